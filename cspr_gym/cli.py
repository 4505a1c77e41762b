"""The ``cspr`` console script: one subcommand per module, each with ``register(subparsers)``.

Each module's ``register`` adds its parser and sets ``func`` to the function that runs it.
"""

from __future__ import annotations

import argparse
import importlib
import sys

#: Modules that provide subcommands, in the order of ``cspr --help``.
SUBCOMMAND_MODULES = (
    "cspr_gym.commands.demo",
    "cspr_gym.commands.evaluate",
    "cspr_gym.commands.reproduce",
    "cspr_gym.commands.train",
    "cspr_gym.commands.leaderboard",
    "cspr_gym.commands.bench",
)


def build_parser() -> argparse.ArgumentParser:
    """The ``cspr`` argument parser with every subcommand."""
    parser = argparse.ArgumentParser(prog="cspr", description="cspr-gym: simulate, evaluate, train, compare.")
    sub = parser.add_subparsers(dest="command", required=True)
    for module in SUBCOMMAND_MODULES:
        importlib.import_module(module).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``cspr`` with ``argv`` (default: the command line); returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result = args.func(args)
    except ValueError as exc:  # bad input: a clear message, no traceback
        print(f"cspr {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except ImportError as exc:  # an optional dependency (extra) is missing
        print(f"cspr {args.command}: error: {exc}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:  # Ctrl-C: one line, the shell's code for SIGINT
        print(f"cspr {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
