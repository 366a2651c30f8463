"""Shared fixtures: the session-built test FMUs of tests/fmu_factory.py."""
from tests.fmu_factory import (c3_fmus, c_fmus, crash_fmu, cstr_fmu_file, faults_fmu, gemseo_fmus,  # noqa: F401
                                tank_fmu)
pytest_plugins = ["pytester"]
