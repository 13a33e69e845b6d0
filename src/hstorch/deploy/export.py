"""Export an HST for runtimes without hstorch: TorchScript and ONNX, with a dynamic number of agents.

The exported function takes plain tensors, NaN = missing, in any frame:

* ``history`` ``[B, A, H, 2]`` the observed positions (metres), the last step is "now";
* ``keypoints`` ``[B, A, H, 33, 3]`` and ``head_yaw`` ``[B, A, H, 1]``, only for models that use them;

and returns ``means [B, A, F, M, 2]``, ``scale_tril [B, A, F, M, 2, 2]`` (lower-triangular Cholesky
factors) and ``logits [B, M]`` (the scene-level mixture weights before the softmax), in the same frame.
A padding agent (all NaN) gets finite, meaningless outputs.

ONNX needs the optional extra: ``pip install "hstorch[export]"`` (onnx, onnxscript; onnxruntime to run it).
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from ..data.dataset import SceneBatch
from ..models.hst.model import HumanSceneTransformer

OUTPUT_NAMES = ("means", "scale_tril", "logits")


class TensorForecaster(nn.Module):
    """An HST as a function of tensors (eval mode, no SceneBatch): what export traces."""

    def __init__(self, model: HumanSceneTransformer) -> None:
        super().__init__()
        self.model = model.eval()
        self.input_names = ["history"] + [f for f in ("keypoints", "head_yaw") if f in model.cfg.features]

    def forward(self, history: torch.Tensor, keypoints: torch.Tensor | None = None,
                head_yaw: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        B, A, H = history.shape[:3]
        batch = SceneBatch(history, torch.ones(B, A, dtype=torch.bool, device=history.device), num_hist=H,
                           dt=0.0, keypoints=keypoints, head_yaw=head_yaw)
        pred = self.model(batch)
        return pred.means, pred.scale_tril, pred.logits

    def example_inputs(self, num_agents: int = 5, batch_size: int = 1) -> tuple[torch.Tensor, ...]:
        """Finite example inputs of the right shapes (walks), with one missing step."""
        g = torch.Generator().manual_seed(0)
        H = self.model.cfg.num_hist
        history = torch.randn(batch_size, num_agents, H, 2, generator=g).cumsum(2) * 0.4
        history[0, 0, 0] = float("nan")
        extra = {"keypoints": (33, 3), "head_yaw": (1,)}
        return (history, *[torch.randn(batch_size, num_agents, H, *extra[n], generator=g)
                           for n in self.input_names[1:]])


def export_torchscript(model: HumanSceneTransformer, path: str | Path) -> Path:
    """Trace the model to a TorchScript file (``torch.jit.load(path)(history)``); any agent count."""
    import warnings

    wrapper = TensorForecaster(model)
    with torch.no_grad(), warnings.catch_warnings():
        # the traced shape checks only involve the fixed numbers of steps, never the agent count
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        traced = torch.jit.trace(wrapper, wrapper.example_inputs(), check_trace=False)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    traced.save(str(path))
    return path


def export_onnx(model: HumanSceneTransformer, path: str | Path, max_agents: int = 1024) -> Path:
    """Export to ONNX with the batch and agent axes dynamic (up to ``max_agents`` agents)."""
    try:
        import onnxscript  # noqa: F401  (the exporter needs it)
    except ImportError as e:
        raise ImportError('ONNX export needs the export extra: pip install "hstorch[export]"') from e
    wrapper = TensorForecaster(model)
    inputs = wrapper.example_inputs(batch_size=2)  # not 1: export would fix a size-1 axis
    batch, agents = torch.export.Dim("batch", min=1, max=4096), torch.export.Dim("agents", min=1, max=max_agents)
    dynamic = {name: {0: batch, 1: agents} for name in wrapper.input_names}  # exactly the inputs given
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with torch.no_grad():
        torch.onnx.export(wrapper, inputs, str(path), dynamo=True, dynamic_shapes=dynamic,
                          input_names=wrapper.input_names, output_names=list(OUTPUT_NAMES), verbose=False)
    return path
