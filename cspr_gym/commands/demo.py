"""``cspr demo``: one short episode on CSPR-v0, printing tensions and errors as it goes."""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import cspr_gym  # noqa: F401  (registers CSPR-v0)
from cspr_gym.baselines.registry import CONTROLLERS, make_controller
from cspr_gym.commands._output import seed_argument
from cspr_gym.evaluation import ControllerError, checked_predict, controller_name


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the ``demo`` subcommand."""
    p = sub.add_parser("demo", help="run one short episode and print tensions and errors")
    p.add_argument("--reference", default="circle", help="reference path name (default: circle)")
    p.add_argument(
        "--controller",
        default="feedforward",
        help=f"one of {', '.join(CONTROLLERS)}, or your own package.module:ClassName (default: feedforward)",
    )
    p.add_argument("--seed", type=seed_argument, default=0, help="seed of the env reset, >= 0 (default: 0)")
    p.add_argument("--every", type=float, default=0.5, help="print every this many seconds")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the demo episode."""
    if not args.every > 0:
        raise ValueError(f"--every must be a positive time (s), got {args.every}")
    env = gym.make("CSPR-v0", reference=args.reference)
    u = env.unwrapped
    controller = make_controller(args.controller, u.nominal_params, u.observation_structure)  # type: ignore[attr-defined]
    name = controller_name(controller)
    obs, info = env.reset(seed=args.seed)
    every = max(round(args.every / u.dt), 1)  # type: ignore[attr-defined]
    print(f"CSPR-v0, reference {info['reference_name']}, controller {args.controller}")
    print(f"{'t (s)':>6} {'T1 (N)':>8} {'T2 (N)':>8} {'T3 (N)':>8} {'tracking (mm)':>14} {'contour (mm)':>13} slack")
    worst_contour = 0.0
    k = 0
    state = None
    while True:
        action, state = checked_predict(controller, name, obs, state, np.array([k == 0]), float(k * u.dt))  # type: ignore[attr-defined]
        try:
            obs, _, terminated, truncated, info = env.step(action)
        except ValueError as exc:  # the env's check of the action
            raise ControllerError(f"controller {name!r}: predict() returned an action the env refused: {exc}") from exc
        k += 1
        worst_contour = max(worst_contour, info["contour_error"])
        if k % every == 0 or terminated or truncated:
            t = info["tensions"]
            print(
                f"{info['time']:6.2f} {t[0]:8.2f} {t[1]:8.2f} {t[2]:8.2f} "
                f"{1e3 * info['tracking_error']:14.4f} {1e3 * info['contour_error']:13.4f} {np.any(info['slack'])}"
            )
        if terminated or truncated:
            break
    end = info["termination_reason"] or "path done"
    print(f"max contour error {1e3 * worst_contour:.4f} mm over {k} steps; end: {end}")
    env.close()
    return 0
