"""The forecaster interface and a registry of models by name (``hst eval --model NAME``)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

from ..data.dataset import SceneBatch
from ..prediction import Prediction


@runtime_checkable
class Forecaster(Protocol):
    """What every model implements: a batch of scenes in, a :class:`Prediction` of the future out.

    ``forecast`` must only read the history steps of ``batch`` (``batch.history()`` and the history of
    any other feature) and predict ``batch.num_future`` steps.
    """

    num_modes: int

    def forecast(self, batch: SceneBatch) -> Prediction: ...


_MODELS: dict[str, Callable[..., Forecaster]] = {}


def register_model(name: str) -> Callable[[Callable[..., Forecaster]], Callable[..., Forecaster]]:
    def deco(factory: Callable[..., Forecaster]) -> Callable[..., Forecaster]:
        if name in _MODELS:
            raise ValueError(f"model '{name}' is already registered")
        _MODELS[name] = factory
        return factory
    return deco


def list_models() -> list[str]:
    return sorted(_MODELS)


def create_model(name: str, **kwargs: object) -> Forecaster:
    if name not in _MODELS:
        raise ValueError(f"unknown model '{name}'; available: {', '.join(list_models())}")
    return _MODELS[name](**kwargs)
