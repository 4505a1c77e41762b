"""Scripts: the demo, evaluation, benchmark, RL training and the leaderboard (``cspr`` subcommands)."""
