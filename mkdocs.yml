# The documentation site: `mkdocs build --strict` (or `mkdocs serve`) from the repository
# root, after `pip install -e ".[docs]"`.  It builds offline: no web fonts, no CDN, no
# analytics, no plugin that fetches anything.
site_name: mecanum-jax
site_description: >-
  Batched, differentiable simulation and parameter identification of four-wheel mecanum
  vehicles (Becker et al. 2014) in JAX
docs_dir: docs
# Not documentation pages: the griffe extension the API reference is rendered with.
exclude_docs: |
  _griffe/
strict: true
# Broken links and anchors between pages fail the strict build too.
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
use_directory_urls: false

theme:
  name: material
  font: false          # no Google Fonts: the system fonts, and the build stays offline
  features:
    - navigation.sections
    - navigation.top
    - navigation.footer
    - toc.follow
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      primary: indigo
      accent: indigo

nav:
  - Home: index.md
  - Guide:
      - The model: model.md
      - Recording your own robot: recording.md
      - Calibrate your robot: calibrate.md
      - Fitting from Python: fitting.md
      - Uncertainty and identifiability: uncertainty.md
      - Sensitivity and sweeps: sensitivity.md
      - Designing an experiment: design.md
      - Monte Carlo: montecarlo.md
      - Performance: performance.md
      - What was validated and how: validation.md
      - Run-log format: run-log-format.md
      - Examples: examples.md
      - The source tree: source-tree.md
  - API reference:
      - Overview: api/index.md
      - "mecanum_jax: model and simulation": api/model.md
      - "mecanum_jax: run logs and sensors": api/logs.md
      - "identification": api/identification.md

plugins:
  - search          # lunr, bundled with the theme: no network
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              # Arrays are typed Any on purpose (shapes go in the docstrings); griffe would
              # warn for every argument documented without a type.
              warn_missing_types: false
            extensions:
              - docs/_griffe/sphinx_roles.py:SphinxRoles
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_root_members_full_path: false
            show_symbol_type_heading: true
            show_symbol_type_toc: true
            show_signature_annotations: true
            separate_signature: true
            signature_crossrefs: true
            merge_init_into_class: true
            members_order: source
            show_if_no_docstring: true
            show_labels: false
            heading_level: 3
            filters: ["!^_"]
            docstring_section_style: list

markdown_extensions:
  - toc:
      permalink: true
  - admonition
  - attr_list
  - md_in_html
  - tables
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.highlight:
      use_pygments: true
  - pymdownx.inlinehilite
