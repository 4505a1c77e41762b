"""Run one controller on one reference and measure it: :func:`run_episode`, :func:`evaluate`.

A controller is anything with SB3's ``predict(observation, state, episode_start,
deterministic) -> (action, state)`` (and, optionally, ``reset()``): the project's baselines,
an SB3 model, a user's class, or a factory ``(params, observation_structure) -> controller``.
Controller *names* belong to the controllers' layer: ``cspr_gym.baselines.evaluate`` resolves
them and calls :func:`evaluate` (this module never imports the controllers).
"""

from __future__ import annotations

import time
from typing import Any

import gymnasium as gym
import numpy as np

from cspr_gym.metrics import Episode, episode_metrics
from cspr_gym.references import Reference
from cspr_gym.scenarios import make_env


def run_episode(env: gym.Env[Any, Any], controller: Any, seed: int | None = None) -> Episode:
    """Run ``controller`` on ``env`` for one episode and record it.

    Calls ``controller.reset()`` if it has one, resets the env with ``seed`` and steps until
    termination or truncation. Every step records, from ``info``, the true position, the
    reference, the tensions, slack flags, applied torques and motor states, and the wall time of
    the ``predict`` call (measured here, the same way for every controller, s). If the controller
    reports the tensions it commanded as ``last_tensions`` (N) after every call, they are recorded too.
    """
    if not callable(getattr(controller, "predict", None)):
        raise ValueError(
            f"controller must have predict(observation, state, episode_start, deterministic), "
            f"got {type(controller).__name__}"
        )
    reset = getattr(controller, "reset", None)
    if callable(reset):
        reset()
    obs, info = env.reset(seed=seed)
    reference = env.unwrapped.reference  # type: ignore[attr-defined]
    dt = float(env.unwrapped.dt)  # type: ignore[attr-defined]
    keys = (
        "time",
        "position",
        "reference_position",
        "tensions",
        "slack",
        "applied_torque",
        "motor_angles",
        "motor_speeds",
    )
    rec: dict[str, list[Any]] = {k: [] for k in keys}
    rewards: list[float] = []
    compute_times: list[float] = []
    commanded: list[Any] = []
    state: Any = None
    episode_start = np.ones(1, dtype=bool)
    clock = time.perf_counter
    while True:
        t0 = clock()
        action, state = controller.predict(obs, state=state, episode_start=episode_start, deterministic=True)
        compute_times.append(clock() - t0)
        commanded.append(getattr(controller, "last_tensions", None))
        episode_start = np.zeros(1, dtype=bool)
        obs, reward, terminated, truncated, info = env.step(action)
        for k in keys:
            rec[k].append(info[k])
        rewards.append(float(reward))
        if terminated or truncated:
            break
    return Episode(
        time=np.asarray(rec["time"], dtype=float),
        position=np.asarray(rec["position"], dtype=float),
        reference_position=np.asarray(rec["reference_position"], dtype=float),
        tensions=np.asarray(rec["tensions"], dtype=float),
        slack=np.asarray(rec["slack"], dtype=bool),
        torques=np.asarray(rec["applied_torque"], dtype=float),
        motor_angles=np.asarray(rec["motor_angles"], dtype=float),
        motor_speeds=np.asarray(rec["motor_speeds"], dtype=float),
        rewards=np.asarray(rewards, dtype=float),
        compute_times=np.asarray(compute_times, dtype=float),
        tension_min=float(info["tension_min"]),
        tension_max=float(info["tension_max"]),
        dt=dt,
        reference=reference,
        termination_reason=info.get("termination_reason"),
        commanded_tensions=None if any(c is None for c in commanded) else np.asarray(commanded, dtype=float),
    )


def build_controller(controller: Any, env: gym.Env[Any, Any]) -> Any:
    """A controller object: ``controller`` itself if it has ``predict``, else ``controller(params, structure)``.

    A callable is a factory (as in ``cspr_gym.baselines.registry.CONTROLLERS``) called with the
    env's *nominal* parameters and ``observation_structure``; controller *names* are resolved one
    layer up, by ``cspr_gym.baselines.evaluate``.
    """
    if callable(getattr(controller, "predict", None)):
        return controller
    if not callable(controller):
        raise ValueError(
            f"controller must be an object with predict() or a factory(params, observation_structure), "
            f"got {type(controller).__name__}"
        )
    u = env.unwrapped
    built = controller(u.nominal_params, u.observation_structure)  # type: ignore[attr-defined]
    if not callable(getattr(built, "predict", None)):
        raise ValueError(f"controller factory {controller!r} returned {type(built).__name__}, which has no predict()")
    return built


def evaluate(
    controller: Any, reference: str | Reference, seed: int = 0, **env_kwargs: Any
) -> tuple[Episode, dict[str, float | int | None]]:
    """Run a controller (object or factory) on a reference (name or object) and measure it.

    Builds the env with :func:`cspr_gym.scenarios.make_env` (``env_kwargs`` go to ``CSPR-v0``),
    the controller with :func:`build_controller`, runs one episode with ``seed`` and returns it with
    its :func:`~cspr_gym.metrics.episode_metrics`. ``cspr_gym.baselines.evaluate`` is the same
    with controller names.
    """
    env = make_env(reference, **env_kwargs)
    try:
        ctrl = build_controller(controller, env)
        episode = run_episode(env, ctrl, seed=seed)
    finally:
        env.close()
    return episode, episode_metrics(episode)
