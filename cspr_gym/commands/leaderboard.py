"""``cspr leaderboard``: every controller on every path family and scenario, over fixed seeds.

Which controller tracks this robot best, within its tension bounds, on paths it was not tuned on?

    cspr leaderboard                     # full: every path family, nominal and realistic, seeds 0 1 2
    cspr leaderboard --quick             # one path per family, seed 0
    cspr leaderboard --controller mypkg.mymodule:MyController   # add your own controller
    cspr leaderboard --reference mypaths:helix --reference my_path.csv   # add your own paths

The paths come in families (:data:`cspr_gym.references.FAMILIES`: ``paper``, ``held-out``,
``bounds``, ``shapes``, ``speed``) plus the user's own (family ``user``). Writes
``DIR/leaderboard.md``, ``.csv``, ``.json`` (one row per controller × path × scenario, every
metric of ``cspr evaluate`` as mean and standard deviation over the seeds that ran to the end;
the paths' tension needs and the run's provenance) and PNG plots. Episodes run in parallel with
joblib; ``--backend`` picks joblib's backend, so the same code runs on a Ray or Dask cluster. A
controller that raises (anything, ``SystemExit`` included) is a failed row; the run goes on.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import functools
import json
import math
import os
import pickle
import platform
import re
import shutil
import signal
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import joblib
import numpy as np

from cspr_gym.baselines.registry import CONTROLLERS, evaluate
from cspr_gym.commands._output import output_folder, seed_argument
from cspr_gym.commands.provenance import git_commit, package_versions
from cspr_gym.metrics import METRIC_KEYS
from cspr_gym.references import FAMILIES, USER_FAMILY, Reference, family_of, make_reference, tension_needs
from cspr_gym.scenarios import SCENARIOS, scenario_env_kwargs

#: The controllers of the table, in display order; every other registered controller but the ones
#: of :data:`NOT_DEFAULT` joins them at the end.
_BASE_CONTROLLERS = ("mpc", "mpc-preview", "pid", "pid-antiwindup", "rl", "feedforward")
#: Registered controllers left out of the default table: variants of a default one.
NOT_DEFAULT = ("mpc-np80",)
DEFAULT_CONTROLLERS = _BASE_CONTROLLERS + tuple(
    n for n in CONTROLLERS if n not in _BASE_CONTROLLERS and n not in NOT_DEFAULT
)
#: Conditions every path runs in.
DEFAULT_SCENARIOS = ("nominal", "realistic")
#: Seeds of the episodes (env resets: disturbances, sensor noise, randomized robots).
DEFAULT_SEEDS = (0, 1, 2)
#: Metrics whose value depends on the machine and its load, not on the seeds.
TIMING_KEYS = ("compute_time_mean_us", "compute_time_p99_us")
#: The real-time budget of one control step: the paper's T_s = 2 ms (µs).
BUDGET_US = 2000.0
#: Ratios to the best controller on a path are taken to at least this contour RMS (m): below it
#: the differences are under a few encoder counts of the realistic robot (3.5 µm of cable each).
SCORE_FLOOR_M = 1e-5
_RANDOM_NAME = re.compile(r"random-\d+")


@dataclass(frozen=True)
class LeaderboardConfig:
    """What the leaderboard runs (validated).

    ``references`` are paths added to the families': names of built-in paths, user specs
    (``package.module:factory``, a ``.csv``/``.npz``/``.yaml`` file; see
    :mod:`cspr_gym.user_paths`) or :class:`~cspr_gym.references.Reference` objects. A path in
    none of the families belongs to the family ``user``.
    """

    controllers: tuple[str, ...] = DEFAULT_CONTROLLERS
    families: tuple[str, ...] = tuple(FAMILIES)
    references: tuple[str | Reference, ...] = ()
    scenarios: tuple[str, ...] = DEFAULT_SCENARIOS
    seeds: tuple[int, ...] = DEFAULT_SEEDS
    #: Only the families' ``quick`` paths.
    quick: bool = False
    #: Parallel jobs for joblib (-1: all usable cores); never more than tasks or usable cores.
    jobs: int = -1
    #: joblib backend ("loky", "threading", "sequential", or a registered one such as "ray", "dask").
    backend: str = "loky"
    #: Wall-clock limit of one episode (s): one that runs longer is a failed row. None: no limit.
    episode_timeout: float | None = None

    def __post_init__(self) -> None:
        if not self.controllers:
            raise ValueError("controllers must name at least one controller")
        for name in self.scenarios:
            if name not in SCENARIOS:
                raise ValueError(f"unknown scenario {name!r}; expected one of {sorted(SCENARIOS)}")
        for name in self.families:
            if name not in FAMILIES:
                raise ValueError(f"unknown path family {name!r}; expected some of {list(FAMILIES)}")
        if not self.families and not self.references:
            raise ValueError("need at least one path: a family or a reference")
        if not self.scenarios:
            raise ValueError("scenarios must name at least one scenario")
        if not self.seeds:
            raise ValueError("seeds must hold at least one seed")
        if any(not isinstance(s, int) or s < 0 for s in self.seeds):
            raise ValueError(f"seeds must be non-negative integers, got {list(self.seeds)}")
        if self.episode_timeout is not None and not (
            isinstance(self.episode_timeout, (int, float)) and 0.0 < self.episode_timeout < math.inf
        ):
            raise ValueError(f"episode_timeout must be a positive number of seconds, got {self.episode_timeout!r}")
        if self.jobs == 0 or self.jobs < -1:
            raise ValueError(f"jobs must be a positive number of workers or -1 for all cores, got {self.jobs}")

    @classmethod
    def quick_config(cls, **changes: Any) -> LeaderboardConfig:
        """One path of every family, one seed."""
        return cls(**{"quick": True, "seeds": (0,), **changes})

    def describe(self) -> dict[str, Any]:
        """The configuration as JSON-safe values (a Reference object by its name and class)."""
        refs = [r if isinstance(r, str) else f"{type(r).__name__}(name={r.name!r})" for r in self.references]
        return {
            "controllers": list(self.controllers),
            "families": list(self.families),
            "references": refs,
            "scenarios": list(self.scenarios),
            "seeds": list(self.seeds),
            "quick": self.quick,
            "jobs": self.jobs,
            "backend": self.backend,
            "episode_timeout": self.episode_timeout,
        }


# --- the paths: built once in the caller, rebuilt or unpickled in the workers -------------------


@dataclass(frozen=True)
class PathTask:
    """How a worker gets a path: ``spec`` it rebuilds (a family path, ``random-<seed>``, a user's
    ``module:factory`` or absolute file name) or ``payload``, the pickled Reference (cloudpickle,
    unpickled after the caller's folder is importable)."""

    name: str
    family: str
    spec: str | None = None
    payload: bytes | None = field(default=None, repr=False)

    def build(self) -> Reference:
        """The path (cached per process: a worker builds each path once)."""
        return _build_path(self.spec, self.payload)


@functools.lru_cache(maxsize=64)
def _build_path(spec: str | None, payload: bytes | None) -> Reference:
    from cspr_gym.user_paths import resolve_path

    if payload is not None:
        ref = pickle.loads(payload)
        assert isinstance(ref, Reference)
        return ref
    assert spec is not None
    return resolve_path(spec)


@dataclass(frozen=True)
class PlannedPath:
    """A path of the run: its task, the reference (in the caller), where it came from, its needs."""

    task: PathTask
    reference: Reference
    source: str


def plan_paths(config: LeaderboardConfig) -> list[PlannedPath]:
    """Every path of the run, built and checked in the caller (a bad one fails here, naming it)."""
    import cloudpickle

    from cspr_gym.user_paths import is_user_spec, load_path

    planned: list[PlannedPath] = []
    for fam_name in config.families:
        fam = FAMILIES[fam_name]
        names = fam.quick if config.quick else tuple(fam.paths)
        for name, ref in zip(names, fam.build(None, names), strict=True):
            planned.append(PlannedPath(PathTask(name, fam_name, spec=name), ref, f"family {fam_name}"))
    for item in config.references:
        if isinstance(item, str) and is_user_spec(item):
            spec = item if ":" in item and not Path(item).suffix else str(Path(item).resolve())
            ref = load_path(item)
            planned.append(PlannedPath(PathTask(ref.name, USER_FAMILY, spec=spec), ref, item))
            continue
        ref = make_reference(item) if isinstance(item, str) else item
        if isinstance(item, str) and (family_of(item) != USER_FAMILY or _RANDOM_NAME.fullmatch(item)):
            planned.append(PlannedPath(PathTask(item, family_of(item), spec=item), ref, item))
            continue
        from cspr_gym.references import check_reference

        check_reference(ref, None, item if isinstance(item, str) else None)
        try:
            payload = cloudpickle.dumps(ref)
        except Exception as exc:
            raise ValueError(
                f"path {ref.name!r} cannot be sent to the workers ({type(exc).__name__}: {exc}); "
                "give it as 'package.module:factory' instead"
            ) from exc
        source = item if isinstance(item, str) else f"{type(ref).__module__}.{type(ref).__qualname__} object"
        planned.append(PlannedPath(PathTask(ref.name, USER_FAMILY, payload=payload), ref, source))
    seen: dict[str, str] = {}
    for p in planned:
        if p.task.name in seen:
            raise ValueError(f"two paths are called {p.task.name!r} ({seen[p.task.name]} and {p.source}); rename one")
        seen[p.task.name] = p.source
    return planned


def path_needs(planned: list[PlannedPath], scenarios: Iterable[str]) -> list[dict[str, Any]]:
    """For each path: family, source, duration, and the tensions it needs (:func:`tension_needs`) on
    the nominal robot and on each scenario's true robot where it differs from the nominal one."""
    out = []
    for p in planned:
        ref = p.reference
        entry: dict[str, Any] = {
            "name": p.task.name,
            "family": p.task.family,
            "source": p.source,
            "class": type(ref).__name__,
            "duration_s": ref.duration,
            "motion_time_s": ref.motion_end - ref.motion_start,
            "step": ref.step_from is not None,
            "needs": {"nominal robot": _needs_dict(ref, None)},
        }
        for s in scenarios:
            true = SCENARIOS[s].params
            if true != SCENARIOS[s].nominal_params:
                entry["needs"][f"{s} robot"] = _needs_dict(ref, true)
        out.append(entry)
    return out


def _needs_dict(ref: Reference, params: Any) -> dict[str, float]:
    n = tension_needs(ref, params)
    return {
        "tension_min_n": n.tension_min_n,
        "tension_max_n": n.tension_max_n,
        "time_below_min_s": n.time_below_min_s,
        "time_above_max_s": n.time_above_max_s,
    }


# --- the episodes -----------------------------------------------------------------------------


@dataclass
class EpisodeResult:
    """One episode's metrics, or the error that stopped it."""

    controller: str
    reference: str
    family: str
    scenario: str
    seed: int
    metrics: dict[str, float | int | None] = field(default_factory=dict)
    error: str | None = None
    termination_reason: str | None = None
    #: CPU time of the worker process during the episode (s): about what it takes on an idle core.
    cpu_s: float = 0.0


def run_one(
    controller: str,
    path: PathTask | str,
    scenario: str,
    seed: int,
    import_path: str = "",
    main_pid: int = 0,
    timeout: float | None = None,
) -> EpisodeResult:
    """One episode of ``controller`` on ``path`` (a :class:`PathTask`, or a path's name); anything
    the controller (or its construction) raises becomes ``error``.

    ``import_path``: a folder to import a user's ``package.module:ClassName`` (and paths) from
    (the caller's current folder: a worker process may have started elsewhere). A
    ``KeyboardInterrupt`` is a failed row in a worker, but stops the run in the caller's process
    (``main_pid``: its process id), where it is the user's Ctrl-C.
    """
    if import_path and import_path not in sys.path:
        sys.path.append(import_path)
    if isinstance(path, str):  # a path's name (or a user's spec), rebuilt here
        path = PathTask(path, family_of(path), spec=path)
    result = EpisodeResult(controller, path.name, path.family, scenario, seed)
    cpu0 = time.process_time()
    try:
        episode, metrics = evaluate(
            controller, path.build(), seed=seed, timeout=timeout, **scenario_env_kwargs(scenario)
        )
        result.metrics = metrics
        result.termination_reason = episode.termination_reason
    except BaseException as exc:  # a faulty controller is one failed row, whatever it raises
        if isinstance(exc, KeyboardInterrupt) and os.getpid() == main_pid:
            raise
        frames = traceback.extract_tb(exc.__traceback__)
        where = f" ({Path(frames[-1].filename).name}:{frames[-1].lineno})" if frames else ""
        result.error = f"{type(exc).__name__}: {exc}{where}"
    result.cpu_s = time.process_time() - cpu0
    return result


def _check_controllers(names: tuple[str, ...]) -> None:
    """Unknown controller names are an error before anything runs."""
    from cspr_gym.baselines.registry import check_controller

    for name in names:
        check_controller(name)  # also imports a user's class: a bad module or class name fails here


def usable_cpus() -> int:
    """CPUs this process may run on (its affinity where the OS tells it)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def worker_count(jobs: int, tasks: int, backend: str) -> int:
    """Workers to start: ``jobs`` (-1: all usable CPUs), never more than the tasks, and for a
    backend on this machine (loky, threading, multiprocessing) never more than its usable CPUs:
    the episodes are CPU-bound, more workers only cost memory. A cluster backend gets ``jobs``
    (-1: all its workers)."""
    if backend not in ("loky", "threading", "multiprocessing", "sequential"):
        return -1 if jobs == -1 else max(1, min(jobs, tasks))  # -1: every worker of the cluster
    cpus = usable_cpus()
    return max(1, min(cpus if jobs == -1 else jobs, cpus, tasks))


@dataclass
class Run:
    """What a leaderboard run produced: the results that finished, and whether it was cut short."""

    results: list[EpisodeResult]
    paths: list[PlannedPath]
    tasks: int
    interrupted: bool = False


def run_leaderboard(config: LeaderboardConfig, progress: bool = False) -> Run:
    """Every controller × path × scenario × seed, in parallel; results in a fixed order.

    On Ctrl-C (KeyboardInterrupt) the workers are stopped and the finished results are returned
    with ``interrupted`` set. ``progress``: show a progress bar (tqdm) on stderr.
    """
    _check_controllers(config.controllers)
    paths = plan_paths(config)
    if config.backend in CLUSTER_BACKENDS:
        register_cluster_backend(config.backend)
    # A scenario the seed cannot change (no noise, disturbance or randomization: `nominal`) runs
    # once per path, with the first seed: the other seeds would repeat it exactly.
    seeds = {s: config.seeds if SCENARIOS[s].stochastic else config.seeds[:1] for s in config.scenarios}
    tasks = [
        (c, p.task, s, seed) for c in config.controllers for s in config.scenarios for p in paths for seed in seeds[s]
    ]
    order = {(c, t.name, s, seed): k for k, (c, t, s, seed) in enumerate(tasks)}
    results: list[EpisodeResult] = []
    interrupted = False
    bar = _progress_bar(len(tasks), progress)

    def record(res: EpisodeResult) -> None:
        results.append(res)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(failed=sum(r.error is not None for r in results), refresh=False)

    try:
        _run_tasks(tasks, config, record)
    except KeyboardInterrupt:
        interrupted = True
        _stop_local_workers(config.backend)
    finally:
        if bar is not None:
            bar.close()
    results.sort(key=lambda r: order[(r.controller, r.reference, r.scenario, r.seed)])
    return Run(results, paths, len(tasks), interrupted)


Task = tuple[str, PathTask, str, int]
#: Rounds of the unfinished episodes after a worker died, before they run one by one.
RETRY_ROUNDS = 2


def _run_tasks(tasks: list[Task], config: LeaderboardConfig, record: Callable[[EpisodeResult], None]) -> None:
    """Run the episodes, ``record`` each result as it arrives.

    ``run_one`` turns anything a controller raises into a result, so an exception here is the
    backend's: a worker process that died (a crash, the OS's out-of-memory killer) or could not
    be reached. Then the unfinished episodes run again, up to :data:`RETRY_ROUNDS` times, and after
    that one by one, so that an episode that kills its worker every time is a failed row and the
    others finish.
    """
    pending = {_key(t): t for t in tasks}

    def run(batch: list[Task], n_jobs: int) -> None:
        for res in _parallel(batch, config, n_jobs):
            pending.pop((res.controller, res.reference, res.scenario, res.seed), None)
            record(res)

    for _ in range(RETRY_ROUNDS + 1):
        n_jobs = worker_count(config.jobs, len(pending), config.backend)
        if config.backend == "loky" and n_jobs == 1 and config.jobs != 1:
            n_jobs = 2  # joblib runs a single job in this process, where a crash would end the run
        try:
            run(list(pending.values()), n_jobs)
            return
        except Exception:  # a worker died: run what is left again
            continue
    for task in list(pending.values()):
        try:
            run([task], 2)  # (as above)
        except Exception as exc:
            pending.pop(_key(task))
            c, path, scenario, seed = task
            reason = f"the worker process running this episode died ({type(exc).__name__}: {exc})"
            record(EpisodeResult(c, path.name, path.family, scenario, seed, error=reason))


def _key(task: Task) -> tuple[str, str, str, int]:
    return task[0], task[1].name, task[2], task[3]


def _parallel(batch: list[Task], config: LeaderboardConfig, n_jobs: int) -> Iterable[EpisodeResult]:
    """The results of ``batch`` from joblib, as they finish where the backend can, else at the end."""
    here, pid = os.getcwd(), os.getpid()
    with joblib.parallel_config(backend=config.backend, n_jobs=n_jobs):
        try:
            parallel = joblib.Parallel(return_as="generator_unordered")
        except ValueError:  # a backend without generators (e.g. Ray's multiprocessing pool)
            parallel = joblib.Parallel(return_as="list")
        yield from parallel(
            joblib.delayed(run_one)(*t, import_path=here, main_pid=pid, timeout=config.episode_timeout) for t in batch
        )


def _stop_local_workers(backend: str) -> None:
    """Kill loky's worker processes now (else they idle on after an interrupted run)."""
    if backend == "loky":
        from joblib.externals.loky import get_reusable_executor

        get_reusable_executor().shutdown(wait=True, kill_workers=True)


def _progress_bar(total: int, enabled: bool) -> Any:
    """A tqdm bar of episodes on stderr, or None (disabled, stderr not a terminal, or no tqdm)."""
    if not enabled or not sys.stderr.isatty():
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, unit="episode", desc="leaderboard", file=sys.stderr)


def aggregate(results: list[EpisodeResult]) -> list[dict[str, Any]]:
    """One row per controller × path × scenario: mean and spread (std) of every metric over the
    episodes that ran to the end (None where none did), and how many failed or ended early."""
    groups: dict[tuple[str, str, str], list[EpisodeResult]] = {}
    for res in results:
        groups.setdefault((res.controller, res.reference, res.scenario), []).append(res)
    rows = []
    for (controller, reference, scenario), runs in groups.items():
        failed = [r for r in runs if r.error is not None]
        early = [r for r in runs if r.error is None and r.metrics.get("terminated")]
        done = [r for r in runs if r.error is None and not r.metrics.get("terminated")]
        row: dict[str, Any] = {
            "controller": controller,
            "reference": reference,
            "family": runs[0].family,
            "scenario": scenario,
            "seeds": [r.seed for r in runs],
            "episodes": len(runs),
            "failed": len(failed),
            "ended_early": len(early),
            "finished": len(done),
            "error": failed[0].error if failed else None,
            "termination_reason": early[0].termination_reason if early else None,
        }
        for key in METRIC_KEYS:
            values = [r.metrics[key] for r in done if r.metrics.get(key) is not None]
            arr = np.asarray(values, dtype=float)
            row[f"{key}_mean"] = float(arr.mean()) if arr.size else None
            row[f"{key}_std"] = float(arr.std()) if arr.size else None
        lower, upper = row["commanded_time_at_lower_bound_s_mean"], row["commanded_time_at_upper_bound_s_mean"]
        row["commanded_time_at_bounds_s_mean"] = None if lower is None or upper is None else lower + upper
        rows.append(row)
    return rows


# --- ranking (computed apart from any rendering) ---------------------------------------------


def path_error(row: dict[str, Any]) -> float:
    """What a path's score ratio is taken of (m): the larger of the mean contour RMS and the mean
    path coverage RMS (:func:`cspr_gym.metrics.path_coverage`) of a row.

    The contour error alone cannot tell a controller that follows the path from one that stays
    put on it (or turns back below a part it cannot reach: a vertical move's contour error is
    zero wherever on the vertical line the mass stops); the coverage is the distance from the
    reference to where the mass went, so the score needs both small."""
    if "path_coverage_rms_m_mean" not in row:
        raise ValueError(
            f"leaderboard row {row['controller']!r} on {row['reference']!r} has no 'path_coverage_rms_m_mean': "
            "it was made by an older cspr-gym; run the leaderboard again"
        )
    return max(row["contour_error_rms_m_mean"], row["path_coverage_rms_m_mean"])


@dataclass(frozen=True)
class Standing:
    """A controller's place on a set of paths in one scenario.

    ``finished``: every episode on every path ran to the end. The score and the means are over
    the paths and are None unless ``finished`` (no number invented for a path that ended early).
    """

    rank: int
    controller: str
    finished: bool
    paths_finished: int
    paths: int
    #: Geometric mean over the paths of (path error) / (best path error on the path), the path error
    #: being the larger of contour RMS and coverage RMS (:func:`path_error`); 1 = best everywhere.
    score: float | None
    contour_rms_m: float | None
    coverage_rms_m: float | None
    tracking_rms_m: float | None
    time_outside_bounds_s: float | None
    violation_integral_ns: float | None
    violation_max_n: float | None
    commanded_at_bounds_s: float | None
    time_slack_s: float | None
    #: Median over the paths of a control step's 99th percentile (µs); machine-dependent.
    compute_p99_us: float | None
    #: Overall standings only: the score in each family (None where it did not finish the family).
    family_scores: dict[str, float | None] | None = None
    #: For a controller that did not finish: the score over the paths it finished (None if none).
    partial_score: float | None = None


def rank(
    rows: list[dict[str, Any]], scenario: str, families: Iterable[str] | None = None, steps: Iterable[str] = ()
) -> list[Standing]:
    """The controllers ranked on the paths of ``families`` (None: all) in ``scenario``.

    Paths in ``steps`` (the step responses, ranked by their own table) are left out. A controller
    that failed or ended early on any episode ranks below every controller that finished all,
    then by paths finished; finishers rank by score, and finishers with the same score share a rank
    (competition ranking, 1, 1, 3: listed by name, the name decides nothing).
    """
    wanted = None if families is None else set(families)
    skip = set(steps)
    sub = [
        r
        for r in rows
        if r["scenario"] == scenario and (wanted is None or r["family"] in wanted) and r["reference"] not in skip
    ]
    paths = list(dict.fromkeys(r["reference"] for r in sub))
    controllers = list(dict.fromkeys(r["controller"] for r in sub))
    complete = {(r["controller"], r["reference"]): r for r in sub if r["finished"] == r["episodes"]}
    best = {}
    for p in paths:
        values = [path_error(r) for (c, q), r in complete.items() if q == p]
        if values:
            best[p] = max(min(values), SCORE_FLOOR_M)
    entries = []
    for c in controllers:
        mine = [complete[(c, p)] for p in paths if (c, p) in complete]
        finished = len(mine) == len(paths) and len(paths) > 0
        ratios = [max(path_error(r), SCORE_FLOOR_M) / best[r["reference"]] for r in mine]
        score = float(np.exp(np.mean(np.log(np.maximum(ratios, 1e-12))))) if ratios else None
        entries.append((c, finished, len(mine), score, mine))
    entries.sort(key=lambda e: (not e[1], -e[2], math.inf if e[3] is None else e[3], e[0]))
    ranks = _shared_ranks([(e[3] if e[1] else None) for e in entries])
    out = []
    for k, (c, finished, n_done, score, mine) in zip(ranks, entries, strict=True):

        def mean(key: str, these: list[dict[str, Any]] = mine, ok: bool = finished) -> float | None:
            vals = [r[f"{key}_mean"] for r in these]
            return float(np.mean(vals)) if ok and vals and None not in vals else None

        p99 = [r["compute_time_p99_us_mean"] for r in mine if r["compute_time_p99_us_mean"] is not None]
        vmax = [r["tension_violation_max_n_mean"] for r in mine]
        out.append(
            Standing(
                rank=k,
                controller=c,
                finished=finished,
                paths_finished=n_done,
                paths=len(paths),
                score=score if finished else None,
                partial_score=None if finished else score,
                contour_rms_m=mean("contour_error_rms_m"),
                coverage_rms_m=mean("path_coverage_rms_m"),
                tracking_rms_m=mean("tracking_error_rms_m"),
                time_outside_bounds_s=mean("time_outside_bounds_s"),
                violation_integral_ns=mean("tension_violation_integral_ns"),
                violation_max_n=float(max(vmax)) if finished and vmax and None not in vmax else None,
                commanded_at_bounds_s=mean("commanded_time_at_bounds_s"),
                time_slack_s=mean("time_slack_s"),
                compute_p99_us=float(np.median(p99)) if finished and p99 else None,
            )
        )
    return out


def rank_overall(rows: list[dict[str, Any]], scenario: str, steps: Iterable[str] = ()) -> list[Standing]:
    """The controllers over every family in ``scenario``: the score is the geometric mean of the
    family scores (each family weighs the same, however many paths it has); the other columns are
    :func:`rank`'s over all paths. A controller that did not finish every family ranks below."""
    steps = tuple(steps)
    families = list(
        dict.fromkeys(r["family"] for r in rows if r["scenario"] == scenario and r["reference"] not in steps)
    )
    pooled = {s.controller: s for s in rank(rows, scenario, None, steps)}
    per_family = {f: {s.controller: s for s in rank(rows, scenario, [f], steps)} for f in families}
    scores: dict[str, float | None] = {}
    family_scores: dict[str, dict[str, float | None]] = {}
    for c, s in pooled.items():
        family_scores[c] = {f: fam[c].score if c in fam else None for f, fam in per_family.items()}
        known = [v for v in family_scores[c].values() if v is not None]
        complete = s.finished and len(known) == len(families) and known
        scores[c] = float(np.exp(np.mean(np.log(known)))) if complete else None
    order = sorted(
        pooled.values(),
        # finishers by the overall score; the others keep their order over all paths (rank())
        key=lambda s: (not s.finished, scores[s.controller] or math.inf, s.rank),
    )
    ranks = _shared_ranks([scores[s.controller] if s.finished else None for s in order])
    return [
        Standing(
            **{**s.__dict__, "rank": k, "score": scores[s.controller], "family_scores": family_scores[s.controller]}
        )
        for k, s in zip(ranks, order, strict=True)
    ]


def _shared_ranks(scores: list[float | None]) -> list[int]:
    """Ranks of standings already in order: a score equal to the one before (not None) shares its
    rank, every other standing gets its position (1-based)."""
    ranks: list[int] = []
    for k, score in enumerate(scores, 1):
        tied = k > 1 and score is not None and score == scores[k - 2]
        ranks.append(ranks[-1] if tied else k)
    return ranks


# --- provenance and output ---------------------------------------------------------------------


def load_average() -> list[float] | None:
    """The 1, 5 and 15 minute load averages, or None where the OS does not tell them."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def provenance(
    config: LeaderboardConfig, run: Run, elapsed_s: float, load_before: list[float] | None, command: str
) -> dict[str, Any]:
    """Configuration, paths, seeds, package versions, commit, machine and load of a run."""
    commit = git_commit()
    return {
        "command": command,
        "config": config.describe(),
        "paths": path_needs(run.paths, config.scenarios),
        "commit": commit.removesuffix("-dirty"),
        "uncommitted_changes": commit.endswith("-dirty"),
        "packages": package_versions(),
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "usable_cpus": usable_cpus(),
        },
        "load_average_before": load_before,
        "load_average_after": load_average(),
        "elapsed_s": round(elapsed_s, 2),
        "episodes": {"planned": run.tasks, "finished": len(run.results)},
        # CPU time of the episodes, summed: on N idle cores they take about this / N of wall time
        "episodes_cpu_s": round(sum(r.cpu_s for r in run.results), 1),
        "partial": run.interrupted,
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
    }


def _fmt(value: float | None, factor: float = 1.0, digits: int = 3) -> str:
    if value is None or not math.isfinite(value):
        return "–"
    return f"{value * factor:.{digits}g}"


def _standings_table(standings: list[Standing]) -> list[str]:
    families = list(standings[0].family_scores or {}) if standings else []
    lines = [
        "| rank | controller | score "
        + "".join(f"| {f} " for f in families)
        + "| contour RMS (mm) | coverage RMS (mm) | tracking RMS (mm) | paths finished "
        "| plant outside bounds (s) | violation (N·s) | max violation (N) | commanded at a bound (s) "
        "| slack (s) | p99 step (µs)¹ |",
        "|---|---|---" + "|---" * len(families) + "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in standings:
        by_family = "".join(f"| {_fmt((s.family_scores or {}).get(f))} " for f in families)
        score = _fmt(s.score)
        if s.partial_score is not None and s.family_scores is None:
            score += f" ({_fmt(s.partial_score)} on {s.paths_finished})"
        lines.append(
            f"| {s.rank} | {s.controller} | {score} {by_family}| {_fmt(s.contour_rms_m, 1e3)} "
            f"| {_fmt(s.coverage_rms_m, 1e3)} | {_fmt(s.tracking_rms_m, 1e3)} | {s.paths_finished}/{s.paths} "
            f"| {_fmt(s.time_outside_bounds_s)} "
            f"| {_fmt(s.violation_integral_ns)} | {_fmt(s.violation_max_n)} | {_fmt(s.commanded_at_bounds_s)} "
            f"| {_fmt(s.time_slack_s)} | {_fmt(s.compute_p99_us, 1, 4)} |"
        )
    return [*lines, ""]


def step_names(info: dict[str, Any]) -> list[str]:
    """The paths of a run that are steps (ranked by their own table)."""
    return [p["name"] for p in info["paths"] if p["step"]]


def markdown(rows: list[dict[str, Any]], info: dict[str, Any]) -> str:
    """The leaderboard as Markdown; the ranking comes from :func:`rank` and :func:`rank_overall`."""
    cfg = info["config"]
    steps = step_names(info)
    families = list(dict.fromkeys(p["family"] for p in info["paths"]))
    load = f"load average {info['load_average_before']} before, {info['load_average_after']} after"
    lines = [
        "# cspr-gym leaderboard",
        "",
        *(
            [
                "**Partial run**: interrupted after "
                f"{info['episodes']['finished']} of {info['episodes']['planned']} episodes.",
                "",
            ]
            if info["partial"]
            else []
        ),
        f"`{info['command']}`: seeds {cfg['seeds']}; commit `{(info['commit'] or 'unknown')[:10]}`"
        f"{' (with uncommitted changes)' if info['uncommitted_changes'] else ''}; "
        f"{info['machine']['usable_cpus']} usable CPUs, {info['machine']['processor']}, Python "
        f"{info['machine']['python']}; {info['elapsed_s']} s; {load}. Mean over the seeds that ran to the "
        "end; a scenario the seed cannot change (`nominal`) runs once per path.",
        "",
        "**Score**: geometric mean over the paths of the controller's path error divided by the best "
        f"controller's on that path (both taken to at least {SCORE_FLOOR_M * 1e6:g} µm); 1 = best on every path, "
        "and no single path dominates. The path error is the larger of the contour RMS (how far the mass "
        "strays from the path) and the coverage RMS (how far the path's points are from where the mass "
        "went: a mass that stops short of a part of the path has no contour error there, but a coverage "
        "error). Overall: geometric mean of the family scores; equal scores share a rank. A controller that "
        "failed or ended early on any episode of a table ranks below every one that finished, and its "
        "means show `–` (in a family, its score on the paths it finished follows in brackets). Bound "
        "columns are means per path of the plant's tensions (violation: Σ over the cables of "
        "∫ max(0, T_min − T, T − T_max) dt); *commanded at a bound*: time with a commanded "
        "tension at T_min or T_max (`–` for controllers that do not report them). ¹ Compute: the median over "
        "the paths of a control step's 99th percentile; it depends on the machine and its load.",
        "",
    ]
    for scenario in cfg["scenarios"]:
        lines += [f"## Overall, {scenario}", "", *_standings_table(rank_overall(rows, scenario, steps))]
        for fam in families:
            standings = rank(rows, scenario, [fam], steps)
            if not standings or standings[0].paths == 0:
                continue
            names = [p["name"] for p in info["paths"] if p["family"] == fam and not p["step"]]
            lines += [f"### {fam}, {scenario}: {', '.join(names)}", "", *_standings_table(standings)]
    lines += _needs_table(info)
    if steps:
        lines += _step_table(rows, cfg["scenarios"], steps)
    for scenario in cfg["scenarios"]:
        lines += _detail_table(rows, scenario, [p["name"] for p in info["paths"]])
    lines += [
        "The step's contour error is the distance to the segment from start to target. `–`: the "
        "episode failed or ended early (see the `failed` column and leaderboard.json). ¹ Machine-dependent.",
        "",
    ]
    return "\n".join(lines)


def _needs_table(info: dict[str, Any]) -> list[str]:
    robots = list(dict.fromkeys(k for p in info["paths"] for k in p["needs"]))
    head = "".join(f"| {r}: T min / max (N) | below T_min / above T_max (s) " for r in robots)
    lines = [
        "## The paths and the tensions they need",
        "",
        "Inverse dynamics of each reference (Eq. 1), every 2 ms, rests included: the tensions an exact "
        "tracking would need. A path with time outside [T_min, T_max] cannot be tracked exactly.",
        "",
        f"| family | path | duration (s) {head}|",
        "|---|---|---" + "|---|---" * len(robots) + "|",
    ]
    for p in info["paths"]:
        cells = ""
        for r in robots:
            n = p["needs"].get(r)
            cells += (
                "| – | – "
                if n is None
                else f"| {n['tension_min_n']:.3g} / {n['tension_max_n']:.4g} "
                f"| {n['time_below_min_s']:.3g} / {n['time_above_max_s']:.3g} "
            )
        lines.append(f"| {p['family']} | {p['name']} | {p['duration_s']:.3g} {cells}|")
    return [*lines, ""]


def _step_table(rows: list[dict[str, Any]], scenarios: list[str], steps: list[str]) -> list[str]:
    lines = [
        "## Step response (paper's Test 1: rise 0.35 s, settling 0.81 s, overshoot 1.95 %)",
        "",
        "| scenario | controller | rise 10–90 % (s) | settling 2 % (s) | overshoot (% of step) "
        "| commanded at T_min (s) | plant outside bounds (s) | violation (N·s) | failed / ended early |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for scenario in scenarios:
        for r in rows:
            if r["reference"] in steps and r["scenario"] == scenario:
                lines.append(
                    f"| {scenario} | {r['controller']} | {_fmt(r['rise_time_s_mean'])} "
                    f"| {_fmt(r['settling_time_s_mean'])} | {_fmt(r['overshoot_pct_mean'])} "
                    f"| {_fmt(r['commanded_time_at_lower_bound_s_mean'])} "
                    f"| {_fmt(r['time_outside_bounds_s_mean'])} | {_fmt(r['tension_violation_integral_ns_mean'])} "
                    f"| {r['failed']} / {r['ended_early']} |"
                )
    return [*lines, ""]


def _detail_table(rows: list[dict[str, Any]], scenario: str, paths: list[str]) -> list[str]:
    lines = [
        f"## Every path, {scenario}",
        "",
        "| family | path | controller | contour max (mm) | contour RMS (mm) | coverage RMS (mm) "
        "| tracking RMS (mm) "
        "| T min / max (N) | outside bounds (s) | violation (N·s) / max (N) | commanded at a bound (s) "
        "| slack (s) | step mean / p99 (µs)¹ | failed / ended early |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for ref in paths:
        for r in rows:
            if r["reference"] != ref or r["scenario"] != scenario:
                continue
            rms = _fmt(r["contour_error_rms_m_mean"], 1e3)
            if r["contour_error_rms_m_std"]:
                rms += f" ± {_fmt(r['contour_error_rms_m_std'], 1e3, 2)}"
            bad = f"{r['failed']} / {r['ended_early']}"
            if r["error"]:
                bad += f": {r['error']}"
            elif r["termination_reason"]:
                bad += f": {r['termination_reason']}"
            lines.append(
                f"| {r['family']} | {ref} | {r['controller']} | {_fmt(r['contour_error_max_m_mean'], 1e3)} | {rms} "
                f"| {_fmt(r['path_coverage_rms_m_mean'], 1e3)} "
                f"| {_fmt(r['tracking_error_rms_m_mean'], 1e3)} "
                f"| {_fmt(r['tension_min_n_mean'])} / {_fmt(r['tension_max_n_mean'])} "
                f"| {_fmt(r['time_outside_bounds_s_mean'])} "
                f"| {_fmt(r['tension_violation_integral_ns_mean'])} / {_fmt(r['tension_violation_max_n_mean'])} "
                f"| {_fmt(r['commanded_time_at_bounds_s_mean'])} | {_fmt(r['time_slack_s_mean'])} "
                f"| {_fmt(r['compute_time_mean_us_mean'], 1, 4)} / {_fmt(r['compute_time_p99_us_mean'], 1, 4)} "
                f"| {bad} |"
            )
    return [*lines, ""]


def write_csv(rows: list[dict[str, Any]], path: Path) -> None:
    """All rows, all metrics (mean and std), one line each."""
    fields = [k for k in rows[0] if k != "seeds"] + ["seeds"] if rows else ["controller"]
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields)
        writer.writeheader()
        for row in rows:
            writer.writerow({**row, "seeds": " ".join(map(str, row["seeds"]))})


OUTPUT_FILES = ("leaderboard.md", "leaderboard.csv", "leaderboard.json")


def write_outputs(
    rows: list[dict[str, Any]], info: dict[str, Any], paths: list[tuple[str, str, Reference]], out: Path
) -> list[Path]:
    """leaderboard.md, .csv, .json and the plots in ``out``, as one set: everything is written into a
    temporary folder inside ``out`` first and then moved in, each file by an atomic rename.
    ``paths``: (name, family, reference) of the paths, for the workspace figure."""
    from cspr_gym.leaderboard_plots import plot_all

    out.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".leaderboard-", dir=out))
    try:
        (staging / "leaderboard.md").write_text(markdown(rows, info))
        write_csv(rows, staging / "leaderboard.csv")
        (staging / "leaderboard.json").write_text(json.dumps({"provenance": info, "rows": rows}, indent=1) + "\n")
        plots = plot_all(rows, info, paths, staging)
        names = [*OUTPUT_FILES, *(p.name for p in plots)]
        for name in names:
            os.replace(staging / name, out / name)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return [out / n for n in names]


def render_saved(saved: Path, out: Path) -> list[Path]:
    """The tables and figures again from a ``leaderboard.json`` (no episode runs): the same rows and
    provenance, today's rendering. The paths are rebuilt from their names and sources; a user path
    whose module or file is gone is left out of the workspace figure only."""
    from cspr_gym.user_paths import resolve_path

    try:
        data = json.loads(saved.read_text())
        rows, info = data["rows"], data["provenance"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"--render {str(saved)!r}: not a leaderboard.json ({exc})") from None
    paths = []
    for p in info["paths"]:
        try:
            spec = p["name"] if p["family"] != USER_FAMILY else p["source"]
            paths.append((p["name"], p["family"], resolve_path(spec)))
        except ValueError:
            continue
    return write_outputs(rows, info, paths, out)


# --- the subcommand ---------------------------------------------------------------------------


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the ``leaderboard`` subcommand."""
    p = sub.add_parser(
        "leaderboard", help="every controller on every path family and scenario; writes tables and plots"
    )
    p.add_argument("--quick", action="store_true", help="one path of every family, seed 0 (about a minute)")
    p.add_argument("--out", type=Path, default=Path("results/leaderboard"), help="output folder")
    p.add_argument("--jobs", type=int, default=-1, help="parallel episodes (-1: all usable cores)")
    p.add_argument(
        "--backend", default="loky", help="joblib backend: loky (default), threading, sequential, or ray/dask"
    )
    p.add_argument(
        "--controller",
        action="append",
        default=[],
        metavar="NAME",
        help="add a controller (a registered name or package.module:ClassName); repeatable",
    )
    p.add_argument(
        "--only", nargs="+", default=None, metavar="NAME", help="run only these controllers instead of the defaults"
    )
    p.add_argument(
        "--reference",
        action="append",
        default=[],
        metavar="PATH",
        help="add a path (family 'user'): package.module:factory, a .csv/.npz/.yaml file or a built-in name; "
        "repeatable",
    )
    p.add_argument(
        "--families",
        nargs="*",
        default=None,
        metavar="NAME",
        help=f"path families to run (default: all of {', '.join(FAMILIES)}; none: only --reference paths)",
    )
    p.add_argument(
        "--seeds", nargs="+", type=seed_argument, default=None, help="episode seeds, >= 0 (default 0 1 2; --quick: 0)"
    )
    p.add_argument(
        "--episode-timeout",
        type=float,
        default=None,
        metavar="S",
        help="an episode running longer than S seconds (wall clock) is a failed row (default: no limit)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--render",
        type=Path,
        default=None,
        metavar="JSON",
        help="write the tables and figures again from a leaderboard.json into --out; runs no episode",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the leaderboard and write its files; on Ctrl-C write what finished, marked partial."""
    if args.render is not None:
        output_folder(args.out, "--out")
        files = render_saved(args.render, args.out)
        print("wrote " + ", ".join(str(f) for f in files))
        return 0
    controllers = tuple(args.only) if args.only else DEFAULT_CONTROLLERS
    controllers = controllers + tuple(c for c in args.controller if c not in controllers)
    changes: dict[str, Any] = {
        "controllers": controllers,
        "jobs": args.jobs,
        "backend": args.backend,
        "references": tuple(args.reference),
        "episode_timeout": args.episode_timeout,
    }
    if args.families is not None:
        changes["families"] = tuple(args.families)
    if args.seeds:
        changes["seeds"] = tuple(args.seeds)
    config = LeaderboardConfig.quick_config(**changes) if args.quick else LeaderboardConfig(**changes)
    output_folder(args.out, "--out")
    command = "cspr leaderboard " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["leaderboard"] else "cspr leaderboard"
    print(f"leaderboard: {len(config.controllers)} controllers, backend {config.backend}", flush=True)
    load_before = load_average()
    t0 = time.perf_counter()
    with _sigterm_as_interrupt():
        result = run_leaderboard(config, progress=not args.quiet)
    elapsed = time.perf_counter() - t0
    rows = aggregate(result.results)
    info = provenance(config, result, elapsed, load_before, command)
    if result.interrupted and not rows:
        print("interrupted before any episode finished; nothing written", file=sys.stderr)
        return 130
    files = write_outputs(rows, info, [(p.task.name, p.task.family, p.reference) for p in result.paths], args.out)
    if result.interrupted:
        print(
            f"interrupted: wrote the {len(result.results)} of {result.tasks} episodes that finished, marked partial, "
            f"to {args.out}",
            file=sys.stderr,
        )
        return 130
    for scenario in config.scenarios:
        print(f"\nOverall, {scenario}:")
        print("\n".join(_standings_table(rank_overall(rows, scenario, step_names(info)))))
    for r in rows:
        if r["failed"]:
            print(f"FAILED {r['controller']} on {r['reference']} ({r['scenario']}): {r['error']}")
    print(f"{len(result.results)} episodes in {elapsed:.1f} s; wrote " + ", ".join(str(f) for f in files))
    return 0


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM ends the run as Ctrl-C does (finished episodes written, workers stopped)."""

    def interrupt(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


CLUSTER_BACKENDS = ("ray", "dask")


def register_cluster_backend(name: str) -> None:
    """Make joblib's ``ray`` or ``dask`` backend available (needs ray or dask.distributed installed).

    Ray: ``ray.util.joblib.register_ray()``; Ray itself connects to the cluster at ``RAY_ADDRESS``
    (or starts a local instance). Dask: joblib's backend uses the current ``distributed.Client``;
    without one, a client is made for the scheduler at ``DASK_SCHEDULER_ADDRESS`` (or a local cluster).
    """
    try:
        if name == "ray":
            from ray.util.joblib import register_ray  # type: ignore[import-not-found]

            register_ray()
        else:
            from dask.distributed import Client, get_client  # type: ignore[import-not-found]

            try:
                get_client()
            except ValueError:  # no client yet
                Client(os.environ.get("DASK_SCHEDULER_ADDRESS"))
    except ImportError as exc:
        raise ImportError(f"backend {name!r} needs its package installed ({exc})") from exc
