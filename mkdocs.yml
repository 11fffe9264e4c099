site_name: rheojax
site_description: JAX-differentiable finite elements for rheological objects
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
exclude_docs: |
  notebooks/*.py
nav:
  - Getting started: index.md
  - The method: method.md
  - Finite strain: finite.md
  - Linear solvers: solvers.md
  - Fit your own data: fit-your-data.md
  - Estimation and pipelines: identification.md
  - Sweeps and batches: sweeps.md
  - Command line and output files: cli.md
  - Scenario and experiment files: toml.md
  - Examples: examples.md
  - Notebooks:
      - Fitting an experiment: notebooks/fit_experiment.ipynb
      - An identification pipeline: notebooks/identification_pipeline.ipynb
  - Architecture: architecture.md
  - API reference: api.md
  - Contributing: contributing.md

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
extra_javascript:
  - https://unpkg.com/mathjax@3/es5/tex-mml-chtml.js
plugins:
  - search
  # the notebooks as last run by tools/execute_notebooks.py (their stored outputs)
  - mkdocs-jupyter:
      execute: false
      include: ["*.ipynb"]
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            members_order: source
            show_signature_annotations: false
            heading_level: 2
