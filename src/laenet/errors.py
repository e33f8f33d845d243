"""Errors a user can cause; the CLI prints them as one line and exits with status 2."""


class LaenetError(Exception):
    """An error caused by the user's input (a bad file, an impossible value)."""


class ScenarioError(LaenetError):
    """A scenario file that cannot be used, with the file, field path and reason in the message."""


class InfeasibleError(LaenetError):
    """No resolution of the profile meets a user's accuracy requirement (C1)."""
