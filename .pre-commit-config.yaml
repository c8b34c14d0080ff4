# Contributors: `pip install pre-commit && pre-commit install`; CI runs the same checks (.ci/run).
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7
    hooks:
      - id: ruff-check
        args: [--fix]
      - id: ruff-format
  - repo: local
    hooks:
      - id: mypy
        name: mypy (uq4r package)
        entry: mypy
        language: system
        pass_filenames: false
        types: [python]
