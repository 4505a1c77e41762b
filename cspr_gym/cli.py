"""The ``cspr`` console script: one subcommand per module, each with ``register(subparsers)``.

Each module's ``register`` adds its parser and sets ``func`` to the function that runs it.
"""

from __future__ import annotations

import argparse
import importlib
import sys

#: The module of each subcommand, in the order of ``cspr --help``: ``cspr NAME ...`` imports that
#: one only (the others pull in the controllers, matplotlib, joblib, ...: start-up a command need not pay).
SUBCOMMAND_OF = {
    "demo": "cspr_gym.commands.demo",
    "evaluate": "cspr_gym.commands.evaluate",
    "reproduce": "cspr_gym.commands.reproduce",
    "train": "cspr_gym.commands.train",
    "agent-report": "cspr_gym.commands.train",
    "leaderboard": "cspr_gym.commands.leaderboard",
    "bench": "cspr_gym.commands.bench",
}
#: Modules that provide subcommands, each with ``register(subparsers)``.
SUBCOMMAND_MODULES = tuple(dict.fromkeys(SUBCOMMAND_OF.values()))


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``cspr`` argument parser with every subcommand, or only with ``command``'s module's
    (the subcommands it registers)."""
    parser = argparse.ArgumentParser(prog="cspr", description="cspr-gym: simulate, evaluate, train, compare.")
    sub = parser.add_subparsers(dest="command", required=True)
    modules = SUBCOMMAND_MODULES if command not in SUBCOMMAND_OF else (SUBCOMMAND_OF[command],)
    for module in modules:
        importlib.import_module(module).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``cspr`` with ``argv`` (default: the command line); returns the exit code."""
    words = sys.argv[1:] if argv is None else argv
    parser = build_parser(words[0] if words else None)  # `cspr --help`: every subcommand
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
