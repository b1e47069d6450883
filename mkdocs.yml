# Documentation site: `mkdocs build --strict` (warnings are errors). The API pages are built
# from the docstrings by mkdocstrings; docs/config.md is regenerated at every build by
# docs/hooks.py; the notebooks are rendered as pages without being executed.
site_name: photojax
site_description: Photoelastic force inversion for granular packings, and the jamming transition, in JAX
docs_dir: docs
strict: true
theme:
  name: readthedocs
  navigation_depth: 3

# contributor notes and the build's own scripts are not pages
exclude_docs: |
  /hooks.py
  /gen_config.py

hooks:
  - docs/hooks.py

markdown_extensions:
  - toc:
      permalink: true
  - tables
  - admonition

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

plugins:
  - search
  - mkdocs-jupyter:
      include: ["notebooks/*.py"]
      execute: false
      cache: false
      include_source: false
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            # the docstrings give shapes and units in the text, not types, and document
            # related arguments together ("f, alpha, beta: (K,) ..."): neither is an error
            docstring_options:
              warn_missing_types: false
              warn_unknown_params: false
              # a Returns: block is one description (continuation lines included)
              returns_multiple_items: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_if_no_docstring: false
            members_order: source
            filters: ["!^_"]
            heading_level: 2
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: false

nav:
  - Home: index.md
  - Conventions: conventions.md
  - The model: model.md
  - Status codes: status.md
  - Configuration: config.md
  - Architecture: architecture.md
  - Series: series.md
  - Notebooks:
      - "01 Forward model": notebooks/01_forward_model.py
      - "02 Solving": notebooks/02_solving.py
      - "03 Real images": notebooks/03_real_images.py
      - "04 Jamming": notebooks/04_jamming.py
  - API reference:
      - Scene and settings: api/scene.md
      - Forward model: api/forward.md
      - Inverse problem: api/inverse.md
      - Image: api/image.md
      - Pipeline: api/pipeline.md
      - Series: api/series.md
      - Analysis and synthetic data: api/analysis.md
