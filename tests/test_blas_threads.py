"""controllers.blas: casadi's OpenBLAS runs one thread unless $OPENBLAS_NUM_THREADS says; runs record it."""
from __future__ import annotations

import ctypes
import json
from pathlib import Path

import pytest

from controllers import blas
from controllers import cstr as C
from controllers import formulations as F
from controllers.mpc import MPC
from cosim.master import run_closed_loop
from scenarios import cstr_common

pytestmark = pytest.mark.skipif(blas.threads() is None, reason="this casadi build has no OpenBLAS of its own")


@pytest.fixture
def one_per_core():
    """casadi's OpenBLAS at 2 threads, OpenBLAS' own default on this 2-core machine; pinned back after."""
    blas._openblas().openblas_set_num_threads(2)
    assert blas.threads() == 2
    yield
    blas.pin_threads()


def test_pin_follows_the_environment_else_one(one_per_core, monkeypatch):
    monkeypatch.delenv(blas.ENV, raising=False)
    assert blas.pin_threads() == 1 and blas.threads() == 1
    monkeypatch.setenv(blas.ENV, "2")
    assert blas.pin_threads() == 2
    monkeypatch.setenv(blas.ENV, "many")  # not a thread count: the default
    assert blas.pin_threads() == 1


def test_a_controller_pins_it_and_the_manifest_records_it(one_per_core, monkeypatch, tmp_path):
    monkeypatch.delenv(blas.ENV, raising=False)
    ctrl = MPC(C.problem(N=10), F.stabilizing(0.9))
    assert blas.threads() == 1 and ctrl.manifest["casadi_openblas_threads"] == 1
    plant = cstr_common.make_plant("fmu")
    try:
        run_closed_loop(plant, ctrl, sample_time=1.0, n_steps=2, start_values={"cA": 0.1, "cB": 1.0},
                        out_dir=tmp_path)
    finally:
        plant.close()
    settings = json.loads((tmp_path / "manifest.json").read_text())["controller_settings"]
    assert settings["formulation"] == "eMPC-sc 0.9" and settings["N"] == 10
    assert settings["casadi_openblas_threads"] == 1 and settings["solver"]["tol"] == 1e-8


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="reads the process' mapped libraries (Linux)")
def test_the_pinned_instance_is_the_one_ipopt_runs_on(one_per_core, monkeypatch):
    """The wheel ships three copies of the library: opening one by path would pin a second instance."""
    monkeypatch.delenv(blas.ENV, raising=False)
    MPC(C.problem(N=10), F.stabilizing(0.9))
    mapped = {line.split()[-1] for line in Path("/proc/self/maps").read_text().splitlines()
              if "libcasadi-tp-openblas" in line}
    assert len(mapped) == 1                                      # no second instance was loaded
    assert ctypes.CDLL(mapped.pop()).openblas_get_num_threads() == 1   # the mapped one is pinned
