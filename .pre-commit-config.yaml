# pre-commit install  (the hooks run the project's own .venv tools: `make venv` first)
repos:
  - repo: local
    hooks:
      - id: ruff-format
        name: ruff format
        entry: .venv/bin/ruff format
        language: system
        types: [python]
      - id: ruff-check
        name: ruff check
        entry: .venv/bin/ruff check --fix
        language: system
        types: [python]
      - id: mypy
        name: mypy
        entry: .venv/bin/mypy fxtgen
        language: system
        types: [python]
        pass_filenames: false
