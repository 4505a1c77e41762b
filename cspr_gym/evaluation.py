"""Run one controller on one reference and measure it: :func:`run_episode`, :func:`evaluate`.

A controller is anything with SB3's ``predict(observation, state, episode_start,
deterministic) -> (action, state)`` (and, optionally, ``reset()``): the project's baselines,
an SB3 model, a user's class. Controller *names* are resolved through
``baselines.registry.make_controller``, imported when needed (``baselines`` depends on
``cspr_gym``, not the other way round).
"""

from __future__ import annotations

import time
from typing import Any

import gymnasium as gym
import numpy as np

import cspr_gym  # noqa: F401  (registers CSPR-v0)
from cspr_gym.metrics import Episode, episode_metrics
from cspr_gym.references import Reference

ENV_ID = "CSPR-v0"


def make_env(reference: str | Reference, **env_kwargs: Any) -> gym.Env[Any, Any]:
    """The evaluation environment: ``gym.make("CSPR-v0", reference=..., **env_kwargs)``.

    The one place where evaluation builds its env (scenarios extend it here). ``env_kwargs``
    are CSPREnv's arguments (``params``, ``nominal_params``, ``preview_steps``, ...); an unknown
    reference name is a ValueError listing the valid ones.
    """
    return gym.make(ENV_ID, reference=reference, **env_kwargs)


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
    """A controller object: ``controller`` itself if it has ``predict``, else built by name.

    Names go through ``baselines.registry.make_controller`` with the env's *nominal* parameters
    and ``observation_structure``; an unknown name is a ValueError listing the valid ones.
    """
    if callable(getattr(controller, "predict", None)):
        return controller
    if not isinstance(controller, str):
        raise ValueError(f"controller must be a name or an object with predict(), got {type(controller).__name__}")
    from baselines.registry import make_controller  # lazy: baselines depends on cspr_gym

    u = env.unwrapped
    return make_controller(controller, u.nominal_params, u.observation_structure)  # type: ignore[attr-defined]


def evaluate(
    controller: Any, reference: str | Reference, seed: int = 0, **env_kwargs: Any
) -> tuple[Episode, dict[str, float | int | None]]:
    """Run a controller (name or object) on a reference (name or object) and measure it.

    Builds the env with :func:`make_env` (``env_kwargs`` go to ``CSPR-v0``, plus the env options a
    named controller needs, ``baselines.registry.controller_env_kwargs``), the controller with
    :func:`build_controller`, runs one episode with ``seed`` and returns it with its
    :func:`~cspr_gym.metrics.episode_metrics`.
    """
    if isinstance(controller, str):
        from baselines.registry import controller_env_kwargs  # lazy: baselines depends on cspr_gym

        for key, value in controller_env_kwargs(controller).items():
            if key in env_kwargs and env_kwargs[key] != value:
                raise ValueError(
                    f"controller {controller!r} needs the env option {key}={value!r}, but {env_kwargs[key]!r} was given"
                )
            env_kwargs[key] = value
    env = make_env(reference, **env_kwargs)
    try:
        ctrl = build_controller(controller, env)
        episode = run_episode(env, ctrl, seed=seed)
    finally:
        env.close()
    return episode, episode_metrics(episode)
