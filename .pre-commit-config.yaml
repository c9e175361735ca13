# pre-commit install  (then every commit runs what `make lint` runs, on the changed files)
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: .venv/bin/ruff check --fix
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format
        entry: .venv/bin/ruff format
        language: system
        types: [python]
      - id: import-linter
        name: layer contract (import-linter)
        entry: .venv/bin/lint-imports
        language: system
        pass_filenames: false
        types: [python]
      - id: readme-tables
        name: README parameter tables from the schema
        entry: .venv/bin/python -m mm_estimator.config.docs README.md
        language: system
        pass_filenames: false
        files: ^(mm_estimator/config/|README.md)
