"""The estimators (docs/estimation.md): the battery EKF (``battery_ekf``), the kinematic filter
(``kinematics``), the pack state kept across restarts (``pack_state``) and the autopilots' own estimates as
baselines (``baselines``). Callers import the module they need (``battery_ekf`` pulls in filterpy and scipy,
so the package imports nothing by itself)."""

__all__ = ["baselines", "battery_ekf", "kinematics", "pack_state"]
