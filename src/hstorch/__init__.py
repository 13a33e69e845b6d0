"""hstorch: the Human Scene Transformer for human trajectory prediction, in PyTorch."""

from importlib.metadata import PackageNotFoundError, version

from .data.dataset import SceneBatch, WindowDataset, collate_scenes
from .data.schema import DataFormatError, Recording
from .data.windows import Scene, WindowSpec
from .deploy import Detection, Predictor
from .models import baselines as _baselines  # noqa: F401  (registers the baselines)
from .models.hst import HSTConfig, HumanSceneTransformer  # registers "hst"
from .models.registry import Forecaster, create_model, list_models, register_model
from .prediction import Prediction

try:
    __version__ = version("hstorch")  # pyproject.toml's, the one place it is written
except PackageNotFoundError:  # run from a source tree that was never installed
    __version__ = "unknown"
__all__ = ["DataFormatError", "Detection", "Forecaster", "HSTConfig", "HumanSceneTransformer", "Prediction",
           "Predictor", "Recording", "Scene", "SceneBatch", "WindowDataset", "WindowSpec", "collate_scenes",
           "create_model", "list_models", "register_model"]
