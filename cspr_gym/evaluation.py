"""Run one controller on one reference and measure it: :func:`run_episode`, :func:`evaluate`.

A controller is anything with SB3's ``predict(observation, state, episode_start,
deterministic) -> (action, state)`` (and, optionally, ``reset()``): the project's baselines,
an SB3 model, a user's class, or a factory ``(params, observation_structure) -> controller``.
Controller *names* belong to the controllers' layer: ``cspr_gym.baselines.evaluate`` resolves
them and calls :func:`evaluate` (this module never imports the controllers).
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import gymnasium as gym
import numpy as np

from cspr_gym.metrics import Episode, episode_metrics
from cspr_gym.references import Reference
from cspr_gym.scenarios import make_env


class ControllerError(ValueError):
    """A controller that failed during an episode: which one, in which call, and what was expected."""


class _Deadline(BaseException):
    """Raised by the timer inside a running call; a BaseException, so a controller's
    ``except Exception`` cannot swallow it."""


def controller_name(controller: Any) -> str:
    """How messages name a controller: its own ``name`` attribute, else ``module:Class`` (as ``--controller``)."""
    cls = type(controller)
    name = getattr(controller, "name", None)
    if isinstance(name, str) and name and name != "controller":  # "controller": the base class's placeholder
        return name
    return f"{cls.__module__}:{cls.__qualname__}"


@contextmanager
def _episode_deadline(timeout: float | None) -> Iterator[None]:
    """Raise :class:`_Deadline` inside whatever runs when ``timeout`` seconds (wall clock) have passed.

    Uses a SIGALRM timer where there is one and this is the main thread (it interrupts a Python
    loop inside ``predict``); elsewhere :func:`run_episode` checks the clock between steps only.
    """
    armed = (
        timeout is not None and hasattr(signal, "setitimer") and threading.current_thread() is threading.main_thread()
    )
    if not armed:
        yield
        return

    def expire(_signum: int, _frame: Any) -> None:
        raise _Deadline

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, float(timeout))  # type: ignore[arg-type]
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, previous)


def checked_predict(controller: Any, name: str, obs: Any, state: Any, episode_start: Any, t: float) -> tuple[Any, Any]:
    """``controller.predict(...)``, with a :class:`ControllerError` naming it if it raises or
    does not return ``(action, state)``."""
    try:
        result = controller.predict(obs, state=state, episode_start=episode_start, deterministic=True)
    except _Deadline:
        raise
    except Exception as exc:
        raise ControllerError(
            f"controller {name!r}: predict(observation, state, episode_start, deterministic) raised "
            f"{type(exc).__name__}: {exc} (at t = {t:.3f} s)"
        ) from exc
    if not (isinstance(result, tuple) and len(result) == 2):
        shown = repr(result)
        shown = shown if len(shown) <= 80 else shown[:77] + "..."
        raise ControllerError(
            f"controller {name!r}: predict(observation, state, episode_start, deterministic) returned {shown}; "
            f"expected a tuple (action, state), action the 3 motor torques (N·m) (at t = {t:.3f} s)"
        )
    return result


def run_episode(
    env: gym.Env[Any, Any], controller: Any, seed: int | None = None, timeout: float | None = None
) -> Episode:
    """Run ``controller`` on ``env`` for one episode and record it.

    Calls ``controller.reset()`` if it has one, resets the env with ``seed`` and steps until
    termination or truncation. Every step records, from ``info``, the true position, the
    reference, the tensions, slack flags, applied torques and motor states, and the wall time of
    the ``predict`` call (measured here, the same way for every controller, s). If the controller
    reports the tensions it commanded as ``last_tensions`` (N) after every call, they are recorded too.

    A controller that raises, returns something other than ``(action, state)``, gives an action
    the env refuses, or (with ``timeout``, s of wall clock) runs past the time limit raises
    :class:`ControllerError` naming it, the call and what was expected.
    """
    if timeout is not None and not (isinstance(timeout, (int, float)) and timeout > 0 and np.isfinite(timeout)):
        raise ValueError(f"episode timeout must be a positive number of seconds, got {timeout!r}")
    if not callable(getattr(controller, "predict", None)):
        raise ValueError(
            f"controller must have predict(observation, state, episode_start, deterministic), "
            f"got {type(controller).__name__}"
        )
    name = controller_name(controller)
    started = time.perf_counter()
    try:
        with _episode_deadline(timeout):
            return _run(env, controller, name, seed, started, timeout)
    except _Deadline:
        pass
    raise ControllerError(
        f"controller {name!r}: the episode ran longer than the time limit of {timeout} s (wall clock)"
    ) from None


def _run(
    env: gym.Env[Any, Any],
    controller: Any,
    name: str,
    seed: int | None,
    started: float,
    timeout: float | None,
) -> Episode:
    """The episode loop of :func:`run_episode`."""
    reset = getattr(controller, "reset", None)
    if callable(reset):
        try:
            reset()
        except Exception as exc:
            raise ControllerError(f"controller {name!r}: reset() raised {type(exc).__name__}: {exc}") from exc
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
    t = 0.0
    while True:
        t0 = clock()
        action, state = checked_predict(controller, name, obs, state, episode_start, t)
        compute_times.append(clock() - t0)
        commanded.append(getattr(controller, "last_tensions", None))
        episode_start = np.zeros(1, dtype=bool)
        try:
            obs, reward, terminated, truncated, info = env.step(action)
        except ValueError as exc:  # the env's check of the action: shape, finiteness
            raise ControllerError(
                f"controller {name!r}: predict() returned an action the env refused (at t = {t:.3f} s): {exc}"
            ) from exc
        t = float(info["time"])
        if timeout is not None and clock() - started > timeout:
            raise _Deadline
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
        qp_failures=_count(getattr(controller, "qp_failures", None)),
    )


def _count(value: Any) -> int | None:
    """A controller's counter (e.g. ``qp_failures``) as an int, or None if it has none."""
    return int(value) if isinstance(value, (int, np.integer)) and not isinstance(value, bool) else None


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
    controller: Any, reference: str | Reference, seed: int = 0, timeout: float | None = None, **env_kwargs: Any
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
        episode = run_episode(env, ctrl, seed=seed, timeout=timeout)
    finally:
        env.close()
    return episode, episode_metrics(episode)
