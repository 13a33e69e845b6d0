"""Export an HST for runtimes without hstorch: TorchScript and ONNX, with a dynamic number of agents; and
ahead-of-time compilation (AOTInductor) to a native library, the fastest way to run it from Python or C++.

The exported function takes plain tensors, NaN = missing, in any frame:

* ``history`` ``[B, A, H, 2]`` the observed positions (metres), the last step is "now";
* ``keypoints`` ``[B, A, H, 33, 3]`` and ``head_yaw`` ``[B, A, H, 1]``, only for models that use them;

and returns ``means [B, A, F, M, 2]``, ``scale_tril [B, A, F, M, 2, 2]`` (lower-triangular Cholesky
factors) and ``logits [B, M]`` (the scene-level mixture weights before the softmax), in the same frame.
A padding agent (all NaN) gets finite, meaningless outputs.

ONNX needs the optional extra: ``pip install "hstorch[export]"`` (onnx, onnxscript; onnxruntime to run it).
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import nn

from ..data.dataset import SceneBatch
from ..models.hst.config import HSTConfig, from_dict, to_dict
from ..models.hst.layers import MultiHeadAttention
from ..models.hst.model import HumanSceneTransformer
from ..prediction import Prediction

OUTPUT_NAMES = ("means", "scale_tril", "logits")


class TensorForecaster(nn.Module):
    """An HST as a function of tensors (eval mode, no SceneBatch): what export traces."""

    def __init__(self, model: HumanSceneTransformer) -> None:
        super().__init__()
        if model.cfg.scene_encoder is not None:
            memory = ", a scene memory" if model.cfg.scene_memory else ""
            raise ValueError(f"the exports take history, keypoints and head yaw only; this model has a scene "
                             f"encoder ({model.cfg.scene_encoder!r}{memory}): run it in PyTorch "
                             "(Predictor.from_checkpoint)")
        self.model = model.eval()
        self.input_names = ["history"] + [f for f in ("keypoints", "head_yaw") if f in model.cfg.features]
        self.eval()  # the wrapper too: the exporters check its own flag

    def forward(self, history: torch.Tensor, keypoints: torch.Tensor | None = None,
                head_yaw: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        B, A, H = history.shape[:3]
        batch = SceneBatch(history, torch.ones(B, A, dtype=torch.bool, device=history.device), num_hist=H,
                           dt=self.model.dt or 1.0, keypoints=keypoints, head_yaw=head_yaw)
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


def export_metadata(model: HumanSceneTransformer, dt: float | None = None,
                    max_agents: int | None = None) -> dict[str, str]:
    """What every export records beside its graph: the model config, the input names, the sizes a caller
    in another language needs (``hstorch_num_hist``, ``hstorch_num_future``, ``hstorch_num_modes``), the
    model's step ``dt`` (seconds; when known) and, where there is one, the agent limit."""
    wrapper = TensorForecaster(model)
    cfg = model.cfg
    meta = {"hstorch_config": json.dumps(to_dict(cfg)), "hstorch_inputs": ",".join(wrapper.input_names),
            "hstorch_num_hist": str(cfg.num_hist), "hstorch_num_future": str(cfg.num_future),
            "hstorch_num_modes": str(cfg.num_modes)}
    if max_agents is not None:
        meta["hstorch_max_agents"] = str(int(max_agents))
    if dt is not None:
        meta["hstorch_dt"] = repr(float(dt))
    return meta


def export_torchscript(model: HumanSceneTransformer, path: str | Path, baked: bool = True,
                       dt: float | None = None) -> Path:
    """Trace the model to a TorchScript file (``torch.jit.load(path)(history)``); any agent count. Traced
    from ``model.baked()`` (as :func:`export_aoti`) unless ``baked=False``. The file holds
    :func:`export_metadata` as the extra file ``hstorch.json`` (``torch.jit.load(path, _extra_files=...)``)."""
    import warnings

    wrapper = TensorForecaster(model.baked() if baked else model)
    with torch.no_grad(), warnings.catch_warnings():
        # the traced shape checks only involve the fixed numbers of steps, never the agent count
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        traced = torch.jit.trace(wrapper, wrapper.example_inputs(), check_trace=False)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    traced.save(str(path), _extra_files={"hstorch.json": json.dumps(export_metadata(model, dt))})
    return path


def export_onnx(model: HumanSceneTransformer, path: str | Path, max_agents: int = 1024,
                dt: float | None = None) -> Path:
    """Export to ONNX with the batch and agent axes dynamic (up to ``max_agents`` agents). The mode attention
    stays one attention op here: ONNX Runtime ran the compiler forms of ``few_key_attention`` 0.92x to 1.0x as
    fast (docs/performance.md). The model's ``metadata_props`` hold :func:`export_metadata`."""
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
    import logging
    import warnings

    quiet = logging.getLogger("torch.onnx")  # the exporter's notes on torchvision ops this model never uses
    level = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        with torch.no_grad(), MultiHeadAttention.flash_for_modes(), warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*treespec.*LeafSpec")  # torch's own deprecation
            # every input shares the batch and agent axes on purpose: the exporter's note on it says nothing
            warnings.filterwarnings("ignore", message=r".*The axis name: \w+ will not be used, since it shares")
            # the weights inside the one file (a few MB, far below protobuf's 2 GB): it can be copied alone
            torch.onnx.export(wrapper, inputs, str(path), dynamo=True, dynamic_shapes=dynamic, external_data=False,
                              input_names=wrapper.input_names, output_names=list(OUTPUT_NAMES), verbose=False)
    finally:
        quiet.setLevel(level)
    import onnx

    proto = onnx.load(str(path))
    onnx.helper.set_model_props(proto, export_metadata(model, dt, max_agents))
    onnx.save(proto, str(path))
    return path


def export_aoti(model: HumanSceneTransformer, path: str | Path, max_agents: int = 1024,
                dt: float | None = None, options: dict[str, object] | None = None, example_agents: int = 3,
                baked: bool = True) -> Path:
    """Compile the model ahead of time with AOTInductor into a ``.pt2`` package (a native library and the
    weights; batch and agent count dynamic, up to ``max_agents``). Needs a C++ compiler, and takes a minute
    or two. The package records the model config (and ``dt`` if given), so
    :class:`AOTIForecaster` and ``Predictor.from_aoti`` need nothing else. It runs on the torch
    version and CPU kind it was built with: build it on the robot.

    ``options``: further Inductor settings (for example ``{"max_autotune": True}``; what they do here is
    measured by ``benchmarks/aoti_options.py``). ``example_agents``: the agent count the build traces with,
    where options that time kernels (``max_autotune``) choose them.

    The package is built from ``model.baked()`` (the same function, with the weights inference derives
    from the parameters computed once, and the linear layers stored transposed), so it holds those weights
    as constants; ``baked=False`` builds from the model as it is (to compare: docs/performance.md)."""
    if not 2 <= example_agents <= max_agents:
        raise ValueError(f"example_agents must be in [2, max_agents={max_agents}], got {example_agents}")
    if baked:
        model = model.baked()
    wrapper = TensorForecaster(model)
    # batch 2, agents >= 2: export would fix a size-1 axis
    inputs = wrapper.example_inputs(num_agents=example_agents, batch_size=2)
    batch, agents = torch.export.Dim("batch", min=1, max=4096), torch.export.Dim("agents", min=1, max=max_agents)
    dynamic = tuple({0: batch, 1: agents} for _ in inputs)
    meta = export_metadata(model, dt, max_agents)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with torch.no_grad():
        program = torch.export.export(wrapper, inputs, dynamic_shapes=dynamic)
        out = torch._inductor.aoti_compile_and_package(
            program, package_path=str(path), inductor_configs={**(options or {}), "aot_inductor.metadata": meta})
    return Path(out)


class AOTIForecaster:
    """A package from :func:`export_aoti` behind the Forecaster interface (``forecast(batch)``,
    ``cfg``, ``num_modes``), so that the :class:`~hstorch.deploy.Predictor` and the evaluation can use it."""

    def __init__(self, path: str | Path) -> None:
        from torch._inductor import aoti_load_package

        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such compiled model (make one with hst export --format aoti)")
        try:
            self.runner = aoti_load_package(str(path))
        except Exception as e:  # noqa: BLE001  (the loader raises RuntimeError, ValueError, ...)
            raise ValueError(f"{path}: not a loadable AOTInductor package ({type(e).__name__}: {e}); it runs "
                             "only with the torch version and the kind of machine that built it") from e
        meta = self.runner.get_metadata()
        if "hstorch_config" not in meta:
            raise ValueError(f"{path}: an AOTInductor package without an hstorch model config in its metadata")
        self.path = path
        self.cfg: HSTConfig = from_dict(json.loads(meta["hstorch_config"]))
        self.num_modes = self.cfg.num_modes
        self.dt = float(meta["hstorch_dt"]) if "hstorch_dt" in meta else None
        self.input_names = meta["hstorch_inputs"].split(",")
        self.max_agents = int(meta.get("hstorch_max_agents", "1024"))  # packages built before it was recorded

    def __call__(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The exported function: ``history [B, A, H, 2]`` (and keypoints, head_yaw) -> means, scale_tril, logits."""
        if len(inputs) != len(self.input_names):
            raise ValueError(f"{self.path.name} takes {len(self.input_names)} tensors ({', '.join(self.input_names)}),"
                             f" got {len(inputs)}")
        if inputs[0].shape[1] > self.max_agents:
            raise ValueError(f"{self.path.name} was built for at most {self.max_agents} agents, got "
                             f"{inputs[0].shape[1]}; export again with a larger max_agents (or pass fewer people)")
        return tuple(self.runner.loader.boxed_run([x.contiguous() for x in inputs]))

    def forecast(self, batch: SceneBatch) -> Prediction:
        H = self.cfg.num_hist
        fields = {"history": batch.positions, "keypoints": batch.keypoints, "head_yaw": batch.head_yaw}
        tails = {"history": (2,), "keypoints": (33, 3), "head_yaw": (1,)}
        B, A = batch.positions.shape[:2]
        inputs = []
        for name in self.input_names:
            value = fields[name]
            if value is None:
                value = torch.full((B, A, batch.num_hist, *tails[name]), float("nan"))
            value = value[:, :, max(batch.num_hist - H, 0):batch.num_hist].float()
            if value.shape[2] < H:  # a shorter history: missing at the start
                pad = torch.full((B, A, H - value.shape[2], *tails[name]), float("nan"))
                value = torch.cat([pad, value], 2)
            inputs.append(value)
        means, tril, logits = self(*inputs)
        F = batch.num_future or self.cfg.num_future
        if F > self.cfg.num_future:
            raise ValueError(f"the batch asks for {F} future steps; this model predicts {self.cfg.num_future}")
        return Prediction(means[:, :, :F], tril[:, :, :F], logits)


class SizeSwitch:
    """Two builds of one model behind the Forecaster interface, chosen per call by the scene's agent count:
    ``few`` below ``crowd_from`` agents, ``crowd`` from there on. For example the float32 AOTInductor package,
    fastest for a few people, and the bf16 one (``hst export --bf16``), fastest in crowds
    (docs/performance.md)."""

    def __init__(self, few: object, crowd: object, crowd_from: int = 10) -> None:
        if crowd_from < 2:
            raise ValueError(f"crowd_from must be at least 2 agents, got {crowd_from}")
        cfgs = [getattr(f, "cfg", None) for f in (few, crowd)]
        if None in cfgs or to_dict(cfgs[0]) != to_dict(cfgs[1]):
            raise ValueError("SizeSwitch needs two builds of the same model (their configs differ or are unknown)")
        self.few, self.crowd, self.crowd_from = few, crowd, int(crowd_from)
        self.cfg: HSTConfig = cfgs[0]
        self.num_modes = self.cfg.num_modes
        self.dt = getattr(few, "dt", None)

    def forecast(self, batch: SceneBatch) -> Prediction:
        return (self.few if batch.positions.shape[1] < self.crowd_from else self.crowd).forecast(batch)
