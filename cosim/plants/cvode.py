"""FMPy's CVODE (`fmpy.sundials.CVodeSolver`) as the Model Exchange steppers use it (one FMU's, or a strongly
coupled system's): a scalar absolute tolerance, a large step budget, guarded derivatives, all its memory freed.
"""
from __future__ import annotations

import ctypes
import math
from typing import Callable, NamedTuple

import numpy as np
from fmpy.fmi1 import FMICallException
from fmpy.sundials import CVodeSolver
from fmpy.sundials.cvode import CVodeFree
from fmpy.sundials.libraries import sundials_core, sundials_cvode
from fmpy.sundials.sundials_nvector import N_Vector

from cosim.errors import SimulationError

MAX_NUM_STEPS = 100_000       # CVODE internal steps per communication interval (fmpy's default is 500)

# fmpy.sundials declares CVodeSVtolerances only; a scalar absolute tolerance needs CVodeSStolerances.
_CVodeSStolerances = sundials_cvode.CVodeSStolerances
_CVodeSStolerances.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_double]
_CVodeSStolerances.restype = ctypes.c_int
# ... and its CVodeSolver.__del__ frees only the CVODE memory, leaking the dense matrix (nx^2 doubles: 0.5 MB for
# 246 states), the linear solver, two vectors and the SUNContext of every solver; free_solver frees them.
_SUNLinSolFree = sundials_core.SUNLinSolFree
_SUNLinSolFree.argtypes, _SUNLinSolFree.restype = [ctypes.c_void_p], ctypes.c_int
_SUNMatDestroy = sundials_core.SUNMatDestroy
_SUNMatDestroy.argtypes, _SUNMatDestroy.restype = [ctypes.c_void_p], None
_N_VDestroy = sundials_core.N_VDestroy
_N_VDestroy.argtypes, _N_VDestroy.restype = [N_Vector], None
_SUNContext_Free = sundials_core.SUNContext_Free
_SUNContext_Free.argtypes, _SUNContext_Free.restype = [ctypes.POINTER(ctypes.c_void_p)], ctypes.c_int


class HeldInputs:
    """The `input` object fmpy's CVodeSolver calls in its root function: our inputs are held in the FMU (ZOH)."""

    def apply(self, time: float) -> None:
        """Nothing to apply: inputs were set with fmi*Set before the step and stay constant during it."""


class ContinuousModel(NamedTuple):
    """The callbacks fmpy's CVodeSolver integrates, each on a ctypes double pointer and a count (set_time on a
    time): one Model Exchange instance's (ModelExchangeStepper.continuous_model) or a strongly coupled system's."""

    get_x: Callable[..., None]
    set_x: Callable[..., None]
    get_dx: Callable[..., None]
    get_z: Callable[..., None]
    get_nominals: Callable[..., None]
    set_time: Callable[[float], None]


def guarded(get_dx: Callable[..., None], on_error: Callable[[Exception], None],
            errors: tuple[type[Exception], ...] = (FMICallException,)) -> Callable[..., None]:
    """`get_dx(dx, n)` for CVODE's right-hand side: one of `errors` goes to `on_error` and NaN derivatives fail
    the step (raising inside a ctypes callback would be ignored)."""
    def derivatives(dx: ctypes.POINTER(ctypes.c_double), n: int) -> None:
        try:
            get_dx(dx, n)
        except errors as e:
            on_error(e)
            np.ctypeslib.as_array(dx, (n,))[:] = np.nan
    return derivatives


def new_solver(model: ContinuousModel, nx: int, nz: int, start_time: float, rtol: float, atol: float,
               max_step: float | None) -> CVodeSolver:
    """fmpy's CVodeSolver on `model` (its get_dx `guarded`), with a real absolute tolerance and a large step
    budget."""
    solver = CVodeSolver.__new__(CVodeSolver)
    solver.cvode_mem = None  # fmpy's __del__ reads it: set before __init__ can fail (an FMI error in it)
    solver.__init__(nx=nx, nz=nz, get_x=model.get_x, set_x=model.set_x, get_dx=model.get_dx, get_z=model.get_z,
                    get_nominals=model.get_nominals, set_time=model.set_time, input=HeldInputs(),
                    startTime=start_time, maxStep=max_step if max_step is not None else math.inf,
                    relativeTolerance=rtol, maxNumSteps=MAX_NUM_STEPS)
    if _CVodeSStolerances(solver.cvode_mem, rtol, atol) != 0:
        raise SimulationError(f"CVodeSStolerances(rtol={rtol}, atol={atol}) failed")
    return solver


def free_solver(solver: CVodeSolver) -> None:
    """Free all that fmpy's CVodeSolver allocated (its __del__ frees the CVODE memory only), in reverse order."""
    CVodeFree(ctypes.byref(ctypes.c_void_p(solver.cvode_mem)))
    solver.cvode_mem = None  # so that __del__ calls CVodeFree(NULL), which does nothing
    _SUNLinSolFree(solver.LS)
    _SUNMatDestroy(solver.A)
    _N_VDestroy(solver.x)
    _N_VDestroy(solver.abstol)
    _SUNContext_Free(ctypes.byref(solver.sunctx))
