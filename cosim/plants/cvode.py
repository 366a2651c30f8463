"""FMPy's CVODE (`fmpy.sundials.CVodeSolver`) as the Model Exchange stepper uses it: a scalar absolute
tolerance, a large step budget, the derivatives through fmpy's raw function, and all its memory freed.
"""
from __future__ import annotations

import ctypes
import math
from typing import Callable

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


def new_solver(fmu: object, get_dx: Callable[..., None], on_error: Callable[[FMICallException], None], nx: int,
               nz: int, start_time: float, rtol: float, atol: float, max_step: float | None) -> CVodeSolver:
    """fmpy's CVodeSolver on FMPy's instance `fmu`, with a real absolute tolerance and a large step budget.

    get_dx: fmpy's raw derivatives function (component, dx, nx), called without its getDerivatives wrapper as
    this runs per RHS; an FMICallException in it goes to `on_error` and fails CVODE (raising inside a ctypes
    callback would be ignored)."""
    instance = fmu.component

    def derivatives(dx: ctypes.POINTER(ctypes.c_double), n: int) -> None:
        try:
            get_dx(instance, dx, n)
        except FMICallException as e:
            on_error(e)
            np.ctypeslib.as_array(dx, (n,))[:] = np.nan

    solver = CVodeSolver.__new__(CVodeSolver)
    solver.cvode_mem = None  # fmpy's __del__ reads it: set before __init__ can fail (an FMI error in it)
    solver.__init__(nx=nx, nz=nz, get_x=fmu.getContinuousStates, set_x=fmu.setContinuousStates, get_dx=derivatives,
                    get_z=fmu.getEventIndicators, get_nominals=fmu.getNominalsOfContinuousStates,
                    set_time=fmu.setTime, input=HeldInputs(), startTime=start_time,
                    maxStep=max_step if max_step is not None else math.inf,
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
