"""Shared fixtures: the session-built test FMUs of tests/fmu_factory.py."""
from tests.fmu_factory import c3_fmus, c_fmus, crash_fmu, cstr_fmu_file, gemseo_fmus, tank_fmu  # noqa: F401
pytest_plugins = ["pytester"]
