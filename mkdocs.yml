# The documentation site: the narrative pages of docs/, the API reference built from the docstrings
# (docs/api/, mkdocstrings), and the repository's README, CHANGELOG and benchmarks/*.md (docs/hooks.py).
# Build: make docs (installs the [docs] extra, then mkdocs build --strict: any warning fails).
site_name: sdeoc_torch
site_description: Data-driven stochastic optimal control of control-affine SDEs through linear transfer operators
docs_dir: docs
site_dir: build/site
strict: true
exclude_docs: |
  hooks.py
  griffe_docstrings.py
hooks:
  - docs/hooks.py
theme:
  name: material
  features: [navigation.sections, navigation.top, search.highlight, content.code.copy]
markdown_extensions:
  - admonition
  - tables
  - toc: {permalink: true}
  - pymdownx.highlight
  - pymdownx.superfences
plugins:
  - search
  - autorefs
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            extensions: [docs/griffe_docstrings.py:HouseDocstrings]
            docstring_style: google
            members_order: source
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            signature_crossrefs: true
            filters: ["!^_"]
nav:
  - Home: README.md
  - Theory: THEORY.md
  - Benchmark problems: BENCHMARKS.md
  - Judging: JUDGING.md
  - Architecture: ARCHITECTURE.md
  - Bad input: BAD_INPUT.md
  - Logged data: LOGGED_DATA.md
  - API reference:
      - api/index.md
      - api/errors.md
      - api/problems.md
      - api/data.md
      - api/operators.md
      - api/control.md
      - api/judging.md
      - api/recipes.md
      - api/pipelines.md
      - api/lightning.md
      - api/artifacts.md
      - api/testing.md
