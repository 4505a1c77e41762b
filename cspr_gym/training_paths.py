"""The distribution of reference paths an RL agent trains on, and the wrapper that draws from it.

The leaderboard asks a controller for smooth paths, paths whose inverse-dynamics tensions leave
[T_min, T_max] (the bounds bind), fast and slow motions, steps and point-to-point moves, closed
curves started anywhere on them. :func:`sample_training_path` draws one path of five families,
each with its own ranges (:class:`TrainingPathConfig`):

* ``smooth``: a random cubic spline as :func:`cspr_gym.references.random_reference` draws them
  (feasible with a 2 N margin), but with motion times from 2 to 6 s;
* ``fast``: random splines with short motion times (1.5-4 s) and no feasibility check, so
  that the inverse-dynamics tensions often leave the bounds;
* ``curves``: horizontal circles and Gerono lemniscates of random centre, size, start phase and
  motion time (1.2-6 s), part of a turn to 1.5 turns;
* ``steps``: a position step (:class:`cspr_gym.references.Step`) between two random points of
  the core box, 0.1-1.1 m long, half of them vertical;
* ``moves``: 1-4 rest-to-rest point-to-point moves (:class:`MoveSequence`) of 0.3-2 s with
  dwells, half of them vertical up-and-down sequences;
* ``top``: 1-2 rest-to-rest rises from the core box to a height of -0.3 to -0.07 m near the
  centre line and back down (moves of 0.6-2.5 s, dwells of 0.2-1.2 s), where the static
  tensions approach T_max and the cables flatten (weight 0 unless asked for).

Nothing is drawn by name: no ``random-<seed>`` path of the leaderboard (or any other named
path) is ever a training path. The paths come from a generator the caller seeds;
:class:`TrainingPaths` seeds its own at the env's first seeded reset, so a run's paths repeat
exactly with its seed.
"""

from __future__ import annotations

import bisect
import functools
import math
from dataclasses import dataclass, fields, replace
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import ArrayLike, NDArray

from cspr_gym import physics
from cspr_gym.envs.vector_env import CSPRVectorEnv
from cspr_gym.params import RobotParams
from cspr_gym.references import (
    CircleCurve,
    FloatArray,
    GeronoCurve,
    Polyline,
    RandomPathConfig,
    Reference,
    SplineCurve,
    Step,
    TimedPath,
    box_inside,
    is_feasible,
    quintic_position,
    quintic_timing,
)
from cspr_gym.wrappers import wrapper_specs

#: The families of :func:`sample_training_path`, in the order of :class:`TrainingPathConfig`'s weights.
FAMILIES = ("smooth", "fast", "curves", "steps", "moves", "top")
#: Seeds of the agent's *selection* paths (``cspr train``'s evaluation callback): one path per
#: seed, ``validation_paths(VALIDATION_SEED + k)``. Training draws its paths from the training
#: envs' generators (seeded with the run's seed), never with these seeds.
VALIDATION_SEED = 1_000_000
#: Seeds of the paths that compare agents and controllers after training (``cspr agent-report
#: --test-paths``, docs/rl.md): ``validation_paths(TEST_SEED + k)``, never trained or selected on.
TEST_SEED = 2_000_000


class MoveSequence(Reference):
    """Rest-to-rest straight moves through ``waypoints`` (m), each with the 5th-degree timing law.

    Move k goes from waypoint k to k + 1 in ``move_times[k]`` s and is followed by a dwell of
    ``dwells[k]`` s; the sequence starts after ``rest_before`` s at the first waypoint. The path
    is the polyline of the waypoints (a move that comes back along a segment adds nothing to it).
    """

    def __init__(
        self,
        waypoints: ArrayLike,
        move_times: ArrayLike,
        dwells: ArrayLike,
        rest_before: float = 0.5,
        name: str = "moves",
        params: RobotParams | None = None,
    ) -> None:
        w = np.asarray(waypoints, dtype=float)
        if w.ndim != 2 or w.shape[1] != 3 or w.shape[0] < 2 or not np.all(np.isfinite(w)):
            raise ValueError(f"waypoints must be a finite (K >= 2, 3) array (m), got shape {w.shape}")
        times, rests = np.asarray(move_times, dtype=float), np.asarray(dwells, dtype=float)
        if times.shape != (w.shape[0] - 1,) or not np.all(np.isfinite(times)) or np.any(times <= 0.0):
            raise ValueError(f"move_times must be {w.shape[0] - 1} positive times (s), got {move_times!r}")
        if rests.shape != times.shape or not np.all(np.isfinite(rests)) or np.any(rests < 0.0):
            raise ValueError(f"dwells must be {times.size} non-negative times (s), got {dwells!r}")
        if not (math.isfinite(rest_before) and rest_before >= 0.0):
            raise ValueError(f"rest_before must be a non-negative time (s), got {rest_before!r}")
        self.name = name
        self.waypoints = w
        self.move_times = times
        #: Start time of each move (s).
        self.starts = rest_before + np.concatenate([[0.0], np.cumsum(times + rests)[:-1]])
        self.duration = float(rest_before + np.sum(times + rests))
        self.motion_start, self.motion_end = float(rest_before), float(self.starts[-1] + times[-1])
        self.initial_position = w[0].copy()
        self.path = Polyline(w)
        self.check_inside((params or RobotParams()).workspace)

    def sample(self, t: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Position, velocity, acceleration at time(s) t, each ``(..., 3)``."""
        tt = np.asarray(t, dtype=float)
        k = np.clip(np.searchsorted(self.starts, tt, side="right") - 1, 0, len(self.move_times) - 1)
        duration = self.move_times[k]
        s, ds, dds = quintic_timing((tt - self.starts[k]) / duration)
        delta = self.waypoints[k + 1] - self.waypoints[k]
        before = (tt < self.starts[0])[..., None]
        p = np.where(before, self.waypoints[0], self.waypoints[k] + s[..., None] * delta)
        v = np.where(before, 0.0, (ds / duration)[..., None] * delta)
        a = np.where(before, 0.0, (dds / duration**2)[..., None] * delta)
        return p, v, a

    def positions(self, t: ArrayLike) -> FloatArray:
        """Position at time(s) t, ``(..., 3)``: the first of :meth:`sample` alone (the same numbers)."""
        tt = np.asarray(t, dtype=float)
        k = np.clip(np.searchsorted(self.starts, tt, side="right") - 1, 0, len(self.move_times) - 1)
        s = quintic_position((tt - self.starts[k]) / self.move_times[k])
        delta = self.waypoints[k + 1] - self.waypoints[k]
        before = (tt < self.starts[0])[..., None]
        return np.where(before, self.waypoints[0], self.waypoints[k] + s[..., None] * delta)

    def _positions_inside(self, low: FloatArray, high: FloatArray) -> bool:
        # every position is on a segment between two waypoints: inside if their box is
        return box_inside(self.waypoints.min(axis=0), self.waypoints.max(axis=0), low, high)


@dataclass(frozen=True)
class TrainingPathConfig:
    """Weights of the families (any non-negative numbers, normalized) and the box of the paths (m)."""

    smooth: float = 0.3
    fast: float = 0.2
    curves: float = 0.2
    steps: float = 0.15
    moves: float = 0.15
    #: Off by default (the earlier agents' distribution draws the same paths with it at 0).
    top: float = 0.0
    #: The box every waypoint, step end and curve centre is drawn in (the random paths' box).
    x_range: tuple[float, float] = (-0.35, 0.35)
    y_range: tuple[float, float] = (-0.25, 0.45)
    z_range: tuple[float, float] = (-1.3, -0.4)
    max_attempts: int = 100
    #: 0 (the default): a new path drawn at every reset. K > 0: every reset takes one of a pool of
    #: K paths of this distribution drawn once, path after path, from ``default_rng(pool_seed)``
    #: (:func:`training_path_pool`), the one taken drawn from the robot's generator; the envs keep a
    #: pooled path's tables, so a reset on it builds nothing (docs/rl.md, the training distribution).
    pool: int = 0
    #: The seed of the pool's paths (with ``pool`` > 0).
    pool_seed: int = 0

    def __post_init__(self) -> None:
        weights = self.weights
        if not all(math.isfinite(w) and w >= 0.0 for w in weights) or sum(weights) <= 0.0:
            raise ValueError(
                f"family weights must be finite, >= 0 and not all 0, got {dict(zip(FAMILIES, weights, strict=True))}"
            )
        for name in ("x_range", "y_range", "z_range"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"{name} must be (low, high) with low < high (m), got {getattr(self, name)!r}")
        if self.max_attempts < 1:
            raise ValueError(f"max_attempts must be >= 1, got {self.max_attempts}")
        for name in ("pool", "pool_seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise ValueError(f"{name} must be an integer >= 0, got {value!r}")

    def family(self, rng: np.random.Generator) -> str:
        """A family drawn by the weights: ``FAMILIES[rng.choice(6, p=weights / sum(weights))]``, the
        same draw (one ``rng.random()`` placed in numpy's normalized cumulative weights, as
        ``Generator.choice`` places it) without ``choice``'s checks of ``p`` at every call."""
        return FAMILIES[bisect.bisect_right(_draw_tables(self)[0], rng.random())]

    @property
    def weights(self) -> tuple[float, ...]:
        """The families' weights, in the order of :data:`FAMILIES`."""
        return tuple(float(getattr(self, f)) for f in FAMILIES)

    def box(self) -> tuple[FloatArray, FloatArray]:
        """Low and high corner of the box (m)."""
        return (
            np.array([self.x_range[0], self.y_range[0], self.z_range[0]]),
            np.array([self.x_range[1], self.y_range[1], self.z_range[1]]),
        )


def _draw_tables(cfg: TrainingPathConfig) -> tuple[list[float], tuple[FloatArray, FloatArray]]:
    """What every draw of ``cfg`` reads, built once per config (:func:`_tables_of`; anew for a
    config of unhashable values, e.g. a box range given as a list)."""
    try:
        return _cached_tables(cfg)
    except TypeError:
        return _tables_of(cfg)


def _tables_of(cfg: TrainingPathConfig) -> tuple[list[float], tuple[FloatArray, FloatArray]]:
    """The cumulative weights as ``Generator.choice`` forms them (``p.cumsum()`` divided by its
    last entry) and the box's corners (read-only: shared by the draws)."""
    p = np.asarray(cfg.weights) / sum(cfg.weights)
    cdf = p.cumsum()
    cdf /= cdf[-1]
    low, high = cfg.box()
    low.flags.writeable = high.flags.writeable = False
    return cdf.tolist(), (low, high)


_cached_tables = functools.lru_cache(maxsize=32)(_tables_of)


def _spline(
    rng: np.random.Generator, cfg: TrainingPathConfig, prm: RobotParams, times: tuple[float, float]
) -> TimedPath:
    """A random spline path, its workspace not checked yet."""
    lo, hi = _draw_tables(cfg)[1]
    k = int(rng.integers(3, 6))
    waypoints = rng.uniform(lo, hi, size=(k, 3))
    if np.any(np.linalg.norm(np.diff(waypoints, axis=0), axis=1) < 0.05):
        raise ValueError("waypoints too close")
    curve = SplineCurve(waypoints)
    return TimedPath(curve, float(rng.uniform(*times)), 1.0, 1.0, name="training-spline", check_workspace=False)


def _smooth(rng: np.random.Generator, cfg: TrainingPathConfig, prm: RobotParams) -> Reference:
    ref = _spline(rng, cfg, prm, (2.0, 6.0))
    # the feasibility first: it rejects most draws, and costs less than the workspace check
    if not is_feasible(ref, prm, RandomPathConfig().tension_margin):
        raise ValueError("not feasible")
    ref.check_inside(prm.workspace)
    return ref


def _fast(rng: np.random.Generator, cfg: TrainingPathConfig, prm: RobotParams) -> Reference:
    ref = _spline(rng, cfg, prm, (1.5, 4.0))
    ref.check_inside(prm.workspace)
    return ref


def _curves(rng: np.random.Generator, cfg: TrainingPathConfig, prm: RobotParams) -> Reference:
    lo, hi = _draw_tables(cfg)[1]
    size = float(rng.uniform(0.1, 0.45))
    centre = (float(rng.uniform(-0.15, 0.15)), float(rng.uniform(-0.05, 0.25)), float(rng.uniform(lo[2], hi[2])))
    phase = float(rng.uniform(0.0, 2.0 * math.pi))
    curve: Any
    if rng.random() < 0.6:
        curve = CircleCurve(centre, size, phase, turns=float(rng.uniform(0.5, 1.5)))
    else:
        curve = GeronoCurve(centre, size, phase)
    motion = float(rng.uniform(1.2, 6.0))
    return TimedPath(curve, motion, float(rng.uniform(0.3, 1.0)), 1.0, prm.workspace, "training-curve")


def _two_points(rng: np.random.Generator, cfg: TrainingPathConfig, vertical: bool) -> tuple[FloatArray, FloatArray]:
    lo, hi = _draw_tables(cfg)[1]
    a = rng.uniform(lo, hi)
    if vertical:
        b = a.copy()
        b[2] = rng.uniform(lo[2], hi[2])
    else:
        b = rng.uniform(lo, hi)
    return a, b


def _steps(rng: np.random.Generator, cfg: TrainingPathConfig, prm: RobotParams) -> Reference:
    a, b = _two_points(rng, cfg, vertical=bool(rng.random() < 0.5))
    size = float(np.linalg.norm(b - a))
    if not 0.1 <= size <= 1.1:
        raise ValueError("step size out of range")
    return Step(a, b, float(rng.uniform(2.0, 3.0)), prm.workspace, "training-step")


def _moves(rng: np.random.Generator, cfg: TrainingPathConfig, prm: RobotParams) -> Reference:
    n = int(rng.integers(1, 5))
    lo, hi = _draw_tables(cfg)[1]
    if rng.random() < 0.5:  # vertical up-and-down sequence at one (x, y)
        xy = rng.uniform(lo[:2], hi[:2])
        points = [np.array([*xy, z]) for z in rng.uniform(lo[2], hi[2], size=n + 1)]
    else:
        points = list(rng.uniform(lo, hi, size=(n + 1, 3)))
    w = np.array(points)
    if np.any(np.linalg.norm(np.diff(w, axis=0), axis=1) < 0.05):
        raise ValueError("waypoints too close")
    times = rng.uniform(0.3, 2.0, size=n)
    dwells = rng.uniform(0.0, 1.0, size=n)
    dwells[-1] = max(dwells[-1], 0.5)  # the last move is followed by a rest long enough to settle
    return MoveSequence(w, times, dwells, float(rng.uniform(0.2, 0.8)), "training-moves", prm)


#: Heights (m) and horizontal box (m) of the ``top`` family's highest waypoint: above the core box,
#: where the static tensions approach and exceed T_max and the cables flatten.
TOP_Z_RANGE = (-0.3, -0.07)
TOP_XY_BOX = ((-0.12, -0.1), (0.12, 0.2))


def _top(rng: np.random.Generator, cfg: TrainingPathConfig, prm: RobotParams) -> Reference:
    lo, hi = _draw_tables(cfg)[1]
    cycles = int(rng.integers(1, 3))
    xy = rng.uniform(TOP_XY_BOX[0], TOP_XY_BOX[1])
    points = [np.array([*xy, rng.uniform(-0.9, lo[2] + 0.9 * (hi[2] - lo[2]))])]
    for _ in range(cycles):
        up = np.array([*(xy + rng.uniform(-0.05, 0.05, size=2)), rng.uniform(*TOP_Z_RANGE)])
        down = np.array([*xy, rng.uniform(-0.9, hi[2])])
        points += [up, down]
    w = np.array(points)
    if np.any(np.linalg.norm(np.diff(w, axis=0), axis=1) < 0.1):
        raise ValueError("waypoints too close")
    n = len(points) - 1
    times = rng.uniform(0.6, 2.5, size=n)
    dwells = rng.uniform(0.2, 1.2, size=n)
    dwells[-1] = max(dwells[-1], 0.5)
    return MoveSequence(w, times, dwells, float(rng.uniform(0.2, 0.8)), "training-top", prm)


_DRAW = {"smooth": _smooth, "fast": _fast, "curves": _curves, "steps": _steps, "moves": _moves, "top": _top}


def sample_training_path(
    rng: np.random.Generator, params: RobotParams | None = None, config: TrainingPathConfig | None = None
) -> tuple[str, Reference]:
    """One training path: ``(family, reference)``, the family drawn by the config's weights, the
    path redrawn until it lies inside the workspace (and, for ``smooth``, is feasible)."""
    prm = params or RobotParams()
    cfg = config or TrainingPathConfig()
    if cfg.pool:
        pool = training_path_pool(cfg, prm)
        return pool[int(rng.integers(len(pool)))]
    family = cfg.family(rng)
    for _ in range(cfg.max_attempts):
        try:
            return family, _DRAW[family](rng, cfg, prm)
        except ValueError:
            continue
    raise ValueError(f"no {family} training path inside the workspace in {cfg.max_attempts} attempts")


def training_path_pool(
    config: TrainingPathConfig, params: RobotParams | None = None
) -> tuple[tuple[str, Reference], ...]:
    """The pool of ``config.pool`` training paths: ``(family, reference)`` pairs drawn one after
    another by :func:`sample_training_path` from ``default_rng(config.pool_seed)`` (with the
    config's weights and box), built once per config and robot in a process and shared by every
    env of it. Its references keep their rows in the envs (``Reference.keep_rows``)."""
    if config.pool < 1:
        raise ValueError(f"a pool needs config.pool >= 1, got {config.pool}")
    prm = params or RobotParams()
    seen = _POOL_OF.get((id(config), id(prm)))
    if seen is not None and seen[0] is config and seen[1] is prm:  # the objects of the last call
        return seen[2]
    key = (repr(config), physics.pack_params(prm).tobytes())  # a config of lists (from YAML) has no hash
    pool = _POOLS.get(key)
    if pool is None:
        fresh = replace(config, pool=0)
        rng = np.random.default_rng(config.pool_seed)
        pool = tuple(sample_training_path(rng, prm, fresh) for _ in range(config.pool))
        for _, ref in pool:
            ref.keep_rows = True
        if len(_POOLS) >= _POOLS_KEPT:
            _POOLS.pop(next(iter(_POOLS)))
        _POOLS[key] = pool
    if len(_POOL_OF) >= 64:
        _POOL_OF.clear()
    _POOL_OF[(id(config), id(prm))] = (config, prm, pool)
    return pool


#: The pools built in this process (:func:`training_path_pool`), the oldest dropped beyond
#: :data:`_POOLS_KEPT`.
_POOLS: dict[tuple[str, bytes], tuple[tuple[str, Reference], ...]] = {}
_POOLS_KEPT = 4
#: The pool of a (config, robot) pair of objects by their ids, the objects kept with it (their ids
#: stay theirs): what a reset finds without hashing the config and packing the robot.
_POOL_OF: dict[tuple[int, int], tuple[TrainingPathConfig, RobotParams, tuple[tuple[str, Reference], ...]]] = {}


def validation_paths(
    first_seed: int, count: int, params: RobotParams | None = None, config: TrainingPathConfig | None = None
) -> list[Reference]:
    """``count`` paths of the training distribution, path k drawn from ``default_rng(first_seed + k)``
    and named ``validation-<seed>-<family>``: a fixed selection set of the same kind as training."""
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    fresh = None if config is None else replace(config, pool=0)  # drawn anew, never from a pool
    out = []
    for k in range(count):
        family, ref = sample_training_path(np.random.default_rng(first_seed + k), params, fresh)
        ref.name = f"validation-{first_seed + k}-{family}"
        out.append(ref)
    return out


#: Wrappers that choose the training episodes' paths: an evaluation (or a deployment) leaves them out.
PATH_WRAPPERS = ("cspr_gym.training_paths.TrainingPaths",)


def evaluation_wrappers(spec: object) -> list[dict[str, dict[str, Any]]]:
    """rl-zoo's ``env_wrapper`` specification without the wrappers that draw training paths."""
    return [{name: kwargs} for name, kwargs in wrapper_specs(spec) if name not in PATH_WRAPPERS]


def _path_config(weights: dict[str, float]) -> TrainingPathConfig:
    """The :class:`TrainingPathConfig` of a wrapper's arguments; ValueError for an unknown one."""
    known = {f.name for f in fields(TrainingPathConfig)}
    unknown = sorted(set(weights) - known)
    if unknown:
        raise ValueError(f"unknown TrainingPaths arguments {unknown}; expected some of {sorted(known)}")
    return TrainingPathConfig(**weights)  # type: ignore[arg-type]


class TrainingPaths(gym.Wrapper[Any, Any, Any, Any]):
    """A new path of the training distribution at every reset (``options["reference"]``).

    Arguments: the family weights of :class:`TrainingPathConfig` (``smooth``, ``fast``,
    ``curves``, ``steps``, ``moves``, ``top``), and ``pool``/``pool_seed`` to take the paths
    from a seeded pool drawn once (:func:`training_path_pool`). The wrapper's generator is seeded at the first reset
    that gets a seed (SB3 seeds env i of a run with ``seed + i``), so the paths repeat with the
    run's seed; ``info["training_family"]`` names the family of the episode's path. A reset
    given its own ``options["reference"]`` keeps it. Place it directly around the env (or its
    Monitor): it changes no observation, action or reward. :class:`VectorTrainingPaths` is the
    same for every robot of a vector env.
    """

    def __init__(self, env: gym.Env[Any, Any], **weights: float) -> None:
        super().__init__(env)
        self.config = _path_config(weights)
        self._rng: np.random.Generator | None = None
        self.family: str | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Reset the env on a new training path."""
        if seed is not None or self._rng is None:
            self._rng = np.random.default_rng(seed)
        opts = dict(options or {})
        if "reference" not in opts:
            nominal = getattr(self.env.unwrapped, "nominal_params", None)
            self.family, opts["reference"] = sample_training_path(self._rng, nominal, self.config)
        else:
            self.family = None
        obs, info = self.env.reset(seed=seed, options=opts)
        info["training_family"] = self.family
        return obs, info


class VectorTrainingPaths(gym.vector.VectorWrapper):
    """:class:`TrainingPaths` for every robot of a Gymnasium vector env whose ``reset`` takes
    ``options={"reference": ..., "reset_mask": ...}`` (:class:`cspr_gym.envs.CSPRVectorEnv`).

    Robot i has its own generator, seeded at the first reset that gives it a seed (``reset(seed=s)``
    gives robot i ``s + i``, as the vector env seeds it), so robot i draws the paths that a
    :class:`TrainingPaths` around a single env reset with that seed draws, autoresets included.
    ``infos["training_family"]`` (with its mask) names the families of the robots that reset.
    The robots that reset are reset in one call of a :class:`~cspr_gym.envs.CSPRVectorEnv`, each
    on its own path (``options={"reference": [...]}``); around another vector env, one after another.
    Arguments: those of :class:`TrainingPaths`.
    """

    def __init__(self, env: gym.vector.VectorEnv[Any, Any, Any], **weights: float) -> None:
        super().__init__(env)
        self.config = _path_config(weights)
        self._rngs: list[np.random.Generator | None] = [None] * self.num_envs
        self.families: list[str | None] = [None] * self.num_envs

    def _seeds(self, seed: int | list[int | None] | None) -> list[int | None]:
        n = self.num_envs
        if seed is None:
            return [None] * n
        if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            return [int(seed) + i for i in range(n)]
        if isinstance(seed, (list, tuple)) and len(seed) == n:
            return list(seed)
        raise ValueError(f"seed must be None, an int or a list of {n} seeds, got {seed!r}")

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset every robot, or those of ``options["reset_mask"]``, each on a new training path
        (or all on ``options["reference"]`` if given)."""
        opts = dict(options or {})
        if "reference" in opts:
            self.families = [None if m else f for m, f in zip(self._mask(opts), self.families, strict=True)]
            return self.env.reset(seed=seed, options=opts)  # type: ignore[arg-type]
        seeds = self._seeds(seed)
        nominal = getattr(self.env.unwrapped, "nominal_params", None)
        obs: Any = None
        infos: dict[str, Any] = {}
        robots = np.flatnonzero(self._mask(opts)).tolist()
        if type(self.env) is CSPRVectorEnv:  # every robot on its own path in one reset
            references: list[Reference | None] = [None] * self.num_envs
            for i in robots:
                references[i] = self._draw(i, seeds[i], nominal)
            mask = self._mask(opts)
            obs, infos = self.env.reset(seed=seeds, options={"reference": references, "reset_mask": mask})  # type: ignore[arg-type]
            return obs, self._with_families(infos, mask)
        for i in robots:
            reference = self._draw(i, seeds[i], nominal)
            one = np.zeros(self.num_envs, dtype=bool)
            one[i] = True
            only = [s if k == i else None for k, s in enumerate(seeds)]
            # a seed per robot, as the vector env takes them
            obs, robot_infos = self.env.reset(seed=only, options={"reference": reference, "reset_mask": one})  # type: ignore[arg-type]
            _merge_row(infos, robot_infos, i)
        return obs, self._with_families(infos, self._mask(opts))

    def _draw(self, i: int, seed: int | None, nominal: Any) -> Reference:
        """Robot i's next training path (its generator seeded with ``seed`` if given or new)."""
        rng = self._rngs[i]
        if seed is not None or rng is None:
            rng = self._rngs[i] = np.random.default_rng(seed)
        self.families[i], reference = sample_training_path(rng, nominal, self.config)
        return reference

    def _with_families(self, infos: dict[str, Any], mask: NDArray[np.bool_]) -> dict[str, Any]:
        families = np.full(self.num_envs, None, dtype=object)
        families[:] = self.families
        infos["training_family"] = families
        infos["_training_family"] = mask.copy()
        return infos

    def _mask(self, options: dict[str, Any]) -> NDArray[np.bool_]:
        mask = options.get("reset_mask")
        return np.ones(self.num_envs, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)


def _merge_row(infos: dict[str, Any], row_infos: dict[str, Any], i: int) -> None:
    """Copy robot i's entries of a vector info dict (``_key`` masks) into ``infos``."""
    for key, value in row_infos.items():
        if key.startswith("_"):
            continue
        if not row_infos[f"_{key}"][i]:
            continue
        if key not in infos:
            infos[key] = np.array(value, copy=True)
            infos[f"_{key}"] = np.zeros(len(value), dtype=bool)
        infos[key][i] = value[i]
        infos[f"_{key}"][i] = True
