"""Deployment: the streaming :class:`Predictor` for robots, and export to TorchScript and ONNX."""

from .export import TensorForecaster, export_onnx, export_torchscript
from .predictor import Detection, DetectionError, Forecast, Predictor, TrackForecast

__all__ = ["Detection", "DetectionError", "Forecast", "Predictor", "TensorForecaster", "TrackForecast", "export_onnx",
           "export_torchscript"]
