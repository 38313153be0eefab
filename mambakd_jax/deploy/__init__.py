"""Deployment: exported detectors (`export`), the robot-side inference API (`Detector`) and the
pedestrian-in-path safety check (`safety`). Importing this package pulls in no training code."""

from mambakd_jax.deploy.detector import Detector, export_workdir
from mambakd_jax.deploy.export import export_detector, export_predict_fn, load_artifact
from mambakd_jax.deploy.safety import Corridor, CorridorReport, check_corridor, yaw_transform

__all__ = ["Corridor", "CorridorReport", "Detector", "check_corridor", "export_detector",
           "export_predict_fn", "export_workdir", "load_artifact", "yaw_transform"]
