"""Arrays of many references packed one after another, for the compiled kernels (:class:`SharedRows`)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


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
    reference object share its rows. The rows of a block no robot uses any more are reused for
    a new block that fits in them (a new episode's path or table: most are of the same size);
    rows no robot uses are reclaimed when they outnumber the used ones (``data`` is then rebuilt
    and every ``start`` may move: see :attr:`version`)."""

    def __init__(self, width: int) -> None:
        self.data = np.zeros((0, width))
        self._blocks: dict[int, _Block] = {}
        self._end = 0
        self._live = 0
        self._free: list[tuple[int, int]] = []  # (start, rows) of released blocks, reusable
        #: Increases whenever blocks move.
        self.version = 0

    def acquire(self, key: object, build: Callable[[], FloatArray], keep: bool = False) -> _Block:
        """One more user of ``key``'s rows; they are built (``build()``, (rows, width)) if new,
        and kept for as long as ``data`` lives if ``keep`` (a user that never releases them)."""
        block = self._blocks.get(id(key))
        if block is None:
            rows = np.asarray(build(), dtype=np.float64)
            start = self._reuse(rows.shape[0])
            if start < 0:
                if self._end - self._live > max(self._live, 4096):
                    self._compact()
                if self._end + rows.shape[0] > self.data.shape[0]:
                    grown = np.zeros((max(2 * self.data.shape[0], self._end + rows.shape[0]), self.data.shape[1]))
                    grown[: self._end] = self.data[: self._end]
                    self.data = grown
                start = self._end
                self._end += rows.shape[0]
            block = _Block(key, start, rows.shape[0])
            block.users = int(keep)
            self.data[start : start + rows.shape[0]] = rows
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
            self._free.append((block.start, block.rows))

    def _reuse(self, rows: int) -> int:
        """The start of released rows that hold ``rows`` rows (the smallest such block, its
        rest kept for later), or -1."""
        fits = [k for k, (_, size) in enumerate(self._free) if size >= rows]
        if not fits:
            return -1
        k = min(fits, key=lambda k: self._free[k][1])
        start, size = self._free.pop(k)
        if size > rows:
            self._free.append((start + rows, size - rows))
        return start

    def block(self, key: object) -> _Block:
        """``key``'s block (its ``start`` follows it when blocks move)."""
        return self._blocks[id(key)]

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
        self._free = []
        self.version += 1

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_blocks"] = list(self._blocks.values())
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._blocks = {id(b.key): b for b in state["_blocks"]}  # ids change across pickling
        self._free = list(state.get("_free", []))  # a pickle of a version without reuse: none free
