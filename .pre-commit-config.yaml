# ruff (format + lint) and mypy on every commit: `pip install pre-commit && pre-commit install`.
# The hooks use the project's own environment (language: system), so their versions are the ones
# `make lint` runs.
repos:
  - repo: local
    hooks:
      - id: ruff-format
        name: ruff format
        entry: .venv/bin/ruff format
        language: system
        types: [python]
      - id: ruff
        name: ruff check
        entry: .venv/bin/ruff check --fix
        language: system
        types: [python]
      - id: mypy
        name: mypy src
        entry: .venv/bin/mypy src
        language: system
        pass_filenames: false
        files: ^src/
