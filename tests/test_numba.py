"""The compiled helpers of cspr_gym._numba that the kernels build on."""

from typing import Any

import numba
import numpy as np
import pytest

from cspr_gym._numba import rows_view


@numba.njit(cache=False)
def _rows_copy(array: Any, start: int, rows: int, width: int, mark: Any) -> Any:
    """A copy of ``rows_view(array, start, rows, width)``, and ``mark`` written into the view's
    last entry (it must land in ``array``: a view, not a copy)."""
    view = rows_view(array, start, rows, width)
    copy = view.copy()
    if rows > 0 and width > 0:
        view[rows - 1, width - 1] = mark
    return copy


# the kernels' cases: a flat buffer's blocks (float64), results and flags in rows of 3 (3-D,
# float64 and bool), the observation (float32), the packed path flat (one row of all)
@pytest.mark.parametrize("dtype", [np.float64, np.float32, np.bool_, np.int64])
@pytest.mark.parametrize("shape", [(30,), (6, 5), (2, 5, 3)])
@pytest.mark.parametrize(("start", "rows", "width"), [(0, 3, 4), (7, 4, 5), (0, 1, 30), (29, 1, 1), (4, 0, 3)])
def test_rows_view_is_the_reshaped_slice(dtype: Any, shape: tuple[int, ...], start: int, rows: int, width: int) -> None:
    array = np.arange(1, 31).astype(dtype).reshape(shape)
    expected = array.reshape(-1)[start : start + rows * width].reshape(rows, width).copy()
    got = _rows_copy(array, start, rows, width, dtype(0))
    assert got.dtype == expected.dtype and got.shape == (rows, width)
    np.testing.assert_array_equal(got, expected)
    if rows > 0:  # the view's last entry is the array's, now 0
        assert array.reshape(-1)[start + rows * width - 1] == 0
        assert np.count_nonzero(array == 0) == 1


# the last two: products that overflow 64-bit integers (they wrapped round to pass)
@pytest.mark.parametrize(
    ("start", "rows", "width"),
    [(-1, 2, 2), (0, 31, 1), (27, 2, 2), (0, -1, 3), (0, 3, -1), (31, 0, 1), (0, 2**62, 4), (2**62, 2**62, 2)],
)
def test_rows_view_outside_the_array_is_an_error(start: int, rows: int, width: int) -> None:
    with pytest.raises(ValueError, match="not inside the array"):
        _rows_copy(np.arange(30.0), start, rows, width, 0.0)


def test_a_kernel_using_other_modules_is_cached_under_their_stamps_and_this_files() -> None:
    """numba's cache checks only a kernel's own file; ``njit_noalloc_using`` puts the stamps of the
    modules it names, and of ``_numba`` itself (whose helpers, e.g. ``rows_view``, are compiled
    into the kernels), into the cache name, so that an edit of any of them compiles it anew."""
    import hashlib
    import os

    from cspr_gym import _numba, physics

    def kernel() -> int:
        return 0

    def tag(*files: str) -> str:
        stamps = [(os.stat(f).st_mtime_ns, os.stat(f).st_size) for f in files]
        return hashlib.sha1(repr(stamps).encode()).hexdigest()[:10]

    for modules in ((), (physics,)):
        compiled = _numba.njit_noalloc_using(*modules)(kernel)
        expected = tag(_numba.__file__, *(m.__file__ for m in modules))
        assert compiled.py_func.__qualname__.endswith(f"_{expected}")  # type: ignore[attr-defined]
        kernel.__qualname__ = "kernel"  # each decoration renames the function it is given


def test_the_one_call_step_refuses_output_arrays_of_another_size() -> None:
    """``step_robots`` makes its views of the outputs with ``rows_view``, which only checks that
    they lie inside the arrays: the step checks their sizes itself (as numba's reshape did)."""
    import gymnasium as gym

    from cspr_gym.commands.bench import _step_outputs
    from cspr_gym.envs import kernels

    env = gym.make_vec("CSPR-v0", num_envs=3, vectorization_mode="vector_entry_point")
    env.reset(seed=0)
    sim = env.unwrapped._sim  # type: ignore[attr-defined]
    results, marks, obs, rewards, ends = _step_outputs(sim)
    flat = np.zeros(9)
    assert kernels.step_robots(0, 3, 0, flat, *sim._fused_args, results, marks, obs, rewards, ends)
    bigger = np.empty((4, *results.shape[1:]))
    with pytest.raises(ValueError, match="output arrays"):
        kernels.step_robots(0, 3, 0, flat, *sim._fused_args, bigger, marks, obs, rewards, ends)
    with pytest.raises(ValueError, match="output arrays"):
        kernels.step_robots(0, 3, 0, flat, *sim._fused_args, results, marks[:2].copy(), obs, rewards, ends)
    env.close()
