"""Running ``laenet`` in-process in tests: exit status, stdout and stderr of one command line."""

from __future__ import annotations

import pytest

from laenet.cli import main


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    try:
        main(list(argv))
        code = 0
    except SystemExit as exc:
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err
