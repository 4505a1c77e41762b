"""How a :class:`~cspr_gym.envs.simulation.Simulation` spreads its robots over threads.

The robots are split into contiguous ranges, one per thread; the compiled kernels run the ranges
in numba's parallel loops (``prange``). The results never depend on the thread count: each robot
is stepped by the same code whatever range it is in. More threads pay off on an idle machine
from a few hundred robots on, but when another process keeps a core busy a parallel step waits
for the thread that lost its core and can be much *slower* than one thread (the rounds of issue
15, docs/speed-history.md, have the measurements). :class:`ThreadChoice` therefore measures both
while the simulation runs and keeps the faster one.
"""

from __future__ import annotations

import math
import os

import numpy as np
from numpy.typing import NDArray

from cspr_gym import _numba

#: Bytes kept free between two threads' scratch: two cache lines (a line and its prefetched
#: neighbour), so that the threads never write to a shared line (false sharing, which costs a
#: large part of the gain of a second thread).
SCRATCH_GAP_BYTES = 128


def usable_cpus() -> int:
    """CPUs this process may run on (its affinity, e.g. ``taskset`` or a container's cpuset), else all."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except AttributeError:  # pragma: no cover - not on Linux
        return os.cpu_count() or 1


def thread_scratch(threads: int, rows: int, cols: int) -> NDArray[np.float64]:
    """Float scratch of ``rows`` × ``cols`` per thread (block ``[thread]``), with unused rows
    after each block so that the blocks lie ``SCRATCH_GAP_BYTES`` apart (C-contiguous, as the
    kernels are compiled for)."""
    gap_rows = -(-SCRATCH_GAP_BYTES // (8 * cols))
    return np.empty((threads, rows + gap_rows, cols))


class ParallelState:
    """Whether this process started numba's threads, and whether it may use them.

    GNU OpenMP (numba's ``omp`` layer) cannot run in a child forked after it started: numba
    kills such a child. A process forked from one that ran the parallel kernels with that layer
    therefore steps its robots in one thread (the results are the same, only slower).
    """

    started = False
    forbidden = False

    @classmethod
    def after_fork_in_child(cls) -> None:
        """Run in a forked child (``os.register_at_fork``): forbid numba's threads if OpenMP ran."""
        if cls.started and _numba.HAVE_NUMBA:
            import numba

            try:
                cls.forbidden = numba.threading_layer() == "omp"
            except ValueError:  # no parallel kernel ran to the end: no layer chosen yet
                cls.forbidden = False


os.register_at_fork(after_in_child=ParallelState.after_fork_in_child)


class ThreadChoice:
    """One thread or all of a simulation's threads, whichever steps its robots faster.

    The kernel time of each step (``add``) is averaged for the current choice (exponential
    average, weight ``SMOOTHING`` for the newest step, of the median of its last ``RECENT``
    steps: one step that another process delayed does not move it; until there are ``RECENT``
    steps, their median is the figure). Steps that are slow for reasons of their own do not
    count: the first ``START_UP`` steps of all (the env's first steps touch its memory for the
    first time, parallel ones the more), the first ``WARM_UP`` steps of a choice (its threads
    start) and the first ``WAKE_UP`` steps after each change of choice (threads that slept wake
    up, and fetch the robots that the other choice's threads moved last). Now and then the other
    choice runs instead for ``PROBE_STEPS`` counted steps (a probe), and the probe's median time
    replaces that choice's older figure: after ``FIRST_PROBE`` steps, then at intervals that double from ``PROBE_MIN``
    to ``PROBE_MAX`` steps while the probes confirm the choice, and from ``PROBE_MIN`` again when
    the choice changes. A probe that confirms the choice and was k times slower puts the next one
    at least (``PROBE_STEPS`` + ``WAKE_UP``) · (k - 1) / ``OVERHEAD`` steps later, so that probing costs at
    most that share of the time while k stays below about 65 (the ``PROBE_MAX`` cap).

    The choice leans to one thread, whose worst case is mild: parallel is chosen only if it took
    less than ``MARGIN`` times one thread's time, and two of the last ``STALL_WINDOW`` parallel
    steps slower than ``STALL`` times one thread's time and by more than ``STALL_SECONDS`` (a
    thread waited for a core: that takes a time slice of the OS scheduler, milliseconds) go back
    to one thread at once, parallel being probed again ``PROBE_MIN`` steps later, then twice as
    late after each such return that the probes since did not contradict (a core that stays
    busy), from ``PROBE_MIN`` again once a probe of one thread confirmed parallel. One such step
    alone does not: a parallel step can stall now and then even on an idle (virtual) machine.
    With ``adaptive=False`` the choice stays ``parallel``.
    """

    SMOOTHING = 0.1
    RECENT = 3
    WARM_UP = 2
    WAKE_UP = 2
    START_UP = 10
    FIRST_PROBE = 16
    PROBE_STEPS = 3
    PROBE_MIN = 16
    PROBE_MAX = 16384
    OVERHEAD = 0.02
    MARGIN = 0.8
    STALL = 4.0
    STALL_SECONDS = 1e-3
    STALL_WINDOW = 8

    def __init__(self, parallel: bool, adaptive: bool) -> None:
        #: Run the current step in parallel.
        self.parallel = parallel
        self.adaptive = adaptive and parallel
        self._preferred = parallel
        self._average: dict[bool, float | None] = {True: None, False: None}
        self._recent: dict[bool, list[float]] = {True: [], False: []}  # the choice's last counted steps
        self._seen = {True: 0, False: 0}
        self._spent = 0.0
        self._timed = False
        self._interval = self.PROBE_MIN
        self._until_probe = self.FIRST_PROBE
        self._probe_left = 0
        self._probe_times: list[float] = []
        self._stall_backoff = self.PROBE_MIN  # steps to the probe after a stall's return to one thread
        self._stalls = 0  # bit k: the k-th last parallel step stalled
        self._waking = 0  # steps left that do not count after a change of choice
        #: Steps begun, and those of them run in parallel.
        self.steps = 0
        self.parallel_steps = 0

    def add(self, seconds: float) -> None:
        """Kernel time (s) spent in the current step."""
        self._spent += seconds
        self._timed = True

    def averages(self) -> dict[str, float | None]:
        """The kernel time per step (s) of each choice, as last measured."""
        return {"parallel": self._average[True], "one_thread": self._average[False]}

    def begin_step(self) -> None:
        """Book the time of the step that ended and choose how to run the next one."""
        self._choose()
        self.steps += 1
        self.parallel_steps += self.parallel

    def _choose(self) -> None:
        if not self.adaptive:
            return
        mode = self.parallel
        probing = mode != self._preferred
        spent, timed = self._spent, self._timed
        self._spent, self._timed = 0.0, False
        if timed:
            self._seen[mode] += 1
            counted = self.steps > self.START_UP and self._seen[mode] > self.WARM_UP and self._waking == 0
            self._waking = max(self._waking - 1, 0)
            if counted and probing:
                self._probe_times.append(spent)
            elif counted:
                recent = self._recent[mode]
                recent.append(spent)
                if len(recent) > self.RECENT:
                    del recent[0]
                typical = _median(recent)
                old = self._average[mode]
                if old is None or len(recent) < self.RECENT:
                    self._average[mode] = typical
                else:
                    self._average[mode] = old + self.SMOOTHING * (typical - old)
                one = self._average[False]
                if mode and one is not None:
                    # a thread waited for a core (jitter is shorter)
                    lost = spent > max(self.STALL * one, one + self.STALL_SECONDS)
                    self._stalls = ((self._stalls << 1) | lost) & ((1 << self.STALL_WINDOW) - 1)
                    if self._stalls.bit_count() >= 2:
                        self._preferred = False
                        self._stalls = 0
                        self._interval = self._stall_backoff
                        self._stall_backoff = min(2 * self._stall_backoff, self.PROBE_MAX)
                        self._until_probe = self._interval
                        self._switch(False)
                        return
        if probing:
            self._probe_left -= 1
            if self._probe_left > 0:
                return
            if self._probe_times:
                self._average[mode] = _median(self._probe_times)
                self._recent[mode] = self._probe_times[-self.RECENT :]  # what a return to it goes on from
            self._judge()
            self._until_probe = self._interval
            self._switch(self._preferred)
            return
        self._until_probe -= 1
        if self._until_probe <= 0:
            other = not self._preferred
            # the waking steps, or those of its threads' warm-up still to come if more
            self._probe_left = max(self.WAKE_UP, self.WARM_UP - self._seen[other]) + self.PROBE_STEPS
            self._probe_times = []
            self._switch(other)

    def _switch(self, parallel: bool) -> None:
        """Run the next step with ``parallel``; its first ``WAKE_UP`` steps after a change do not count."""
        if parallel != self.parallel:
            self._waking = self.WAKE_UP
        self.parallel = parallel

    def _judge(self) -> None:
        """After a probe: keep or change the choice, and space the next probe."""
        par, one = self._average[True], self._average[False]
        if par is None or one is None:
            return
        parallel = par < self.MARGIN * one
        if parallel and self._preferred:  # parallel held through a whole interval: no core kept busy
            self._stall_backoff = self.PROBE_MIN
        if parallel == self._preferred:
            ratio = max(par, one) / max(min(par, one), 1e-12)
            spaced = math.ceil((self.PROBE_STEPS + self.WAKE_UP) * (ratio - 1.0) / self.OVERHEAD)
            self._interval = min(max(2 * self._interval, spaced), self.PROBE_MAX)
        else:
            self._preferred = parallel
            self._interval = self.PROBE_MIN


def _median(times: list[float]) -> float:
    """The median of a few step times (the lower of the two middle ones for an even count)."""
    ordered = sorted(times)
    return ordered[(len(ordered) - 1) // 2]
