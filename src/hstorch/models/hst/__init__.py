"""The Human Scene Transformer: one module per block of the paper's Figure 3."""

from .config import ABLATIONS, PRESETS, HSTConfig, load_config
from .model import HumanSceneTransformer, create_hst

__all__ = ["ABLATIONS", "PRESETS", "HSTConfig", "HumanSceneTransformer", "create_hst", "load_config"]
