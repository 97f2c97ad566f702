# scenecl — `make demo` runs the smoke benchmark (about 2 minutes), `make run` the default
# benchmark, `make test` the test suite.
# Each installs what is missing first; `make setup` is a no-op once done.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.scenecl-installed
CONFIG ?= configs/synthetic.yaml
# Debian packages the stack needs at run time (open3d loads libusb-1.0).
SYSTEM_LIBS := libusb-1.0-0

.PHONY: setup system-libs demo run sweep calibration test lint clean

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

sweep: setup
	$(BIN)/scenecl sweep --config $(CONFIG)

# the shift strength from properties of the data on the dev scenes: results/calibration/
calibration: setup
	$(BIN)/scenecl calibrate --config $(CONFIG)

# one worker per core (at most 4), a test file per worker at a time: tests/conftest.py orders
# the files, slowest first, so that the workers end together
test: setup
	$(BIN)/python -m pytest -q -n auto --maxprocesses 4 --dist loadfile --no-loadscope-reorder

lint: setup
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) .cache runs *.egg-info
