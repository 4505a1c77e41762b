"""The choice between one thread and several (cspr_gym.envs.threads), on synthetic timings;
and the kernels an adaptive simulation loads for it."""

from typing import Any

import numpy as np
import pytest

from cspr_gym.envs import CSPRVectorEnv
from cspr_gym.envs.simulation import PARALLEL_MIN_ROBOTS
from cspr_gym.envs.threads import ThreadChoice, thread_scratch


def _run(choice: ThreadChoice, steps: int, cost: dict[bool, float]) -> list[bool]:
    """Step ``steps`` times, each step costing ``cost[parallel]`` seconds; the modes used."""
    modes = []
    for _ in range(steps):
        choice.begin_step()
        modes.append(choice.parallel)
        choice.add(cost[choice.parallel])
    return modes


def test_keeps_parallel_when_it_is_faster_and_probes_less_and_less() -> None:
    choice = ThreadChoice(parallel=True, adaptive=True)
    modes = _run(choice, 3 * ThreadChoice.PROBE_MAX, {True: 0.5e-3, False: 1.0e-3})
    serial = [k for k, m in enumerate(modes) if not m]
    assert modes[0] and 0 < len(serial) < 12 * (ThreadChoice.PROBE_STEPS + 1)  # a dozen probes at most
    starts = [k for k in serial if modes[k - 1]]
    assert all(not modes[k] for s in starts for k in range(s, s + ThreadChoice.PROBE_STEPS))
    assert np.diff(starts)[-1] >= ThreadChoice.PROBE_MAX  # the probes back off
    assert choice.averages() == {"parallel": 0.5e-3, "one_thread": 1.0e-3}


def test_switches_to_one_thread_when_parallel_is_slower_and_back() -> None:
    choice = ThreadChoice(parallel=True, adaptive=True)
    cost = {True: 16e-3, False: 1.0e-3}  # another process holds a core: parallel steps wait for it
    busy = _run(choice, 3000, cost)
    assert not busy[-1]
    spent = sum(cost[m] for m in busy[100:])
    assert spent <= 1.03 * cost[False] * len(busy[100:])  # the probes cost at most ~2 %
    quiet = _run(choice, 2 * ThreadChoice.PROBE_MAX + 50, {True: 0.5e-3, False: 1.0e-3})
    assert all(quiet[-40:])  # the core came back: parallel again


def test_a_stalled_parallel_step_goes_back_to_one_thread_at_once() -> None:
    choice = ThreadChoice(parallel=True, adaptive=True)
    _run(choice, 500, {True: 0.5e-3, False: 1.0e-3})
    assert choice.parallel
    choice.begin_step()
    choice.add(50e-3)  # one stall (a hiccup of the machine) keeps the choice
    choice.begin_step()
    assert choice.parallel
    choice.add(5e-3)  # a second one within the window: a thread is waiting for a core
    choice.begin_step()
    assert not choice.parallel
    jitter = ThreadChoice(parallel=True, adaptive=True)
    _run(jitter, 500, {True: 0.05e-3, False: 0.1e-3})
    jitter.begin_step()
    jitter.add(0.5e-3)  # 5x, but only 0.4 ms more: scheduling jitter, not a lost core
    jitter.begin_step()
    assert jitter.parallel


def _run_with(choice: ThreadChoice, steps: int, cost: Any) -> list[bool]:
    """As ``_run``, the cost a function of (parallel, steps since the choice last changed)."""
    modes: list[bool] = []
    for _ in range(steps):
        choice.begin_step()
        run = 0
        while run < len(modes) and modes[-1 - run] == choice.parallel:
            run += 1
        modes.append(choice.parallel)
        choice.add(cost(choice.parallel, run))
    return modes


def test_warm_up_and_wake_up_steps_do_not_count() -> None:
    # the first step after each change (threads waking) and the first steps of all (threads
    # starting) are slow; the averages must hold only the steady costs
    slow = {True: 0.5e-3, False: 1.0e-3}
    choice = ThreadChoice(parallel=True, adaptive=True)
    modes = _run_with(choice, 5000, lambda par, run: 1.0 if run == 0 else slow[par])
    assert choice.averages() == {"parallel": 0.5e-3, "one_thread": 1.0e-3}
    assert sum(modes) > 0.99 * len(modes)


def test_parallel_must_win_by_the_margin() -> None:
    # 10 % faster is not enough: one thread is kept (its worst case is milder)
    choice = ThreadChoice(parallel=True, adaptive=True)
    modes = _run(choice, 2000, {True: 0.9e-3, False: 1.0e-3})
    assert not any(modes[-500:])
    assert ThreadChoice.MARGIN < 0.9


def test_probe_cost_stays_bounded_when_parallel_is_much_slower() -> None:
    cost = {True: 40e-3, False: 1.0e-3}  # far beyond the 5-20x seen with a busy core
    choice = ThreadChoice(parallel=True, adaptive=True)
    modes = _run(choice, 60_000, cost)
    tail = modes[1000:]
    spent = sum(cost[m] for m in tail)
    assert spent <= (1 + ThreadChoice.OVERHEAD) * cost[False] * len(tail)


def test_not_adaptive_keeps_the_given_choice() -> None:
    # an explicit thread count, and one thread (nothing to choose from), never change
    for choice in (ThreadChoice(parallel=True, adaptive=False), ThreadChoice(parallel=False, adaptive=True)):
        expected = choice.parallel
        assert _run(choice, 200, {True: 1.0, False: 0.001}) == [expected] * 200


def test_simulations_adapt_only_without_an_explicit_thread_count() -> None:
    assert CSPRVectorEnv(PARALLEL_MIN_ROBOTS).thread_choice.adaptive == (
        CSPRVectorEnv(PARALLEL_MIN_ROBOTS).num_threads > 1
    )
    assert not CSPRVectorEnv(PARALLEL_MIN_ROBOTS, num_threads=2).thread_choice.adaptive
    assert not CSPRVectorEnv(4).thread_choice.adaptive


def test_thread_scratch_blocks_are_apart() -> None:
    a = thread_scratch(3, 5, 3)
    assert a.flags.c_contiguous and a.shape[1] >= 5
    assert a.strides[0] - 5 * 3 * 8 >= 128


def test_one_delayed_step_in_the_first_measurements_does_not_decide() -> None:
    # another process delays one of parallel's first counted steps (or of a probe's): the
    # figures are medians of the last steps, so the choice stays parallel from the start
    cost = {True: 0.5e-3, False: 1.0e-3}
    for delayed in range(ThreadChoice.WARM_UP, ThreadChoice.FIRST_PROBE + 8):
        choice = ThreadChoice(parallel=True, adaptive=True)
        modes = _run_with(choice, 600, lambda par, run, k=delayed: 20e-3 if run == k else cost[par])
        assert sum(modes) > 0.95 * len(modes), delayed
        assert choice.averages() == {"parallel": 0.5e-3, "one_thread": 1.0e-3}, delayed


def test_after_a_stall_parallel_is_probed_again_soon_when_it_had_held_long() -> None:
    # parallel held for many probes (their intervals grown long), then a core was busy for a
    # moment (two stalled steps): one thread, and parallel again after PROBE_MIN steps or so,
    # not after the long interval
    choice = ThreadChoice(parallel=True, adaptive=True)
    _run(choice, 3000, {True: 0.5e-3, False: 1.0e-3})
    assert choice.parallel and choice._interval > 8 * ThreadChoice.PROBE_MIN
    for _ in range(2):
        choice.begin_step()
        choice.add(10e-3)
    modes = _run(choice, 3 * ThreadChoice.PROBE_MIN, {True: 0.5e-3, False: 1.0e-3})
    assert 0 < modes.index(True) <= ThreadChoice.PROBE_MIN + 1
    assert sum(modes) >= len(modes) - ThreadChoice.PROBE_MIN - 2 * (ThreadChoice.PROBE_STEPS + 2)


def test_the_first_steps_of_an_env_do_not_decide() -> None:
    # an env's first steps touch its memory for the first time, parallel ones the more: parallel
    # steps slower than one thread's then (and in the waking steps after each probe) must not
    # make the choice one thread; it stays parallel, leaving it only for probes
    steady = {True: 0.55e-3, False: 1.0e-3}
    step = [0]

    def cost(par: bool, run: int) -> float:
        step[0] += 1
        slow = step[0] <= ThreadChoice.START_UP or run < ThreadChoice.WAKE_UP
        return 1.6e-3 if par and slow else steady[par]

    choice = ThreadChoice(parallel=True, adaptive=True)
    modes = _run_with(choice, 600, cost)
    runs, length = [], 0
    for parallel in modes:
        length = 0 if parallel else length + 1
        runs.append(length)
    assert max(runs) <= ThreadChoice.WAKE_UP + ThreadChoice.PROBE_STEPS  # one thread only for probes


def test_a_probe_counts_its_steps_after_the_waking_ones() -> None:
    # each step of a probe of one thread costs a little more than the one before it (its threads
    # waking): the figure of a probe after the first (whose threads had run before) is the median
    # of its steps 3 to 5, WAKE_UP = 2 not counted (1.02e-3 with one not counted)
    assert ThreadChoice.WAKE_UP == 2 and ThreadChoice.PROBE_STEPS == 3
    choice = ThreadChoice(parallel=True, adaptive=True)
    probes, run = 0, 0
    for _ in range(5000):  # to the end of the second probe of one thread
        if probes == 2 and run == 0:
            break
        choice.begin_step()
        if choice.parallel:
            run = 0
            choice.add(0.5e-3)
        else:
            probes += run == 0
            choice.add(1e-3 + run * 1e-5)
            run += 1
    assert probes == 2 and choice.averages()["one_thread"] == pytest.approx(1.03e-3)


_PROBE_FORMS = """
import numpy as np
from cspr_gym.config import SensorConfig
from cspr_gym.envs import CSPRVectorEnv, kernels
from cspr_gym.envs.threads import ThreadChoice

out = {}
encoders = {"sensors": SensorConfig(encoder_counts=4096, delay=1)}
for name, kwargs in (("plain", {}), ("delay", {"torque_delay": 1}), ("sensors", encoders)):
    env = CSPRVectorEnv(8, num_threads=2, **kwargs)
    env._sim.threads = ThreadChoice(parallel=True, adaptive=True)  # adaptive whatever the cores
    env.reset(seed=0)  # its observation in parallel: no load (a step's arrays may differ in layout)
    actions = np.full((8, 3), 0.01, dtype=np.float32)
    for _ in range(3):
        env.step(actions)
    kinds = (kernels.step_robots, kernels.advance, kernels.evaluate, kernels.observe)
    def forms():  # what numba has made ready: forms, and those loaded from its cache or compiled
        return [(len(k.overloads), sum(k.stats.cache_hits.values()), sum(k.stats.cache_misses.values())) for k in kinds]
    ready = forms()
    env._sim.threads = ThreadChoice(parallel=False, adaptive=False)  # a probe's step: the kernels in one thread
    env.step(actions)
    out[name] = [tuple(b - a for a, b in zip(x, y)) for x, y in zip(ready, forms())]
print(out)
"""


def test_the_probes_one_thread_kernels_are_loaded_after_the_first_parallel_step() -> None:
    # an adaptive simulation loads each kernel's one-thread form right after the first parallel
    # call of a step (from numba's cache), instead of at the first probe in the middle
    # of a run: a probe's one-thread step then loads nothing (in a new process, where no other
    # test has loaded these forms), with the one-call step, the per-period kernels (a torque
    # delay) and the encoders' readings (whose arrays a step gives another layout)
    import ast
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", _PROBE_FORMS], capture_output=True, text=True, timeout=600, check=True)
    new_forms = ast.literal_eval(done.stdout.strip().splitlines()[-1])
    nothing = [(0, 0, 0)] * 4  # for each kernel: no new form, none loaded, none compiled
    assert new_forms == {"plain": nothing, "delay": nothing, "sensors": nothing}


def test_load_compiled_makes_a_form_ready_without_calling_it() -> None:
    numba = pytest.importorskip("numba")
    from cspr_gym.envs import kernels

    weights = np.ones(3, dtype=np.float32)  # a signature no other test calls reward with
    kernels.load_compiled(kernels.reward, 0.1, 0.2, 0.3, True, weights)
    assert tuple(numba.typeof(a) for a in (0.1, 0.2, 0.3, True, weights)) in kernels.reward.overloads
