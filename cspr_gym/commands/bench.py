"""``cspr bench``: steps per second of the envs and the controllers' time per step, in one run.

    cspr bench [--json FILE] [--steps N]

Measures, on this machine and in this run:

* ``gym.make("CSPR-v0")`` and ``gym.make("Pendulum-v1")``: the same number of steps with random
  actions drawn beforehand from each action space, reset when an episode ends; steps/s and
  their ratio;
* the native vector env (``gym.make_vec(..., vectorization_mode="vector_entry_point")``) at
  N = 1, 64, 1024, 4096 robots: robot-steps/s, with its default threads and, where that is more
  than one, with one thread too;
* training: SB3's PPO with the shipped ``rl-bounded`` agent's hyperparameters
  (``train/hyperparams/ppo.yml``: training paths, bounded residual, log tracking reward, plant
  bounds cost) on CSPR-v0 as ``cspr train --vec-env native`` builds it, and the same PPO
  (n_envs, n_steps, batch, epochs, network, VecNormalize) on ``Pendulum-v1`` in a
  ``DummyVecEnv``: env-steps/s of ``learn``, their ratio, and the share of the learn time spent
  in the envs; and what a random training path costs on reset (drawn, then a robot reset on it),
  in µs and in CSPR-v0 steps;
* the controllers' control step over one closed-loop episode on the circle: median and p99 of
  the time of ``predict`` (µs), and how many times they fit in the 2 ms control period.

Each figure is printed with its target (:data:`TARGETS`, issue 15). Each timing is the best of
``--repeats`` runs (other processes on the machine only ever slow a run down; the two trainings
alternate, so that both meet the same load), except ``--kernel-parts``' medians over consecutive
steps (each a new state); the load average before and after is reported,
because it is what makes numbers from a busy machine low. A
controller that is missing or fails is reported as skipped.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import cspr_gym
from cspr_gym.commands._output import output_file, output_folder, seed_argument
from cspr_gym.envs.threads import usable_cpus
from cspr_gym.params import RobotParams
from cspr_gym.sensors import check_count

#: The control period of the paper's robot (s): the real-time budget of one control step.
BUDGET_S = RobotParams().control_period
#: The hyperparameter file of the training measurement: the shipped ``rl-bounded`` agent's
#: (baselines/agents/ppo-bounded), the default of ``cspr train``.
TRAIN_HYPERPARAMS = "ppo.yml"
#: The pool of the pooled training-path measurement (``TrainingPaths(pool=...)``).
POOL_SIZE = 256
#: Steps of random actions before ``--kernel-parts`` times the kernels (the robots far from the
#: path by then, as in the vector env's measurement).
KERNEL_PARTS_STEPS = 150
#: Consecutive steps timed by ``--kernel-parts`` (their medians count).
KERNEL_PARTS_SAMPLES = 50
#: Steps of the training envs before their measurement (``--paths-vector-size``).
PATHS_WARM_UP = 600
#: The targets the report prints next to each figure: (comparison, value).
TARGETS: dict[str, tuple[str, float]] = {
    "env_vs_pendulum": (">=", 1.5),
    "vector_steps_per_s/1024": (">=", 3e6),
    "vector_steps_per_s/4096": (">=", 4e6),
    "train_vs_pendulum": (">=", 0.9),
    "train_env_share": ("<=", 0.2),
    # issue 15: a random path on reset (drawn, a robot reset on it) costs "a few" CSPR-v0 steps
    "train_path_vs_env_step": ("<=", 5.0),
    # the same with the paths from a pool (TrainingPaths(pool=POOL_SIZE)), the issue's other way
    "train_pool_vs_env_step": ("<=", 5.0),
    "mpc_step_median_us": ("<=", 15.0),
    "mpc_step_p99_us": ("<=", 60.0),
}


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the ``bench`` subcommand."""
    p = sub.add_parser("bench", help="measure env steps/s (vs Pendulum-v1), vector env and controller step times")
    p.add_argument("--steps", type=int, default=20000, help="steps of CSPR-v0 and of Pendulum-v1 (default: 20000)")
    p.add_argument(
        "--vector-sizes",
        default="1,64,1024,4096",
        help="robot counts of the native vector env, comma-separated (default: 1,64,1024,4096)",
    )
    p.add_argument(
        "--vector-robot-steps",
        type=int,
        default=200_000,
        help="robot-steps per vector env measurement (at least 10 steps each; default: 200000)",
    )
    p.add_argument(
        "--num-threads",
        type=int,
        default=None,
        help="num_threads of the vector env (default: its own choice, measured while it runs)",
    )
    p.add_argument(
        "--train-timesteps",
        type=int,
        default=8192,
        help="env-steps of each PPO learn (CSPR-v0 and Pendulum-v1), rounded up to whole rollouts; "
        "0 skips the training measurement (default: 8192, two rollouts)",
    )
    p.add_argument(
        "--paths-vector-size",
        type=int,
        default=0,
        help="also step the native SB3 training envs of N robots on random training paths, new ones and "
        "from a pool (TrainingPaths and the shipped agent's bounded PD law at zero action), 400 steps "
        "after 600; 0 skips it (default)",
    )
    p.add_argument(
        "--kernel-parts",
        type=int,
        default=0,
        metavar="N",
        help="also time the compiled step's parts for N robots in one thread (CPU time a robot: the "
        "whole step, the physics, the errors with the contour search and reward, the observation), "
        f"the median of {KERNEL_PARTS_SAMPLES} consecutive steps after {KERNEL_PARTS_STEPS} steps of random "
        "actions; 0 skips it (default)",
    )
    p.add_argument(
        "--train-vec-env",
        choices=("native", "dummy"),
        default="native",
        help="the training envs of CSPR-v0, as cspr train --vec-env (default: native)",
    )
    p.add_argument("--controllers", default="mpc,mpc-ff,pid,pid-bounded", help="controllers to time, comma-separated")
    p.add_argument("--reference", default="circle", help="reference of the closed-loop episodes (default: circle)")
    p.add_argument(
        "--controller-steps", type=int, default=None, help="cut the closed-loop episodes after this many steps"
    )
    p.add_argument("--repeats", type=int, default=3, help="runs per timing; the best counts (default: 3)")
    p.add_argument("--seed", type=seed_argument, default=0, help="seed of the actions and resets, >= 0 (default: 0)")
    p.add_argument(
        "--busy-cores",
        type=int,
        default=0,
        help="keep this many cores busy with spinning processes during the whole run, to see the "
        "envs and controllers on a shared machine (default: 0)",
    )
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="write the results as JSON here")
    p.add_argument(
        "--profile",
        type=Path,
        default=None,
        metavar="DIR",
        help="then profile the single env and the vector env at the largest N with pyinstrument "
        "(the dev extra): text reports profile_single.txt, profile_vector_<N>.txt in DIR",
    )
    p.set_defaults(func=run)


def _best_time(run_once: Callable[[], None], repeats: int) -> float:
    """Shortest wall time (s) of ``repeats`` calls."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        run_once()
        best = min(best, time.perf_counter() - t0)
    return best


def env_steps_per_s(env_id: str, steps: int, repeats: int, seed: int) -> float:
    """Steps/s of ``gym.make(env_id)`` under random actions (drawn beforehand), reset at episode ends."""
    env = gym.make(env_id)
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(steps)]
    env.reset(seed=seed)
    for a in actions[:10]:  # warm up (compiled kernels load, the env checker's first step)
        env.step(a)

    def run_once() -> None:
        env.reset(seed=seed)
        for a in actions:
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                env.reset()

    elapsed = _best_time(run_once, repeats)
    env.close()
    return steps / elapsed


def vector_steps_per_s(
    num_envs: int, robot_steps: int, repeats: int, seed: int, num_threads: int | None = None
) -> tuple[float, int, float]:
    """Robot-steps/s of the native vector env with ``num_envs`` robots (random actions), its
    threads (``num_threads``; ``None``: the env's default) and the share of steps run in them."""
    env = gym.make_vec("CSPR-v0", num_envs=num_envs, vectorization_mode="vector_entry_point", num_threads=num_threads)
    steps = max(robot_steps // num_envs, 10)
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(steps)]
    env.reset(seed=seed)
    for a in actions[:3]:
        env.step(a)

    def run_once() -> None:
        # Stepping only: the initial reset of all N robots is set-up, not throughput; robots whose
        # episode ends restart by themselves (next-step autoreset) and that is counted.
        for a in actions:
            env.step(a)

    elapsed = _best_time(run_once, repeats)
    vector: Any = env.unwrapped
    choice = vector.thread_choice
    env.close()
    return num_envs * steps / elapsed, int(vector.num_threads), choice.parallel_steps / choice.steps


def _stepped_env(num_envs: int, threads: int, steps: int, drawn: int, seed: int) -> tuple[Any, Any, list[Any]]:
    """The native vector env of ``num_envs`` robots in ``threads`` threads after ``steps`` steps
    of seeded random actions, its simulation, and the ``drawn`` actions (those steps' first)."""
    env = gym.make_vec("CSPR-v0", num_envs=num_envs, vectorization_mode="vector_entry_point", num_threads=threads)
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(drawn)]
    env.reset(seed=seed)
    for a in actions[:steps]:
        env.step(a)
    return env, env.unwrapped._sim, actions  # type: ignore[attr-defined]


def _step_outputs(sim: Any) -> tuple[Any, ...]:
    """New output arrays of :func:`~cspr_gym.envs.kernels.step_robots` for the robots of ``sim``
    (results and flags in rows of 3, observation, rewards, end flags), as its step makes them."""
    from cspr_gym.envs.layout import END_FLAGS, N_FLAG_ROWS, N_FLOAT_ROWS

    n, size = sim.num_envs, sim._obs_high.shape[0]
    return (
        np.empty((n, N_FLOAT_ROWS, 3)), np.empty((n, N_FLAG_ROWS, 3), dtype=np.bool_),
        np.empty((n, size), dtype=np.float32), np.empty(n), np.empty((len(END_FLAGS), n), dtype=np.bool_),
    )  # fmt: skip


def _robot_numbers(sim: Any) -> tuple[Any, ...]:
    """Copies of what a step of ``sim`` changes of its robots (their floats, integers and slack
    flags), for :func:`_restore_robot_numbers`."""
    return sim._floats.copy(), sim._ints.copy(), sim.slack.copy()


def _restore_robot_numbers(sim: Any, kept: tuple[Any, ...]) -> None:
    """The robots of ``sim`` back to the numbers :func:`_robot_numbers` copied."""
    sim._floats[:], sim._ints[:], sim.slack[:] = kept


def kernel_parts_ns(num_envs: int, steps: int, samples: int, seed: int) -> dict[str, float]:
    """CPU time (ns a robot, one thread, median over ``samples`` consecutive steps) of the
    compiled kernels of one agent step of the native vector env with ``num_envs`` robots, on
    seeded random actions after ``steps`` steps of them: ``step`` the whole one-call step
    (:func:`~cspr_gym.envs.kernels.step_robots`), then on the same state and action its parts
    called one by one: ``advance`` (the physics), ``evaluate`` (clock, errors with the contour
    search, reward, end flags), ``observe`` (the encoders' pose and the observation), which leave
    the state the step left. Every sample is a new step on a new state (the robots' cost changes
    as they move, and a state timed again and again would find its branches and memory warm)."""
    from cspr_gym.envs import kernels
    from cspr_gym.envs.layout import N_STEP_FLAGS, N_STEP_FLOATS

    env, sim, actions = _stepped_env(num_envs, 1, steps, steps + samples, seed)
    n = num_envs
    out, flags = np.zeros((n, N_STEP_FLOATS)), np.zeros((n, N_STEP_FLAGS), dtype=np.bool_)
    fused = _step_outputs(sim)
    obs = fused[2]
    # the kernels' arguments as the simulation's step passes them (the torques held: commanded = acting)
    advance_args = sim._advance_args(sim.torque, sim.config.frame_skip, out, flags)
    evaluate_args = sim._evaluate_args(sim.torque, sim._previous, sim.torque, out, flags)
    observe_args = sim._observe_args(obs, np.empty(n, dtype=np.bool_))
    step: Callable[..., bool] = kernels.step_robots  # its arguments packed by the simulation
    times: dict[str, list[float]] = {"step": [], "advance": [], "evaluate": [], "observe": []}
    for a in actions[steps:]:
        flat = np.ascontiguousarray(a, dtype=np.float64).reshape(-1)
        kept = _robot_numbers(sim)
        t0 = time.thread_time()
        step(0, n, 0, flat, *sim._fused_args, *fused)
        times["step"].append(time.thread_time() - t0)
        _restore_robot_numbers(sim, kept)
        sim._previous[:] = sim.torque  # as the step leaves them
        sim.torque[:] = flat.reshape(n, 3)  # the parts step under these torques (the one-call step saturates them)
        for name, kernel, args in (
            ("advance", kernels.advance, advance_args),
            ("evaluate", kernels.evaluate, evaluate_args),
            ("observe", kernels.observe, observe_args),
        ):
            t0 = time.thread_time()
            kernel(0, n, 0, *args)
            times[name].append(time.thread_time() - t0)
    env.close()
    return {name: 1e9 * float(np.median(t)) / n for name, t in times.items()}


def thread_split_us(num_envs: int, steps: int, samples: int, seed: int) -> dict[str, float]:
    """Wall time (µs, median over ``samples`` consecutive steps after ``steps``, as
    :func:`kernel_parts_ns`) of the one-call step of the vector env's two robot ranges: each
    alone in one thread (``first_half``, ``second_half``), then both in numba's two threads
    (``both_in_threads``, what a two-thread step runs). With two cores of their own, the last
    is the slower half and a little for the hand-off; more is each thread running slower while
    the other runs (shared caches, memory, or cores that are not wholly the process's)."""
    from cspr_gym.envs import kernels
    from cspr_gym.envs.simulation import IN_RANGES

    env, sim, actions = _stepped_env(num_envs, 2, steps, steps + samples, seed)
    bounds = sim._range_bounds
    fused = _step_outputs(sim)
    step: Callable[..., bool] = kernels.step_robots
    both: Callable[..., bool] = IN_RANGES[kernels.step_robots]
    calls: dict[str, Callable[[Any], Any]] = {
        "first_half": lambda flat: step(bounds[0], bounds[1], 0, flat, *sim._fused_args, *fused),
        "second_half": lambda flat: step(bounds[1], bounds[2], 1, flat, *sim._fused_args, *fused),
        "both_in_threads": lambda flat: both(bounds, flat, *sim._fused_args, *fused),
    }
    times: dict[str, list[float]] = {name: [] for name in calls}
    for a in actions[steps:]:
        flat = np.ascontiguousarray(a, dtype=np.float64).reshape(-1)
        kept = _robot_numbers(sim)
        for name, call in calls.items():  # the last leaves the state the step leaves
            _restore_robot_numbers(sim, kept)
            t0 = time.perf_counter()
            call(flat)
            times[name].append(time.perf_counter() - t0)
    env.close()
    return {name: 1e6 * float(np.median(t)) for name, t in times.items()}


class _EnvClock:
    """Wall time (s) spent in the ``step_async``, ``step_wait`` and ``reset`` of a VecEnv: the env
    side of a learn (an action wrapper's work happens in ``step_async``)."""

    def __init__(self) -> None:
        self.seconds = 0.0

    def wrap(self, venv: Any) -> Any:
        """``venv`` with its ``step_wait`` and ``reset`` timed into :attr:`seconds`."""
        from stable_baselines3.common.vec_env import VecEnvWrapper

        clock = self

        class Timed(VecEnvWrapper):
            def reset(self) -> Any:
                t0 = time.perf_counter()
                obs = self.venv.reset()
                clock.seconds += time.perf_counter() - t0
                return obs

            def step_async(self, actions: Any) -> None:
                t0 = time.perf_counter()
                self.venv.step_async(actions)
                clock.seconds += time.perf_counter() - t0

            def step_wait(self) -> Any:
                t0 = time.perf_counter()
                out = self.venv.step_wait()
                clock.seconds += time.perf_counter() - t0
                return out

        return Timed(venv)


def train_steps_per_s(
    env_id: str, timesteps: int, repeats: int, seed: int, vec_env: str = "native"
) -> tuple[float, float]:
    """Env-steps/s of SB3's ``PPO.learn`` for ``timesteps`` steps, and the share of its time spent
    in the envs (their ``step_async``, ``step_wait`` and ``reset``, VecNormalize included); best
    of ``repeats`` fresh models.

    PPO takes the shipped agent's hyperparameters (:data:`TRAIN_HYPERPARAMS`). ``CSPR-v0``:
    the envs of ``cspr train --vec-env <vec_env>`` (``native``: the native vector env and the
    file's wrappers in their vector forms; ``dummy``: a ``DummyVecEnv`` of wrapped single envs),
    normalized as ``cspr train`` does (:class:`~cspr_gym.vec_wrappers.CompiledVecNormalize`, SB3's
    ``VecNormalize`` with the same bytes); ``Pendulum-v1``: a ``DummyVecEnv`` of as many single
    envs and SB3's ``VecNormalize`` with the same arguments. torch runs in one thread,
    deterministic, as ``cspr train`` sets it.
    """
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from cspr_gym.commands.train import HYPERPARAMS_DIR, _algo_kwargs, _normalize_kwargs, load_hyperparams, make_envs
    from cspr_gym.vec_wrappers import CompiledVecNormalize

    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    hp = load_hyperparams(HYPERPARAMS_DIR / TRAIN_HYPERPARAMS)
    n_envs = int(hp.get("n_envs", 1))
    best_rate, share = 0.0, 0.0
    for _ in range(repeats):
        if env_id == cspr_gym.ENV_ID:
            env_kwargs = {"reference": "random", **dict(hp.get("env_kwargs") or {})}
            venv = make_envs(env_kwargs, hp.get("env_wrapper"), n_envs, seed, None, None, vec_env)
        else:
            venv = make_vec_env(env_id, n_envs=n_envs, seed=seed, vec_env_cls=DummyVecEnv)
        normalize = _normalize_kwargs(hp)
        if normalize is not None:  # as cspr train normalizes CSPR-v0 (the same bytes); SB3's class for Pendulum-v1
            venv = (CompiledVecNormalize if env_id == cspr_gym.ENV_ID else VecNormalize)(venv, **normalize)
        clock = _EnvClock()
        model = PPO(
            hp.get("policy", "MlpPolicy"), clock.wrap(venv), seed=seed, device="cpu", verbose=0, **_algo_kwargs(hp)
        )
        t0 = time.perf_counter()
        model.learn(total_timesteps=timesteps)
        elapsed = time.perf_counter() - t0
        rate = model.num_timesteps / elapsed
        if rate > best_rate:
            best_rate, share = rate, clock.seconds / elapsed
        venv.close()
    return best_rate, share


def training_path_us(count: int, repeats: int, seed: int, pool: int = 0) -> tuple[float, float, float]:
    """Wall time (µs) per random training path of the shipped agent's file (the family weights of
    its ``TrainingPaths``): drawing it (:func:`cspr_gym.training_paths.sample_training_path`) and
    resetting one robot of the native vector env on it; best of ``repeats`` over the ``count``
    paths of ``default_rng(seed)``. With ``pool`` > 0 the paths come from a pool of that many
    (``TrainingPaths(pool=...)``), built and every one of its paths once reset on before the
    timing: the third number is that set-up (s), 0 without a pool."""
    from cspr_gym.commands.train import HYPERPARAMS_DIR, load_hyperparams
    from cspr_gym.envs import CSPRVectorEnv
    from cspr_gym.training_paths import TrainingPathConfig, sample_training_path, training_path_pool
    from cspr_gym.wrappers import wrapper_specs

    hp = load_hyperparams(HYPERPARAMS_DIR / TRAIN_HYPERPARAMS)
    weights = dict(wrapper_specs(hp.get("env_wrapper"))).get("cspr_gym.training_paths.TrainingPaths", {})
    config = TrainingPathConfig(**{**weights, "pool": pool})
    env = CSPRVectorEnv(2, **{"reference": "random", **dict(hp.get("env_kwargs") or {})})
    env.reset(seed=seed)
    params = env.nominal_params
    one = np.array([True, False])
    t0 = time.perf_counter()
    first = [ref for _, ref in training_path_pool(config, params)] if pool else []
    for path in first or [sample_training_path(np.random.default_rng(seed), params, config)[1]]:
        env.reset(options={"reference": path, "reset_mask": one})
    set_up = time.perf_counter() - t0 if pool else 0.0
    draw, reset = float("inf"), float("inf")
    for _ in range(repeats):
        rng = np.random.default_rng(seed)
        t0 = time.perf_counter()
        paths = [sample_training_path(rng, params, config)[1] for _ in range(count)]
        draw = min(draw, time.perf_counter() - t0)
        t0 = time.perf_counter()
        for path in paths:
            env.reset(options={"reference": path, "reset_mask": one})
        reset = min(reset, time.perf_counter() - t0)
    env.close()
    return 1e6 * draw / count, 1e6 * reset / count, set_up


def training_paths_vector_steps_per_s(
    num_envs: int, steps: int, repeats: int, seed: int, pool: int
) -> tuple[float, float]:
    """Robot-steps/s (physics steps) of the native SB3 envs of ``cspr train --vec-env native`` with
    ``num_envs`` robots, the shipped agent's ``TrainingPaths`` (with ``pool``) and its bounded PD law
    (``BoundedResidualFeedback``) at zero action, so that the robots track their paths and reset
    at their ends; best of ``repeats`` runs of ``steps`` steps after :data:`PATHS_WARM_UP` (by
    then the episodes end at their steady rate: they last ~2-10 s, 200-1,000 steps). Also the
    resets a step of the best run."""
    from cspr_gym.commands.train import HYPERPARAMS_DIR, load_hyperparams, make_envs
    from cspr_gym.wrappers import wrapper_specs

    hp = load_hyperparams(HYPERPARAMS_DIR / TRAIN_HYPERPARAMS)
    specs = dict(wrapper_specs(hp.get("env_wrapper")))
    weights = specs["cspr_gym.training_paths.TrainingPaths"]
    law = specs["cspr_gym.bounded_residual.BoundedResidualFeedback"]
    env_kwargs = {"reference": "random", **dict(hp.get("env_kwargs") or {})}
    wrappers = [
        {"cspr_gym.training_paths.TrainingPaths": {**weights, "pool": pool}},
        {"cspr_gym.bounded_residual.BoundedResidualFeedback": law},
    ]
    best, resets = 0.0, 0.0
    for _ in range(repeats):
        venv = make_envs(env_kwargs, wrappers, num_envs, seed, None, None, "native")
        venv.reset()
        action = np.zeros((num_envs, 3), dtype=np.float32)
        for _ in range(PATHS_WARM_UP):
            venv.step(action)
        ended = 0
        t0 = time.perf_counter()
        for _ in range(steps):
            ended += int(venv.step(action)[2].sum())
        rate = steps * num_envs * int(env_kwargs.get("frame_skip", 1)) / (time.perf_counter() - t0)
        if rate > best:
            best, resets = rate, ended / steps
        venv.close()
    return best, resets


def controller_step_times(name: str, reference: str, max_steps: int | None, seed: int) -> np.ndarray:
    """Wall time (s) of each ``predict`` call of controller ``name`` over one closed-loop episode."""
    from cspr_gym.baselines.registry import controller_env_kwargs, make_controller

    env = gym.make("CSPR-v0", reference=reference, **controller_env_kwargs(name))
    u: Any = env.unwrapped
    controller = make_controller(name, u.nominal_params, u.observation_structure)
    obs, _ = env.reset(seed=seed)
    controller.predict(obs, deterministic=True)  # warm up: first-call setup is not a control step
    if hasattr(controller, "reset"):
        controller.reset()
    times: list[float] = []
    while max_steps is None or len(times) < max_steps:
        t0 = time.perf_counter()
        action, _ = controller.predict(obs, deterministic=True)
        times.append(time.perf_counter() - t0)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    env.close()
    return np.asarray(times)


def _spin() -> None:  # pragma: no cover - runs in a child process until it is terminated
    while True:
        pass


def _vector_sizes(args: argparse.Namespace) -> list[int]:
    """The robot counts of ``--vector-sizes``; ValueError unless positive integers."""
    try:
        return [check_count("--vector-sizes", int(s), 1) for s in args.vector_sizes.split(",")]
    except ValueError as exc:
        raise ValueError(f"--vector-sizes must be positive integers separated by commas: {exc}") from None


def measure(args: argparse.Namespace) -> dict[str, Any]:
    """Every measurement of ``cspr bench``, as the JSON record."""
    steps = check_count("--steps", args.steps, 1)
    repeats = check_count("--repeats", args.repeats, 1)
    sizes = _vector_sizes(args)
    record: dict[str, Any] = {
        "machine": {
            "cpu_count": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
            "cspr_gym": cspr_gym.__version__,
            "gymnasium": gym.__version__,
            "numpy": np.__version__,
            "load_average_before": list(os.getloadavg()),
        },
        "steps": steps,
        "repeats": repeats,
    }
    env_rate = env_steps_per_s("CSPR-v0", steps, repeats, args.seed)
    pendulum_rate = env_steps_per_s("Pendulum-v1", steps, repeats, args.seed)
    record.update(
        env_steps_per_s=env_rate,
        pendulum_steps_per_s=pendulum_rate,
        env_vs_pendulum=env_rate / pendulum_rate,
        env_step_us=1e6 / env_rate,
        pendulum_step_us=1e6 / pendulum_rate,
    )
    record["vector_steps_per_s"] = {}
    record["vector_threads"] = {}
    record["vector_steps_per_s_one_thread"] = {}  # where the default is several threads
    robot_steps = check_count("--vector-robot-steps", args.vector_robot_steps, 1)
    if args.num_threads is not None:
        check_count("--num-threads", args.num_threads, 1)
    record["vector_num_threads_argument"] = args.num_threads
    record["vector_parallel_share"] = {}
    for n in sizes:
        rate, threads, share = vector_steps_per_s(n, robot_steps, repeats, args.seed, args.num_threads)
        record["vector_steps_per_s"][str(n)] = rate
        record["vector_threads"][str(n)] = threads
        record["vector_parallel_share"][str(n)] = share
        if threads > 1:
            one_thread, _, _ = vector_steps_per_s(n, robot_steps, repeats, args.seed, 1)
            record["vector_steps_per_s_one_thread"][str(n)] = one_thread
    train_timesteps = args.train_timesteps
    if not isinstance(train_timesteps, int) or train_timesteps < 0:
        raise ValueError(f"--train-timesteps must be an integer >= 0, got {train_timesteps!r}")
    if train_timesteps > 0:
        # the two alternate, so that both meet the same load (the other processes come and go)
        rate, env_share, pendulum, pendulum_share = 0.0, 0.0, 0.0, 0.0
        for _ in range(repeats):
            one = train_steps_per_s(cspr_gym.ENV_ID, train_timesteps, 1, args.seed, args.train_vec_env)
            rate, env_share = max((rate, env_share), one)
            one = train_steps_per_s("Pendulum-v1", train_timesteps, 1, args.seed)
            pendulum, pendulum_share = max((pendulum, pendulum_share), one)
        draw, reset, _ = training_path_us(100, repeats, args.seed)
        pool_draw, pool_reset, pool_set_up = training_path_us(1000, repeats, args.seed, pool=POOL_SIZE)
        record.update(
            train_path_draw_us=draw,
            train_path_reset_us=reset,
            train_path_vs_env_step=(draw + reset) / record["env_step_us"],
            train_pool_size=POOL_SIZE,
            train_pool_set_up_s=pool_set_up,
            train_pool_draw_us=pool_draw,
            train_pool_reset_us=pool_reset,
            train_pool_vs_env_step=(pool_draw + pool_reset) / record["env_step_us"],
            train_steps_per_s=rate,
            pendulum_train_steps_per_s=pendulum,
            train_vs_pendulum=rate / pendulum,
            train_env_share=env_share,
            pendulum_train_env_share=pendulum_share,
            train_vec_env=args.train_vec_env,
        )
    paths_size = args.paths_vector_size
    if not isinstance(paths_size, int) or paths_size < 0:
        raise ValueError(f"--paths-vector-size must be an integer >= 0, got {paths_size!r}")
    if paths_size > 0:
        record["paths_vector_size"] = paths_size
        for pool, key in ((0, "new"), (POOL_SIZE, "pool")):
            rate, resets = training_paths_vector_steps_per_s(paths_size, 400, repeats, args.seed, pool)
            record[f"paths_vector_steps_per_s_{key}"] = rate
            record[f"paths_vector_resets_per_step_{key}"] = resets
    kernel_robots = args.kernel_parts
    if not isinstance(kernel_robots, int) or kernel_robots < 0:
        raise ValueError(f"--kernel-parts must be an integer >= 0, got {kernel_robots!r}")
    if kernel_robots > 0:
        record["kernel_parts_num_envs"] = kernel_robots
        record["kernel_parts_after_steps"] = KERNEL_PARTS_STEPS
        record["kernel_parts_samples"] = KERNEL_PARTS_SAMPLES
        record["kernel_parts_ns"] = kernel_parts_ns(kernel_robots, KERNEL_PARTS_STEPS, KERNEL_PARTS_SAMPLES, args.seed)
        if kernel_robots >= 2 and usable_cpus() >= 2:
            record["kernel_halves_us"] = thread_split_us(
                kernel_robots, KERNEL_PARTS_STEPS, KERNEL_PARTS_SAMPLES, args.seed
            )
    record["controller_reference"] = args.reference
    record["controllers_skipped"] = {}
    for name in [c for c in args.controllers.split(",") if c]:
        key = name.replace("-", "_")
        try:
            times = controller_step_times(name, args.reference, args.controller_steps, args.seed)
        except Exception as exc:  # a missing or broken controller is reported, not fatal
            record["controllers_skipped"][name] = f"{type(exc).__name__}: {exc}"
            record[f"{key}_step_median_us"] = None
            record[f"{key}_step_p99_us"] = None
            continue
        median = float(np.median(times))
        record[f"{key}_step_median_us"] = 1e6 * median
        record[f"{key}_step_p99_us"] = 1e6 * float(np.percentile(times, 99))
        record[f"{key}_step_max_us"] = 1e6 * float(times.max())
        record[f"{key}_steps"] = int(times.size)
        record[f"{key}_budget_ratio"] = BUDGET_S / median  # this many steps fit in one control period
    record["machine"]["load_average_after"] = list(os.getloadavg())
    record["busy_cores"] = args.busy_cores
    record["targets"] = {key: f"{op} {value:g}" for key, (op, value) in TARGETS.items()}
    return record


def _target(key: str, value: float | None) -> str:
    """`` (target >= 1.5: met)`` for a figure with a target, else nothing."""
    if key not in TARGETS or value is None:
        return ""
    op, goal = TARGETS[key]
    met = value >= goal if op == ">=" else value <= goal
    shown = f"{goal:,.0f}" if goal >= 1000 else f"{goal:g}"
    return f"  (target {op} {shown}: {'met' if met else 'not met'})"


def format_report(record: dict[str, Any]) -> str:
    """The results as readable lines."""
    m = record["machine"]
    lines = [
        f"machine: {m['cpu_count']} CPUs, load average {m['load_average_before'][0]:.2f} before, "
        f"{m['load_average_after'][0]:.2f} after (1 min)"
        + (f"; {record['busy_cores']} core(s) kept busy by spinning processes" if record.get("busy_cores") else ""),
        f"gym.make('CSPR-v0')     {record['env_steps_per_s']:>12,.0f} steps/s  ({record['env_step_us']:.1f} µs/step)",
        f"gym.make('Pendulum-v1') {record['pendulum_steps_per_s']:>12,.0f} steps/s  "
        f"({record['pendulum_step_us']:.1f} µs/step)",
        f"CSPR-v0 / Pendulum-v1   {record['env_vs_pendulum']:>12.2f}"
        + _target("env_vs_pendulum", record["env_vs_pendulum"]),
    ]
    for n, rate in record["vector_steps_per_s"].items():
        threads = record["vector_threads"][n]
        target = _target(f"vector_steps_per_s/{n}", rate)
        if threads == 1:
            lines.append(f"vector env, N = {n:<5}   {rate:>12,.0f} robot-steps/s  (1 thread){target}")
            continue
        share = record["vector_parallel_share"][n]
        where = "" if share == 1.0 else f" on {100 * share:.0f} % of the steps, the rest in one"
        lines.append(
            f"vector env, N = {n:<5}   {rate:>12,.0f} robot-steps/s  ({threads} threads{where}; "
            f"one thread only: {record['vector_steps_per_s_one_thread'][n]:,.0f}){target}"
        )
    if "train_steps_per_s" in record:
        lines += [
            f"PPO learn, CSPR-v0      {record['train_steps_per_s']:>12,.0f} env-steps/s  "
            f"(--vec-env {record.get('train_vec_env', 'native')}) "
            f"(envs {100 * record['train_env_share']:.0f} % of the time)"
            + _target("train_env_share", record["train_env_share"]),
            f"PPO learn, Pendulum-v1  {record['pendulum_train_steps_per_s']:>12,.0f} env-steps/s  "
            f"(envs {100 * record['pendulum_train_env_share']:.0f} % of the time)",
            f"CSPR-v0 / Pendulum-v1   {record['train_vs_pendulum']:>12.2f}"
            + _target("train_vs_pendulum", record["train_vs_pendulum"]),
        ]
    if "train_path_draw_us" in record:
        lines.append(
            f"random training path    {record['train_path_draw_us']:>12,.0f} µs to draw, "
            f"{record['train_path_reset_us']:,.0f} µs to reset a robot on it "
            f"(= {record['train_path_vs_env_step']:.0f} CSPR-v0 steps)"
            + _target("train_path_vs_env_step", record["train_path_vs_env_step"])
        )
    if "train_pool_draw_us" in record:
        lines.append(
            f"... from a pool of {record['train_pool_size']:<4} {record['train_pool_draw_us']:>8,.1f} µs to draw, "
            f"{record['train_pool_reset_us']:,.1f} µs to reset (= {record['train_pool_vs_env_step']:.1f} CSPR-v0 "
            f"steps; the pool built once in {record['train_pool_set_up_s']:.2f} s)"
            + _target("train_pool_vs_env_step", record["train_pool_vs_env_step"])
        )
    if "paths_vector_size" in record:
        n = record["paths_vector_size"]
        lines.append(
            f"training envs, N = {n:<5} {record['paths_vector_steps_per_s_new']:>12,.0f} robot-steps/s on new paths, "
            f"{record['paths_vector_steps_per_s_pool']:,.0f} from the pool "
            f"({record['paths_vector_resets_per_step_new']:.2f} resets a step)"
        )
    if "kernel_parts_ns" in record:
        ns = record["kernel_parts_ns"]
        lines.append(
            f"compiled step, N = {record['kernel_parts_num_envs']:<5} {ns['step']:>8.0f} ns a robot (one thread, CPU "
            f"time, median of {record['kernel_parts_samples']} steps after {record['kernel_parts_after_steps']}): "
            f"physics {ns['advance']:.0f}, errors and reward "
            f"{ns['evaluate']:.0f}, observation {ns['observe']:.0f}"
        )
    if "kernel_halves_us" in record:
        us = record["kernel_halves_us"]
        slower = max(us["first_half"], us["second_half"])
        lines.append(
            f"two threads, N = {record['kernel_parts_num_envs']:<5} {us['both_in_threads']:>8.0f} µs a step, each half "
            f"alone {us['first_half']:.0f} and {us['second_half']:.0f} µs ({us['both_in_threads'] / slower:.2f}x the "
            "slower half; 1 would be a perfect split)"
        )
    for name, reason in record["controllers_skipped"].items():
        lines.append(f"{name}: skipped ({reason})")
    for key in [k[: -len("_step_median_us")] for k in record if k.endswith("_step_median_us")]:
        if record[f"{key}_step_median_us"] is None:
            continue
        median, p99 = record[f"{key}_step_median_us"], record[f"{key}_step_p99_us"]
        lines.append(
            f"{key} step on {record['controller_reference']}: median {median:.1f} µs"
            + _target(f"{key}_step_median_us", median)
            + f", p99 {p99:.1f} µs"
            + _target(f"{key}_step_p99_us", p99)
            + f" over {record[f'{key}_steps']} steps; "
            f"{record[f'{key}_budget_ratio']:.0f}× inside the {1e3 * BUDGET_S:.0f} ms budget"
        )
    return "\n".join(lines)


def profile(directory: Path, sizes: list[int], steps: int, robot_steps: int, seed: int) -> list[Path]:
    """Text reports (pyinstrument) of ``steps`` single-env steps and of the vector env at the largest N."""
    try:
        from pyinstrument import Profiler
    except ImportError as exc:  # cspr's main turns this into exit code 3
        raise ImportError("cspr bench --profile needs pyinstrument: pip install cspr-gym[dev]") from exc
    directory.mkdir(parents=True, exist_ok=True)
    n = max(sizes)
    runs: list[tuple[str, Callable[[], object]]] = [
        ("single", lambda: env_steps_per_s("CSPR-v0", steps, 1, seed)),
        (f"vector_{n}", lambda: vector_steps_per_s(n, robot_steps, 1, seed)),
    ]
    written = []
    for label, run_once in runs:
        profiler = Profiler(interval=0.0002)
        profiler.start()
        run_once()
        profiler.stop()
        path = directory / f"profile_{label}.txt"
        path.write_text(profiler.output_text(unicode=True, color=False, show_all=False))
        written.append(path)
    return written


def run(args: argparse.Namespace) -> int:
    """Measure, print, and write the JSON (and the profiles), with ``--busy-cores`` spinning
    processes alive throughout."""
    if args.busy_cores < 0:
        raise ValueError(f"--busy-cores must be >= 0, got {args.busy_cores}")
    if args.json is not None:
        output_file(args.json, "--json")
    if args.profile is not None:
        output_folder(args.profile, "--profile")
    context = multiprocessing.get_context("spawn")
    spinners = [context.Process(target=_spin, daemon=True) for _ in range(args.busy_cores)]
    for process in spinners:
        process.start()
    try:
        record = measure(args)
        print(format_report(record))
        if args.json is not None:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(record, indent=2) + "\n")
            print(f"wrote {args.json}")
        if args.profile is not None:
            for path in profile(args.profile, _vector_sizes(args), args.steps, args.vector_robot_steps, args.seed):
                print(f"wrote {path}")
    finally:
        for process in spinners:
            process.terminate()
            process.join()
    return 0
