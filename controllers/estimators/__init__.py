"""State estimators on the controller's own model: `EKF`, `MHE`, and the observability check of a sensor set
(docs/estimation.md)."""
