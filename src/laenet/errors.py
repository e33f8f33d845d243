"""Errors a user can cause; the CLI prints them as one line each and exits with status 2."""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class LaenetError(Exception):
    """An error caused by the user's input (a bad file, an impossible value); one line per problem."""


class Interrupted(Exception):
    """Ctrl-C during a command, with where its finished work is kept: the CLI prints it as one line and exits
    with status 130."""


class ScenarioError(LaenetError):
    """A scenario file that cannot be used, with the file, field path and reason in the message."""


class InfeasibleError(LaenetError):
    """No resolution of the profile meets a user's accuracy requirement (C1)."""


def did_you_mean(word: str, choices: Iterable[str]) -> str:
    """`` (did you mean 'x'?)`` for the closest of ``choices`` to a mistyped ``word``, else ``''``."""
    close = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""
