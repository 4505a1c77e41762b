"""The batched simulation behind both the single and the vector environment.

It combines the physics (``cspr_gym.physics``) and the references (``cspr_gym.references``)
for N robots at once: state, reference tables, observation, reward, and the per-step info
arrays. :class:`~cspr_gym.envs.cspr_env.CSPREnv` runs it with N = 1; the vector env with N robots.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cspr_gym import physics, references
from cspr_gym.disturbances import DisturbanceConfig, ForceProfiles, RandomizationConfig, randomize_params
from cspr_gym.envs.threads import ParallelState, ThreadChoice, thread_scratch, usable_cpus
from cspr_gym.params import RobotParams
from cspr_gym.physics import njit_noalloc, njit_noalloc_using, prange
from cspr_gym.references import Reference, polyline_distance
from cspr_gym.sensors import DelayLine, EncoderSensors, SensorConfig, check_count

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Observation blocks in order, with their size; ``preview`` is added when preview_steps > 0.
BASE_OBSERVATION = (
    ("position", 3),
    ("velocity", 3),
    ("motor_angles", 3),
    ("motor_speeds", 3),
    ("reference_position", 3),
    ("reference_velocity", 3),
    ("reference_acceleration", 3),
)
#: Bound of each observation block's Box, in the block's SI unit: far beyond anything physical.
OBSERVATION_BOUNDS = {
    "position": 10.0,
    "velocity": 100.0,
    "motor_angles": 1e4,
    "motor_speeds": 1e5,
    "reference_position": 10.0,
    "reference_velocity": 100.0,
    "reference_acceleration": 1e4,
    "preview": 10.0,
}


def _columns(*blocks: tuple[str, int]) -> dict[str, slice]:
    """Name → slice of consecutive blocks of the given sizes."""
    out: dict[str, slice] = {}
    start = 0
    for name, size in blocks:
        out[name] = slice(start, start + size)
        start += size
    return out


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the reward r = -(w_tracking·|e| + w_tension·Σ violation + w_torque_change·|ΔC|²).

    ``|e|`` is the tracking error (m), the violation is how far each tension lies outside
    [T_min, T_max] (N), ``ΔC`` the change of the commanded torques since the last step (N·m).
    """

    tracking: float = 10.0
    tension: float = 0.01
    torque_change: float = 1.0

    def __post_init__(self) -> None:
        for name in ("tracking", "tension", "torque_change"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"reward weight {name} must be a finite number >= 0, got {v!r}")


@dataclass(frozen=True)
class SimulationConfig:
    """Everything that defines the simulated world of an environment (typed, validated).

    The *true* robot (``params``, or a draw around it under ``randomization``) is what is
    simulated; the *nominal* robot (``nominal``) is what controllers are built from and what the
    encoders' forward kinematics uses. Controllers only ever get the nominal one. Every realism
    option (``sensors``, ``torque_delay``, ``disturbances``, ``randomization``) is off by default.
    """

    #: The true robot that is simulated (the base of the draws under ``randomization``).
    params: RobotParams = field(default_factory=RobotParams)
    #: The robot as controllers know it (nominal model); defaults to ``params``.
    nominal_params: RobotParams | None = None
    #: Future reference positions in the observation, every ``preview_stride`` agent steps.
    preview_steps: int = 0
    preview_stride: int = 1
    #: Control periods per agent step (the physics still runs at the control period).
    frame_skip: int = 1
    #: RK4 sub-steps per control period; ``None``: 1 for rigid cables, 20 for elastic ones.
    substeps: int | None = None
    reward_weights: RewardWeights = field(default_factory=RewardWeights)
    #: Encoders and speed estimate: quantization, noise, measurement delay (ideal by default).
    sensors: SensorConfig = field(default_factory=SensorConfig)
    #: Actuation delay: the torque commanded now is applied this many control periods later.
    torque_delay: int = 0
    #: External force on the mass, drawn at every reset (none by default).
    disturbances: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    #: Domain randomization: ranges of the true robot drawn at every reset; ``None``: ``params``.
    randomization: RandomizationConfig | None = None

    def __post_init__(self) -> None:
        for name, lo in (("preview_steps", 0), ("preview_stride", 1), ("frame_skip", 1)):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < lo:
                raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
        if self.substeps is not None and (
            not isinstance(self.substeps, (int, np.integer)) or isinstance(self.substeps, bool) or self.substeps < 1
        ):
            raise ValueError(f"substeps must be an integer >= 1 or None, got {self.substeps!r}")
        if not isinstance(self.params, RobotParams):
            raise ValueError(f"params must be a RobotParams, got {type(self.params).__name__}")
        if self.nominal_params is not None and not isinstance(self.nominal_params, RobotParams):
            raise ValueError(f"nominal_params must be a RobotParams, got {type(self.nominal_params).__name__}")
        for name, kind in (("sensors", SensorConfig), ("disturbances", DisturbanceConfig)):
            if not isinstance(getattr(self, name), kind):
                raise ValueError(f"{name} must be a {kind.__name__}, got {type(getattr(self, name)).__name__}")
        if self.randomization is not None and not isinstance(self.randomization, RandomizationConfig):
            raise ValueError(f"randomization must be a RandomizationConfig or None, got {self.randomization!r}")
        check_count("torque_delay", self.torque_delay, 0)

    @property
    def nominal(self) -> RobotParams:
        """The robot as controllers know it."""
        return self.params if self.nominal_params is None else self.nominal_params

    @property
    def physics_substeps(self) -> int:
        """RK4 sub-steps per control period actually used."""
        if self.substeps is not None:
            return int(self.substeps)
        return 20 if self.params.cable_model == "elastic" else 1

    @property
    def agent_period(self) -> float:
        """Time between two agent steps (s)."""
        return self.frame_skip * self.params.control_period

    @property
    def observation_structure(self) -> dict[str, slice]:
        """Name → slice of the flat observation."""
        blocks = list(BASE_OBSERVATION)
        if self.preview_steps > 0:
            blocks.append(("preview", 3 * self.preview_steps))
        return _columns(*blocks)

    @property
    def observation_size(self) -> int:
        """Observation size."""
        return max(s.stop for s in self.observation_structure.values())

    @property
    def observation_high(self) -> NDArray[np.float32]:
        """Upper bound of the observation Box (the lower bound is its negative)."""
        high = np.empty(self.observation_size, dtype=np.float32)
        for name, sl in self.observation_structure.items():
            high[sl] = OBSERVATION_BOUNDS[name]
        return high


# --- per-step results ----------------------------------------------------------------------


#: Float results of a step, columns of ``StepResult.out``: name → slice (units in CSPREnv's docstring).
STEP_FLOATS = _columns(
    ("reward", 1),
    ("tensions", 3),
    ("tension_violation", 3),
    ("cost", 1),
    ("tracking_error", 1),
    ("contour_error", 1),
    ("reference_position", 3),
    ("position", 3),
    ("motor_angles", 3),
    ("motor_speeds", 3),
    ("time", 1),
    ("applied_torque", 3),
    ("commanded_torque", 3),
    ("disturbance_force", 3),
    ("reward_tracking", 1),
    ("reward_tension", 1),
    ("reward_torque_change", 1),
)
#: Boolean results of a step, columns of ``StepResult.flags``.
STEP_FLAGS = _columns(
    ("slack", 3),
    ("torque_saturated", 3),
    ("terminated", 1),
    ("truncated", 1),
    ("left_workspace", 1),
    ("non_finite", 1),
)
N_STEP_FLOATS = max(sl.stop for sl in STEP_FLOATS.values())
N_STEP_FLAGS = max(sl.stop for sl in STEP_FLAGS.values())
# The kernels' column indices (compile-time constants for numba).
_REWARD = STEP_FLOATS["reward"].start
_TENSIONS = STEP_FLOATS["tensions"].start
_VIOLATION = STEP_FLOATS["tension_violation"].start
_COST = STEP_FLOATS["cost"].start
_TRACKING = STEP_FLOATS["tracking_error"].start
_CONTOUR = STEP_FLOATS["contour_error"].start
_REFERENCE = STEP_FLOATS["reference_position"].start
_POSITION = STEP_FLOATS["position"].start
_ANGLES = STEP_FLOATS["motor_angles"].start
_SPEEDS = STEP_FLOATS["motor_speeds"].start
_TIME = STEP_FLOATS["time"].start
_APPLIED = STEP_FLOATS["applied_torque"].start
_COMMANDED = STEP_FLOATS["commanded_torque"].start
_FORCE = STEP_FLOATS["disturbance_force"].start
_R_TRACKING = STEP_FLOATS["reward_tracking"].start
_R_TENSION = STEP_FLOATS["reward_tension"].start
_R_TORQUE = STEP_FLOATS["reward_torque_change"].start
_SLACK = STEP_FLAGS["slack"].start
_SATURATED = STEP_FLAGS["torque_saturated"].start
_TERMINATED = STEP_FLAGS["terminated"].start
_TRUNCATED = STEP_FLAGS["truncated"].start
_LEFT = STEP_FLAGS["left_workspace"].start
_NON_FINITE = STEP_FLAGS["non_finite"].start
#: From this many robots on, a Simulation steps them in threads by default (at most MAX_THREADS).
#: Measured on this project's 2-core machines: see the README's Speed section.
PARALLEL_MIN_ROBOTS = 256
MAX_THREADS = 8
#: Keys of a step's results that are not ``info`` entries (they are the step's other returns).
NOT_INFO = frozenset(("reward", "terminated", "truncated", "left_workspace", "non_finite"))


class StepResult:
    """Per-robot results of one agent step, as the compiled kernels wrote them.

    ``out`` (N, len) float64 with the columns of :data:`STEP_FLOATS`, ``flags`` (N, len) bool
    with those of :data:`STEP_FLAGS`. ``result[name]`` is a column: (N,) for a scalar, (N, 3)
    for a vector. A new result is made every step, so its arrays are never overwritten.
    """

    __slots__ = ("flags", "out")

    def __init__(self, out: FloatArray, flags: BoolArray) -> None:
        self.out = out
        self.flags = flags

    def __getitem__(self, name: str) -> FloatArray | BoolArray:
        arr: FloatArray | BoolArray = self.out
        if name in STEP_FLOATS:
            sl = STEP_FLOATS[name]
        else:
            sl, arr = STEP_FLAGS[name], self.flags
        return arr[:, sl.start] if sl.stop - sl.start == 1 else arr[:, sl]

    def keys(self) -> list[str]:
        """Names of every result."""
        return [*STEP_FLOATS, *STEP_FLAGS]

    def arrays(self) -> dict[str, FloatArray | BoolArray]:
        """Every result as its column (see ``__getitem__``)."""
        return {name: self[name] for name in self.keys()}

    def info(self, i: int) -> dict[str, Any]:
        """The ``info`` entries of robot i: Python floats and bools for scalars, (3,) arrays otherwise."""
        values = self.out[i].tolist()
        row, flags = self.out[i], self.flags[i]
        info: dict[str, Any] = {name: values[c] for name, c in INFO_FLOAT_SCALARS}
        for name, sl in INFO_FLOAT_VECTORS:
            info[name] = row[sl]
        for name, sl in INFO_FLAG_VECTORS:
            info[name] = flags[sl]
        return info


def _info_columns(columns: dict[str, slice], width: int) -> list[tuple[str, Any]]:
    return [
        (name, sl.start if width == 1 else sl)
        for name, sl in columns.items()
        if name not in NOT_INFO and (sl.stop - sl.start == 1) == (width == 1)
    ]


INFO_FLOAT_SCALARS = _info_columns(STEP_FLOATS, 1)
INFO_FLOAT_VECTORS = _info_columns(STEP_FLOATS, 3)
INFO_FLAG_VECTORS = _info_columns(STEP_FLAGS, 3)
assert not _info_columns(STEP_FLAGS, 1), "a scalar flag in info needs a line in StepResult.info"


def termination_reason(result: StepResult, i: int) -> str | None:
    """Why robot i's episode terminated at this step: ``"non_finite_state"``, ``"left_workspace"`` or None."""
    if result.flags[i, _NON_FINITE]:
        return "non_finite_state"
    if result.flags[i, _LEFT]:
        return "left_workspace"
    return None


# --- reference tables and paths of many robots in one array --------------------------------


class _Block:
    __slots__ = ("extra", "key", "rows", "start", "users")

    def __init__(self, key: object, start: int, rows: int) -> None:
        self.key = key
        self.start = start
        self.rows = rows
        self.users = 0
        self.extra: dict[str, Any] = {}


class SharedRows:
    """Arrays of many references packed one after another in ``data`` (rows of ``width`` floats),
    so that a compiled kernel reads every robot's array from one place; robots that use the same
    reference object share its rows. Rows no robot uses are reclaimed when they outnumber the
    used ones (``data`` is then rebuilt and every ``start`` may move: see :attr:`version`)."""

    def __init__(self, width: int) -> None:
        self.data = np.zeros((0, width))
        self._blocks: dict[int, _Block] = {}
        self._end = 0
        self._live = 0
        #: Increases whenever blocks move.
        self.version = 0

    def acquire(self, key: object, build: Callable[[], FloatArray]) -> _Block:
        """One more user of ``key``'s rows; they are built (``build()``, (rows, width)) if new."""
        block = self._blocks.get(id(key))
        if block is None:
            rows = np.asarray(build(), dtype=np.float64)
            if self._end - self._live > max(self._live, 4096):
                self._compact()
            if self._end + rows.shape[0] > self.data.shape[0]:
                grown = np.zeros((max(2 * self.data.shape[0], self._end + rows.shape[0]), self.data.shape[1]))
                grown[: self._end] = self.data[: self._end]
                self.data = grown
            block = _Block(key, self._end, rows.shape[0])
            self.data[self._end : self._end + rows.shape[0]] = rows
            self._end += rows.shape[0]
            self._live += rows.shape[0]
            self._blocks[id(key)] = block
        block.users += 1
        return block

    def release(self, key: object) -> None:
        """One user fewer of ``key``'s rows (forgotten when nobody uses them)."""
        block = self._blocks[id(key)]
        block.users -= 1
        if block.users == 0:
            del self._blocks[id(key)]
            self._live -= block.rows

    def start(self, key: object) -> int:
        """First row of ``key``'s array in ``data``."""
        return self._blocks[id(key)].start

    def _compact(self) -> None:
        data = np.zeros((max(2 * self._live, 1), self.data.shape[1]))
        end = 0
        for block in self._blocks.values():
            data[end : end + block.rows] = self.data[block.start : block.start + block.rows]
            block.start = end
            end += block.rows
        self.data, self._end = data, end
        self.version += 1

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_blocks"] = list(self._blocks.values())
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._blocks = {id(b.key): b for b in state["_blocks"]}  # ids change across pickling


# --- compiled kernels of one agent step ----------------------------------------------------


@njit_noalloc
def _maximum(a: float, b: float) -> float:
    """``np.maximum`` of two floats (NaN propagates)."""
    if a != a:
        return a
    if b != b:
        return b
    return a if a >= b else b


@njit_noalloc
def _command(actions: FloatArray, limit: float, commanded: FloatArray, flags: BoolArray) -> bool:
    """Saturate the actions at ±``limit`` (N·m) into ``commanded``, flagging which were; False
    (and nothing written) if an action is not finite."""
    for n in range(actions.shape[0]):
        for i in range(3):
            if not math.isfinite(actions[n, i]):
                return False
    for n in range(actions.shape[0]):
        for i in range(3):
            a = actions[n, i]
            c = min(max(a, -limit), limit)
            commanded[n, i] = c
            flags[n, _SATURATED + i] = c != a
    return True


@njit_noalloc_using(physics, references)
def _advance(
    lo: int,
    hi: int,
    thread: int,
    state: FloatArray,
    acting: FloatArray,
    force: FloatArray,
    packed: FloatArray,
    dt: float,
    substeps: int,
    periods: int,
    t_min: float,
    t_max: float,
    tensions: FloatArray,
    slack: BoolArray,
    out: FloatArray,
    flags: BoolArray,
    work: FloatArray,
    stages: FloatArray,
) -> None:
    """``periods`` control periods of ``dt`` (s) of robots ``lo`` to ``hi - 1`` under held motor
    torques ``acting`` (N·m) and external forces ``force`` (N) (:func:`physics.step_robot`); the
    worst tension violation (N outside [t_min, t_max]) and any slack are accumulated in ``out``/``flags``.
    ``work[thread]`` and ``stages[thread]`` are this thread's scratch."""
    w = work[thread]
    s = stages[thread]
    for n in range(lo, hi):
        torque = acting[n]
        f = force[n]
        prm = packed[n]
        for _ in range(periods):
            physics.step_robot(state, n, torque, f, prm, dt, substeps, tensions, slack, w, s)
            for i in range(3):
                t = tensions[n, i]
                v = _maximum(t_min - t, 0.0) + _maximum(t - t_max, 0.0)
                out[n, _VIOLATION + i] = _maximum(out[n, _VIOLATION + i], v)
                flags[n, _SLACK + i] |= slack[n, i]


@njit_noalloc_using(physics, references)
def _evaluate(
    lo: int,
    hi: int,
    thread: int,
    state: FloatArray,
    commanded: FloatArray,
    previous: FloatArray,
    acting: FloatArray,
    force: FloatArray,
    tensions: FloatArray,
    step_index: NDArray[np.int64],
    n_steps: NDArray[np.int64],
    tables: FloatArray,
    table_start: NDArray[np.int64],
    paths: FloatArray,
    path_start: NDArray[np.int64],
    path_vertices: NDArray[np.int64],
    path_hint: NDArray[np.int64],
    bounds: FloatArray,
    weights: FloatArray,
    agent_period: float,
    out: FloatArray,
    flags: BoolArray,
) -> None:
    """Advance the clock of robots ``lo`` to ``hi - 1`` and write their errors, reward terms and end flags.

    ``bounds`` is the workspace box (low, high) as a (2, 3) array (m), ``weights`` the reward
    weights (tracking, tension, torque change). Tables and paths are packed by
    :class:`SharedRows`; the contour error is :func:`references.polyline_distance`.
    """
    w_track, w_tension, w_torque = weights[0], weights[1], weights[2]
    for n in range(lo, hi):
        k = min(step_index[n] + 1, n_steps[n])
        step_index[n] = k
        row = table_start[n] + k
        finite = True
        for j in range(physics.N_STATE):
            if not math.isfinite(state[n, j]):
                finite = False
        inside = finite
        for a in range(3):
            p = state[n, a]
            if not (p >= bounds[0, a] and p <= bounds[1, a]):
                inside = False
        dx, dy, dz = state[n, 0] - tables[row, 0], state[n, 1] - tables[row, 1], state[n, 2] - tables[row, 2]
        tracking = math.sqrt(dx * dx + dy * dy + dz * dz)
        contour = math.nan
        if finite:
            contour, path_hint[n] = polyline_distance(
                state[n, 0], state[n, 1], state[n, 2], paths, path_start[n], path_vertices[n], path_hint[n]
            )
        violation = out[n, _VIOLATION] + out[n, _VIOLATION + 1] + out[n, _VIOLATION + 2]
        change = 0.0
        for i in range(3):
            d = commanded[n, i] - previous[n, i]
            change += d * d
        r_track = -w_track * tracking
        r_tension = -w_tension * violation
        r_torque = -w_torque * change
        out[n, _REWARD] = r_track + r_tension + r_torque if finite else -1e3
        out[n, _COST] = violation
        out[n, _TRACKING] = tracking
        out[n, _CONTOUR] = contour
        out[n, _TIME] = k * agent_period
        out[n, _R_TRACKING] = r_track
        out[n, _R_TENSION] = r_tension
        out[n, _R_TORQUE] = r_torque
        for a in range(3):
            out[n, _TENSIONS + a] = tensions[n, a]
            out[n, _REFERENCE + a] = tables[row, a]
            out[n, _POSITION + a] = state[n, a]
            out[n, _ANGLES + a] = state[n, 6 + a]
            out[n, _SPEEDS + a] = state[n, 9 + a]
            out[n, _APPLIED + a] = acting[n, a]
            out[n, _COMMANDED + a] = commanded[n, a]
            out[n, _FORCE + a] = force[n, a]
        flags[n, _TERMINATED] = not inside
        flags[n, _TRUNCATED] = inside and k >= n_steps[n]
        flags[n, _LEFT] = finite and not inside
        flags[n, _NON_FINITE] = not finite


@njit_noalloc_using(physics, references)
def _observe(
    lo: int,
    hi: int,
    thread: int,
    angles: FloatArray,
    speeds: FloatArray,
    nominal: FloatArray,
    step_index: NDArray[np.int64],
    tables: FloatArray,
    table_start: NDArray[np.int64],
    preview_steps: int,
    preview_stride: int,
    high: NDArray[np.float32],
    pos: FloatArray,
    vel: FloatArray,
    work: FloatArray,
    obs: NDArray[np.float32],
    clipped: NDArray[np.bool_],
) -> None:
    """The flat observations of robots ``lo`` to ``hi - 1`` (see ``observation_structure``): the
    pose from the encoder readings ``angles``/``speeds`` through the nominal robot's forward
    kinematics, the readings, the reference now and its preview. A value outside the Box (e.g.
    the forward kinematics of a slack cable's encoder) is clipped to it, NaN read as 0, and
    ``clipped[n]`` says so. ``work[thread]`` is this thread's scratch."""
    w = work[thread]
    for n in range(lo, hi):
        clipped[n] = False
        physics.encoder_pose(angles, speeds, nominal, n, pos, vel, w)
        row = table_start[n] + step_index[n]
        for a in range(3):
            obs[n, a] = pos[n, a]
            obs[n, 3 + a] = vel[n, a]
            obs[n, 6 + a] = angles[n, a]
            obs[n, 9 + a] = speeds[n, a]
        for c in range(9):
            obs[n, 12 + c] = tables[row, c]
        for j in range(preview_steps):
            ahead = row + preview_stride * (j + 1)
            for a in range(3):
                obs[n, 21 + 3 * j + a] = tables[ahead, a]
        for c in range(obs.shape[1]):
            v = obs[n, c]
            if v != v:
                obs[n, c] = 0.0
                clipped[n] = True
            elif v > high[c]:
                obs[n, c] = high[c]
                clipped[n] = True
            elif v < -high[c]:
                obs[n, c] = -high[c]
                clipped[n] = True


# One parallel form per kernel, not one generic form taking the kernel as an argument: numba
# does not cache a function that takes another compiled function (it would compile anew in
# every process, ~0.5 s per kernel; measured).
@njit_noalloc_using(physics, references, parallel=True)
def _advance_ranges(bounds: NDArray[np.int64], *args: Any) -> None:
    """:func:`_advance` on the robot ranges ``bounds[k]`` to ``bounds[k + 1] - 1``, in numba's threads."""
    for k in prange(bounds.shape[0] - 1):
        _advance(bounds[k], bounds[k + 1], k, *args)


@njit_noalloc_using(physics, references, parallel=True)
def _evaluate_ranges(bounds: NDArray[np.int64], *args: Any) -> None:
    """:func:`_evaluate` on the robot ranges ``bounds[k]`` to ``bounds[k + 1] - 1``, in numba's threads."""
    for k in prange(bounds.shape[0] - 1):
        _evaluate(bounds[k], bounds[k + 1], k, *args)


@njit_noalloc_using(physics, references, parallel=True)
def _observe_ranges(bounds: NDArray[np.int64], *args: Any) -> None:
    """:func:`_observe` on the robot ranges ``bounds[k]`` to ``bounds[k + 1] - 1``, in numba's threads."""
    for k in prange(bounds.shape[0] - 1):
        _observe(bounds[k], bounds[k + 1], k, *args)


#: Each kernel of one agent step and its multi-threaded form.
_IN_RANGES: dict[Callable[..., None], Callable[..., None]] = {
    _advance: _advance_ranges,
    _evaluate: _evaluate_ranges,
    _observe: _observe_ranges,
}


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
        cfg = self.config
        if self.sensors is None:
            angles = self.state[:, physics.S_ANGLE]
            speeds = self.state[:, physics.S_SPEED]
        else:  # quantized, noisy, estimated, delayed readings
            angles = self.sensors.angles
            speeds = self.sensors.speeds
        obs = np.empty((self.num_envs, self._obs_high.shape[0]), dtype=np.float32)
        self._for_robots(
            _observe,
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

    def _for_robots(self, kernel: Callable[..., None], *args: Any) -> None:
        """``kernel(lo, hi, thread, *args)`` on every robot range: one call for all robots when
        the step runs in one thread (``self.threads``; always in a child forked after OpenMP
        started, see :class:`~cspr_gym.envs.threads.ParallelState`), else the ranges in parallel
        (the kernel's form in ``_IN_RANGES``); timed for the thread choice when it measures."""
        if ParallelState.forbidden and self.threads.parallel:  # a forked child: one thread from now on
            self.threads = ThreadChoice(parallel=False, adaptive=False)
        t0 = time.perf_counter() if self.threads.adaptive else 0.0
        if self.threads.parallel:
            ParallelState.started = True
            _IN_RANGES[kernel](self._range_bounds, *args)
        else:
            kernel(0, self.num_envs, 0, *args)
        if self.threads.adaptive:
            self.threads.add(time.perf_counter() - t0)

    # --- one agent step ------------------------------------------------------------------
    def _shaped_actions(self, actions: object) -> FloatArray:
        """Actions as a float64 (N, 3) array; ValueError for a wrong shape."""
        arr = np.asarray(actions, dtype=np.float64)
        expected = (self.num_envs, 3)
        if arr.shape != expected:
            if not (self.num_envs == 1 and arr.shape == (3,)):
                shown = "(3,)" if self.num_envs == 1 else str(expected)
                raise ValueError(f"action must be motor torques of shape {shown} (N·m), got shape {arr.shape}")
            arr = arr.reshape(expected)
        return arr

    def validate_actions(self, actions: object) -> FloatArray:
        """Actions as a float64 (N, 3) array; ValueError for a wrong shape or non-finite value."""
        arr = self._shaped_actions(actions)
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"action must be finite motor torques (N·m), got {arr.tolist()}")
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
        commanded = np.empty((n, 3))
        arr = self._shaped_actions(actions)
        if not _command(arr, self._torque_limit, commanded, flags):
            raise ValueError(f"action must be finite motor torques (N·m), got {arr.tolist()}")
        previous = self.torque
        self.torque = commanded
        acting = commanded
        # Per-period work between physics steps (delays, disturbances, sensors) splits the agent step.
        hooks = self._torque_line is not None or self.disturbance is not None or self.sensors is not None
        for j in range(cfg.frame_skip if hooks else 1):
            if self._torque_line is not None:
                acting = self._torque_line.push(commanded)
            if self.disturbance is not None:
                self.force[:] = self.disturbance.at(self.step_index * cfg.frame_skip + j)
            self._for_robots(
                _advance,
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
            _evaluate,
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
