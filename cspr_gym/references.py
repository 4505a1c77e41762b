"""Reference paths: ``sample(t) -> (position, velocity, acceleration)`` with analytic derivatives.

The paper's four tests (Section 4.2) with the gaps it leaves filled as stated in each class,
a fixed ``hold`` point, and a seeded generator of random smooth feasible paths. Every reference
also carries its geometric path (a fine polyline) for the contour error, and is checked
against the robot's workspace when it is built.

Further down: what a path needs (:func:`tension_needs`, inverse dynamics), the contract every
path is checked against (:func:`check_reference`), more geometries, paths from waypoints and
from sampled positions, and the leaderboard's path families (:data:`FAMILIES`).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cspr_gym import physics
from cspr_gym._numba import bits_float, float_bits, njit_noalloc, njit_noalloc_using, rows_view
from cspr_gym.params import RobotParams, Workspace
from cspr_gym.physics import inverse_dynamics_tensions

FloatArray = NDArray[np.float64]

#: Vertices of the geometric-path polyline; the chord error on the paper's circle is ~3e-8 m.
PATH_RESOLUTION = 8001


# --- geometric path and the exact distance to it ------------------------------------------

#: The polyline's bounding capsules: chunks of 16 segments, 8 chunks per middle node, 8 middle
#: nodes per top node (so a top node spans 1024 segments).
_CHUNK = 16
_FAN = 8
#: The pruning keeps this much slack (m), so rounding can never prune the nearest segment.
_PRUNE_SLACK = 1e-12
#: A node's capsule is 8 floats (see :func:`_capsule_bound`); the capsules of 8 sibling nodes
#: (a group) are stored field by field, 8 of each, so that one group is tested in SIMD lanes.
_FIELDS = 8
_AX, _AY, _AZ, _BX, _BY, _BZ, _INV, _RADIUS = (_FAN * f for f in range(_FIELDS))
#: Rows of 4 floats per group of capsules.
_GROUP_ROWS = _FAN * _FIELDS // 4
#: A chunk's 17 vertices are stored coordinate by coordinate (x of all, then y, then z; one
#: float of padding), so that its 16 segments are computed in SIMD lanes from plain loads.
_SPAN = _CHUNK + 1
_CHUNK_ROWS = (3 * _SPAN + 3) // 4
#: The lowest set bit of each mask of 8 capsules (the loops visit the nodes not pruned by it).
_LOWEST_BIT = np.array([(k & -k).bit_length() - 1 for k in range(1 << _FAN)], dtype=np.int64)


@njit_noalloc
def _tree_sizes(n_vertices: int) -> tuple[int, int, int]:
    """Numbers of chunks, middle nodes and top nodes of the capsule tree of a polyline."""
    n_chunks = (max(n_vertices - 1, 1) + _CHUNK - 1) // _CHUNK
    n_mids = (n_chunks + _FAN - 1) // _FAN
    return n_chunks, n_mids, (n_mids + _FAN - 1) // _FAN


@njit_noalloc
def _segment_distance2(px: float, py: float, pz: float, chunk: FloatArray, j: int) -> float:
    """Squared distance (m²) from point p to segment j of a chunk (``chunk``: its vertices,
    coordinate by coordinate, see :data:`_SPAN`)."""
    ax, ay, az = chunk[j], chunk[_SPAN + j], chunk[2 * _SPAN + j]
    bx, by, bz = chunk[j + 1] - ax, chunk[_SPAN + j + 1] - ay, chunk[2 * _SPAN + j + 1] - az
    wx, wy, wz = px - ax, py - ay, pz - az
    bb = bx * bx + by * by + bz * bz
    tt = (wx * bx + wy * by + wz * bz) / bb if bb > 0.0 else 0.0
    tt = min(max(tt, 0.0), 1.0)
    ex, ey, ez = wx - tt * bx, wy - tt * by, wz - tt * bz
    return ex * ex + ey * ey + ez * ez


@njit_noalloc
def _capsule_bound(px: float, py: float, pz: float, v: FloatArray, group: int, k: int) -> float:
    """Lower bound (m) of the distance from p to a piece of the polyline, from its capsule.

    The capsule is node ``k`` of the group of capsules at ``v[group]`` (``v`` flat): the chord
    from the piece's first vertex ``a`` to its last, ``a + b``, 1/|b|² (0 for a point) and the
    radius, the largest distance of the piece's vertices from the chord (hence of the whole
    piece: the distance to a segment is convex).
    """
    g = group + k
    wx, wy, wz = px - v[g + _AX], py - v[g + _AY], pz - v[g + _AZ]
    bx, by, bz = v[g + _BX], v[g + _BY], v[g + _BZ]
    tt = min(max((wx * bx + wy * by + wz * bz) * v[g + _INV], 0.0), 1.0)
    ex, ey, ez = wx - tt * bx, wy - tt * by, wz - tt * bz
    return math.sqrt(ex * ex + ey * ey + ez * ez) - v[g + _RADIUS] - _PRUNE_SLACK


@njit_noalloc
def _near_capsules(px: float, py: float, pz: float, v: FloatArray, group: int, count: int, best: float) -> int:
    """Bit mask of the first ``count`` capsules of the group at ``v[group]`` that lie nearer to
    p than ``best`` (m): those not pruned. The test of :func:`_capsule_bound` ``< best`` without
    a square root, for the 8 capsules at once (SIMD lanes: no branch per capsule)."""
    g = v[group : group + _FAN * _FIELDS]  # indices from 0 up: no wrap-around of negative ones
    mask = 0
    for k in range(count):  # not a constant count: LLVM would unroll the loop instead of vectorizing it
        wx, wy, wz = px - g[k + _AX], py - g[k + _AY], pz - g[k + _AZ]
        bx, by, bz = g[k + _BX], g[k + _BY], g[k + _BZ]
        tt = min(max((wx * bx + wy * by + wz * bz) * g[k + _INV], 0.0), 1.0)
        ex, ey, ez = wx - tt * bx, wy - tt * by, wz - tt * bz
        reach = best + g[k + _RADIUS] + _PRUNE_SLACK
        mask |= (1 if ex * ex + ey * ey + ez * ez < reach * reach else 0) << k
    return mask


@njit_noalloc_using()  # calls float_bits (this module's cache does not see an edit of _numba's)
def _chunk_bits(px: float, py: float, pz: float, v: FloatArray, start: int, n_seg: int, c: int) -> int:
    """The smallest squared distance (m²) from p to the segments of chunk c, as its bits
    (:func:`~cspr_gym._numba.float_bits`: the integer minimum runs in SIMD lanes)."""
    first = start + 4 * _CHUNK_ROWS * c
    chunk = v[first : first + 4 * _CHUNK_ROWS]  # indices from 0 up: no wrap-around of negative ones
    smallest = float_bits(math.inf)
    for j in range(min(_CHUNK, n_seg - c * _CHUNK)):
        smallest = min(smallest, float_bits(_segment_distance2(px, py, pz, chunk, j)))
    return smallest


@njit_noalloc
def _lowest_bound(px: float, py: float, pz: float, v: FloatArray, groups: int, count: int) -> int:
    """Which of the ``count`` capsules stored in groups from ``v[groups]`` on has the smallest bound."""
    best, lowest = 0, math.inf
    for k in range(count):
        lb = _capsule_bound(px, py, pz, v, groups + 4 * _GROUP_ROWS * (k // _FAN), k % _FAN)
        if lb < lowest:
            best, lowest = k, lb
    return best


@njit_noalloc_using()  # calls rows_view and bits_float (as _chunk_bits)
def polyline_distance(
    px: float, py: float, pz: float, data: FloatArray, start: int, n_vertices: int, hint: int
) -> tuple[float, int]:
    """Exact distance (m) from point p to the polyline packed at ``data[start:]`` (see
    :class:`Polyline`; ``data`` in its rows of 4 floats or flat, ``data.reshape(data.size)``,
    ``start`` counted in rows either way), and the chunk that holds its nearest segment.

    Branch and bound over three levels of bounding capsules: a seed chunk gives a first distance,
    then every node whose bound is not below it is skipped (8 siblings tested at once). The seed
    is ``hint`` if it is a valid chunk (e.g. the nearest chunk of the previous step: it only
    saves work), else the chunk reached by always descending into the node with the smallest
    bound. The answer is the brute force's over all segments (the bounds keep a slack of 1e-12
    m; the square root of the smallest squared distance is exactly the smallest distance).
    """
    n_seg = n_vertices - 1
    v = rows_view(data, 0, 1, data.size)[0]  # flat, without numba's reshape (a call into its C helper)
    base = 4 * start
    if n_seg == 0:
        dx, dy, dz = px - v[base], py - v[base + _SPAN], pz - v[base + 2 * _SPAN]
        return math.sqrt(dx * dx + dy * dy + dz * dz), 0
    n_chunks, n_mids, n_tops = _tree_sizes(n_vertices)
    # the groups of chunks (one per middle node), of middle nodes (one per top node), of top nodes
    chunks = base + 4 * _CHUNK_ROWS * n_chunks
    mids = chunks + 4 * _GROUP_ROWS * n_mids
    tops = mids + 4 * _GROUP_ROWS * n_tops
    size = 4 * _GROUP_ROWS
    c_seed = hint
    if not 0 <= hint < n_chunks:
        t = _lowest_bound(px, py, pz, v, tops, n_tops)
        m = _FAN * t + _lowest_bound(px, py, pz, v, mids + size * t, min(n_mids - _FAN * t, _FAN))
        c_seed = _FAN * m + _lowest_bound(px, py, pz, v, chunks + size * m, min(n_chunks - _FAN * m, _FAN))
    best_bits = _chunk_bits(px, py, pz, v, base, n_seg, c_seed)
    best = math.sqrt(bits_float(best_bits))
    nearest = c_seed
    # The seed's own group of middle nodes and of chunks are tested first, against the seed's
    # distance: their addresses are known, so these tests and the top nodes' run at once
    # instead of each waiting for the test above it. (Tested later, against what was found
    # on the way, they could only prune more: never a nearer chunk.)
    m_seed, t_seed = c_seed // _FAN, c_seed // (_FAN * _FAN)
    own_mids = _near_capsules(px, py, pz, v, mids + size * t_seed, min(n_mids - _FAN * t_seed, _FAN), best)
    own_chunks = _near_capsules(px, py, pz, v, chunks + size * m_seed, min(n_chunks - _FAN * m_seed, _FAN), best)
    own_chunks &= ~(1 << (c_seed - _FAN * m_seed))  # the seed is done
    for tg in range((n_tops + _FAN - 1) // _FAN):
        near_tops = _near_capsules(px, py, pz, v, tops + size * tg, min(n_tops - _FAN * tg, _FAN), best)
        while near_tops:  # the nodes not pruned, in order: the lowest bit, then clear it
            t = _FAN * tg + _LOWEST_BIT[near_tops]
            near_tops &= near_tops - 1
            near_mids = own_mids
            if t != t_seed:
                near_mids = _near_capsules(px, py, pz, v, mids + size * t, min(n_mids - _FAN * t, _FAN), best)
            while near_mids:
                m = _FAN * t + _LOWEST_BIT[near_mids]
                near_mids &= near_mids - 1
                near = own_chunks
                if m != m_seed:
                    near = _near_capsules(px, py, pz, v, chunks + size * m, min(n_chunks - _FAN * m, _FAN), best)
                while near:
                    c = _FAN * m + _LOWEST_BIT[near]
                    near &= near - 1
                    bits = _chunk_bits(px, py, pz, v, base, n_seg, c)
                    if bits < best_bits:
                        best_bits = bits
                        best = math.sqrt(bits_float(best_bits))
                        nearest = c
    return best, nearest


@njit_noalloc_using()  # calls polyline_distance (as _chunk_bits)
def _polyline_distances(points: FloatArray, data: FloatArray, n_vertices: int, out: FloatArray) -> None:
    """Distance of each point (rows of ``points``) to the polyline packed in ``data``."""
    for k in range(points.shape[0]):
        out[k] = polyline_distance(points[k, 0], points[k, 1], points[k, 2], data, 0, n_vertices, -1)[0]


@njit_noalloc
def _write_capsule(v: FloatArray, first: int, last: int, tree: FloatArray, group: int, k: int) -> None:
    """The capsule (see :func:`_capsule_bound`) of vertices ``v[first]`` to ``v[last]`` as node
    ``k`` of the group at ``tree[group]`` (flat): the chord from the first to the last vertex,
    1/|chord|² (0 for a point), and the largest distance of the vertices from it."""
    ax, ay, az = v[first, 0], v[first, 1], v[first, 2]
    cx, cy, cz = v[last, 0] - ax, v[last, 1] - ay, v[last, 2] - az
    bb = cx * cx + cy * cy + cz * cz
    inv = 1.0 / bb if bb > 0.0 else 0.0
    radius = 0.0
    for j in range(first, last + 1):
        wx, wy, wz = v[j, 0] - ax, v[j, 1] - ay, v[j, 2] - az
        t = min(max((wx * cx + wy * cy + wz * cz) * inv, 0.0), 1.0)
        ex, ey, ez = wx - t * cx, wy - t * cy, wz - t * cz
        radius = max(radius, math.sqrt(ex * ex + ey * ey + ez * ez))
    g = group + k
    tree[g + _AX], tree[g + _AY], tree[g + _AZ] = ax, ay, az
    tree[g + _BX], tree[g + _BY], tree[g + _BZ] = cx, cy, cz
    tree[g + _INV], tree[g + _RADIUS] = inv, radius


@njit_noalloc
def _pack_polyline(v: FloatArray, packed: FloatArray) -> None:
    """The chunks' vertices and the three levels of capsules of :class:`Polyline` into
    ``packed`` (zeros beforehand: the unused places of the last chunk and group stay zero)."""
    n_vertices = v.shape[0]
    n_seg = n_vertices - 1
    flat = packed.reshape(packed.size)
    n_chunks = _tree_sizes(n_vertices)[0]
    for c in range(n_chunks):
        for j in range(min(_SPAN, n_vertices - c * _CHUNK)):
            for a in range(3):
                flat[4 * _CHUNK_ROWS * c + a * _SPAN + j] = v[c * _CHUNK + j, a]
    group = 4 * _CHUNK_ROWS * n_chunks
    size = _CHUNK
    for _ in range(3):  # chunks, middle nodes, top nodes
        count = (n_seg + size - 1) // size
        for k in range(count):
            _write_capsule(
                v, k * size, min((k + 1) * size, n_seg), flat, group + 4 * _GROUP_ROWS * (k // _FAN), k % _FAN
            )
        group += 4 * _GROUP_ROWS * ((count + _FAN - 1) // _FAN)
        size *= _FAN


class Polyline:
    """A geometric path as a fine polyline, with the exact point-to-path distance.

    ``packed`` holds it for the compiled kernels, in rows of 4 floats: the vertices of each
    chunk of 16 segments (its 17 vertices, coordinate by coordinate, in 13 rows), then the
    capsule tree (see :func:`_capsule_bound`) in groups of 8 sibling nodes, 16 rows each: the
    chunks, the middle nodes of 8 chunks, the top nodes of 8 middle nodes;
    :func:`polyline_distance` reads it. It is built when first needed.
    """

    def __init__(self, vertices: ArrayLike) -> None:
        v = np.ascontiguousarray(vertices, dtype=float)
        if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 1:
            raise ValueError(f"vertices must be an (M, 3) array with M >= 1, got shape {v.shape}")
        self.vertices = v
        self._packed: FloatArray | None = None

    @property
    def packed(self) -> FloatArray:
        """The vertices and the capsule tree in rows of 4 floats (see the class)."""
        if self._packed is None:
            v = self.vertices
            sizes = _tree_sizes(v.shape[0])
            groups = sum((n + _FAN - 1) // _FAN for n in sizes)
            packed = np.zeros((_CHUNK_ROWS * sizes[0] + _GROUP_ROWS * groups, 4))
            _pack_polyline(v, packed)
            self._packed = packed
        return self._packed

    def distance(self, points: ArrayLike) -> FloatArray:
        """Distance (m) from each point (``(3,)`` or ``(N, 3)``) to the nearest point of the path."""
        pts = np.asarray(points, dtype=float)
        flat = np.ascontiguousarray(pts.reshape(-1, 3))
        d = np.empty(flat.shape[0])
        _polyline_distances(flat, self.packed, self.vertices.shape[0], d)
        return d.reshape(pts.shape[:-1])


# --- timing law ---------------------------------------------------------------------------


def quintic_timing(tau: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """5th-degree timing law s(τ) = 10τ³ - 15τ⁴ + 6τ⁵ on τ ∈ [0, 1] and its τ-derivatives.

    Rest to rest: s' and s'' vanish at both ends.
    """
    t = np.clip(tau, 0.0, 1.0)
    s = _quintic(t)
    ds = 30.0 * t**2 * (1.0 - t) ** 2
    dds = 60.0 * t * (1.0 - t) * (1.0 - 2.0 * t)
    return s, ds, dds


def quintic_position(tau: FloatArray) -> FloatArray:
    """s(τ) of :func:`quintic_timing` alone (the same numbers)."""
    return _quintic(np.clip(tau, 0.0, 1.0))


def _quintic(t: FloatArray) -> FloatArray:
    return t**3 * (10.0 - 15.0 * t + 6.0 * t**2)  # type: ignore[no-any-return]


# --- references ---------------------------------------------------------------------------


class Reference(ABC):
    """A reference motion of the mass. Times in s, positions in m.

    ``sample(t)`` accepts a scalar or an array of times; before 0 and after ``duration`` the
    reference holds its end points.
    """

    name: str
    #: Length of the episode that tracks this reference (s).
    duration: float
    #: Where the mass starts, at rest (m).
    initial_position: FloatArray
    #: The geometric path, for the contour error.
    path: Polyline
    #: Time at which the motion starts and ends (s); the rest of the episode is rest.
    motion_start: float = 0.0
    motion_end: float = 0.0
    #: For a step: its initial and final value, else None.
    step_from: FloatArray | None = None
    step_to: FloatArray | None = None
    #: For a straight line: (point, unit direction) of the infinite line, else None.
    line: tuple[FloatArray, FloatArray] | None = None
    #: The workspace the reference was last found inside (:meth:`check_inside`).
    _inside_of: Workspace | None = None
    #: Whether an env keeps this reference's tables (its sampled table, its packed path) once no
    #: robot tracks it any more, for episodes that come back to it (a pool of training paths).
    keep_rows: bool = False

    @abstractmethod
    def sample(self, t: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Position, velocity, acceleration at time(s) t, each ``(..., 3)``."""

    def positions(self, t: ArrayLike) -> FloatArray:
        """Position at time(s) t, ``(..., 3)``: the first of :meth:`sample` (which a subclass may
        compute alone, faster)."""
        return self.sample(t)[0]

    def check_inside(self, workspace: Workspace) -> None:
        """Raise ValueError if the reference ever leaves ``workspace``.

        A reference does not change once built (the envs keep its sampled tables too), so a
        passed check is remembered for that workspace: the env's check of a path that was
        checked when it was drawn costs nothing.
        """
        if self._inside_of is workspace or self._inside_of == workspace:
            return
        low, high = workspace.low, workspace.high
        timed = None
        if not self._positions_inside(low, high):  # not sure: the positions every millisecond or so decide
            timed = self.positions(np.linspace(0.0, self.duration, max(int(self.duration / 1e-3), 2)))
        for pts in (timed, self.path.vertices, self.initial_position[None]):
            if pts is None:
                continue
            k = _first_outside(np.ascontiguousarray(pts, dtype=np.float64), low, high)
            if k < 0:  # all inside, so all finite
                continue
            if not np.all(np.isfinite(pts)):
                raise ValueError(f"reference {self.name!r} is not finite (NaN or inf) at some time or path point")
            bad = pts[k]
            raise ValueError(
                f"reference {self.name!r} leaves the workspace at {np.round(bad, 4).tolist()} m; "
                f"the workspace is x in [{workspace.x_min}, {workspace.x_max}], "
                f"y in [{workspace.y_min}, {workspace.y_max}], z in [{workspace.z_min}, {workspace.z_max}]"
            )
        try:
            self._inside_of = workspace
        except AttributeError:  # a subclass with __slots__: checked every time
            pass

    def _positions_inside(self, low: FloatArray, high: FloatArray) -> bool:
        """True if the reference's positions at every time are surely inside the box [low, high]
        (m), known without evaluating them (e.g. from a box that holds the whole curve, at least
        :data:`CHECK_MARGIN` inside); False: not known, so :meth:`check_inside` evaluates the
        positions every millisecond or so. The base class knows nothing; subclasses that can, do."""
        return False

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, duration={self.duration})"


#: How far inside the workspace (m) a box that holds a reference's whole path must be for the
#: workspace check to pass its positions without evaluating them (Reference._positions_inside).
#: The positions numpy computes are points of the path up to rounding (a few 1e-16 m here), far
#: below it: a path whose box is that far inside passes the check evaluated point by point too,
#: so the check decides as it did (the paths of the same seed are the same).
CHECK_MARGIN = 1e-9


def box_inside(lo: ArrayLike, hi: ArrayLike, low: ArrayLike, high: ArrayLike) -> bool:
    """True if the box [lo, hi] lies :data:`CHECK_MARGIN` inside the box [low, high] (m) (False
    for NaN)."""
    values = (np.ravel(lo).tolist(), np.ravel(hi).tolist(), np.ravel(low).tolist(), np.ravel(high).tolist())
    corners = zip(*values, strict=True)
    return all(a >= la + CHECK_MARGIN and b <= hb - CHECK_MARGIN for a, b, la, hb in corners)


@njit_noalloc
def _first_outside(points: FloatArray, low: FloatArray, high: FloatArray) -> int:
    """Index of the first point (row) outside the box [low, high] (bounds included; NaN is
    outside), or -1: :meth:`Workspace.contains` for a check that stops at the first one."""
    x0, y0, z0, x1, y1, z1 = low[0], low[1], low[2], high[0], high[1], high[2]
    for k in range(points.shape[0]):
        x, y, z = points[k, 0], points[k, 1], points[k, 2]
        if not (x >= x0 and x <= x1 and y >= y0 and y <= y1 and z >= z0 and z <= z1):
            return k
    return -1


def _point(value: ArrayLike, name: str) -> FloatArray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be a finite 3-D point (m), got {value!r}")
    return arr


def _positive_time(value: float, name: str, allow_zero: bool = False) -> float:
    v = float(value)
    if not math.isfinite(v) or v < 0.0 or (v == 0.0 and not allow_zero):
        raise ValueError(f"{name} must be a {'non-negative' if allow_zero else 'positive'} time (s), got {value!r}")
    return v


class Hold(Reference):
    """Hold a fixed point for ``duration`` s."""

    def __init__(
        self,
        point: ArrayLike = (0.0, 0.0, -0.5),
        duration: float = 3.0,
        workspace: Workspace | None = None,
        name: str = "hold",
    ) -> None:
        self.name = name
        self.point = _point(point, "point")
        self.duration = _positive_time(duration, "duration")
        self.initial_position = self.point.copy()
        self.path = Polyline(self.point[None])
        self.check_inside(workspace or RobotParams().workspace)

    def sample(self, t: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Position, velocity, acceleration at time(s) t, each ``(..., 3)``."""
        shape = np.shape(t) + (3,)
        return np.broadcast_to(self.point, shape).copy(), np.zeros(shape), np.zeros(shape)

    def _positions_inside(self, low: FloatArray, high: FloatArray) -> bool:
        return bool(np.all((self.point >= low) & (self.point <= high)))  # the one position, exactly


class Step(Reference):
    """Position step: the mass rests at ``start``; at t = 0 the reference jumps to ``target``.

    Paper, Test 1: a descending step along z; the size is not stated. The default 1 m descent
    from (0, 0, -0.5) to (0, 0, -1.5) fits the reported rise and settling times; 3 s long.
    The reference's velocity and acceleration are zero (the step is not a feasible motion).
    """

    def __init__(
        self,
        start: ArrayLike = (0.0, 0.0, -0.5),
        target: ArrayLike = (0.0, 0.0, -1.5),
        duration: float = 3.0,
        workspace: Workspace | None = None,
        name: str = "step",
    ) -> None:
        self.name = name
        self.step_from = _point(start, "start")
        self.step_to = _point(target, "target")
        self.duration = _positive_time(duration, "duration")
        self.initial_position = self.step_from.copy()
        self.path = Polyline(np.linspace(self.step_from, self.step_to, 2))
        self.motion_start, self.motion_end = 0.0, self.duration
        self.check_inside(workspace or RobotParams().workspace)

    def sample(self, t: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Position, velocity, acceleration at time(s) t, each ``(..., 3)``."""
        assert self.step_to is not None
        shape = np.shape(t) + (3,)
        return np.broadcast_to(self.step_to, shape).copy(), np.zeros(shape), np.zeros(shape)

    def _positions_inside(self, low: FloatArray, high: FloatArray) -> bool:
        point = np.asarray(self.step_to)  # the one position, compared exactly
        return bool(np.all((point >= low) & (point <= high)))


CurveFn = Callable[[FloatArray], tuple[FloatArray, FloatArray, FloatArray]]


class TimedPath(Reference):
    """A geometric curve c(s), s ∈ [0, 1], run with the 5th-degree timing law and rests.

    ``curve(s)`` returns c(s), dc/ds and d²c/ds², each ``(..., 3)`` (and, if the curve has a
    ``position(s)`` method, that gives c(s) alone). Then p = c(s), ṗ = c'·ṡ,
    p̈ = c''·ṡ² + c'·s̈ with s = s(τ), τ = (t - rest_before)/motion_time. The geometric path is
    built when first needed. ``check_workspace=False`` skips the workspace check (the caller
    then calls :meth:`check_inside` itself, e.g. after cheaper tests). A curve with a
    ``bounds()`` method (the low and high corner of a box that holds c(s) for every s in [0, 1])
    passes the check's positions without their evaluation where that box lies
    :data:`CHECK_MARGIN` inside the workspace.
    """

    def __init__(
        self,
        curve: CurveFn,
        motion_time: float,
        rest_before: float = 1.0,
        rest_after: float = 1.0,
        workspace: Workspace | None = None,
        name: str = "path",
        *,
        check_workspace: bool = True,
    ) -> None:
        self.name = name
        self.curve = curve
        self.motion_time = _positive_time(motion_time, "motion_time")
        self.rest_before = _positive_time(rest_before, "rest_before", allow_zero=True)
        self.rest_after = _positive_time(rest_after, "rest_after", allow_zero=True)
        self.duration = self.rest_before + self.motion_time + self.rest_after
        self.motion_start = self.rest_before
        self.motion_end = self.rest_before + self.motion_time
        self._path: Polyline | None = None
        self.initial_position = self._curve_positions(np.zeros(1))[0]  # c(0) alone (the same numbers)
        if check_workspace:
            self.check_inside(workspace or RobotParams().workspace)

    @property
    def path(self) -> Polyline:
        """The geometric path: the curve at ``PATH_RESOLUTION`` evenly spaced s (built on first use)."""
        if self._path is None:
            self._path = Polyline(self._curve_positions(np.linspace(0.0, 1.0, PATH_RESOLUTION)))
        return self._path

    @path.setter
    def path(self, value: Polyline) -> None:
        self._path = value

    def _curve_positions(self, s: FloatArray) -> FloatArray:
        position = getattr(self.curve, "position", None)
        return position(s) if callable(position) else self.curve(s)[0]

    def sample(self, t: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Position, velocity, acceleration at time(s) t, each ``(..., 3)``."""
        tt = np.asarray(t, dtype=float)
        tau = (tt - self.rest_before) / self.motion_time
        s, ds, dds = quintic_timing(tau)
        c, dc, ddc = self.curve(s)
        sdot, sddot = ds / self.motion_time, dds / self.motion_time**2
        if dc.shape != sdot.shape + (3,) or ddc.shape != dc.shape:  # a curve of other shapes: numpy broadcasts
            return c, dc * sdot[..., None], ddc * sdot[..., None] ** 2 + dc * sddot[..., None]
        v, a = np.empty(dc.shape), np.empty(dc.shape)
        rows = (np.ascontiguousarray(x, dtype=np.float64).reshape(-1, 3) for x in (dc, ddc, v, a))
        dc_rows, ddc_rows, v_rows, a_rows = rows  # v's and a's rows are views: the kernel fills v and a
        _chain_rule(dc_rows, ddc_rows, sdot.reshape(-1), sddot.reshape(-1), v_rows, a_rows)
        return c, v, a

    def positions(self, t: ArrayLike) -> FloatArray:
        """Position at time(s) t, ``(..., 3)`` (the curve's positions only)."""
        tau = (np.asarray(t, dtype=float) - self.rest_before) / self.motion_time
        return self._curve_positions(quintic_position(tau))

    def motion_rows(self, times: FloatArray) -> tuple[FloatArray, FloatArray] | None:
        """Position and acceleration (m, m/s², (K, 3)) at the (K,) ``times`` (s), evaluated
        compiled (:func:`_spline_motion`; rounding as compiled code does, not as :meth:`sample`),
        for a spline; None for other curves."""
        curve = self.curve
        if type(curve) is not SplineCurve:
            return None
        t = np.ascontiguousarray(times, dtype=np.float64)
        p, a = np.empty((t.shape[0], 3)), np.empty((t.shape[0], 3))
        timing = np.array([self.rest_before, self.motion_time])
        _spline_motion(*curve._coefficients, curve._breaks, timing, t, p, a)
        return p, a

    def _positions_inside(self, low: FloatArray, high: FloatArray) -> bool:
        # the positions are points of the curve: inside if a box that holds the curve is
        bounds = getattr(self.curve, "bounds", None)
        if not callable(bounds):
            return False
        lo, hi = bounds()
        return box_inside(lo, hi, low, high)


def _plane_rows(scale: float, x: ArrayLike, y: ArrayLike, centre: ArrayLike | None = None) -> FloatArray:
    """``[centre +] scale * numpy.stack([x, y, zeros], axis=-1)`` (``(..., 3)``) with numpy's
    arithmetic, so the same bits, in one compiled pass (numpy broadcasts the centre over the rows
    of 3 one row at a time, which cost a circle's 8,001 path vertices some 0.2 ms)."""
    xs, ys = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    out = np.empty(xs.shape + (3,))
    offset = np.zeros(3) if centre is None else np.asarray(centre, dtype=np.float64)
    _plane_kernel(float(scale), np.ascontiguousarray(xs).reshape(-1), np.ascontiguousarray(ys).reshape(-1),
                  offset, centre is not None, out.reshape(-1, 3))  # fmt: skip
    return out


@njit_noalloc
def _plane_kernel(
    scale: float, x: FloatArray, y: FloatArray, centre: FloatArray, offset: bool, out: FloatArray
) -> None:
    """Row k of ``out``: scale·(x_k, y_k, 0), plus ``centre`` if ``offset`` (added after the product, as numpy does)."""
    for k in range(x.shape[0]):
        px, py, pz = scale * x[k], scale * y[k], scale * 0.0
        if offset:
            px, py, pz = centre[0] + px, centre[1] + py, centre[2] + pz
        out[k, 0], out[k, 1], out[k, 2] = px, py, pz


@njit_noalloc
def _chain_rule(
    dc: FloatArray, ddc: FloatArray, sdot: FloatArray, sddot: FloatArray, v: FloatArray, a: FloatArray
) -> None:
    """Velocity c'·ṡ and acceleration c''·ṡ² + c'·s̈ row by row (m/s, m/s²), as numpy's
    ``dc * sdot``, ``ddc * sdot**2 + dc * sddot`` over rows of 3 (``sdot**2`` is numpy's square)."""
    for k in range(dc.shape[0]):
        sd, sdd = sdot[k], sddot[k]
        sd2 = sd * sd
        for j in range(3):
            v[k, j] = dc[k, j] * sd
            a[k, j] = ddc[k, j] * sd2 + dc[k, j] * sdd


@dataclass(frozen=True)
class CircleCurve:
    """Horizontal circle, counter-clockwise seen from above (+z), from ``start_angle`` (rad)."""

    centre: tuple[float, float, float]
    radius: float
    start_angle: float
    turns: float = 1.0

    def __post_init__(self) -> None:
        _point(self.centre, "centre")
        if not (math.isfinite(self.radius) and self.radius > 0.0):
            raise ValueError(f"radius must be > 0 (m), got {self.radius!r}")

    def __call__(self, s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """c(s), dc/ds, d²c/ds² at s ∈ [0, 1]."""
        span = 2.0 * math.pi * self.turns
        phi = self.start_angle + span * np.asarray(s, dtype=float)
        cos, sin = np.cos(phi), np.sin(phi)
        p = _plane_rows(self.radius, cos, sin, self.centre)  # centre + radius·(cos, sin, 0)
        dp = _plane_rows(self.radius * span, -sin, cos)
        ddp = _plane_rows(-self.radius * span**2, cos, sin)
        return p, dp, ddp

    def position(self, s: FloatArray) -> FloatArray:
        """c(s) alone (the same numbers as the first of :meth:`__call__`)."""
        phi = self.start_angle + 2.0 * math.pi * self.turns * np.asarray(s, dtype=float)
        return _plane_rows(self.radius, np.cos(phi), np.sin(phi), self.centre)

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Low and high corner of a box that holds the curve (m): the whole circle's."""
        centre, reach = np.asarray(self.centre, dtype=float), np.array([self.radius, self.radius, 0.0])
        return centre - reach, centre + reach


@dataclass(frozen=True)
class GeronoCurve:
    """Gerono lemniscate x = α·cos φ, y = α·sin φ·cos φ (so x⁴ = α²(x² - y²)), one loop."""

    centre: tuple[float, float, float]
    alpha: float
    start_angle: float = math.pi / 2

    def __post_init__(self) -> None:
        _point(self.centre, "centre")
        if not (math.isfinite(self.alpha) and self.alpha > 0.0):
            raise ValueError(f"alpha must be > 0 (m), got {self.alpha!r}")

    def __call__(self, s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """c(s), dc/ds, d²c/ds² at s ∈ [0, 1]."""
        span, a = 2.0 * math.pi, self.alpha
        phi = self.start_angle + span * np.asarray(s, dtype=float)
        cos, sin = np.cos(phi), np.sin(phi)
        cos2, sin2 = np.cos(2 * phi), np.sin(2 * phi)
        p = _plane_rows(a, cos, 0.5 * sin2, self.centre)  # centre + α·(cos φ, sin 2φ / 2, 0)
        dp = _plane_rows(a * span, -sin, cos2)
        ddp = _plane_rows(a * span**2, -cos, -2.0 * sin2)
        return p, dp, ddp

    def position(self, s: FloatArray) -> FloatArray:
        """c(s) alone (the same numbers as the first of :meth:`__call__`)."""
        phi = self.start_angle + 2.0 * math.pi * np.asarray(s, dtype=float)
        return _plane_rows(self.alpha, np.cos(phi), 0.5 * np.sin(2 * phi), self.centre)

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Low and high corner of a box that holds the curve (m): |x - x_c| <= α, |y - y_c| <= α/2."""
        centre, reach = np.asarray(self.centre, dtype=float), np.array([self.alpha, 0.5 * self.alpha, 0.0])
        return centre - reach, centre + reach


@dataclass(frozen=True)
class LineCurve:
    """Straight segment from ``start`` to ``end`` (m)."""

    start: tuple[float, float, float]
    end: tuple[float, float, float]

    def __post_init__(self) -> None:
        a, b = _point(self.start, "start"), _point(self.end, "end")
        if np.linalg.norm(b - a) == 0.0:
            raise ValueError("start and end of a line must differ")

    def __call__(self, s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """c(s), dc/ds, d²c/ds² at s ∈ [0, 1]."""
        a, b = np.asarray(self.start, dtype=float), np.asarray(self.end, dtype=float)
        s3 = np.asarray(s, dtype=float)[..., None]
        shape = s3.shape[:-1] + (3,)
        return a + s3 * (b - a), np.broadcast_to(b - a, shape).copy(), np.zeros(shape)

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Low and high corner of a box that holds the segment (m)."""
        ends = np.array([self.start, self.end], dtype=float)
        return ends.min(axis=0), ends.max(axis=0)


class SplineCurve:
    """C² cubic spline through waypoints (m), parametrized by normalized chord length."""

    def __init__(self, waypoints: ArrayLike) -> None:
        w = np.asarray(waypoints, dtype=float)
        if w.ndim != 2 or w.shape[1] != 3 or w.shape[0] < 2 or not np.all(np.isfinite(w)):
            raise ValueError(f"waypoints must be a finite (K >= 2, 3) array, got shape {w.shape}")
        chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(w, axis=0), axis=1))])
        if np.any(np.diff(chord) <= 0.0):
            raise ValueError("consecutive waypoints must differ")
        self.waypoints = w
        # The pieces' coefficients of c, c' and c'' (scipy's PPoly layout), built and evaluated compiled.
        self._breaks = np.ascontiguousarray(chord / chord[-1])
        pieces = w.shape[0] - 1
        self._coefficients = (np.empty((4, pieces, 3)), np.empty((3, pieces, 3)), np.empty((2, pieces, 3)))
        _natural_spline(self._breaks, np.ascontiguousarray(w), *self._coefficients, np.empty((w.shape[0], 10)))

    def __call__(self, s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """c(s), dc/ds, d²c/ds² at s ∈ [0, 1]."""
        return self._evaluate(s, 0), self._evaluate(s, 1), self._evaluate(s, 2)

    def position(self, s: FloatArray) -> FloatArray:
        """c(s) at s ∈ [0, 1] alone."""
        return self._evaluate(s, 0)

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Low and high corner of a box that holds the curve (m): each cubic piece lies in the convex
        hull of its four Bézier control points (:func:`_spline_box`)."""
        box = np.empty((2, 3))
        _spline_box(self._coefficients[0], self._breaks, box)
        return box[0], box[1]

    def _evaluate(self, s: FloatArray, derivative: int) -> FloatArray:
        arr = np.asarray(s, dtype=np.float64)
        flat = np.ascontiguousarray(arr.ravel())
        values = np.empty((flat.shape[0], 3))
        _piecewise_polynomial(self._coefficients[derivative], self._breaks, flat, values)
        return values.reshape(arr.shape + (3,))


@njit_noalloc
def _spline_motion(
    c: FloatArray, d1: FloatArray, d2: FloatArray, breaks: FloatArray, timing: FloatArray, times: FloatArray,
    p: FloatArray, a: FloatArray,
) -> None:  # fmt: skip
    """Row k: the position ``p[k]`` (m) and acceleration ``a[k]`` (m/s²) at ``times[k]`` (s) of a
    :class:`TimedPath` on a spline (the cubic pieces ``c`` of c(s), ``d1`` of c', ``d2`` of c''
    between ``breaks``; ``timing``: rest before, motion time (s)), with the 5th-degree law of
    :func:`quintic_timing`: p = c(s), p̈ = c''·ṡ² + c'·s̈, the pieces by Horner's rule."""
    rest, motion = timing[0], timing[1]
    last = breaks.shape[0] - 2
    for k in range(times.shape[0]):
        tau = min(max((times[k] - rest) / motion, 0.0), 1.0)
        s = tau * tau * tau * (10.0 - 15.0 * tau + 6.0 * tau * tau)
        sdot = 30.0 * tau * tau * (1.0 - tau) * (1.0 - tau) / motion
        sddot = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau) / (motion * motion)
        i = 0
        while i < last and s >= breaks[i + 1]:
            i += 1
        d = s - breaks[i]
        for axis in range(3):
            p[k, axis] = ((c[0, i, axis] * d + c[1, i, axis]) * d + c[2, i, axis]) * d + c[3, i, axis]
            slope = (d1[0, i, axis] * d + d1[1, i, axis]) * d + d1[2, i, axis]
            a[k, axis] = (d2[0, i, axis] * d + d2[1, i, axis]) * sdot * sdot + slope * sddot


@njit_noalloc
def _spline_box(c: FloatArray, breaks: FloatArray, box: FloatArray) -> None:
    """``box[0]``, ``box[1]``: the low and high corner of the Bézier control points of the cubic
    pieces ``c`` (scipy's ``PPoly`` layout) between ``breaks``: a box that holds the curve."""
    for a in range(3):
        box[0, a], box[1, a] = math.inf, -math.inf
    for i in range(c.shape[1]):
        h = breaks[i + 1] - breaks[i]
        for a in range(3):  # the piece e + c·d + b·d² + a·d³, d = h·u, in Bernstein form
            e, lin, quad = c[3, i, a], c[2, i, a] * h, c[1, i, a] * h * h
            for point in (e, e + lin / 3.0, e + 2.0 * lin / 3.0 + quad / 3.0, e + lin + quad + c[0, i, a] * h * h * h):
                box[0, a] = min(box[0, a], point)
                box[1, a] = max(box[1, a], point)


@njit_noalloc
def _natural_spline(
    x: FloatArray, y: FloatArray, c: FloatArray, d1: FloatArray, d2: FloatArray, work: FloatArray
) -> None:
    """The natural cubic spline through the points ``y`` (n, 3) at the increasing ``x`` (n >= 3):
    the coefficients of the pieces of c, c' and c'' in scipy's ``PPoly`` layout (``c``: (4, n - 1,
    3), ``d1``: (3, n - 1, 3), ``d2``: (2, n - 1, 3)); ``work``: (n, 10) scratch.

    The arithmetic of ``scipy.interpolate.CubicSpline(x, y, bc_type="natural")`` and its
    ``derivative(1)``, ``derivative(2)``, operation for operation, so the same bits
    (tests/test_references.py compares them): the slopes s_i solve the tridiagonal system
    dx_i·s_(i-1) + 2(dx_(i-1) + dx_i)·s_i + dx_(i-1)·s_(i+1) = 3(dx_i·m_(i-1) + dx_(i-1)·m_i)
    (m the chord slopes), with 2dx_0·s_0 + dx_0·s_1 = 3(y_1 - y_0) and its mirror at the end,
    solved as LAPACK's ``dgtsv`` does (Gaussian elimination with partial pivoting), then the
    cubic Hermite pieces.
    """
    n = x.shape[0]
    dl, d, du, dx = work[:, 0], work[:, 1], work[:, 2], work[:, 3]
    b, slope = work[:, 4:7], work[:, 7:10]
    for i in range(n - 1):
        dx[i] = x[i + 1] - x[i]
        for a in range(3):
            slope[i, a] = (y[i + 1, a] - y[i, a]) / dx[i]
    for i in range(1, n - 1):
        d[i] = 2.0 * (dx[i - 1] + dx[i])
        du[i] = dx[i - 1]
        dl[i - 1] = dx[i]
        for a in range(3):
            b[i, a] = 3.0 * (dx[i] * slope[i - 1, a] + dx[i - 1] * slope[i, a])
    d[0], du[0] = 2.0 * dx[0], dx[0]
    d[n - 1], dl[n - 2] = 2.0 * dx[n - 2], dx[n - 2]
    for a in range(3):  # the natural ends, y'' = 0, as scipy writes them (-0.5·0·dx² + ...)
        b[0, a] = -0.0 + 3.0 * (y[1, a] - y[0, a])
        b[n - 1, a] = 0.0 + 3.0 * (y[n - 1, a] - y[n - 2, a])
    for i in range(n - 1):  # dgtsv's elimination
        if abs(d[i]) >= abs(dl[i]):
            fact = dl[i] / d[i]
            d[i + 1] = d[i + 1] - fact * du[i]
            for a in range(3):
                b[i + 1, a] = b[i + 1, a] - fact * b[i, a]
            if i < n - 2:
                dl[i] = 0.0
        else:  # interchange rows i and i + 1
            fact = d[i] / dl[i]
            d[i] = dl[i]
            temp = d[i + 1]
            d[i + 1] = du[i] - fact * temp
            if i < n - 2:
                dl[i] = du[i + 1]
                du[i + 1] = -fact * dl[i]
            du[i] = temp
            for a in range(3):
                temp = b[i, a]
                b[i, a] = b[i + 1, a]
                b[i + 1, a] = temp - fact * b[i + 1, a]
    for a in range(3):  # dgtsv's back substitution
        b[n - 1, a] = b[n - 1, a] / d[n - 1]
        b[n - 2, a] = (b[n - 2, a] - du[n - 2] * b[n - 1, a]) / d[n - 2]
        for i in range(n - 3, -1, -1):
            b[i, a] = (b[i, a] - du[i] * b[i + 1, a] - dl[i] * b[i + 2, a]) / d[i]
    for i in range(n - 1):  # scipy's CubicHermiteSpline pieces, then PPoly.derivative's factors
        for a in range(3):
            t = (b[i, a] + b[i + 1, a] - 2.0 * slope[i, a]) / dx[i]
            c[0, i, a] = t / dx[i]
            c[1, i, a] = (slope[i, a] - b[i, a]) / dx[i] - t
            c[2, i, a] = b[i, a]
            c[3, i, a] = y[i, a]
            d1[0, i, a], d1[1, i, a], d1[2, i, a] = c[0, i, a] * 3.0, c[1, i, a] * 2.0, c[2, i, a] * 1.0
            d2[0, i, a], d2[1, i, a] = c[0, i, a] * 6.0, c[1, i, a] * 2.0


@njit_noalloc
def _piecewise_polynomial(c: FloatArray, breaks: FloatArray, s: FloatArray, out: FloatArray) -> None:
    """``out[k]`` = the piecewise polynomial of coefficients ``c`` (degree, piece, axis; highest
    degree first, as scipy's ``PPoly.c``) on the pieces between ``breaks``, at ``s[k]``.

    The same arithmetic as ``PPoly.__call__`` (so the same bits): the piece i with
    breaks[i] <= s < breaks[i + 1] (the last one from the last break on, the first one below
    the first break), then Σ_j c[degree - j]·(s - breaks[i])^j summed from j = 0 up, the powers
    by repeated products.
    """
    last = breaks.shape[0] - 2
    degree = c.shape[0] - 1
    for k in range(s.shape[0]):
        x = s[k]
        i = 0
        while i < last and x >= breaks[i + 1]:
            i += 1
        d = x - breaks[i]
        vx, vy, vz = 0.0, 0.0, 0.0
        z = 1.0
        for j in range(degree + 1):
            vx = vx + c[degree - j, i, 0] * z
            vy = vy + c[degree - j, i, 1] * z
            vz = vz + c[degree - j, i, 2] * z
            if j < degree:
                z *= d
        out[k, 0], out[k, 1], out[k, 2] = vx, vy, vz


def circle(workspace: Workspace | None = None) -> TimedPath:
    """Paper, Test 2: radius 0.4 m, 5 s, 5th-degree law. Gaps filled: horizontal, centre
    (0, 0, -0.5), start (0, 0.4, -0.5), one counter-clockwise turn; 1 s rest before and after."""
    return TimedPath(CircleCurve((0.0, 0.0, -0.5), 0.4, math.pi / 2), 5.0, 1.0, 1.0, workspace, "circle")


def lemniscate(workspace: Workspace | None = None) -> TimedPath:
    """Paper, Test 3: Gerono lemniscate at z = -0.5, α = 0.35 m (Δx = 2α, Δy = α; the paper's
    Eq. 16 misses a square), from the crossing φ = π/2, one loop in 5 s, 1 s rests."""
    return TimedPath(GeronoCurve((0.0, 0.0, -0.5), 0.35), 5.0, 1.0, 1.0, workspace, "lemniscate")


def line(workspace: Workspace | None = None) -> TimedPath:
    """Paper, Test 4: from [-0.1, -0.1, -1] to [0.4, 0.4, -0.5] m in 3 s, 5th-degree law, 1 s rests."""
    a, b = np.array([-0.1, -0.1, -1.0]), np.array([0.4, 0.4, -0.5])
    ref = TimedPath(LineCurve((-0.1, -0.1, -1.0), (0.4, 0.4, -0.5)), 3.0, 1.0, 1.0, workspace, "line")
    ref.line = (a, (b - a) / np.linalg.norm(b - a))
    return ref


def step(workspace: Workspace | None = None) -> Step:
    """Paper, Test 1 (see :class:`Step`)."""
    return Step(workspace=workspace)


def hold(workspace: Workspace | None = None) -> Hold:
    """Hold (0, 0, -0.5) for 3 s."""
    return Hold(workspace=workspace)


#: The named references; ``make_reference`` looks names up here. Add new ones in one place.
REFERENCES: dict[str, Callable[[Workspace | None], Reference]] = {
    "step": step,
    "circle": circle,
    "lemniscate": lemniscate,
    "line": line,
    "hold": hold,
}
PAPER_REFERENCES = ("step", "circle", "lemniscate", "line")


def make_reference(reference: str | Reference, params: RobotParams | None = None) -> Reference:
    """A reference by name (see ``REFERENCES``) or the object itself, checked against the workspace."""
    ws = (params or RobotParams()).workspace
    if isinstance(reference, Reference):
        reference.check_inside(ws)
        return reference
    if isinstance(reference, str):
        if reference.startswith("random-"):
            try:
                seed = int(reference.removeprefix("random-"))
            except ValueError:
                seed = -1
            if seed < 0:
                raise ValueError(
                    f"random reference name must be 'random-<seed>', got {reference!r}; expected an integer seed >= 0"
                )
            return random_reference(seed, params)
        if reference in REFERENCES:
            return REFERENCES[reference](ws)
        in_family = family_reference(reference, params)  # the paths of FAMILIES, below
        if in_family is not None:
            return in_family
    raise ValueError(
        f"unknown reference {reference!r}; expected a Reference or one of {sorted(REFERENCES)} or 'random-<seed>' "
        "or a path of FAMILIES (and, as an env's reference, 'random': a new random path every reset)"
    )


# --- random smooth feasible paths ------------------------------------------------------


@dataclass(frozen=True)
class RandomPathConfig:
    """Ranges of the random paths (m, s). The box sits inside the static workspace's core."""

    n_waypoints_min: int = 3
    n_waypoints_max: int = 5
    x_range: tuple[float, float] = (-0.35, 0.35)
    y_range: tuple[float, float] = (-0.25, 0.45)
    z_range: tuple[float, float] = (-1.2, -0.4)
    motion_time_range: tuple[float, float] = (3.0, 6.0)
    rest_before: float = 1.0
    rest_after: float = 1.0
    #: Inverse-dynamics tensions must stay this far inside [T_min, T_max] (N).
    tension_margin: float = 2.0
    max_attempts: int = 200


#: How far (N) the tensions of a compiled evaluation of a path's motion must lie inside, or
#: outside, the bounds for :func:`is_feasible` to decide without numpy's. The two evaluations
#: differ by rounding only (below 1e-9 N on these paths, tests/test_references.py), so such a
#: decision is numpy's: the paths of the same seed stay the same.
FEASIBILITY_MARGIN = 1e-6


#: :func:`is_feasible` looks at every this many times first.
FEASIBILITY_STRIDE = 8


def _compiled_tension_range(reference: Reference, times: FloatArray, params: RobotParams) -> tuple[float, float] | None:
    """The least and the largest inverse-dynamics tension (N) over ``times`` (s), from the
    compiled motion of a :class:`TimedPath` on a spline (numpy's ``min`` and ``max``: NaN if one
    is); None for other references."""
    motion = reference.motion_rows(times) if isinstance(reference, TimedPath) else None
    if motion is None:
        return None
    tensions = np.empty_like(motion[0])
    physics._inverse_dynamics_rows(*motion, physics._packed(params), tensions, np.empty((8, 3)))
    return float(tensions.min()), float(tensions.max())


def is_feasible(reference: Reference, params: RobotParams, margin: float = 0.0, dt: float = 5e-3) -> bool:
    """True if the inverse-dynamics tensions of the reference stay within the bounds (± margin)."""
    times = np.arange(0.0, reference.duration + dt, dt)
    low, high = params.tension_min + margin, params.tension_max - margin
    # decided by the compiled motion where its tensions are clearly in or out; every
    # FEASIBILITY_STRIDE-th time first: the rows of those times are rows of all times (each row is
    # computed alone), so a tension clearly out among them decides as all of them would, at a
    # fraction of the cost (most drawn splines are rejected, their tensions out over long stretches)
    for sample in (times[::FEASIBILITY_STRIDE], times):
        extremes = _compiled_tension_range(reference, sample, params)
        if extremes is None:
            break
        least, most = extremes
        if least < low - FEASIBILITY_MARGIN or most > high + FEASIBILITY_MARGIN:
            return False
        if sample is times:
            if least >= low + FEASIBILITY_MARGIN and most <= high - FEASIBILITY_MARGIN:
                return True
    p, _, a = reference.sample(times)
    try:
        t = inverse_dynamics_tensions(p, a, params)
    except np.linalg.LinAlgError:
        return False
    return bool(np.all(t >= params.tension_min + margin) and np.all(t <= params.tension_max - margin))


def random_reference(seed: int, params: RobotParams | None = None, config: RandomPathConfig | None = None) -> TimedPath:
    """A seeded random smooth path: a spline through random waypoints, 5th-degree timing law,
    rests at both ends; redrawn until it is inside the workspace and feasible."""
    prm = params or RobotParams()
    cfg = config or RandomPathConfig()
    rng = np.random.default_rng(seed)
    lo = np.array([cfg.x_range[0], cfg.y_range[0], cfg.z_range[0]])
    hi = np.array([cfg.x_range[1], cfg.y_range[1], cfg.z_range[1]])
    for _ in range(cfg.max_attempts):
        k = int(rng.integers(cfg.n_waypoints_min, cfg.n_waypoints_max + 1))
        waypoints = rng.uniform(lo, hi, size=(k, 3))
        if np.any(np.linalg.norm(np.diff(waypoints, axis=0), axis=1) < 0.05):
            continue
        motion_time = float(rng.uniform(*cfg.motion_time_range))
        name = f"random-{seed}"
        ref = TimedPath(
            SplineCurve(waypoints), motion_time, cfg.rest_before, cfg.rest_after, name=name, check_workspace=False
        )
        if not is_feasible(ref, prm, cfg.tension_margin):  # the common rejection, and cheaper to test
            continue
        try:
            ref.check_inside(prm.workspace)
        except ValueError:
            continue
        return ref
    raise ValueError(f"no feasible random path found in {cfg.max_attempts} attempts (seed {seed})")


# --- what a path needs: inverse-dynamics tensions -----------------------------------------


@dataclass(frozen=True)
class TensionNeeds:
    """The tensions a robot needs to follow a reference exactly (inverse dynamics, Eq. 1).

    Sampled every ``dt`` over the whole reference, rests included. A step's reference has no
    velocity or acceleration (it is not a feasible motion), so its needs are those of its rests.
    """

    #: Smallest and largest tension of any cable (N).
    tension_min_n: float
    tension_max_n: float
    #: Time with at least one cable below T_min / above T_max (s).
    time_below_min_s: float
    time_above_max_s: float

    @property
    def leaves_bounds(self) -> bool:
        """True if the exact motion needs tensions outside [T_min, T_max] at some time."""
        return self.time_below_min_s > 0.0 or self.time_above_max_s > 0.0


def tension_needs(reference: Reference, params: RobotParams | None = None, dt: float = 2e-3) -> TensionNeeds:
    """:class:`TensionNeeds` of ``reference`` for robot ``params`` (default: the paper's), every ``dt`` s.

    Raises ValueError where the structure matrix is singular (the mass in the anchors' plane).
    """
    prm = params or RobotParams()
    times = np.arange(0.0, reference.duration + 0.5 * dt, _positive_time(dt, "dt"))
    p, _, a = reference.sample(times)
    try:
        t = inverse_dynamics_tensions(p, a, prm)
    except np.linalg.LinAlgError:
        raise ValueError(
            f"reference {reference.name!r} crosses the anchors' plane (singular structure matrix)"
        ) from None
    return TensionNeeds(
        tension_min_n=float(t.min()),
        tension_max_n=float(t.max()),
        time_below_min_s=float(np.count_nonzero(np.any(t < prm.tension_min, axis=1)) * dt),
        time_above_max_s=float(np.count_nonzero(np.any(t > prm.tension_max, axis=1)) * dt),
    )


# --- the Reference contract, checked the same way for every path ---------------------------


def check_reference(reference: object, params: RobotParams | None = None, source: str | None = None) -> Reference:
    """``reference`` if it keeps the :class:`Reference` contract, else a ValueError naming it.

    The contract: a :class:`Reference` with a ``name`` (str), a positive finite ``duration`` (s),
    an ``initial_position`` (3,) (m), a ``path`` (:class:`Polyline`), ``motion_start <=
    motion_end`` within [0, duration] (s), and ``sample(t)`` returning three finite ``(N, 3)``
    arrays (m, m/s, m/s²) for N times; inside the robot's workspace at every sampled time.
    ``source`` names where the path came from, for the messages.
    """
    label = source or getattr(reference, "name", None) or type(reference).__name__
    if not isinstance(reference, Reference):
        raise ValueError(f"path {label!r} must be a cspr_gym.references.Reference, got {type(reference).__name__}")
    problems = []
    if not isinstance(getattr(reference, "name", None), str) or not reference.name:
        problems.append("name must be a non-empty str")
    duration = getattr(reference, "duration", None)
    if not isinstance(duration, (int, float)) or not (math.isfinite(duration) and duration > 0.0):
        problems.append(f"duration must be a positive finite time (s), got {duration!r}")
    start = np.asarray(getattr(reference, "initial_position", None), dtype=object)
    if start.shape != (3,) or not np.all(np.isfinite(start.astype(float))):
        problems.append("initial_position must be a finite 3-D point (m)")
    if not isinstance(getattr(reference, "path", None), Polyline):
        problems.append("path must be a cspr_gym.references.Polyline of the geometric path")
    if problems:
        raise ValueError(f"path {label!r}: " + "; ".join(problems))
    if not (0.0 <= reference.motion_start <= reference.motion_end <= reference.duration + 1e-9):
        raise ValueError(
            f"path {label!r}: need 0 <= motion_start <= motion_end <= duration (s), got "
            f"{reference.motion_start}, {reference.motion_end}, {reference.duration}"
        )
    times = np.linspace(0.0, reference.duration, 257)
    try:
        samples = reference.sample(times)
    except Exception as exc:
        raise ValueError(f"path {label!r}: sample(t) raised {type(exc).__name__}: {exc}") from exc
    if not (isinstance(samples, tuple) and len(samples) == 3):
        raise ValueError(f"path {label!r}: sample(t) must return (position, velocity, acceleration)")
    for what, arr in zip(("position", "velocity", "acceleration"), samples, strict=True):
        values = np.asarray(arr, dtype=float)
        if values.shape != (times.size, 3):
            raise ValueError(f"path {label!r}: sample(t) {what} has shape {values.shape}, expected ({times.size}, 3)")
        if not np.all(np.isfinite(values)):
            raise ValueError(f"path {label!r}: sample(t) {what} is not finite at some time")
    try:
        reference.check_inside((params or RobotParams()).workspace)
    except ValueError as exc:
        raise ValueError(f"path {label!r}: {exc}") from None
    return reference


# --- more geometries (for the `shapes` family and users) -----------------------------------


@dataclass(frozen=True)
class HelixCurve:
    """Helix about a vertical axis through ``centre`` (x, y): ``turns`` turns counter-clockwise
    from ``start_angle`` (rad), from ``z_start`` to ``z_end`` (m) at a constant pitch."""

    centre: tuple[float, float]
    radius: float
    z_start: float
    z_end: float
    turns: float = 2.0
    start_angle: float = math.pi / 2

    def __call__(self, s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """c(s), dc/ds, d²c/ds² at s ∈ [0, 1]."""
        span, r, dz = 2.0 * math.pi * self.turns, self.radius, self.z_end - self.z_start
        ss = np.asarray(s, dtype=float)
        phi = self.start_angle + span * ss
        cos, sin, one = np.cos(phi), np.sin(phi), np.ones_like(phi)
        p = np.stack([self.centre[0] + r * cos, self.centre[1] + r * sin, self.z_start + dz * ss], axis=-1)
        dp = np.stack([-r * span * sin, r * span * cos, dz * one], axis=-1)
        ddp = np.stack([-r * span**2 * cos, -r * span**2 * sin, 0.0 * one], axis=-1)
        return p, dp, ddp


@dataclass(frozen=True)
class RoundedPolygonCurve:
    """Horizontal rounded polygon with ``sides`` corners: c(φ) = centre + R·(cos φ, sin φ) +
    ρ·(cos((1 - k)φ), sin((1 - k)φ)), k = ``sides``, ρ = ``roundness``·R/(k - 1)², one turn
    counter-clockwise from ``start_angle`` (rad). Convex for ``roundness`` < 1; smaller is rounder."""

    centre: tuple[float, float, float]
    radius: float
    sides: int = 4
    roundness: float = 0.75
    start_angle: float = 0.0

    def __post_init__(self) -> None:
        _point(self.centre, "centre")
        if not (self.sides >= 3 and 0.0 <= self.roundness < 1.0 and self.radius > 0.0):
            raise ValueError(f"need sides >= 3, 0 <= roundness < 1 and radius > 0 (m), got {self}")

    def __call__(self, s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """c(s), dc/ds, d²c/ds² at s ∈ [0, 1]."""
        span, k = 2.0 * math.pi, self.sides
        rho = self.roundness * self.radius / (k - 1) ** 2
        phi = self.start_angle + span * np.asarray(s, dtype=float)
        psi, w = (1 - k) * phi, (1 - k) * span
        zero = np.zeros_like(phi)
        p = np.asarray(self.centre) + np.stack(
            [self.radius * np.cos(phi) + rho * np.cos(psi), self.radius * np.sin(phi) + rho * np.sin(psi), zero],
            axis=-1,
        )
        dp = np.stack(
            [
                -self.radius * span * np.sin(phi) - rho * w * np.sin(psi),
                self.radius * span * np.cos(phi) + rho * w * np.cos(psi),
                zero,
            ],
            axis=-1,
        )
        ddp = np.stack(
            [
                -self.radius * span**2 * np.cos(phi) - rho * w**2 * np.cos(psi),
                -self.radius * span**2 * np.sin(phi) - rho * w**2 * np.sin(psi),
                zero,
            ],
            axis=-1,
        )
        return p, dp, ddp


@dataclass(frozen=True)
class SpiralCurve:
    """Horizontal Archimedean spiral: radius from ``radius_start`` to ``radius_end`` (m) linearly
    in the angle, ``turns`` turns counter-clockwise from ``start_angle`` (rad)."""

    centre: tuple[float, float, float]
    radius_start: float
    radius_end: float
    turns: float = 2.0
    start_angle: float = 0.0

    def __call__(self, s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """c(s), dc/ds, d²c/ds² at s ∈ [0, 1]."""
        ss = np.asarray(s, dtype=float)
        span, dr = 2.0 * math.pi * self.turns, self.radius_end - self.radius_start
        phi = self.start_angle + span * ss
        r = self.radius_start + dr * ss
        cos, sin, zero = np.cos(phi), np.sin(phi), np.zeros_like(phi)
        p = np.asarray(self.centre) + np.stack([r * cos, r * sin, zero], axis=-1)
        # d/ds (r·cos φ) = dr·cos φ - r·span·sin φ; again: -2·dr·span·sin φ - r·span²·cos φ
        dp = np.stack([dr * cos - r * span * sin, dr * sin + r * span * cos, zero], axis=-1)
        ddp = np.stack(
            [-2.0 * dr * span * sin - r * span**2 * cos, 2.0 * dr * span * cos - r * span**2 * sin, zero], axis=-1
        )
        return p, dp, ddp


@dataclass(frozen=True)
class SaddleCurve:
    """A 3-D closed curve on a saddle: the circle of ``radius`` about ``centre`` with
    z = z_c + ``height``·cos(2φ) (m), one turn counter-clockwise from ``start_angle`` (rad)."""

    centre: tuple[float, float, float]
    radius: float
    height: float
    start_angle: float = 0.0

    def __call__(self, s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """c(s), dc/ds, d²c/ds² at s ∈ [0, 1]."""
        span, r, h = 2.0 * math.pi, self.radius, self.height
        phi = self.start_angle + span * np.asarray(s, dtype=float)
        cos, sin, cos2, sin2 = np.cos(phi), np.sin(phi), np.cos(2 * phi), np.sin(2 * phi)
        p = np.asarray(self.centre) + np.stack([r * cos, r * sin, h * cos2], axis=-1)
        dp = span * np.stack([-r * sin, r * cos, -2.0 * h * sin2], axis=-1)
        ddp = span**2 * np.stack([-r * cos, -r * sin, -4.0 * h * cos2], axis=-1)
        return p, dp, ddp


# --- paths from waypoints and from sampled positions ---------------------------------------


def _rest_to_rest(
    tau: FloatArray, start: FloatArray, delta: FloatArray, move_time: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """A straight rest-to-rest move ``start`` → ``start + delta`` with the 5th-degree law at τ ∈ [0, 1]."""
    s, ds, dds = quintic_timing(tau)
    mt = move_time[..., None]
    return start + s[..., None] * delta, ds[..., None] * delta / mt, dds[..., None] * delta / mt**2


class WaypointPath(Reference):
    """Straight moves from waypoint to waypoint, each rest to rest with the 5th-degree timing
    law, with a dwell (rest) at every waypoint.

    ``waypoints`` (K >= 2, 3) m; ``move_times`` (K - 1,) s, one per move (or one for all);
    ``dwell_times`` (K,) s at each waypoint, the first before the motion and the last after it
    (or one for all). Position, velocity and acceleration are continuous (C²); the jerk jumps at
    every start and end of a move. The geometric path is the polyline through the waypoints.
    """

    def __init__(
        self,
        waypoints: ArrayLike,
        move_times: ArrayLike,
        dwell_times: ArrayLike = 0.5,
        workspace: Workspace | None = None,
        name: str = "waypoints",
    ) -> None:
        w = np.asarray(waypoints, dtype=float)
        if w.ndim != 2 or w.shape[1] != 3 or w.shape[0] < 2 or not np.all(np.isfinite(w)):
            raise ValueError(f"path {name!r}: waypoints must be a finite (K >= 2, 3) array (m), got shape {w.shape}")
        if np.any(np.linalg.norm(np.diff(w, axis=0), axis=1) == 0.0):
            raise ValueError(f"path {name!r}: consecutive waypoints must differ")
        moves = np.broadcast_to(np.asarray(move_times, dtype=float), (w.shape[0] - 1,)).copy()
        dwells = np.broadcast_to(np.asarray(dwell_times, dtype=float), (w.shape[0],)).copy()
        if not (np.all(np.isfinite(moves)) and np.all(moves > 0.0)):
            raise ValueError(f"path {name!r}: move_times must be positive times (s), got {moves.tolist()}")
        if not (np.all(np.isfinite(dwells)) and np.all(dwells >= 0.0)):
            raise ValueError(f"path {name!r}: dwell_times must be non-negative times (s), got {dwells.tolist()}")
        self.name = name
        self.waypoints, self.move_times, self.dwell_times = w, moves, dwells
        # Move j starts after the dwells 0..j and the moves 0..j-1.
        self._move_starts = np.cumsum(dwells[:-1]) + np.concatenate([[0.0], np.cumsum(moves[:-1])])
        self.duration = float(dwells.sum() + moves.sum())
        self.motion_start = float(dwells[0])
        self.motion_end = self.duration - float(dwells[-1])
        self.initial_position = w[0].copy()
        self.path = Polyline(w)
        self.check_inside(workspace or RobotParams().workspace)

    def sample(self, t: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Position, velocity, acceleration at time(s) t, each ``(..., 3)``."""
        tt = np.asarray(t, dtype=float)
        j = np.clip(np.searchsorted(self._move_starts, tt, side="right") - 1, 0, self.move_times.size - 1)
        tau = (tt - self._move_starts[j]) / self.move_times[j]
        return _rest_to_rest(tau, self.waypoints[j], self.waypoints[j + 1] - self.waypoints[j], self.move_times[j])


class SampledPath(Reference):
    """A path given as positions at times, for recorded or externally planned motions.

    ``times`` (N >= 2,) s, strictly increasing, the first >= 0; ``positions`` (N, 3) m. Between the
    samples the reference is the C² cubic spline through them (``scipy.interpolate.CubicSpline``)
    with zero velocity at the first and last sample (clamped ends: the mass starts and ends at
    rest); velocity and acceleration are that spline's derivatives. Before ``times[0]`` the
    reference rests at the first sample, after ``times[-1]`` at the last; ``duration =
    times[-1]``. The geometric path is the spline sampled at :data:`PATH_RESOLUTION` times.
    """

    def __init__(
        self, times: ArrayLike, positions: ArrayLike, workspace: Workspace | None = None, name: str = "sampled"
    ) -> None:
        t = np.asarray(times, dtype=float)
        p = np.asarray(positions, dtype=float)
        if t.ndim != 1 or t.size < 2 or p.shape != (t.size, 3):
            raise ValueError(
                f"path {name!r}: need times (N >= 2,) s and positions (N, 3) m, got shapes {t.shape} and {p.shape}"
            )
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
            raise ValueError(f"path {name!r}: times and positions must be finite")
        if t[0] < 0.0 or np.any(np.diff(t) <= 0.0):
            raise ValueError(f"path {name!r}: times must start at >= 0 s and increase strictly")
        from scipy.interpolate import CubicSpline  # scipy.interpolate takes a while to import: only here

        self.name = name
        self.times, self.sampled_positions = t, p
        self._spline = CubicSpline(t, p, bc_type="clamped")
        self._d1, self._d2 = self._spline.derivative(1), self._spline.derivative(2)
        self.duration = float(t[-1])
        self.motion_start, self.motion_end = float(t[0]), float(t[-1])
        self.initial_position = p[0].copy()
        self.path = Polyline(self._spline(np.linspace(t[0], t[-1], PATH_RESOLUTION)))
        self.check_inside(workspace or RobotParams().workspace)

    def sample(self, t: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Position, velocity, acceleration at time(s) t, each ``(..., 3)``."""
        tt = np.asarray(t, dtype=float)
        inside = ((tt >= self.times[0]) & (tt <= self.times[-1]))[..., None]
        tc = np.clip(tt, self.times[0], self.times[-1])
        return self._spline(tc), np.where(inside, self._d1(tc), 0.0), np.where(inside, self._d2(tc), 0.0)


# --- path families: named, documented, seeded sets ------------------------------------------

PathFactory = Callable[[RobotParams | None], Reference]


@dataclass(frozen=True)
class PathFamily:
    """A named set of paths built the same way every time (no randomness beyond fixed seeds).

    ``paths`` maps each path's name to its factory ``(params) -> Reference`` (``params``: the robot
    whose workspace and bounds the path is checked against; None for the paper's); ``quick``
    names the paths of ``cspr leaderboard --quick``; ``leaving`` names the paths whose exact
    motion needs tensions outside [T_min, T_max] on the paper's robot (:func:`tension_needs`):
    every other path stays within them.
    """

    name: str
    description: str
    paths: dict[str, PathFactory]
    quick: tuple[str, ...]
    leaving: tuple[str, ...] = ()

    def build(self, params: RobotParams | None = None, names: tuple[str, ...] | None = None) -> list[Reference]:
        """The family's paths (all, or ``names``), each checked by :func:`check_reference`."""
        chosen = tuple(self.paths) if names is None else names
        return [check_reference(self.paths[n](params), params, n) for n in chosen]


def _workspace(params: RobotParams | None) -> Workspace:
    return (params or RobotParams()).workspace


def _paper_circle(motion_time: float, start_angle: float, name: str) -> PathFactory:
    """The paper's circle geometry (radius 0.4 m about (0, 0, -0.5)) at another speed or start."""

    def build(params: RobotParams | None) -> Reference:
        curve = CircleCurve((0.0, 0.0, -0.5), 0.4, start_angle)
        return TimedPath(curve, motion_time, 1.0, 1.0, _workspace(params), name)

    return build


def _timed(curve: CurveFn, motion_time: float, name: str, rest: float = 1.0) -> PathFactory:
    def build(params: RobotParams | None) -> Reference:
        return TimedPath(curve, motion_time, rest, rest, _workspace(params), name)

    return build


def _moves(waypoints: list[tuple[float, float, float]], move_time: float, dwell: float, name: str) -> PathFactory:
    def build(params: RobotParams | None) -> Reference:
        return WaypointPath(waypoints, move_time, dwell, _workspace(params), name)

    return build


def _held_out(seed: int) -> PathFactory:
    def build(params: RobotParams | None) -> Reference:
        return random_reference(seed, params)

    return build


#: Random paths drawn without the tension margin and fast (1.2-2 s motions) for the `bounds` family.
FAST_RANDOM_CONFIG = RandomPathConfig(motion_time_range=(1.2, 2.0), tension_margin=-math.inf)


def fast_random_reference(seed: int, params: RobotParams | None = None, attempts: int = 50) -> Reference:
    """A seeded random path (see :func:`random_reference`, :data:`FAST_RANDOM_CONFIG`) kept only if
    its inverse-dynamics tensions leave [T_min, T_max]: the first such path of the draws
    ``seed·1000 + k``, k = 0, 1, ...; named ``fast-random-<seed>``."""
    for k in range(attempts):
        ref = random_reference(seed * 1000 + k, params, FAST_RANDOM_CONFIG)
        if tension_needs(ref, params).leaves_bounds:
            ref.name = f"fast-random-{seed}"
            return ref
    raise ValueError(f"no random path leaving the tension bounds in {attempts} draws (seed {seed})")


def _fast_random(seed: int) -> PathFactory:
    def build(params: RobotParams | None) -> Reference:
        return fast_random_reference(seed, params)

    return build


#: Seeds of the `held-out` family. Training draws its paths' seeds from [0, 2³¹) at random and the
#: MPC preview was tuned on seeds 100-101; these are fixed here and used nowhere else.
HELD_OUT_SEEDS = (7001, 7002, 7003)
#: Seeds of the `bounds` family's random paths (used nowhere else).
FAST_RANDOM_SEEDS = (8001, 8002)
#: Motion times of the `speed` family (s); the paper's circle (5 s) is the sweep's slowest point.
SPEED_MOTION_TIMES = (4.0, 3.0, 2.5, 2.0, 1.5)
_TOP = -0.06  # m: within 1 cm of the workspace's top, where the static tensions exceed T_max = 200 N


def _speed_name(motion_time: float) -> str:
    return f"circle-{motion_time:g}s"


#: The families, in display order. Controllers are tuned or trained only on the `paper` paths and
#: on random paths of other seeds; `held-out`, `bounds` and `shapes` are for evaluation only.
FAMILIES: dict[str, PathFamily] = {
    f.name: f
    for f in (
        PathFamily(
            "paper",
            "the paper's four tests (Section 4.2): step, circle, lemniscate, straight line",
            {
                "step": lambda p: step(_workspace(p)),
                "circle": lambda p: circle(_workspace(p)),
                "lemniscate": lambda p: lemniscate(_workspace(p)),
                "line": lambda p: line(_workspace(p)),
            },
            ("step", "circle"),
        ),
        PathFamily(
            "held-out",
            "seeded random smooth paths kept 2 N inside the bounds (random_reference), seeds no controller saw",
            {f"random-{s}": _held_out(s) for s in HELD_OUT_SEEDS},
            (f"random-{HELD_OUT_SEEDS[0]}",),
        ),
        PathFamily(
            "bounds",
            "paths whose exact motion needs tensions outside [T_min, T_max] for part of the time",
            {
                "circle-2s-east": _paper_circle(2.0, 0.0, "circle-2s-east"),
                "lemniscate-2s": _timed(GeronoCurve((0.0, 0.0, -0.5), 0.35), 2.0, "lemniscate-2s"),
                "vertical-fast": _moves(
                    [(0.0, 0.0, -0.5), (0.0, 0.0, -1.3), (0.0, 0.0, -0.5), (0.0, 0.0, -1.3), (0.0, 0.0, -0.5)],
                    0.4,
                    0.4,
                    "vertical-fast",
                ),
                "top-dwell": _moves([(0.0, 0.0, -0.5), (0.0, 0.0, _TOP), (0.0, 0.0, -0.5)], 1.5, 0.5, "top-dwell"),
                **{f"fast-random-{s}": _fast_random(s) for s in FAST_RANDOM_SEEDS},
            },
            ("lemniscate-2s",),
            leaving=("circle-2s-east", "lemniscate-2s", "vertical-fast", "top-dwell")
            + tuple(f"fast-random-{s}" for s in FAST_RANDOM_SEEDS),
        ),
        PathFamily(
            "shapes",
            "geometries the paper does not test: helix, rounded square, spiral, a 3-D saddle loop",
            {
                "helix": _timed(HelixCurve((0.0, 0.2), 0.25, -0.5, -1.0, 2.0), 6.0, "helix", 0.5),
                "rounded-square": _timed(RoundedPolygonCurve((0.0, 0.2, -0.7), 0.3, 4), 5.0, "rounded-square", 0.5),
                "spiral": _timed(SpiralCurve((0.0, 0.2, -0.6), 0.05, 0.3, 2.0), 5.0, "spiral", 0.5),
                "saddle": _timed(SaddleCurve((0.0, 0.2, -0.8), 0.3, 0.15), 5.0, "saddle", 0.5),
            },
            ("helix",),
        ),
        PathFamily(
            "speed",
            "the paper's circle at shorter motion times, for a speed sweep (its 5 s circle is the slowest point)",
            {_speed_name(t): _paper_circle(t, math.pi / 2, _speed_name(t)) for t in SPEED_MOTION_TIMES},
            (_speed_name(2.0),),
            leaving=(_speed_name(1.5),),
        ),
    )
}
#: The family of a path that is in none of :data:`FAMILIES`: the user's own.
USER_FAMILY = "user"


def family_of(name: str) -> str:
    """The family that holds the path called ``name``, or :data:`USER_FAMILY`."""
    return next((f.name for f in FAMILIES.values() if name in f.paths), USER_FAMILY)


def family_reference(name: str, params: RobotParams | None = None) -> Reference | None:
    """The family path called ``name``, built and checked, or None if no family holds it."""
    for fam in FAMILIES.values():
        if name in fam.paths:
            return check_reference(fam.paths[name](params), params, name)
    return None
