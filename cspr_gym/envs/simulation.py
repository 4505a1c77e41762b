"""The batched simulation behind both the single and the vector environment.

:class:`Simulation` combines the physics (``cspr_gym.physics``) and the references
(``cspr_gym.references``) for N robots at once: state, reference tables, observation, reward and
the per-step results (:mod:`cspr_gym.envs.layout`), computed by the compiled kernels of
:mod:`cspr_gym.envs.kernels`. :class:`~cspr_gym.envs.cspr_env.CSPREnv` runs it with N = 1; the
vector env with N robots.
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cspr_gym import physics
from cspr_gym.config import SimulationConfig
from cspr_gym.disturbances import ForceProfiles, randomize_params
from cspr_gym.envs import kernels
from cspr_gym.envs.kernels import (
    IN_RANGES,
    advance,
    command,
    compiled_entry,
    evaluate,
    load_compiled,
    observe,
    step_robots,
)
from cspr_gym.envs.layout import (
    END_FLAGS,
    N_FLAG_ROWS,
    N_FLOAT_ROWS,
    N_STEP_FLAGS,
    N_STEP_FLOATS,
    STEP_FLAGS,
    StepResult,
    robot_returns,
)
from cspr_gym.envs.rows import SharedRows
from cspr_gym.envs.threads import ParallelState, ThreadChoice, thread_scratch, usable_cpus
from cspr_gym.params import RobotParams
from cspr_gym.references import Reference
from cspr_gym.sensors import DelayLine, EncoderSensors, check_count

FloatArray = NDArray[np.float64]
_FLOAT_DTYPES = (np.dtype(np.float64), np.dtype(np.float32))
_CLIPPED = STEP_FLAGS["observation_clipped"].start

#: From this many robots on, a Simulation steps them in threads by default (at most MAX_THREADS;
#: docs/speed-history.md shows the measurements behind it).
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
        # Every robot's numbers live in two packed buffers (the one-call step takes them whole);
        # state, torque, ... are views of their blocks (kernels.FLOAT_BLOCKS, INT_BLOCKS). The
        # parameters are rows of a table at the end of ``floats``: the nominal robot's, the true
        # robot's that the robots share, and with randomization one row per robot.
        own_rows = num_envs if config.randomization is not None else 0
        floats, ints = kernels.packed_sizes(num_envs, kernels.OWN_ROWS + own_rows)
        self._floats = np.zeros(floats)
        self._ints = np.zeros(ints, dtype=np.int64)
        self._floats[kernels.C_TORQUE_LIMIT] = p.motor_torque_limit
        self._floats[kernels.C_CONTROL_PERIOD] = p.control_period
        self._floats[kernels.C_TENSION_MIN] = p.tension_min
        self._floats[kernels.C_TENSION_MAX] = p.tension_max
        self._floats[kernels.C_AGENT_PERIOD] = config.agent_period
        self._floats[kernels.C_BOUNDS : kernels.C_BOUNDS + 6] = np.concatenate([p.workspace.low, p.workspace.high])
        weights = config.reward_weights
        self._floats[kernels.C_WEIGHTS : kernels.C_WEIGHTS + 3] = [
            weights.tracking,
            weights.tension,
            weights.torque_change,
        ]
        self._ints[kernels.S_SUBSTEPS] = config.physics_substeps
        self._ints[kernels.S_PERIODS] = config.frame_skip
        self._ints[kernels.S_PREVIEW_STEPS] = config.preview_steps
        self._ints[kernels.S_PREVIEW_STRIDE] = config.preview_stride
        self._bind_views()
        self.param_table[kernels.NOMINAL_ROW] = physics.pack_params(config.nominal)
        self.param_table[kernels.SHARED_ROW] = physics.pack_params(p)
        self._param_row[:] = kernels.SHARED_ROW
        self._nominal_row[:] = kernels.NOMINAL_ROW
        self.n_steps[:] = 1
        self.slack = np.zeros((num_envs, 3), dtype=bool)
        self.references: list[Reference | None] = [None] * num_envs
        # Reference tables (position, velocity, acceleration per agent step) and geometric paths.
        self._tables = SharedRows(9)
        self._paths = SharedRows(4)
        self._path_vertices[:] = 1
        self._path_hint[:] = -1
        self._layout = (0, 0)
        self._unset = num_envs  # robots that never had a reference
        self._torque_limit = p.motor_torque_limit
        self._obs_high = config.observation_high
        self._substeps = config.physics_substeps
        # Scratch of the compiled kernels, one per thread.
        self._work = thread_scratch(self.num_threads, physics.WORK_ROWS, 3)
        self._stages = thread_scratch(self.num_threads, physics.BLOCK_ROWS, physics.BLOCK)  # robots in SIMD lanes
        #: The true robot of each robot's current episode (``params`` unless randomized).
        self.true_params: list[RobotParams] = [p] * num_envs
        self.sensors = None if config.sensors.ideal else EncoderSensors(config.sensors, num_envs, p.control_period)
        self._torque_line = DelayLine(num_envs, 3, config.torque_delay) if config.torque_delay > 0 else None
        self.disturbance = (
            ForceProfiles(config.disturbances, num_envs, p.control_period) if config.disturbances.active else None
        )
        # Per-period work between physics steps (delays, disturbances, sensors) splits the agent
        # step into several kernel calls; without it one call (step_robots) does the whole step.
        self._hooks = self._torque_line is not None or self.disturbance is not None or self.sensors is not None
        #: The observation the last one-call step computed and its flags, until ``observe`` returns it.
        self._pending: tuple[NDArray[np.float32], NDArray[np.bool_]] | None = None
        self._stale: list[int] = []  # robots reset since the pending observation
        self._clipped: NDArray[np.bool_] | None = np.zeros(num_envs, dtype=np.bool_)
        self._clipped_flags = np.zeros((num_envs, N_FLAG_ROWS, 3), dtype=np.bool_)
        self._fused_args: tuple[Any, ...] = ()
        self._pack_fused_args()
        #: Whether a step is one compiled call (no per-period hooks: delays, disturbances, sensors);
        #: then a simulation of one robot can :meth:`step_one`.
        self.one_call = not self._hooks and num_envs == 1
        self._tension_bounds = (p.tension_min, p.tension_max)
        self._entries: dict[np.dtype[Any], Callable[..., bool]] = {}  # step_robots by action dtype
        self._spares: list[tuple[FloatArray, NDArray[np.bool_], NDArray[np.float32]]] = []  # step_one's arrays
        self._one_robot_ends = (np.empty(1), np.empty((len(END_FLAGS), 1), dtype=np.bool_))  # and its rewards, ends
        self._observe_entry: Callable[..., None] | None = None  # observe's compiled form (observe, _observe_stale)
        self._reset_entry: Callable[..., None] | None = None  # kernels.reset_robots' compiled form
        # the kernels whose one-thread form the thread choice's probes will run is loaded (_for_robots)
        self._one_thread_forms: set[Callable[..., Any]] = set()
        # what reset_robots passes for no step results (results, flags, rewards, ends) and no observation
        self._no_rows = (
            np.zeros((0, N_STEP_FLOATS)),
            np.zeros((0, N_STEP_FLAGS), dtype=np.bool_),
            np.zeros(0),
            np.zeros((len(END_FLAGS), 0), dtype=np.bool_),
            np.zeros((0, self._obs_high.shape[0]), dtype=np.float32),
        )

    def _bind_views(self) -> None:
        """The robots' arrays as views of the packed buffers (again after unpickling: pickle copies views)."""
        n = self.num_envs
        block = kernels.float_block
        int_block = kernels.int_block
        self.state = block(self._floats, n, kernels.B_STATE)
        self.torque = block(self._floats, n, kernels.B_TORQUE)
        self._previous = block(self._floats, n, kernels.B_PREVIOUS)
        self.force = block(self._floats, n, kernels.B_FORCE)
        self.tensions = block(self._floats, n, kernels.B_TENSIONS)
        #: (rows, N_PARAMS): the packed parameters (``physics.pack_params``) of the nominal robot
        #: (row ``kernels.NOMINAL_ROW``: the encoders' forward kinematics uses it, as a real
        #: controller would), of the true robot the robots share (``SHARED_ROW``), and with
        #: randomization each robot's own (``OWN_ROWS + i``); ``_param_row[i]``/``_nominal_row[i]``
        #: are robot i's rows.
        self.param_table = kernels.param_table(self._floats, n)
        self._pose = (block(self._floats, n, kernels.B_POSITION), block(self._floats, n, kernels.B_VELOCITY))
        self.step_index = int_block(self._ints, n, kernels.I_STEP_INDEX)
        self.n_steps = int_block(self._ints, n, kernels.I_N_STEPS)
        self._table_start = int_block(self._ints, n, kernels.I_TABLE_START)
        self._path_start = int_block(self._ints, n, kernels.I_PATH_START)
        self._path_vertices = int_block(self._ints, n, kernels.I_PATH_VERTICES)
        self._path_hint = int_block(self._ints, n, kernels.I_PATH_HINT)
        self._param_row = int_block(self._ints, n, kernels.I_PARAM_ROW)
        self._nominal_row = int_block(self._ints, n, kernels.I_NOMINAL_ROW)
        self._bounds = self._floats[kernels.C_BOUNDS : kernels.C_BOUNDS + 6].reshape(2, 3)
        self._weights = self._floats[kernels.C_WEIGHTS : kernels.C_WEIGHTS + 3]

    def _pack_fused_args(self) -> None:
        # the arguments of step_robots between the actions and the results (again whenever the
        # shared tables may have moved: at a reset)
        self._fused_args = (
            self._floats, self._ints, self.slack, self._tables.data, self._paths.data, self._obs_high,
            self._work, self._stages,
        )  # fmt: skip

    _VIEWS = (
        "state", "torque", "_previous", "force", "tensions", "param_table", "_pose", "step_index", "n_steps",
        "_table_start", "_path_start", "_path_vertices", "_path_hint", "_param_row", "_nominal_row", "_bounds",
        "_weights", "_fused_args", "_entries", "_spares", "_observe_entry", "_reset_entry", "_one_thread_forms",
    )  # fmt: skip

    def __getstate__(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k not in self._VIEWS}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._bind_views()
        self._pack_fused_args()
        self._entries = {}
        self._spares = []
        self._observe_entry = None
        self._reset_entry = None
        self._one_thread_forms = set()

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
        self.reset_robots([i], [reference], [rng])

    def reset_robots(
        self,
        robots: Sequence[int] | NDArray[np.int64],
        references: Sequence[Reference],
        rngs: Sequence[np.random.Generator | None],
        result: StepResult | None = None,
    ) -> None:
        """:meth:`reset_robot` of each robot of ``robots`` (distinct) on its reference and
        generator: the same results and draws in the same order (robot after robot), in one
        pass (the shared rows taken for all of them, then their numbers).

        ``result`` (the step that just ran): the robots' rows there become those of a robot
        just reset (0 and False, except the entries of its reset info: position, motor angles
        and speeds, tensions; see ``kernels.reset_result_row``). Without per-period hooks
        (delays, disturbances, sensors) one compiled call writes every robot's numbers, and
        observes them into the step's pending observation; with them, :meth:`_reset_in_python`.
        """
        cfg = self.config
        index = np.array(robots, dtype=np.int64)  # a new C-ordered array: the kept compiled form reads it
        each: list[int] = index.tolist()
        if not len(each) == len(references) == len(rngs):
            raise ValueError(
                f"reset_robots needs one reference and one generator per robot: got {len(each)} robots, "
                f"{len(references)} references and {len(rngs)} generators"
            )
        if not each:
            return
        one = len(set(map(id, references))) == 1  # every robot on the same reference (the usual autoreset)
        blocks = self._take_all_rows(each, references, one)
        if self._hooks or not self.compiled_resets:
            if result is not None:  # as reset_result_row leaves their rows of out and flags
                result.rewards[index] = 0.0
                result.ends[0, index] = False
                result.ends[1, index] = False
            self._reset_in_python(blocks, each, references, rngs, result)
            return
        if one and cfg.randomization is None:  # the nominal robot on one reference: one row for all
            for i in each:
                self.true_params[i] = cfg.params
            start, row = self._starts_and_rest(*blocks[0], references[0], cfg.params)
            starts, rows = np.array([start], dtype=np.int64), row.reshape(1, -1)
        else:
            starts_of, rows_of = [], []
            # robots on the same reference and the nominal robot share their starts and state at rest
            shared: dict[int, tuple[tuple[int, int, int, int], FloatArray]] = {}
            for (table, path), i, reference, rng in zip(blocks, each, references, rngs, strict=True):
                if cfg.randomization is None:
                    self.true_params[i] = cfg.params
                    both = shared.get(id(reference))
                    if both is None:
                        both = shared[id(reference)] = self._starts_and_rest(table, path, reference, cfg.params)
                else:
                    true = self._randomized(i, rng)
                    self.true_params[i] = true
                    both = self._starts_and_rest(table, path, reference, true)
                starts_of.append(both[0])
                rows_of.append(both[1])
            starts, rows = np.array(starts_of, dtype=np.int64), np.array(rows_of)
        out, flags, rewards, ends, obs = self._no_rows
        if result is not None:
            out, flags, rewards, ends = result.out, result.flags, result.rewards, result.ends
        if self._pending is not None:  # the step's observation stands for the others; these anew
            obs, marks = self._pending
            flags = marks.reshape(self.num_envs, N_STEP_FLAGS)
        kernel = self._reset_entry
        args = (index, starts, rows, self._floats, self._ints, self.slack, self._tables.data, self._obs_high,
                self._work, self._stages, out, flags, rewards, ends, obs)  # fmt: skip
        if kernel is None:  # numba's dispatch once, then its compiled form (the arguments' types never change)
            dispatch: Callable[..., None] = kernels.reset_robots
            dispatch(*args)
            self._reset_entry = compiled_entry(dispatch, *args)
        else:
            kernel(*args)

    def _starts_and_rest(
        self, table: Any, path: Any, reference: Reference, true: RobotParams
    ) -> tuple[tuple[int, int, int, int], FloatArray]:
        """A robot's row of ``kernels.reset_robots``' ``starts`` (the ``kernels.R_*`` columns)
        on ``reference`` (its blocks ``table`` and ``path``), and of its ``at_rest`` (robot ``true``)."""
        n_steps = max(round(reference.duration / self.config.agent_period), 1)
        start = (table.start, path.start, reference.path.vertices.shape[0], n_steps)
        return start, self._at_rest_row(table.extra, true, reference.initial_position)

    @property
    def draws_at_reset(self) -> bool:
        """Whether :meth:`reset_robots` may draw from the robots' generators (randomization,
        disturbances, sensors: noisy ones draw); without them it needs none (``None`` will do)."""
        return self.config.randomization is not None or self.disturbance is not None or self.sensors is not None

    #: Whether :meth:`reset_robots` writes the robots' numbers in one compiled call when it can
    #: (False: robot after robot in Python, as with per-period hooks; the same numbers).
    compiled_resets = True

    def _take_all_rows(self, robots: list[int], references: Sequence[Reference], one: bool) -> list[tuple[Any, Any]]:
        """The blocks of the robots' new references (:meth:`_take_rows`), every robot's starts
        updated if blocks moved, and the kernels' arguments with the shared rows as they are now.
        ``one``: every reference is the same object."""
        current = self.references
        if one and all(current[i] is references[0] for i in robots):  # nothing changes: the blocks only
            blocks = [self._take_rows(robots[0], references[0])] * len(robots)
        else:
            blocks = []
            kept: dict[int, tuple[Any, Any]] = {}  # the blocks of a reference that robots keep
            for i, reference in zip(robots, references, strict=True):
                if current[i] is reference:  # nothing changes: the blocks only
                    both = kept.get(id(reference))
                    if both is None:
                        both = kept[id(reference)] = self._take_rows(i, reference)
                else:
                    both = self._take_rows(i, reference)
                blocks.append(both)
        layout = (self._tables.version, self._paths.version)
        if layout != self._layout:  # blocks moved: every robot's start
            self._layout = layout
            for k, ref in enumerate(self.references):
                if ref is not None:
                    self._table_start[k] = self._tables.start(ref)
                    self._path_start[k] = self._paths.start(ref.path)
        args = self._fused_args
        if args[3] is not self._tables.data or args[4] is not self._paths.data:  # the tables grew
            self._pack_fused_args()
        return blocks

    def _randomized(self, i: int, rng: np.random.Generator | None) -> RobotParams:
        """A randomized true robot for robot i's new episode, drawn from ``rng`` (packed into its
        own row of the parameter table)."""
        cfg = self.config
        if rng is None:
            raise ValueError("domain randomization needs a random generator: pass rng (the env's np_random)")
        assert cfg.randomization is not None
        true = randomize_params(cfg.params, cfg.randomization, rng)
        row = kernels.OWN_ROWS + i
        self.param_table[row] = physics.pack_params(true)
        self._param_row[i] = row
        return true

    def _reset_in_python(
        self,
        blocks: list[tuple[Any, Any]],
        robots: list[int],
        references: Sequence[Reference],
        rngs: Sequence[np.random.Generator | None],
        result: StepResult | None,
    ) -> None:
        """:meth:`reset_robots` robot after robot (the per-period hooks draw from each robot's
        generator after its randomization), the observations left to :meth:`observe`."""
        cfg = self.config
        if self._pending is not None:  # the step's observation stands for the others
            self._stale.extend(robots)
        # robot after robot with plain indexing: for the few robots a step resets, cheaper than
        # numpy's fancy indexing of each array
        for (table, path), i, reference, rng in zip(blocks, robots, references, rngs, strict=True):
            self._table_start[i] = table.start  # where the blocks are now
            self._path_start[i] = path.start
            self._path_vertices[i] = reference.path.vertices.shape[0]
            self._path_hint[i] = -1
            n_steps = max(round(reference.duration / cfg.agent_period), 1)
            self.n_steps[i] = n_steps
            self.step_index[i] = 0
            true = cfg.params if cfg.randomization is None else self._randomized(i, rng)
            self.true_params[i] = true
            self.state[i], self.torque[i], self.tensions[i] = self._at_rest(
                table.extra, true, reference.initial_position
            )
            self.slack[i] = False
            self.force[i] = 0.0
            if self._torque_line is not None:
                self._torque_line.fill(i, self.torque[i])  # the motors held the mass before the episode
            if self.disturbance is not None:
                self.disturbance.reset_robot(i, n_steps * cfg.frame_skip, rng)
            if self.sensors is not None:
                self.sensors.reset_robot(i, self.state[i, physics.S_ANGLE], self.state[i, physics.S_SPEED], rng)
            if result is not None:
                kernels.reset_result_row(i, self.state, self.tensions, result.out, result.flags)

    def _take_rows(self, i: int, reference: Reference) -> tuple[Any, Any]:
        """Robot i's reference becomes ``reference``: the rows of its table and path acquired (the
        old one's released; nothing changes when it is the same); their blocks."""
        old = self.references[i]
        if old is reference:
            return self._tables.block(reference), self._paths.block(reference.path)
        keep = reference.keep_rows
        table = self._tables.acquire(reference, lambda: self._reference_table(reference), keep)
        path = self._paths.acquire(reference.path, lambda: reference.path.packed, keep)
        if old is not None:
            self._tables.release(old)
            self._paths.release(old.path)
        else:
            self._unset -= 1
        self.references[i] = reference
        return table, path

    def _at_rest(
        self, kept: dict[str, Any], true: RobotParams, start: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The state at rest at ``start``, holding torques and static tensions (Eq. 1, Eq. 15) of
        robot ``true``; kept in the table's ``kept`` for the nominal robot."""
        nominal = true is self.config.params
        at_rest = kept.get("at_rest") if nominal else None
        if at_rest is None:
            at_rest = (
                physics.initial_state(start, true),
                physics.holding_torques(start, true),
                physics.static_tensions(start, true),
            )
            if nominal:
                kept["at_rest"] = at_rest
        return at_rest

    def _at_rest_row(self, kept: dict[str, Any], true: RobotParams, start: FloatArray) -> FloatArray:
        """:meth:`_at_rest` as one row (state, holding torques, static tensions: the
        ``kernels.R_*`` columns), kept in ``kept`` for the nominal robot."""
        nominal = true is self.config.params
        row = kept.get("at_rest_row") if nominal else None
        if row is None:
            row = np.concatenate(self._at_rest(kept, true, start))
            if nominal:
                kept["at_rest_row"] = row
        return row

    # --- what the controller sees ---------------------------------------------------------
    def reference_now(self) -> FloatArray:
        """(N, 9): reference position, velocity, acceleration at each robot's current time."""
        return self._tables.data[self._table_start + self.step_index]

    def observe(self) -> NDArray[np.float32]:
        """The flat observation of every robot (see ``observation_structure``).

        ``observation_clipped`` (N,) then says which robots' observation had a value outside the
        Box (clipped to it) or NaN (read as 0), e.g. the encoders' pose while a cable is slack.
        """
        return self._observe(in_step=False)

    def _observe(self, in_step: bool) -> NDArray[np.float32]:
        """:meth:`observe`; ``in_step``: called by a step (see :meth:`_for_robots`)."""
        if self._pending is not None:  # computed by the step that just ran (its flags say which were clipped)
            obs, self._clipped_flags = self._pending
            self._clipped = None
            self._pending = None
            if self._stale:  # robots reset since: only theirs anew (the same numbers as for all)
                self._observe_stale(obs)
            return obs
        obs = np.empty((self.num_envs, self._obs_high.shape[0]), dtype=np.float32)
        self._clipped = np.empty(self.num_envs, dtype=np.bool_)
        args = self._observe_args(obs, self._clipped)
        threads = self.threads
        if threads.parallel or threads.adaptive or self.sensors is not None:
            self._for_robots(observe, *args, in_step=in_step)
        elif self._observe_entry is not None:  # one thread, untimed: observe's compiled form, no dispatch
            self._observe_entry(0, self.num_envs, 0, *args)
        else:
            observe(0, self.num_envs, 0, *args)
            self._observe_entry = compiled_entry(observe, 0, self.num_envs, 0, *args)
        return obs

    def _observe_stale(self, obs: NDArray[np.float32]) -> None:
        """The observation of each robot reset since the step into ``obs``, its flag into the
        step's flags: one kernel call a robot, numba's dispatch only for the first call of the
        simulation when the angles are the state's (then the arguments' types never change;
        the encoders' readings may be a new array of another layout at every step)."""
        clipped = np.empty(self.num_envs, dtype=np.bool_)
        flags = self._clipped_flags.reshape(self.num_envs, N_STEP_FLAGS)
        args = self._observe_args(obs, clipped)
        kernel = self._observe_entry
        for i in self._stale:
            if kernel is None:
                dispatch: Callable[..., None] = observe
                dispatch(i, i + 1, 0, *args)
                if self.sensors is None:
                    kernel = self._observe_entry = compiled_entry(dispatch, i, i + 1, 0, *args)
            else:
                kernel(i, i + 1, 0, *args)
            flags[i, _CLIPPED] = clipped[i]
        self._stale = []

    def _advance_args(
        self, acting: FloatArray, periods: int, out: FloatArray, flags: NDArray[np.bool_]
    ) -> tuple[Any, ...]:
        """The arguments of the advance kernel after the robot range and thread: ``periods``
        control periods under the torques ``acting``, the worst violations and slack into
        ``out`` and ``flags``."""
        p = self.config.params
        return (
            self.state, acting, self.force, self.param_table, self._param_row, p.control_period, self._substeps,
            periods, p.tension_min, p.tension_max, self.tensions, self.slack, out, flags, self._work, self._stages,
        )  # fmt: skip

    def _evaluate_args(
        self,
        commanded: FloatArray,
        previous: FloatArray,
        acting: FloatArray,
        out: FloatArray,
        flags: NDArray[np.bool_],
    ) -> tuple[Any, ...]:
        """The arguments of the evaluate kernel after the robot range and thread, into ``out``
        and ``flags``."""
        return (
            self.state, commanded, previous, acting, self.force, self.tensions, self.step_index, self.n_steps,
            self._tables.data, self._table_start, self._paths.data, self._path_start, self._path_vertices,
            self._path_hint, self._bounds, self._weights, self.config.agent_period, out, flags,
        )  # fmt: skip

    def _observe_args(self, obs: NDArray[np.float32], clipped: NDArray[np.bool_]) -> tuple[Any, ...]:
        """The arguments of the observe kernel after the robot range and thread, into ``obs``
        and ``clipped``."""
        cfg = self.config
        if self.sensors is None:
            angles = self.state[:, physics.S_ANGLE]
            speeds = self.state[:, physics.S_SPEED]
        else:  # quantized, noisy, estimated, delayed readings
            angles = self.sensors.angles
            speeds = self.sensors.speeds
        args = (
            angles,
            speeds,
            self.param_table,
            self._nominal_row,
            self.step_index,
            self._tables.data,
            self._table_start,
            cfg.preview_steps,
            cfg.preview_stride,
            self._obs_high,
            self._pose[0],
            self._pose[1],
            self._work,
            self._stages,
            obs,
            clipped,
        )
        return args

    @property
    def observation_clipped(self) -> NDArray[np.bool_]:
        """(N,) bool: which robots' last observation (:meth:`observe`) had a value outside the
        Box (clipped to it) or NaN (read as 0)."""
        if self._clipped is None:
            self._clipped = self._clipped_flags.reshape(self.num_envs, N_STEP_FLAGS)[:, _CLIPPED]
        return self._clipped

    def _for_robots(self, kernel: Callable[..., Any], *args: Any, in_step: bool = False) -> Any:
        """``kernel(lo, hi, thread, *args)`` on every robot range: one call for all robots when
        the step runs in one thread (``self.threads``; always in a child forked after OpenMP
        started, see :class:`~cspr_gym.envs.threads.ParallelState`), else the ranges in parallel
        (the kernel's form in ``IN_RANGES``); timed for the thread choice when it measures.
        ``in_step``: a call of an agent step (with the argument types of the steps to come),
        after which the thread choice's probes would call the kernel in one thread."""
        if ParallelState.forbidden and self.threads.parallel:  # a forked child: one thread from now on
            self.threads = ThreadChoice(parallel=False, adaptive=False)
        t0 = time.perf_counter() if self.threads.adaptive else 0.0
        parallel = self.threads.parallel
        if parallel:
            ParallelState.started = True
            result = IN_RANGES[kernel](self._range_bounds, *args)
        else:
            result = kernel(0, self.num_envs, 0, *args)
        if self.threads.adaptive:
            self.threads.add(time.perf_counter() - t0)
            if parallel and in_step and kernel not in self._one_thread_forms:
                # the one-thread form that the choice's probes run, loaded now, after the step's
                # first parallel call (which loaded its own), not at the first probe, whose step
                # the load would make many times slower (docs/speed.md, round 14)
                self._one_thread_forms.add(kernel)
                with contextlib.suppress(Exception):  # only ahead of time: the probe's call loads it, or says why not
                    load_compiled(kernel, 0, self.num_envs, 0, *args)
        return result

    # --- one agent step ------------------------------------------------------------------
    def _shaped_actions(self, actions: object) -> FloatArray:
        """Actions as a C-contiguous float (N, 3) array, or (3,) for one robot (float32 arrays
        stay float32: the kernels read them as float64, exactly); ValueError for a wrong shape,
        a masked array (its mask would be ignored), complex values (their imaginary part would
        be dropped) or non-numbers."""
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
        if arr.shape != expected and not (self.num_envs == 1 and arr.shape == (3,)):
            shown = "(3,)" if self.num_envs == 1 else str(expected)
            raise ValueError(f"action must be motor torques of shape {shown} (N·m), got shape {arr.shape}")
        return arr

    def step(self, actions: ArrayLike) -> StepResult:
        """Advance every robot one agent step under motor torques ``actions`` (N, 3), N·m.

        Returns the per-robot results the envs turn into reward, flags and info. Raises
        ValueError, before anything moves, if an action is not finite.
        """
        cfg = self.config
        n = self.num_envs
        if self._unset:
            raise RuntimeError("every robot needs reset_robot() before step()")
        self.threads.begin_step()
        arr = self._shaped_actions(actions)
        if not self._hooks:
            return self._step_in_one_call(arr)
        out = np.zeros((n, N_STEP_FLOATS))
        flags = np.zeros((n, N_STEP_FLAGS), dtype=bool)
        arr = arr.reshape(n, 3)
        commanded = np.empty((n, 3))
        if not command(arr, self._torque_limit, commanded, flags):
            raise ValueError(f"action must be finite motor torques (N·m), got {arr.tolist()}")
        previous = self._previous
        previous[:] = self.torque
        self.torque[:] = commanded
        acting = commanded
        hooks = self._hooks
        for j in range(cfg.frame_skip if hooks else 1):
            if self._torque_line is not None:
                acting = self._torque_line.push(commanded)
            if self.disturbance is not None:
                self.force[:] = self.disturbance.at(self.step_index * cfg.frame_skip + j)
            self._for_robots(
                advance, *self._advance_args(acting, 1 if hooks else cfg.frame_skip, out, flags), in_step=True
            )
            if self.sensors is not None:
                self.sensors.measure(self.state[:, physics.S_ANGLE], self.state[:, physics.S_SPEED])
        self._for_robots(evaluate, *self._evaluate_args(commanded, previous, acting, out, flags), in_step=True)
        # the observation after the step, as the one-call step leaves it (its flags in ``flags``)
        self._pending = None
        obs = self._observe(in_step=True)
        flags[:, _CLIPPED] = self.observation_clipped
        self._stale = []
        self._pending = (obs, flags)
        return StepResult(out, flags)

    def _step_in_one_call(self, actions: FloatArray) -> StepResult:
        """The whole agent step (and the observation after it) in one kernel call (no per-period hooks)."""
        n = self.num_envs
        results, marks, obs, rewards, ends = self._fused_step(actions)
        self._stale = []
        self._pending = (obs, marks)
        return StepResult(results.reshape(n, N_STEP_FLOATS), marks.reshape(n, N_STEP_FLAGS), rewards, ends)

    def _fused_step(
        self, actions: FloatArray
    ) -> tuple[FloatArray, NDArray[np.bool_], NDArray[np.float32], FloatArray, NDArray[np.bool_]]:
        """:func:`~cspr_gym.envs.kernels.step_robots` on new result arrays: results and flags in
        rows of 3 (see the kernel), the observation, the rewards and the end flags' rows."""
        n = self.num_envs
        results = np.empty((n, N_FLOAT_ROWS, 3))  # the kernel writes every entry
        marks = np.empty((n, N_FLAG_ROWS, 3), dtype=np.bool_)
        obs = np.empty((n, self._obs_high.shape[0]), dtype=np.float32)
        rewards = np.empty(n)
        ends = np.empty((len(END_FLAGS), n), dtype=np.bool_)
        flat = actions if actions.ndim == 1 else actions.reshape(-1)
        threads = self.threads
        if threads.parallel or threads.adaptive or ParallelState.forbidden:
            done = self._for_robots(
                step_robots, flat, *self._fused_args, results, marks, obs, rewards, ends, in_step=True
            )
        else:  # one thread, nothing to measure: the call itself
            kernel: Callable[..., bool] = step_robots
            done = kernel(0, n, 0, flat, *self._fused_args, results, marks, obs, rewards, ends)
        if not done:
            raise ValueError(f"action must be finite motor torques (N·m), got {actions.reshape(n, 3).tolist()}")
        return results, marks, obs, rewards, ends

    #: How many sets of step_one's arrays are kept for reuse.
    SPARES = 3

    def _one_robot_arrays(self) -> tuple[FloatArray, NDArray[np.bool_], NDArray[np.float32]]:
        """Arrays for :meth:`step_one` to return (results, flags in rows of 3, observation;
        the kernel writes every entry): a kept set that nothing refers to any more (the caller
        dropped the observation and the info of that step, and every view of them), else new
        ones (allocating them is a large part of a one-robot step). Nothing the caller still
        holds is ever written again."""
        refs = sys.getrefcount
        for arrays in self._spares:  # 2 references: the kept tuple's and refs' argument
            if refs(arrays[0]) == 2 and refs(arrays[1]) == 2 and refs(arrays[2]) == 2:
                return arrays
        arrays = (
            np.empty((N_FLOAT_ROWS, 3)),
            np.empty((N_FLAG_ROWS, 3), dtype=np.bool_),
            np.empty(self._obs_high.shape[0], dtype=np.float32),
        )
        if len(self._spares) < self.SPARES:
            self._spares.append(arrays)
        return arrays

    def step_one(self, action: object) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        """The agent step of a simulation of one robot that steps in one call (:attr:`one_call`),
        as the single env returns it: :func:`~cspr_gym.envs.layout.robot_returns` (observation,
        reward, terminated, truncated, info). The checks and numbers of :meth:`step` and
        :meth:`observe`, with less around them (this is most of the single env's step)."""
        if self._unset:
            raise RuntimeError("every robot needs reset_robot() before step()")
        kernel = None
        if type(action) is np.ndarray and action.shape == (3,) and action.flags.c_contiguous:
            kernel = self._entries.get(action.dtype)  # only float dtypes are ever added
        flat: FloatArray = action if kernel is not None else self._shaped_actions(action).reshape(-1)  # type: ignore[assignment]
        self.threads.steps += 1  # one robot: one thread, nothing to measure
        results, marks, obs = self._one_robot_arrays()
        ends = self._one_robot_ends  # never returned: the same arrays every step
        if kernel is not None:  # the types of the arguments are those of the first call, by construction
            done = kernel(0, 1, 0, flat, *self._fused_args, results, marks, obs, *ends)
        else:  # numba's dispatch (the first call of this action dtype compiles or loads it)
            dispatch: Callable[..., bool] = step_robots
            done = dispatch(0, 1, 0, flat, *self._fused_args, results, marks, obs, *ends)
            self._entries[flat.dtype] = compiled_entry(
                dispatch, 0, 1, 0, flat, *self._fused_args, results, marks, obs, *ends
            )
        if not done:
            raise ValueError(f"action must be finite motor torques (N·m), got {flat.reshape(1, 3).tolist()}")
        self._pending = None
        self._clipped, self._clipped_flags = None, marks
        return robot_returns(obs, results, marks, self._tension_bounds)
