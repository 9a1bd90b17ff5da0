# The checks of `make lint`, before each commit. Once, after `make setup`:
#   .venv/bin/pre-commit install
# The hooks run the tools of the project's venv (pinned in pyproject's `test` extra), so that
# pre-commit, `make lint` and CI agree on their versions and nothing is fetched: commit from a
# shell with .venv/bin on PATH (`source .venv/bin/activate`). Run every hook on every file:
#   .venv/bin/pre-commit run --all-files
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check --fix --force-exclude
        language: system
        types_or: [python, pyi]
        require_serial: true
      - id: ruff-format
        name: ruff format
        entry: ruff format --force-exclude
        language: system
        types_or: [python, pyi]
        require_serial: true
      - id: mypy
        name: mypy
        entry: mypy
        language: system
        types_or: [python, pyi]
        pass_filenames: false  # mypy checks the files listed in pyproject's [tool.mypy]
        require_serial: true
