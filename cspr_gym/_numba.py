"""How the kernels are compiled: numba's options in one place (``njit``, ``njit_noalloc``, ``prange``).

Every compiled kernel of the package (physics, references, the env's step kernels, the MPC)
is decorated from here. numba is a dependency; without it the decorators return the functions
unchanged, so the same code runs in pure Python (slower) and the package stays importable.
"""

from __future__ import annotations

import hashlib
import os
import struct
from collections.abc import Callable
from types import ModuleType
from typing import Any, TypeVar

F = TypeVar("F", bound=Callable[..., Any])

try:
    from numba import njit as _njit
    from numba import prange

    HAVE_NUMBA = True
    #: numba options of the kernels that allocate nothing; ``_nrt`` is a private numba option,
    #: stable since numba 0.3x. error_model="numpy": IEEE division (inf/nan, no zero checks in
    #: every division); cache=True: compiled once per source version, loaded from disk after.
    _NOALLOC: dict[str, Any] = {"cache": True, "fastmath": False, "error_model": "numpy", "nogil": True, "_nrt": False}

    def njit(fn: F) -> F:
        """Compile with numba (cached), or return the function unchanged without numba."""
        return _njit(cache=True, fastmath=False, error_model="numpy")(fn)  # type: ignore[return-value]

    def njit_noalloc(fn: F) -> F:
        """:func:`njit` for kernels that allocate nothing (no arrays, no views they keep).

        Compiled without numba's reference counting (``_nrt=False``): every array passed to a
        compiled call otherwise costs two atomic updates, which dominated the physics step.
        A kernel that tries to allocate fails to compile, so the contract is checked. It also
        releases the GIL, so threads can run it on disjoint robots.
        """
        return _njit(**_NOALLOC)(fn)  # type: ignore[no-any-return]

    def njit_parallel_noalloc(fn: F) -> F:
        """:func:`njit_noalloc` with numba's parallel loops: the iterations of a ``prange`` loop
        in ``fn`` run in numba's threads (its threading layer; OpenMP where present, whose
        hand-off of work to its threads is much cheaper than a Python thread pool's)."""
        return _njit(**_NOALLOC, parallel=True)(fn)  # type: ignore[no-any-return]

    from llvmlite import ir as _ir
    from numba.core import types as _types
    from numba.extending import intrinsic as _intrinsic

    @_intrinsic
    def _bits_of(typingctx: Any, x: Any) -> Any:
        if x != _types.float64:
            return None

        def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
            return builder.bitcast(args[0], _ir.IntType(64))

        return _types.uint64(_types.float64), codegen

    @_intrinsic
    def _float_of(typingctx: Any, bits: Any) -> Any:
        if bits != _types.uint64:
            return None

        def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
            return builder.bitcast(args[0], _ir.DoubleType())

        return _types.float64(_types.uint64), codegen

    @_intrinsic
    def _rows_of(typingctx: Any, array: Any, start: Any, rows: Any, width: Any) -> Any:
        if not (isinstance(array, _types.Array) and array.layout == "C"):
            return None
        result = array.copy(ndim=2, layout="C")

        def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
            from numba.core import cgutils
            from numba.core.imputils import impl_ret_borrowed
            from numba.np.arrayobj import make_array, populate_array

            source = make_array(signature.args[0])(context, builder, args[0])
            view = make_array(signature.return_type)(context, builder)
            _, first, n_rows, n_cols = args
            itemsize = source.itemsize
            populate_array(
                view,
                data=builder.gep(source.data, [first], inbounds=True),
                shape=cgutils.pack_array(builder, [n_rows, n_cols]),
                strides=cgutils.pack_array(builder, [builder.mul(n_cols, itemsize), itemsize]),
                itemsize=itemsize,
                meminfo=source.meminfo,
                parent=source.parent,
            )
            # a new reference to the array's memory where numba counts them (no-op in the kernels)
            return impl_ret_borrowed(context, builder, signature.return_type, view._getvalue())

        return result(array, _types.intp, _types.intp, _types.intp), codegen

    @_njit(**_NOALLOC, inline="always")
    def rows_view(array: Any, start: int, rows: int, width: int) -> Any:
        """The (rows, width) view of a C-contiguous array's elements from ``start`` on (flat
        order): ``array.reshape(-1)[start:start + rows * width].reshape(rows, width)`` without
        numba's reshape, a call into its C helper. ValueError if they are not all inside (the
        product in floats, exact for any array's size, so that no integer overflow passes).
        Not for a ``prange`` loop's body itself: its ``raise`` would keep numba from running
        that loop in parallel (inside a kernel that the loop calls, as the step's are, it is fine)."""
        if start < 0 or rows < 0 or width < 0 or start > array.size or float(rows) * float(width) > array.size - start:
            raise ValueError("rows_view: the rows are not inside the array")
        return _rows_of(array, start, rows, width)  # type: ignore[call-arg]

    @_njit(**_NOALLOC)
    def float_bits(x: float) -> int:
        """The 64 bits of float ``x`` read as an unsigned integer (nothing converted).

        For floats >= +0.0 the integers sort as the floats do, and a NaN of either sign reads
        larger than +inf: an integer minimum over such bits is the float minimum ignoring NaN,
        and unlike a float minimum (whose NaN rules LLVM must keep without fastmath) it
        compiles to SIMD instructions."""
        return _bits_of(x)  # type: ignore[call-arg, no-any-return]

    @_njit(**_NOALLOC)
    def bits_float(bits: int) -> float:
        """The float whose 64 bits are ``bits`` (the inverse of :func:`float_bits`)."""
        return _float_of(bits)  # type: ignore[call-arg, no-any-return]

except ImportError:  # pragma: no cover - exercised only without numba
    HAVE_NUMBA = False
    prange = range  # type: ignore[misc]

    def rows_view(array: Any, start: int, rows: int, width: int) -> Any:
        """The (rows, width) view of a C-contiguous array's elements from ``start`` on (see the numba form)."""
        if not array.flags.c_contiguous:
            raise ValueError("rows_view: the array must be C-contiguous")
        if start < 0 or rows < 0 or width < 0 or start + rows * width > array.size:
            raise ValueError("rows_view: the rows are not inside the array")
        return array.reshape(-1)[start : start + rows * width].reshape(rows, width)

    def float_bits(x: float) -> int:
        """The 64 bits of float ``x`` read as an unsigned integer (see the numba form)."""
        return int(struct.unpack("<Q", struct.pack("<d", x))[0])

    def bits_float(bits: int) -> float:
        """The float whose 64 bits are ``bits`` (the inverse of :func:`float_bits`)."""
        return float(struct.unpack("<d", struct.pack("<Q", bits))[0])

    def njit(fn: F) -> F:
        """Compile with numba (cached), or return the function unchanged without numba."""
        return fn

    def njit_noalloc(fn: F) -> F:
        """Compile with numba (cached), or return the function unchanged without numba."""
        return fn

    def njit_parallel_noalloc(fn: F) -> F:
        """Compile with numba (cached), or return the function unchanged without numba."""
        return fn


def njit_noalloc_using(*modules: ModuleType, parallel: bool = False, inline: bool = False) -> Callable[[F], F]:
    """:func:`njit_noalloc` for a kernel that calls kernels of ``modules`` (other files) or
    reads their constants.

    numba's cache only checks the kernel's own file: after an edit of a called module the cached
    kernel would go on running the old code. The modules' file stamps (time, size), and this
    file's (its helpers: :func:`rows_view`, :func:`float_bits`, ...), go into the kernel's cache
    name instead, so such an edit compiles it anew. ``inline``: compiled into
    every compiled caller (numba's ``inline="always"``) instead of called, which saves passing
    its arguments when the call does little work.
    """
    files = [__file__, *(m.__file__ or "" for m in modules)]
    stamps = [(os.stat(f).st_mtime_ns, os.stat(f).st_size) for f in files]
    tag = hashlib.sha1(repr(stamps).encode()).hexdigest()[:10]

    def wrap(fn: F) -> F:
        fn.__qualname__ = f"{fn.__qualname__}_{tag}"
        if inline and HAVE_NUMBA:
            return _njit(**_NOALLOC, inline="always")(fn)  # type: ignore[no-any-return]
        return njit_parallel_noalloc(fn) if parallel else njit_noalloc(fn)

    return wrap


__all__ = [
    "HAVE_NUMBA",
    "bits_float",
    "float_bits",
    "njit",
    "njit_noalloc",
    "njit_noalloc_using",
    "njit_parallel_noalloc",
    "prange",
    "rows_view",
]
