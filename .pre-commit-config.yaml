# ruff from the project's environment (python -m pip install -e ".[test,dev]"),
# so the hooks need no download
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check --fix
        language: system
        types_or: [python, pyi]
      - id: ruff-format
        name: ruff format
        entry: ruff format
        language: system
        types_or: [python, pyi]
      - id: import-check
        name: one-way imports
        entry: python tools/import_check.py
        language: system
        pass_filenames: false
        files: ^rheojax/
