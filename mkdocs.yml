site_name: scenecl
site_description: Continual adaptation of semantic segmentation from posed RGB-D sequences
docs_dir: docs
site_dir: site
strict: true
# pages include sections of the README: `make docs` rebuilds when it changes too
watch: [README.md]
exclude_docs: |
  *.py

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - The benchmark: benchmark.md
  - The online protocol: online.md
  - Results and tracking: results.md
  - Extending:
      - Adding a baseline: extending/baseline.md
      - Adding a model: extending/model.md
      - Adding a dataset: extending/dataset.md
      - Adding a mapping backend: extending/mapping.md
  - On a cluster: cluster.md
  - Internals: internals.md
  - API reference: api.md

theme:
  name: material
  features:
    - content.code.copy
    - navigation.sections
    - navigation.top
    - toc.follow

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  # the README's sections, included where a page shows them too (one text for both)
  - pymdownx.snippets:
      base_path: [.]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          # The repository root is the package scenecl (setup.cfg: package_dir scenecl = .), and
          # griffe looks for a folder of that name: `make docs` links build/docs-src/scenecl to
          # the root, whatever the checkout's folder is called.
          paths: [build/docs-src]
          options:
            extensions: [docs/sphinx_roles.py:SphinxRoles]
            docstring_style: sphinx
            merge_init_into_class: true
            show_root_heading: true
            show_source: false
            members_order: source
            heading_level: 3
