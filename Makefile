# scenecl — `make demo` runs the smoke benchmark (about 2 minutes), `make run` the default
# benchmark, `make test` the test suite, `make docs` serves the documentation.
# Each installs what is missing first; `make setup` is a no-op once done.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.scenecl-installed
DOCS_STAMP := $(VENV)/.scenecl-docs-installed
# mkdocstrings and mypy find the package as a folder named scenecl and read every file under it;
# the repository root (the package, whatever the clone's folder is named) also holds .venv, the
# data and the tests, so it gets a folder of links to the package's sources: __init__.py and the
# top-level sub-packages that setup.cfg lists
DOCS_SRC := build/docs-src/scenecl
SUBPACKAGES = $(shell sed -n '/^packages =/,/^[a-z_]* =/s/^ *scenecl\.\([a-z_]*\)$$/\1/p' setup.cfg)
CONFIG ?= configs/synthetic.yaml
# Debian packages the stack needs at run time (open3d loads libusb-1.0).
SYSTEM_LIBS := libusb-1.0-0

.PHONY: setup system-libs demo run full online sweep budget replay-share calibration test lint docs docs-build docs-src clean

setup: system-libs $(STAMP)

system-libs:
	@missing=""; for lib in $(SYSTEM_LIBS); do \
	  dpkg -s $$lib >/dev/null 2>&1 || ldconfig -p 2>/dev/null | grep -q "$${lib%-0}" || missing="$$missing $$lib"; \
	done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "installing system libraries:$$missing"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing; \
	  else \
	    echo "scenecl needs the system libraries:$$missing"; \
	    echo "install them, e.g.: sudo apt-get install$$missing"; exit 1; \
	  fi; \
	fi

$(STAMP): setup.cfg pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test,ray]'
	touch $(STAMP)

# the smoke preset end to end: data, pre-training, the grid, the report in results/smoke/
demo: setup
	$(BIN)/scenecl run --config smoke
	@echo "demo done: the report is in results/smoke/ (table.md first);" \
	  "for the scenecl command: source $(BIN)/activate"

run: setup
	$(BIN)/scenecl run --config $(CONFIG)

# the held-out reference benchmark: 24 scenes x 3 seeds, hours on 2 cores, resumable
full: setup
	$(BIN)/scenecl run --config configs/synthetic-full.yaml

# the online protocol (adaptation while deployed) on the default scenes x 3 seeds:
# results/synthetic-online/
online: setup
	$(BIN)/scenecl run --config $(CONFIG) protocol=online 'seeds=[0,1,2]' \
	  name=$(notdir $(basename $(CONFIG)))-online

sweep: setup
	$(BIN)/scenecl sweep --config $(CONFIG)

# one-factor experiments on the held-out benchmark's first seed (its data and network), each
# with its findings against synthetic-full's, paired by scene (results/<name>/versus.md): the
# adaptation budget (3x the epochs of replay and of URMA, which has its own; the paper trains
# 50) and the replay share (one replayed sample per new one instead of one per four)
budget: setup
	$(BIN)/scenecl run --config configs/synthetic-full.yaml 'seeds=[0]' adapt.epochs=24 \
	  adapt.urma.epochs=30 'adapt.strategies=[replay,urma]' name=synthetic-full-epochs24
	$(BIN)/scenecl report --run synthetic-full-epochs24 --versus synthetic-full

replay-share: setup
	$(BIN)/scenecl run --config configs/synthetic-full.yaml 'seeds=[0]' \
	  'adapt.replay.ratio=[1,1]' 'adapt.strategies=[replay]' name=synthetic-full-replay-1to1
	$(BIN)/scenecl report --run synthetic-full-replay-1to1 --versus synthetic-full

# the shift strength from properties of the data on the dev scenes: results/calibration/
calibration: setup
	$(BIN)/scenecl calibrate --config $(CONFIG)

# one worker per core (at most 4), a test file per worker at a time: tests/conftest.py orders
# the files, slowest first, so that the workers end together
test: setup
	$(BIN)/python -m pytest -q -n auto --maxprocesses 4 --dist loadfile --no-loadscope-reorder

# the code's lint, its import layers (setup.cfg's [importlinter] contract) and its types
# (setup.cfg's [mypy]: the package through its links, not the tests)
lint: setup docs-src
	$(BIN)/ruff check .
	$(BIN)/lint-imports --no-cache
	MYPYPATH=$(dir $(DOCS_SRC)) $(BIN)/mypy -p scenecl

$(DOCS_STAMP): $(STAMP)
	$(BIN)/python -m pip install -q -e '.[docs]'
	touch $(DOCS_STAMP)

docs-src:
	rm -rf $(DOCS_SRC) && mkdir -p $(DOCS_SRC)
	for f in __init__.py $(SUBPACKAGES); do ln -sfn ../../../$$f $(DOCS_SRC)/$$f; done

# the site at http://127.0.0.1:8000, rebuilt on every edit
docs: $(DOCS_STAMP) docs-src
	$(BIN)/mkdocs serve

# what CI builds: a broken link, a missing page or an API entry that cannot be found fails it
docs-build: $(DOCS_STAMP) docs-src
	$(BIN)/mkdocs build --strict

clean:
	rm -rf $(VENV) .cache runs *.egg-info build site
