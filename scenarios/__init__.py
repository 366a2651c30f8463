"""Runnable studies and use cases (one script per study); importable so sweeps and tests can reuse them."""
