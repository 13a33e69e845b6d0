"""``hst demo`` and ``hst models``: the shipped models, run and listed."""

from __future__ import annotations

import argparse
import json
import math
import warnings
from pathlib import Path

from .. import create_model, list_models
from ..data.dataset import WindowDataset, collate_scenes
from ..data.schema import Recording
from ..data.synthetic import make_demo_recording
from ..data.windows import WindowSpec
from ..eval.runner import evaluate
from ._common import format_table


def demo_scene(pretrained: str, seed: int = 0) -> tuple[Recording, WindowDataset, tuple[float, ...], str]:
    """The demo's recording, its windows, the horizons (s) scored and what it is, for a shipped model: the
    ETH/UCY models on a synthetic crossing (8 observed -> 12 predicted steps of 0.4 s, every agent present
    throughout scored), the synthetic crowd's on a minute of the crowd, with keypoints and head yaw (the JRDB
    protocol: 7 -> 12 steps of 1/3 s, people within 7 m of the robot)."""
    from ..models.hst.pretrained import pretrained_info

    if pretrained_info(pretrained).get("dataset") == "crowd":
        from ..data import crowd
        from ..data import jrdb_protocol as jp

        rec = crowd.make_crowd_recording(seed, crowd.CrowdConfig(duration_s=60.0), name="demo-crowd")
        return (rec, WindowDataset([rec], jp.PROTOCOL, transform=jp.eval_transform()), (1.0, 4.0),
                "a minute of the synthetic crowd, with pose")
    rec = make_demo_recording(seed=seed)
    return (rec, WindowDataset([rec], WindowSpec(num_hist=8, num_future=12, stride=1, score="full")), (1.2, 4.8),
            "synthetic crossing scene")


def cmd_demo(args: argparse.Namespace) -> int:
    from ..viz import plot_predictions

    out = Path(args.out)
    rec, ds, horizons, what = demo_scene(args.pretrained, args.seed)
    hst = create_model("hst", pretrained=args.pretrained)
    models = {f"hst ({args.pretrained})": hst, "constant-velocity": create_model("constant-velocity"),
              "constant-velocity-sampled": create_model("constant-velocity-sampled", seed=args.seed,
                                                        num_modes=hst.num_modes)}  # best of as many as HST's
    results = {name: evaluate(m, ds, horizons, batch_size=64, progress=False) for name, m in models.items()}
    spec, scored = ds.spec, next(iter(results.values()))["num_agents_scored"]  # after the scene's own rules
    print(f"demo scene: {rec.tracks['agent_id'].nunique()} people, {len(ds)} windows, {scored} scored "
          f"agent-windows ({spec.num_hist} observed -> {spec.num_future} predicted steps, dt={rec.dt:.3g} s)")
    print(format_table(results))
    # plot the window with the most scored agents
    best = max(range(len(ds)), key=lambda i: int(ds.scene(i).score_mask.sum()))
    batch = collate_scenes([ds.scene(best)])
    png = plot_predictions(batch, {n: m.forecast(batch) for n, m in models.items()}, out / "demo.png",
                           title=f"hst demo: {what} (history solid, ground truth dashed black, "
                                 "modes thin, most likely mode thick)")
    rec.to_parquet(out / "demo_recording.parquet")
    (out / "demo_metrics.json").write_text(json.dumps(results, indent=2) + "\n")
    # the scene streamed frame by frame through the online Predictor, as a robot would run the model
    from ..deploy.predictor import Predictor
    from ..deploy.replay import replay

    with warnings.catch_warnings():  # the crowd's people carry keypoints and head yaw, read or not
        warnings.filterwarnings("ignore", message="this model reads", category=UserWarning)
        page = replay(rec, Predictor.from_pretrained(args.pretrained), out / "replay", gif_frames=0,
                      progress=False, html_frames=1000, model_name=args.pretrained).page
    print(f"wrote {png}, {out / 'demo_metrics.json'} and {out / 'demo_recording.parquet'}")
    print(f"and {page}: the scene replayed through the online Predictor, every prediction; open it in a browser")
    return 0


def cmd_models(args: argparse.Namespace) -> int:
    """The registered models, then each shipped HST with what it was trained for and its validation figures."""
    from safetensors import safe_open

    from ..models.hst.pretrained import list_pretrained, pretrained_info, pretrained_path
    from ..train.checkpoint import read_model_config

    print(f"models (hst eval --model NAME): {', '.join(list_models())}")
    rows = []
    for name in list_pretrained():
        info, path = pretrained_info(name), pretrained_path(name)
        cfg = read_model_config(path)
        with safe_open(str(path), framework="pt") as f:
            numbers = sum(math.prod(f.get_slice(k).get_shape()) for k in f.keys())  # weights and buffers
        cal = info.get("calibration") or {}  # the shipped weights on the whole validation split
        val = {k: cal[k]["chosen"] for k in ("min_ade", "min_fde") if isinstance(cal.get(k), dict)} \
            or info.get("val") or {}
        rows.append((name, info.get("dataset", ""), info.get("scene") or "-", f"{info.get('dt') or 0:.3g}",
                     f"{cfg.num_hist}->{cfg.num_future}", str(cfg.num_modes), f"{numbers / 1e3:.0f}k",
                     f"{path.stat().st_size / 1e6:.1f}",
                     f"{val['min_ade']:.3f}/{val['min_fde']:.3f}" if "min_ade" in val else "",
                     f"{info['train_minutes']:g}" if "train_minutes" in info else ""))
    head = ("pretrained", "dataset", "held out", "dt s", "steps", "modes", "numbers", "MB", "val minADE/FDE",
            "train min")
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    print("\nshipped weights (hst eval --pretrained NAME, Predictor.from_pretrained(NAME); test figures and "
          "how they were trained: docs/results.md, for crowd-* docs/crowd.md):")
    for r in [head, *rows]:
        print("  " + "  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip())
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    """The command's arguments, on the ``hst`` parser's subcommands ``sub``."""
    d = sub.add_parser("demo", help="run a shipped HST model and the baselines on a synthetic scene, and plot them")
    d.add_argument("--out", default="hst-demo", help="output folder (default: hst-demo)")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--pretrained", default="eth_ucy-zara1",
                   help="the shipped HST model to run (`hst models`); a crowd-* model runs on the synthetic "
                        "crowd, with pose")
    d.set_defaults(func=cmd_demo)

    m = sub.add_parser("models", help="list the models and the trained weights shipped in the package")
    m.set_defaults(func=cmd_models)
