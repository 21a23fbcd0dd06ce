site_name: sb3-crr
site_description: Critic Regularized Regression (Wang et al., NeurIPS 2020) for Stable-Baselines3
docs_dir: docs
exclude_docs: hooks.py
strict: true

nav:
  - Home: index.md
  - Algorithms:
      - CRR (and BC): algorithms/crr.md
      - D4PG, ABM, BCQ: algorithms/baselines.md
  - Guide:
      - Offline evaluation: guide/offline_evaluation.md
      - The Hugging Face hub: guide/hub.md
      - Speed: guide/speed.md
  - API: api.md
  - Changelog: changelog.md

theme:
  name: readthedocs

hooks:
  - docs/hooks.py

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: sphinx
            merge_init_into_class: true
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            members_order: source
            filters: ["!^_"]
            heading_level: 3
