"""Deployment: the streaming :class:`Predictor` for robots; export to TorchScript and ONNX, and ahead-of-time
compilation (AOTInductor)."""

from ..eval.collision import CollisionMap
from .export import AOTIForecaster, SizeSwitch, TensorForecaster, export_aoti, export_onnx, export_torchscript
from .predictor import Detection, DetectionError, Forecast, Predictor, TrackForecast
from .risk import CollisionRisk, disc_probability

__all__ = ["AOTIForecaster", "CollisionMap", "CollisionRisk", "Detection", "DetectionError", "Forecast", "Predictor",
           "SizeSwitch", "TensorForecaster", "TrackForecast", "disc_probability", "export_aoti", "export_onnx",
           "export_torchscript"]
