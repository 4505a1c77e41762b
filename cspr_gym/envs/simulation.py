"""The batched simulation behind both the single and the vector environment.

:class:`Simulation` combines the physics (``cspr_gym.physics``) and the references
(``cspr_gym.references``) for N robots at once: state, reference tables, observation, reward and
the per-step results (:mod:`cspr_gym.envs.layout`), computed by the compiled kernels of
:mod:`cspr_gym.envs.kernels`. :class:`~cspr_gym.envs.cspr_env.CSPREnv` runs it with N = 1; the
vector env with N robots.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cspr_gym import physics
from cspr_gym.config import SimulationConfig
from cspr_gym.disturbances import ForceProfiles, randomize_params
from cspr_gym.envs.kernels import IN_RANGES, advance, command, evaluate, observe, step_robots
from cspr_gym.envs.layout import N_STEP_FLAGS, N_STEP_FLOATS, StepResult
from cspr_gym.envs.rows import SharedRows
from cspr_gym.envs.threads import ParallelState, ThreadChoice, thread_scratch, usable_cpus
from cspr_gym.params import RobotParams
from cspr_gym.references import Reference
from cspr_gym.sensors import DelayLine, EncoderSensors, check_count

FloatArray = NDArray[np.float64]
_FLOAT_DTYPES = (np.dtype(np.float64), np.dtype(np.float32))

#: From this many robots on, a Simulation steps them in threads by default (at most MAX_THREADS;
#: docs/speed.md shows the measurements behind it).
PARALLEL_MIN_ROBOTS = 256
MAX_THREADS = 8


class Simulation:
    """N robots tracking their references. All arrays have the robots along axis 0."""

    def __init__(self, config: SimulationConfig, num_envs: int, num_threads: int | None = None) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        adaptive = num_threads is None
        if num_threads is None:  # threads pay off from a few hundred robots, on an idle machine
            num_threads = 1 if num_envs < PARALLEL_MIN_ROBOTS else min(usable_cpus(), MAX_THREADS)
        check_count("num_threads", num_threads, 1)
        #: The robots are split into this many contiguous ranges, stepped in parallel by numba's
        #: threads (``prange``); the results do not depend on it.
        self.num_threads = min(num_threads, num_envs)
        self._range_bounds = np.linspace(0, num_envs, self.num_threads + 1).round().astype(np.int64)
        #: Whether each step runs in one thread or in ``num_threads`` (chosen by the measured speed
        #: when ``num_threads`` was not given, see :class:`~cspr_gym.envs.threads.ThreadChoice`).
        self.threads = ThreadChoice(self.num_threads > 1, adaptive)
        self.config = config
        self.num_envs = num_envs
        p = config.params
        self.packed = np.tile(physics.pack_params(p), (num_envs, 1))
        self.state = np.zeros((num_envs, physics.N_STATE))
        self.torque = np.zeros((num_envs, 3))
        self.force = np.zeros((num_envs, 3))
        self.tensions = np.zeros((num_envs, 3))
        self.slack = np.zeros((num_envs, 3), dtype=bool)
        self.step_index = np.zeros(num_envs, dtype=np.int64)
        self.n_steps = np.ones(num_envs, dtype=np.int64)
        self.references: list[Reference | None] = [None] * num_envs
        # Reference tables (position, velocity, acceleration per agent step) and geometric paths.
        self._tables = SharedRows(9)
        self._paths = SharedRows(4)
        self._table_start = np.zeros(num_envs, dtype=np.int64)
        self._path_start = np.zeros(num_envs, dtype=np.int64)
        self._path_vertices = np.ones(num_envs, dtype=np.int64)
        self._path_hint = np.full(num_envs, -1, dtype=np.int64)
        self._layout = (0, 0)
        self._unset = num_envs  # robots that never had a reference
        self._bounds = np.stack([p.workspace.low, p.workspace.high])
        self._weights = np.array(
            [config.reward_weights.tracking, config.reward_weights.tension, config.reward_weights.torque_change]
        )
        self._torque_limit = p.motor_torque_limit
        self._obs_high = config.observation_high
        self._substeps = config.physics_substeps
        # Scratch of the compiled kernels, one per thread.
        self._work = thread_scratch(self.num_threads, physics.WORK_ROWS, 3)
        self._stages = thread_scratch(self.num_threads, physics.N_STAGES, physics.N_STATE)
        self._pose = np.empty((2, num_envs, 3))
        #: The true robot of each robot's current episode (``params`` unless randomized).
        self.true_params: list[RobotParams] = [p] * num_envs
        #: The nominal robot, packed: the encoders' forward kinematics uses it, as a real controller would.
        self.nominal_packed = np.tile(physics.pack_params(config.nominal), (num_envs, 1))
        self.sensors = None if config.sensors.ideal else EncoderSensors(config.sensors, num_envs, p.control_period)
        self._torque_line = DelayLine(num_envs, 3, config.torque_delay) if config.torque_delay > 0 else None
        self.disturbance = (
            ForceProfiles(config.disturbances, num_envs, p.control_period) if config.disturbances.active else None
        )
        # Per-period work between physics steps (delays, disturbances, sensors) splits the agent
        # step into several kernel calls; without it one call (step_robots) does the whole step.
        self._hooks = self._torque_line is not None or self.disturbance is not None or self.sensors is not None
        self._previous = np.zeros((num_envs, 3))
        self._constants = np.array(
            [p.motor_torque_limit, p.control_period, p.tension_min, p.tension_max, config.agent_period]
        )
        self._settings = np.array(
            [self._substeps, config.frame_skip, config.preview_steps, config.preview_stride], dtype=np.int64
        )
        self._step_args: tuple[Any, ...] = ()
        self._step_data: tuple[FloatArray | None, FloatArray | None] = (None, None)  # tables, paths packed
        #: The observation the last one-call step computed, until ``observe`` returns it.
        self._pending: tuple[NDArray[np.float32], NDArray[np.bool_]] | None = None

    # --- episodes -------------------------------------------------------------------------
    def _reference_table(self, reference: Reference) -> FloatArray:
        """Reference position, velocity, acceleration at every agent step of an episode, and the preview beyond."""
        cfg = self.config
        dt = cfg.agent_period
        n_steps = max(round(reference.duration / dt), 1)
        horizon = n_steps + cfg.preview_steps * cfg.preview_stride + 1
        pos, vel, acc = reference.sample(np.arange(horizon) * dt)
        return np.concatenate([pos, vel, acc], axis=-1)

    def reset_robot(self, i: int, reference: Reference, rng: np.random.Generator | None = None) -> None:
        """Put robot i at rest at the reference's start, the motors holding it.

        ``rng`` (the env's ``np_random``) is needed only by the random options (randomization,
        disturbances, sensor noise); it is drawn from in that order, and not at all without them.
        """
        cfg = self.config
        self._pending = None
        old = self.references[i]
        table = self._tables.acquire(reference, lambda: self._reference_table(reference))
        path = self._paths.acquire(reference.path, lambda: reference.path.packed)
        if old is not None:
            self._tables.release(old)
            self._paths.release(old.path)
        else:
            self._unset -= 1
        self.references[i] = reference
        layout = (self._tables.version, self._paths.version)
        if layout != self._layout:  # blocks moved: every robot's start
            self._layout = layout
            for k, ref in enumerate(self.references):
                if ref is not None:
                    self._table_start[k] = self._tables.start(ref)
                    self._path_start[k] = self._paths.start(ref.path)
        self._table_start[i] = table.start
        self._path_start[i] = path.start
        self._path_vertices[i] = reference.path.vertices.shape[0]
        self._path_hint[i] = -1
        n_steps = max(round(reference.duration / cfg.agent_period), 1)
        self.n_steps[i] = n_steps
        self.step_index[i] = 0
        start = reference.initial_position
        true = cfg.params
        if cfg.randomization is not None:
            if rng is None:
                raise ValueError("domain randomization needs a random generator: pass rng (the env's np_random)")
            true = randomize_params(cfg.params, cfg.randomization, rng)
            self.packed[i] = physics.pack_params(true)
        self.true_params[i] = true
        at_rest = table.extra.get("at_rest") if true is cfg.params else None
        if at_rest is None:  # the state at rest, holding torques and static tensions (Eq. 1, Eq. 15)
            at_rest = (
                physics.initial_state(start, true),
                physics.holding_torques(start, true),
                physics.static_tensions(start, true),
            )
            if true is cfg.params:
                table.extra["at_rest"] = at_rest
        self.state[i], self.torque[i], self.tensions[i] = at_rest
        self.slack[i] = False
        self.force[i] = 0.0
        if self._torque_line is not None:
            self._torque_line.fill(i, self.torque[i])  # the motors held the mass before the episode
        if self.disturbance is not None:
            self.disturbance.reset_robot(i, n_steps * cfg.frame_skip, rng)
        if self.sensors is not None:
            self.sensors.reset_robot(i, self.state[i, physics.S_ANGLE], self.state[i, physics.S_SPEED], rng)

    # --- what the controller sees ---------------------------------------------------------
    def reference_now(self) -> FloatArray:
        """(N, 9): reference position, velocity, acceleration at each robot's current time."""
        return self._tables.data[self._table_start + self.step_index]

    def observe(self) -> NDArray[np.float32]:
        """The flat observation of every robot (see ``observation_structure``).

        ``observation_clipped`` (N,) then says which robots' observation had a value outside the
        Box (clipped to it) or NaN (read as 0), e.g. the encoders' pose while a cable is slack.
        """
        if self._pending is not None:  # computed by the step that just ran
            obs, self.observation_clipped = self._pending
            self._pending = None
            return obs
        cfg = self.config
        if self.sensors is None:
            angles = self.state[:, physics.S_ANGLE]
            speeds = self.state[:, physics.S_SPEED]
        else:  # quantized, noisy, estimated, delayed readings
            angles = self.sensors.angles
            speeds = self.sensors.speeds
        obs = np.empty((self.num_envs, self._obs_high.shape[0]), dtype=np.float32)
        self._for_robots(
            observe,
            angles,
            speeds,
            self.nominal_packed,
            self.step_index,
            self._tables.data,
            self._table_start,
            cfg.preview_steps,
            cfg.preview_stride,
            self._obs_high,
            self._pose[0],
            self._pose[1],
            self._work,
            obs,
            clipped := np.empty(self.num_envs, dtype=np.bool_),
        )
        self.observation_clipped = clipped
        return obs

    def _for_robots(self, kernel: Callable[..., Any], *args: Any) -> Any:
        """``kernel(lo, hi, thread, *args)`` on every robot range: one call for all robots when
        the step runs in one thread (``self.threads``; always in a child forked after OpenMP
        started, see :class:`~cspr_gym.envs.threads.ParallelState`), else the ranges in parallel
        (the kernel's form in ``IN_RANGES``); timed for the thread choice when it measures."""
        if ParallelState.forbidden and self.threads.parallel:  # a forked child: one thread from now on
            self.threads = ThreadChoice(parallel=False, adaptive=False)
        t0 = time.perf_counter() if self.threads.adaptive else 0.0
        if self.threads.parallel:
            ParallelState.started = True
            result = IN_RANGES[kernel](self._range_bounds, *args)
        else:
            result = kernel(0, self.num_envs, 0, *args)
        if self.threads.adaptive:
            self.threads.add(time.perf_counter() - t0)
        return result

    # --- one agent step ------------------------------------------------------------------
    def _shaped_actions(self, actions: object) -> FloatArray:
        """Actions as a float (N, 3) array (float32 arrays stay float32: the kernels read them
        as float64, exactly); ValueError for a wrong shape, a masked array (its mask would be
        ignored), complex values (their imaginary part would be dropped) or non-numbers."""
        if type(actions) is np.ndarray and actions.dtype in _FLOAT_DTYPES and actions.flags.c_contiguous:
            arr = actions
        else:
            if isinstance(actions, np.ma.MaskedArray):
                raise ValueError("action must be a plain array of motor torques (N·m), got a masked array")
            raw = np.asarray(actions)
            if raw.dtype.kind not in "iuf":
                raise ValueError(f"action must be real motor torques (N·m), got {raw.dtype} values {raw.tolist()!r}")
            arr = np.ascontiguousarray(raw, dtype=np.float64)
        expected = (self.num_envs, 3)
        if arr.shape != expected:
            if not (self.num_envs == 1 and arr.shape == (3,)):
                shown = "(3,)" if self.num_envs == 1 else str(expected)
                raise ValueError(f"action must be motor torques of shape {shown} (N·m), got shape {arr.shape}")
            arr = arr.reshape(expected)
        return arr

    def step(self, actions: ArrayLike) -> StepResult:
        """Advance every robot one agent step under motor torques ``actions`` (N, 3), N·m.

        Returns the per-robot results the envs turn into reward, flags and info. Raises
        ValueError, before anything moves, if an action is not finite.
        """
        cfg = self.config
        p = cfg.params
        n = self.num_envs
        if self._unset:
            raise RuntimeError("every robot needs reset_robot() before step()")
        self.threads.begin_step()
        out = np.zeros((n, N_STEP_FLOATS))
        flags = np.zeros((n, N_STEP_FLAGS), dtype=bool)
        arr = self._shaped_actions(actions)
        if not self._hooks:
            return self._step_in_one_call(arr, out, flags)
        commanded = np.empty((n, 3))
        if not command(arr, self._torque_limit, commanded, flags):
            raise ValueError(f"action must be finite motor torques (N·m), got {arr.tolist()}")
        previous = self.torque
        self.torque = commanded
        acting = commanded
        hooks = self._hooks
        for j in range(cfg.frame_skip if hooks else 1):
            if self._torque_line is not None:
                acting = self._torque_line.push(commanded)
            if self.disturbance is not None:
                self.force[:] = self.disturbance.at(self.step_index * cfg.frame_skip + j)
            self._for_robots(
                advance,
                self.state,
                acting,
                self.force,
                self.packed,
                p.control_period,
                self._substeps,
                1 if hooks else cfg.frame_skip,
                p.tension_min,
                p.tension_max,
                self.tensions,
                self.slack,
                out,
                flags,
                self._work,
                self._stages,
            )
            if self.sensors is not None:
                self.sensors.measure(self.state[:, physics.S_ANGLE], self.state[:, physics.S_SPEED])
        self._for_robots(
            evaluate,
            self.state,
            commanded,
            previous,
            acting,
            self.force,
            self.tensions,
            self.step_index,
            self.n_steps,
            self._tables.data,
            self._table_start,
            self._paths.data,
            self._path_start,
            self._path_vertices,
            self._path_hint,
            self._bounds,
            self._weights,
            cfg.agent_period,
            out,
            flags,
        )
        return StepResult(out, flags)

    def _step_in_one_call(self, actions: FloatArray, out: FloatArray, flags: NDArray[np.bool_]) -> StepResult:
        """The whole agent step (and the observation after it) in one kernel call (no per-period hooks)."""
        n = self.num_envs
        obs = np.empty((n, self._obs_high.shape[0]), dtype=np.float32)
        clipped = np.empty(n, dtype=np.bool_)
        if self._step_data[0] is not self._tables.data or self._step_data[1] is not self._paths.data:
            self._step_args = self._pack_step_args()
            self._step_data = (self._tables.data, self._paths.data)
        threads = self.threads
        if threads.parallel or threads.adaptive or ParallelState.forbidden:
            done = self._for_robots(step_robots, actions, *self._step_args, out, flags, obs, clipped)
        else:  # one thread, nothing to measure: the call itself
            kernel: Callable[..., bool] = step_robots
            done = kernel(0, n, 0, actions, *self._step_args, out, flags, obs, clipped)
        if not done:
            raise ValueError(f"action must be finite motor torques (N·m), got {actions.tolist()}")
        self._pending = (obs, clipped)
        return StepResult(out, flags)

    def _pack_step_args(self) -> tuple[Any, ...]:
        """The arguments of :func:`~cspr_gym.envs.kernels.step_robots` that stay the same from step
        to step (packed once, again when the shared tables move)."""
        tables, paths = self._tables.data, self._paths.data
        return (
            self._constants,
            self._settings,
            self.torque,
            self._previous,
            self.state,
            self.force,
            self.packed,
            self.tensions,
            self.slack,
            self.step_index,
            self.n_steps,
            self._table_start,
            self._path_start,
            self._path_vertices,
            self._path_hint,
            tables,
            paths,
            self._bounds,
            self._weights,
            self.nominal_packed,
            self._obs_high,
            self._pose,
            self._work,
            self._stages,
        )
