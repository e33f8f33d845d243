"""The ``laenet`` command line (docs/mdp.md#policies-and-the-evaluator).

Every command that reports numbers accepts ``--json`` and then prints one JSON object on stdout.  Exit
status: 0 on success, 2 on a user error (one line on stderr), 1 on an internal error (with traceback).
Each command lives in its own module under :mod:`laenet.commands` with ``register(subparsers)``; heavy
imports happen inside the command so that ``laenet --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from laenet import __version__
from laenet.errors import Interrupted, LaenetError

COMMAND_MODULES = ("solve", "evaluate", "train", "design_reward", "optimize_trajectory", "reproduce", "sweep", "plot")


class UsageError(LaenetError):
    """A malformed command line."""


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports a usage mistake as one line (and exit status 2) instead of usage + error."""

    def error(self, message: str) -> None:  # type: ignore[override]
        """The subcommand's name before the message (``main`` adds the leading ``laenet: error:``)."""
        raise UsageError(message if self.prog == "laenet" else f"{self.prog.removeprefix('laenet ')}: {message}")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(
        prog="laenet",
        description="Simulate and optimise UAV-enabled LAENets with onboard VLM inference (ARPO + LLaRA).",
    )
    parser.add_argument("--version", action="version", version=f"laenet {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    for name in COMMAND_MODULES:
        importlib.import_module(f"laenet.commands.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> None:
    """Entry point: user errors become one line on stderr and exit status 2."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return
        args.func(args)
    except LaenetError as exc:
        sys.stderr.writelines(f"laenet: error: {line}\n" for line in str(exc).splitlines() or [""])
        sys.exit(2)
    except Interrupted as exc:
        sys.stderr.write(f"laenet: interrupted; {exc}\n")
        sys.exit(130)
    except KeyboardInterrupt:
        sys.stderr.write("laenet: interrupted (finished work is kept; rerun with --resume where offered)\n")
        sys.exit(130)


if __name__ == "__main__":
    main()
