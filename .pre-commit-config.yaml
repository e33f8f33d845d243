# pre-commit hooks: `pip install -e '.[dev]' && pre-commit install`, then every `git commit` runs them
# (`pre-commit run --all-files` runs them on the whole tree). The hooks call the ruff and mypy of the
# active environment, so they check with the same versions and settings (pyproject.toml) as CI.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: ruff check --force-exclude
        language: system
        types_or: [python, pyi]
      - id: ruff-format
        name: ruff format
        entry: ruff format --force-exclude
        language: system
        types_or: [python, pyi]
      - id: mypy
        name: mypy (src/, as configured in pyproject.toml)
        entry: mypy
        language: system
        types: [python]
        pass_filenames: false
