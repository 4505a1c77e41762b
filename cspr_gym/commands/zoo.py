"""rl-zoo's scripts on CSPR-v0, for the one of them that cannot find it alone.

rl-zoo's own entry points train and enjoy an agent on CSPR-v0 (``--gym-packages cspr_gym``,
``--conf-file train/hyperparams/ppo.yml``; see docs/rl.md). Its ``record_video`` script has no
``--gym-packages`` and ignores the hyperparameter file's ``env_kwargs`` (so it would film the agent
in another env than it was trained in, e.g. at ``frame_skip=1``). This module runs any of the three
scripts with ``CSPR-v0`` registered and, when rl-zoo builds the env to show the agent, with the
saved ``env_kwargs`` of the run under those of ``args.yml`` and of the command line::

    python -m cspr_gym.commands.zoo record_video --algo ppo --env CSPR-v0 -f logs -n 500

The arguments after the script's name are rl-zoo's, unchanged.
"""

from __future__ import annotations

import runpy
import sys
from typing import Any

#: rl-zoo scripts this runs: name → module.
SCRIPTS = {"train": "rl_zoo3.train", "enjoy": "rl_zoo3.enjoy", "record_video": "rl_zoo3.record_video"}


def _with_saved_env_kwargs(create_test_env: Any) -> Any:
    """rl-zoo's ``create_test_env`` that also applies ``hyperparams["env_kwargs"]`` (the run's saved
    ``config.yml``), under the ``env_kwargs`` the script passes."""

    def create(env_id: str, *args: Any, hyperparams: dict[str, Any] | None = None, **kwargs: Any) -> Any:
        hyperparams = dict(hyperparams or {})
        saved = dict(hyperparams.pop("env_kwargs", None) or {})
        kwargs["env_kwargs"] = {**saved, **dict(kwargs.get("env_kwargs") or {})}
        return create_test_env(env_id, *args, hyperparams=hyperparams, **kwargs)

    return create


def main(argv: list[str] | None = None) -> int:
    """Run ``rl_zoo3.<script>`` with ``argv[1:]`` as its command line; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in SCRIPTS:
        print(f"usage: python -m cspr_gym.commands.zoo {{{','.join(SCRIPTS)}}} [rl-zoo arguments]", file=sys.stderr)
        return 2
    try:
        import rl_zoo3
        import rl_zoo3.utils
    except ImportError as exc:
        print(f"rl-zoo is not installed: pip install 'cspr-gym[rl,zoo]' ({exc})", file=sys.stderr)
        return 3

    import cspr_gym  # noqa: F401  (registers CSPR-v0)

    patched = _with_saved_env_kwargs(rl_zoo3.utils.create_test_env)
    rl_zoo3.utils.create_test_env = patched
    rl_zoo3.create_test_env = patched  # type: ignore[attr-defined]
    script = SCRIPTS[argv[0]]
    sys.argv = [script, *argv[1:]]
    try:
        runpy.run_module(script, run_name="__main__", alter_sys=True)
    except SystemExit as exc:  # argparse's --help and errors
        return int(exc.code or 0) if not isinstance(exc.code, str) else 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
