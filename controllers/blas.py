"""The thread count of the casadi wheel's own OpenBLAS, under IPOPT's MUMPS: one unless $OPENBLAS_NUM_THREADS says.

OpenBLAS starts one thread per core by default, and the thread count changes the summation order inside the
factorizations, so on the distillation train's flat optima IPOPT takes another path (other iterations, other
closed-loop numbers) on a machine with other cores. One thread makes the numbers the machine's core count
does not decide, and was faster here as well (`benchmarks/blas_threads.py`, docs/notes/solver.md).
"""
from __future__ import annotations

import ctypes
import functools
import os

import casadi

ENV = "OPENBLAS_NUM_THREADS"


@functools.cache
def _openblas() -> ctypes.CDLL | None:
    """The OpenBLAS instance IPOPT runs on, or None when this casadi build has none of its own.

    The wheel ships the library as three copies (.so, .so.0, .so.0.3), not links: opening one by its path
    could load a second instance and set that one. So IPOPT's plugin is loaded first and its library is
    found by the name IPOPT links it with, without loading anything (RTLD_NOLOAD).
    """
    x = casadi.SX.sym("x")  # an IPOPT instance loads the plugin (load_nlpsol would warn when it is loaded)
    casadi.nlpsol("blas_probe", "ipopt", {"x": x, "f": x ** 2}, {"print_time": False, "ipopt": {"print_level": 0}})
    try:  # the Linux wheel's name; other builds link other BLAS libraries, which are left alone
        lib = ctypes.CDLL("libcasadi-tp-openblas.so.0", mode=getattr(os, "RTLD_NOLOAD", 0) | ctypes.DEFAULT_MODE)
    except OSError:
        return None
    ok = hasattr(lib, "openblas_set_num_threads") and hasattr(lib, "openblas_get_num_threads")
    return lib if ok else None


def threads() -> int | None:
    """The threads casadi's OpenBLAS uses now; None when casadi has no OpenBLAS of its own."""
    lib = _openblas()
    return None if lib is None else int(lib.openblas_get_num_threads())


def pin_threads() -> int | None:
    """Set casadi's OpenBLAS to $OPENBLAS_NUM_THREADS when that is a positive integer, else to 1; the count now."""
    lib = _openblas()
    if lib is None:
        return None
    wanted = os.environ.get(ENV, "")
    lib.openblas_set_num_threads(int(wanted) if wanted.isdigit() and int(wanted) >= 1 else 1)
    return threads()
