"""OSQP's own C functions, called through ctypes: the allocation's per-tick solve without the
Python binding's marshalling.

A vessel's QP has 3 to 13 variables, and OSQP solves one in some 20 us. Through the ``osqp``
package's binding (pybind11, 1.1.3) each tick's five calls (the vectors, the matrices, the warm
start, the solve, the result) cost about as much again: every call converts its arguments,
and reading the solution builds new arrays. The extension module that binding ships also
exports OSQP's C API, so this module calls that same library directly: the solver is set up
with the same data and settings, each tick makes the same five C calls in the same order on
the same arrays, and the iterate is read where OSQP writes it. The results are the binding's
to the bit (``tests/test_osqp_direct.py`` runs both side by side).

What it relies on is checked when it loads: OSQP built with ``int`` indices and ``double``
values (the binding says which), and ``OSQPSettings`` laid out as this file declares it (the
defaults OSQP writes into it must read back as the binding's own defaults). If either check
fails, :data:`AVAILABLE` is False and the allocation uses the binding, as before.
"""

from __future__ import annotations

import ctypes

import numpy as np
import osqp.ext_builtin as _ext
import scipy.sparse as sp

_c_int = ctypes.c_int  # OSQPInt (checked below: OSQP_USE_LONG is 0)
_c_float = ctypes.c_double  # OSQPFloat (OSQP_USE_FLOAT is 0)
_p_int = ctypes.POINTER(_c_int)
_p_float = ctypes.POINTER(_c_float)


class _Csc(ctypes.Structure):
    _fields_ = (
        ("m", _c_int),
        ("n", _c_int),
        ("p", _p_int),
        ("i", _p_int),
        ("x", _p_float),
        ("nzmax", _c_int),
        ("nz", _c_int),
        ("owned", _c_int),
    )


class _Settings(ctypes.Structure):
    """osqp_api_types.h of OSQP 1.x, field for field (enums are ints)."""

    _fields_ = (
        ("device", _c_int),
        ("linsys_solver", _c_int),
        ("allocate_solution", _c_int),
        ("verbose", _c_int),
        ("profiler_level", _c_int),
        ("warm_starting", _c_int),
        ("scaling", _c_int),
        ("polishing", _c_int),
        ("rho", _c_float),
        ("rho_is_vec", _c_int),
        ("sigma", _c_float),
        ("alpha", _c_float),
        ("cg_max_iter", _c_int),
        ("cg_tol_reduction", _c_int),
        ("cg_tol_fraction", _c_float),
        ("cg_precond", _c_int),
        ("adaptive_rho", _c_int),
        ("adaptive_rho_interval", _c_int),
        ("adaptive_rho_fraction", _c_float),
        ("adaptive_rho_tolerance", _c_float),
        ("max_iter", _c_int),
        ("eps_abs", _c_float),
        ("eps_rel", _c_float),
        ("eps_prim_inf", _c_float),
        ("eps_dual_inf", _c_float),
        ("scaled_termination", _c_int),
        ("check_termination", _c_int),
        ("check_dualgap", _c_int),
        ("time_limit", _c_float),
        ("delta", _c_float),
        ("polish_refine_iter", _c_int),
    )


class _Info(ctypes.Structure):
    _fields_ = (
        ("status", ctypes.c_char * 32),
        ("status_val", _c_int),
        ("status_polish", _c_int),
        ("obj_val", _c_float),
        ("dual_obj_val", _c_float),
        ("prim_res", _c_float),
        ("dual_res", _c_float),
        ("duality_gap", _c_float),
        ("iter", _c_int),
        ("rho_updates", _c_int),
        ("rho_estimate", _c_float),
        ("setup_time", _c_float),
        ("solve_time", _c_float),
        ("update_time", _c_float),
        ("polish_time", _c_float),
        ("run_time", _c_float),
        ("primdual_int", _c_float),
        ("rel_kkt_error", _c_float),
    )


class _Solution(ctypes.Structure):
    _fields_ = (("x", _p_float), ("y", _p_float), ("prim_inf_cert", _p_float), ("dual_inf_cert", _p_float))


class _Solver(ctypes.Structure):
    _fields_ = (
        ("settings", ctypes.POINTER(_Settings)),
        ("solution", ctypes.POINTER(_Solution)),
        ("info", ctypes.POINTER(_Info)),
        ("work", ctypes.c_void_p),
    )


def _load():
    """The library's functions, or None with the reason when this build cannot be called this way."""
    if int(_ext.OSQP_USE_LONG) or int(_ext.OSQP_USE_FLOAT):
        return None, "OSQP built with long indices or single precision"
    lib = ctypes.PyDLL(_ext.__file__)  # the GIL is kept: each call is some microseconds
    p_solver = ctypes.POINTER(_Solver)
    functions = {
        "osqp_set_default_settings": (None, [ctypes.POINTER(_Settings)]),
        "osqp_setup": (
            _c_int,
            [
                ctypes.POINTER(p_solver),
                ctypes.POINTER(_Csc),
                ctypes.c_void_p,
                ctypes.POINTER(_Csc),
                ctypes.c_void_p,
                ctypes.c_void_p,
                _c_int,
                _c_int,
                ctypes.POINTER(_Settings),
            ],
        ),
        "osqp_update_data_vec": (_c_int, [p_solver, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]),
        "osqp_update_data_mat": (
            _c_int,
            [p_solver, ctypes.c_void_p, ctypes.c_void_p, _c_int, ctypes.c_void_p, ctypes.c_void_p, _c_int],
        ),
        "osqp_warm_start": (_c_int, [p_solver, ctypes.c_void_p, ctypes.c_void_p]),
        "osqp_solve": (_c_int, [p_solver]),
        "osqp_cleanup": (_c_int, [p_solver]),
    }
    for name, (restype, argtypes) in functions.items():
        fn = getattr(lib, name, None)
        if fn is None:
            return None, f"{name} is not exported"
        fn.restype, fn.argtypes = restype, argtypes
    # the layout: OSQP's defaults written through this declaration must read back as the binding's
    ours, theirs = _Settings(), _ext.OSQPSettings()
    lib.osqp_set_default_settings(ctypes.byref(ours))
    _ext.osqp_set_default_settings(theirs)
    for name in dir(theirs):
        if name.startswith("_"):
            continue
        want = getattr(theirs, name)
        want = int(want) if not isinstance(want, float) else want
        if getattr(ours, name, None) != want:
            return None, f"OSQPSettings.{name} does not read back ({getattr(ours, name, None)!r} != {want!r})"
    return lib, ""


_LIB, WHY_NOT = _load()
AVAILABLE = _LIB is not None
# the per-tick functions' addresses, for compiled callers (vehicle_agent/core/corrections.py)
ADDRESSES = (
    {}
    if _LIB is None
    else {
        name: ctypes.cast(getattr(_LIB, name), ctypes.c_void_p).value
        for name in ("osqp_update_data_vec", "osqp_update_data_mat", "osqp_warm_start", "osqp_solve")
    }
)
# where OSQPInfo keeps what a solve reports, in bytes from its start
INFO_OFFSETS = {name: getattr(_Info, name).offset for name in ("status_val", "iter", "solve_time", "update_time")}
INFO_OFFSETS["polish_time"] = _Info.polish_time.offset
INFO_SIZE = ctypes.sizeof(_Info)


class _CscData:
    """An OSQPCscMatrix over arrays this object keeps alive (CSC, sorted, int32 indices)."""

    def __init__(self, M: sp.csc_matrix) -> None:
        M = sp.csc_matrix(M)
        M.sort_indices()
        self.p = np.ascontiguousarray(M.indptr, dtype=np.int32)
        self.i = np.ascontiguousarray(M.indices, dtype=np.int32)
        self.x = np.ascontiguousarray(M.data, dtype=float)
        rows, cols = M.shape
        self.struct = _Csc(
            rows,
            cols,
            self.p.ctypes.data_as(_p_int),
            self.i.ctypes.data_as(_p_int),
            self.x.ctypes.data_as(_p_float),
            len(self.x),
            -1,
            0,
        )


class DirectSolver:
    """One OSQP problem set up through the C API, solved again and again on fixed arrays.

    ``P`` (upper triangle) and ``A`` are CSC matrices whose patterns never change; ``q``,
    ``lower``, ``upper``, ``Px`` and ``Ax`` are the caller's arrays, read at every :meth:`solve` (they must stay
    alive and in place: their addresses are taken here). ``settings`` are OSQPSettings fields.
    """

    def __init__(self, P, q, A, lower, upper, Px, Ax, **settings) -> None:
        if not AVAILABLE:
            raise RuntimeError(f"OSQP's C API cannot be called directly here: {WHY_NOT}")
        self._solver = None
        arrays = (q, lower, upper, Px, Ax)
        if any(a.dtype != np.float64 or not a.flags.c_contiguous for a in arrays):
            raise ValueError("q, lower, upper, Px and Ax must be contiguous float64 arrays")
        if sp.tril(P, -1).nnz:  # as osqp.OSQP.setup: OSQP reads P's upper triangle
            P = sp.triu(P, format="csc")
        self._P, self._A = _CscData(P), _CscData(A)
        if len(Px) != len(self._P.x) or len(Ax) != len(self._A.x):
            raise ValueError("Px and Ax must have as many entries as P's upper triangle and A")
        n, m = self._P.struct.n, self._A.struct.m
        inf = float(_ext.OSQP_INFTY)
        l0, u0 = np.maximum(lower, -inf), np.minimum(upper, inf)  # as osqp.OSQP.setup does
        s = _Settings()
        _LIB.osqp_set_default_settings(ctypes.byref(s))
        for name, value in settings.items():
            if not hasattr(s, name) or name.startswith("_"):
                raise ValueError(f"unknown OSQP setting {name!r}")
            setattr(s, name, value)
        solver = ctypes.POINTER(_Solver)()
        q0 = np.ascontiguousarray(q, dtype=float)
        status = _LIB.osqp_setup(
            ctypes.byref(solver),
            ctypes.byref(self._P.struct),
            q0.ctypes.data,
            ctypes.byref(self._A.struct),
            l0.ctypes.data,
            u0.ctypes.data,
            m,
            n,
            ctypes.byref(s),
        )
        if status != 0 or not solver:
            raise RuntimeError(f"osqp_setup failed with error {status}")
        self._solver = solver
        self._keep = arrays
        self._q, self._l, self._u = q.ctypes.data, lower.ctypes.data, upper.ctypes.data
        self._Px, self._Ax, self._nP, self._nA = Px.ctypes.data, Ax.ctypes.data, len(Px), len(Ax)
        self._zero = np.zeros(n)
        self._zero_p = self._zero.ctypes.data
        self._info = solver.contents.info.contents
        # OSQP writes each iterate into the same buffer: a view of it, read right after each solve
        self.x = np.ctypeslib.as_array(solver.contents.solution.contents.x, shape=(n,))
        self._update_vec, self._update_mat = _LIB.osqp_update_data_vec, _LIB.osqp_update_data_mat
        self._warm_start, self._solve = _LIB.osqp_warm_start, _LIB.osqp_solve
        # the same five calls made from compiled code: the addresses and counts they take, in order
        # (solver, q, l, u, Px, Ax, len Px, len Ax, the zero start), and OSQPInfo's bytes
        address = ctypes.cast(solver, ctypes.c_void_p).value
        self.pointers = np.array(
            (address, self._q, self._l, self._u, self._Px, self._Ax, self._nP, self._nA, self._zero_p), dtype=np.int64
        )
        self.info_bytes = np.ctypeslib.as_array((ctypes.c_uint8 * INFO_SIZE).from_address(ctypes.addressof(self._info)))

    def solve(self) -> tuple[int, int, float, np.ndarray]:
        """Push q, l, u and the matrices' values, start the primal at zero, solve:
        (status_val, iterations, solver seconds, the iterate: a view OSQP overwrites next time)."""
        solver = self._solver
        self._update_vec(solver, self._q, self._l, self._u)
        self._update_mat(solver, self._Px, None, self._nP, self._Ax, None, self._nA)
        self._warm_start(solver, self._zero_p, None)
        self._solve(solver)
        info = self._info
        return info.status_val, info.iter, info.update_time + info.solve_time + info.polish_time, self.x

    def __del__(self) -> None:
        if self._solver is not None and _LIB is not None:
            _LIB.osqp_cleanup(self._solver)
            self._solver = None
