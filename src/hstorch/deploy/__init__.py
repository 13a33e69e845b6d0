"""Deployment: the streaming :class:`Predictor` for robots."""

from .predictor import Detection, DetectionError, Forecast, Predictor, TrackForecast

__all__ = ["Detection", "DetectionError", "Forecast", "Predictor", "TrackForecast"]
