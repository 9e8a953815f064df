"""numpy's own BLAS products, callable from compiled (numba) code: the same bits as numpy's ``@``.

numpy computes a float64 product ``A @ x`` of a C-contiguous (m, n) matrix and a vector with
its bundled OpenBLAS: ``0.0 + ddot`` when m is 1, ``dgemv`` otherwise; and ``A @ B`` of two
matrices with ``dgemm``, or ``dgemv`` on B transposed when A has one row (OpenBLAS's kernels
fuse multiplies and adds, so even a sum of two products can round differently in a loop). A plain compiled loop
sums in another order and rounds differently in a fifth to half of random cases, so compiled
code that must keep every bit of a numpy computation calls those same two routines of that
same library. numba declares them as external symbols and llvmlite resolves them when the code
loads, which keeps the compiled functions in numba's disk cache (a ctypes pointer baked into
the code would not).

:data:`AVAILABLE` says whether numpy's library was found; users also check their own results
against numpy at import (``plant.compiled``, ``vehicle_agent.core.corrections``) and fall back
to numpy where they differ.
"""

from __future__ import annotations

import ctypes
import glob
import os

import numpy as np
from numba import njit, types

_DGEMV, _DDOT, _DGEMM = "scipy_cblas_dgemv64_", "scipy_cblas_ddot64_", "scipy_cblas_dgemm64_"
ROW_MAJOR, NO_TRANS, TRANS = 101, 111, 112  # CBLAS enums


def _addresses() -> tuple[int, int, int] | None:
    """The addresses of numpy's bundled cblas_dgemv, cblas_ddot and cblas_dgemm (ILP64, as numpy 2
    ships them)."""
    libs = os.path.join(os.path.dirname(os.path.dirname(np.__file__)), "numpy.libs")
    for path in sorted(glob.glob(os.path.join(libs, "libscipy_openblas64_*.so"))):
        try:
            lib = ctypes.CDLL(path)
            return (
                ctypes.cast(lib.scipy_cblas_dgemv64_, ctypes.c_void_p).value,
                ctypes.cast(lib.scipy_cblas_ddot64_, ctypes.c_void_p).value,
                ctypes.cast(lib.scipy_cblas_dgemm64_, ctypes.c_void_p).value,
            )
        except (OSError, AttributeError):
            continue
    return None


_FOUND = _addresses()
AVAILABLE = _FOUND is not None

_i32, _i64, _f64, _ptr = types.int32, types.int64, types.float64, types.intp  # pointers as integers
dgemv = types.ExternalFunction(
    _DGEMV, types.void(_i32, _i32, _i64, _i64, _f64, _ptr, _i64, _ptr, _i64, _f64, _ptr, _i64)
)
ddot = types.ExternalFunction(_DDOT, _f64(_i64, _ptr, _i64, _ptr, _i64))
dgemm = types.ExternalFunction(
    _DGEMM, types.void(_i32, _i32, _i32, _i64, _i64, _i64, _f64, _ptr, _i64, _ptr, _i64, _f64, _ptr, _i64)
)

if AVAILABLE:
    import llvmlite.binding as _llvm

    _llvm.add_symbol(_DGEMV, _FOUND[0])
    _llvm.add_symbol(_DDOT, _FOUND[1])
    _llvm.add_symbol(_DGEMM, _FOUND[2])


@njit(cache=True)
def matvec(A, x, out):
    """out = A @ x as numpy computes it, for a C-contiguous float64 (m, n) ``A`` with n >= 1 and
    contiguous ``x`` (n,) and ``out`` (m,). Only call it where :data:`AVAILABLE` is True."""
    m, n = A.shape
    if m == 0:
        return
    if m == 1:
        out[0] = 0.0 + ddot(n, A.ctypes.data, 1, x.ctypes.data, 1)
        return
    dgemv(ROW_MAJOR, NO_TRANS, m, n, 1.0, A.ctypes.data, n, x.ctypes.data, 1, 0.0, out.ctypes.data, 1)


@njit(cache=True)
def matmul(A, B, out):
    """out = A @ B as numpy computes it, for C-contiguous float64 (m, n) ``A`` and (n, p) ``B`` with
    n >= 2 and p >= 2, and a C-contiguous (m, p) ``out``: ``dgemm``, or for one row ``dgemv`` on
    B transposed. Only call it where :data:`AVAILABLE` is True."""
    m, n = A.shape
    p = B.shape[1]
    if m == 0:
        return
    if m == 1:
        dgemv(ROW_MAJOR, TRANS, n, p, 1.0, B.ctypes.data, p, A.ctypes.data, 1, 0.0, out.ctypes.data, 1)
        return
    dgemm(ROW_MAJOR, NO_TRANS, NO_TRANS, m, p, n, 1.0, A.ctypes.data, n, B.ctypes.data, p, 0.0, out.ctypes.data, p)


def _draw(rng, shape):
    return rng.standard_normal(shape) * 10.0 ** rng.uniform(-3, 3, shape)


def agrees_with_numpy(shapes, trials: int = 200, seed: int = 20261218, matrices=()) -> bool:
    """Whether :func:`matvec` gives numpy's ``A @ x`` to the bit on random inputs of these (m, n)
    shapes, and :func:`matmul` numpy's ``A @ B`` on these (m, n, p) ones."""
    if not AVAILABLE:
        return False
    rng = np.random.default_rng(seed)
    for m, n in shapes:
        for _ in range(trials):
            A, x = _draw(rng, (m, n)), _draw(rng, n)
            out = np.empty(m)
            matvec(A, x, out)
            if not np.array_equal(out, A @ x):
                return False
    for m, n, p in matrices:
        for _ in range(trials):
            A, B = _draw(rng, (m, n)), _draw(rng, (n, p))
            out = np.empty((m, p))
            matmul(A, B, out)
            if not np.array_equal(out, A @ B):
                return False
    return True
