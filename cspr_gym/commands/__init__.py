"""One module per ``cspr`` subcommand; each has ``register(subparsers)`` and ``run(args)``."""
