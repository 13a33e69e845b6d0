import dataclasses
import math

import numpy as np
import pytest
from torch.utils.data import Subset

from hstorch import create_model
from hstorch.data import eth_ucy
from hstorch.data.dataset import WindowDataset
from hstorch.data.schema import KEYPOINT_COLUMNS
from hstorch.eval.runner import evaluate
from hstorch.models.hst.pretrained import list_pretrained, pretrained_info, pretrained_path

CROWD_FEATURES = {"crowd-position": ("position",), "crowd-head_yaw": ("position", "head_yaw"),
                  "crowd-keypoints": ("position", "keypoints"), "crowd-pose": ("position", "keypoints", "head_yaw"),
                  "crowd-position-walls": ("position",)}


def test_shipped_models_load_and_are_small():
    names = list_pretrained()
    assert {"eth_ucy-zara1", *CROWD_FEATURES} <= set(names)
    for name in names:
        assert pretrained_path(name).stat().st_size < 5 * 2**20
        m = create_model("hst", pretrained=name)
        info = pretrained_info(name)
        assert not m.training and info["step"] > 0
        if name.startswith("eth_ucy-"):  # the authors' ETH/UCY preset, one model per held-out scene
            assert m.cfg.num_modes == 20 and info["scene"] == name.split("-", 1)[1] and m.dt == 0.4
        else:  # the synthetic crowd: the JRDB preset, and the inputs the name says
            assert info["dataset"] == "crowd" and info["scene"] is None
            assert m.cfg.num_modes == 6 and tuple(m.cfg.features) == CROWD_FEATURES[name]
            assert m.dt == pytest.approx(1 / 3) and (m.cfg.num_hist, m.cfg.num_future) == (7, 12)
            assert (m.cfg.scene_encoder == "points") == name.endswith("-walls")  # the hall's walls as points
    with pytest.raises(ValueError, match="unknown pretrained"):
        pretrained_info("eth_ucy-mars")


@pytest.mark.parametrize("name", [n for n in list_pretrained() if n.startswith("eth_ucy-")])
def test_shipped_model_beats_sampled_cv_on_validation(eth_ucy_root, name):
    scene = name.split("-", 1)[1]
    ds = WindowDataset(eth_ucy.load_split(eth_ucy_root, scene, "val"), eth_ucy.PROTOCOL)
    sub = Subset(ds, np.linspace(0, len(ds) - 1, 40).astype(int).tolist())  # 40 windows, evenly spaced
    hst = evaluate(create_model("hst", pretrained=name), sub, progress=False)
    cv = evaluate(create_model("constant-velocity-sampled"), sub, progress=False)
    assert hst["min_ade"] < cv["min_ade"] and hst["min_fde"] < cv["min_fde"]


@pytest.fixture(scope="module")
def unseen_crowd():
    """A minute of the synthetic crowd from a seed outside the benchmark's (``hst data synth`` draws its
    recordings' seeds from ``--seed``): people none of the crowd models was trained or chosen on."""
    from hstorch.data import crowd

    return [crowd.make_crowd_recording(2026, crowd.CrowdConfig(duration_s=60.0))]


def test_shipped_crowd_models_read_pose_where_a_track_has_just_begun(unseen_crowd):
    """The paper's claim, from the shipped weights: with one observed step, keypoints or head yaw point the
    modes where a person will walk; with the whole history every model beats constant velocity."""
    from hstorch.data import jrdb_protocol as jp
    from hstorch.eval.studies import history_study

    models = {n: create_model("hst", pretrained=n) for n in CROWD_FEATURES} | {
        "cv": create_model("constant-velocity")}
    res = history_study(models, unseen_crowd, jp.PROTOCOL, jp.eval_transform(), steps=[1], every=2,
                        progress=False)
    one = {n: r["1"]["min_ade"] for n, r in res.items()}
    assert res["crowd-position"]["1"]["num_agents_scored"] > 300
    for name in ("crowd-head_yaw", "crowd-keypoints", "crowd-pose"):
        assert one[name] < one["crowd-position"], one
    assert all(res[n]["all"]["min_ade"] < res["cv"]["all"]["min_ade"] for n in CROWD_FEATURES), res
    # the same model and people with their pose hidden: it is the pose that helps, not the weights
    rec = unseen_crowd[0]
    blind = dataclasses.replace(rec, tracks=rec.tracks.assign(**{c: np.nan for c in ("head_yaw", *KEYPOINT_COLUMNS)}))
    unposed = history_study({"crowd-pose": models["crowd-pose"]}, [blind], jp.PROTOCOL, jp.eval_transform(), steps=[1],
                            every=2, progress=False)["crowd-pose"]
    assert unposed["1"]["num_agents_scored"] == res["crowd-pose"]["1"]["num_agents_scored"]
    assert one["crowd-pose"] < unposed["1"]["min_ade"], (one, unposed["1"]["min_ade"])


def test_the_walls_model_reads_the_walls_it_is_given(unseen_crowd):
    """crowd-position-walls forecasts from the hall's walls (the recording's scene points): moved 200 m away
    they change its forecasts, and without them it is refused; a model without a scene encoder ignores them."""
    from hstorch.data import jrdb_protocol as jp
    from hstorch.data.dataset import collate_scenes

    rec = unseen_crowd[0]
    walls = rec.meta["scene_points"]
    away = dataclasses.replace(rec, meta=rec.meta | {"scene_points": {"x": [x + 200.0 for x in walls["x"]],
                                                                      "y": list(walls["y"])}})
    bare = dataclasses.replace(rec, meta={k: v for k, v in rec.meta.items() if k != "scene_points"})
    windows = [WindowDataset([r], jp.PROTOCOL, transform=jp.eval_transform()) for r in (rec, away, bare)]
    idx = [0, len(windows[0]) // 2, len(windows[0]) - 1]
    for name, reads in (("crowd-position-walls", True), ("crowd-position", False)):
        model = create_model("hst", pretrained=name)
        here, there = (model.forecast(collate_scenes([w[i] for i in idx])).means for w in windows[:2])
        moved = (here - there).abs().nan_to_num().amax().item()
        assert (moved > 1e-3) == reads, (name, moved)
        if reads:
            with pytest.raises(ValueError, match="scene_points"):
                model.forecast(collate_scenes([windows[2][i] for i in idx]))


def _same(a, b) -> bool:  # JSON lists against config tuples
    def norm(v):
        return list(v) if isinstance(v, list | tuple) else v

    return norm(a) == norm(b)


@pytest.mark.parametrize("name", list_pretrained())
def test_recipe_gives_back_the_shipped_runs_configs(name):
    import dataclasses

    from hstorch.models.hst.config import to_dict
    from hstorch.train.checkpoint import read_model_config
    from hstorch.train.recipe import recipe

    info, shipped = pretrained_info(name), to_dict(read_model_config(pretrained_path(name)))
    r = recipe(name)
    model, train = to_dict(r.model), dataclasses.asdict(r.train)
    assert r.scene == info["scene"] and r.dataset == info["dataset"]
    assert shipped["mode_spread"] == info["calibration"]["mode_spread"]  # the spread hst calibrate chose ...
    assert shipped["cov_scale"] == info["calibration"].get("cov_scale", 1.0)  # ... and covariance scale ...
    assert model["mode_spread"] == model["cov_scale"] == 1.0  # ... and, in the recipe, what every run trained with
    calibrated = {"mode_spread", "cov_scale"}
    assert {k: v for k, v in model.items() if k not in calibrated} == {k: v for k, v in shipped.items()
                                                                       if k not in calibrated}
    assert all(_same(train[k], v) for k, v in info["train"].items()), name
    changed = recipe(name, {"dropout": 0.3}, {"max_steps": 7, "seed": 5})
    assert (changed.model.dropout, changed.train.max_steps, changed.train.seed) == (0.3, 7, 5)
    assert changed.model.hidden == r.model.hidden and changed.train.lr == r.train.lr
    with pytest.raises(ValueError, match="unknown"):
        recipe(name, train_overrides={"no_such_field": 1})
    # holding the means, the recipe's minADE (a metric of the means alone) gives way to the held-means default
    assert recipe(name, train_overrides={"prior_means_only": True}).train.val_metric == "nll"
    assert recipe(name, train_overrides={"prior_means_only": True, "val_metric": "ml_ade"}).train.val_metric \
        == "ml_ade"
    with pytest.raises(ValueError, match="means alone"):
        recipe(name, train_overrides={"prior_means_only": True, "val_metric": "min_ade"})


def test_recipes_undo_the_calibrated_spread(monkeypatch, tmp_path):
    """A shipped file holds the spread and covariance scale hst calibrate chose; its recipe trains at those
    the run had."""
    import copy

    import hstorch.models.hst.pretrained as pretrained
    from hstorch.train.checkpoint import read_model_config, write_with_config
    from hstorch.train.recipe import recipe

    assert all(recipe(n).model.mode_spread == 1.0 for n in list_pretrained())  # every shipped run trained at 1
    name = "eth_ucy-zara1"
    src = pretrained_path(name)
    calibrated = write_with_config(src, tmp_path / "calibrated.safetensors",
                                   read_model_config(src).replace(mode_spread=1.3, cov_scale=0.8))
    info = copy.deepcopy(pretrained_info(name))
    info["calibration"].update(mode_spread=1.3, own_spread=1.0, cov_scale=0.8, own_cov_scale=1.0)
    real_info = pretrained.pretrained_info
    monkeypatch.setattr(pretrained, "pretrained_info", lambda n: info if n == name else real_info(n))
    monkeypatch.setattr(pretrained, "pretrained_path", lambda n: calibrated)
    assert read_model_config(pretrained.pretrained_path(name)).mode_spread == 1.3
    assert read_model_config(pretrained.pretrained_path(name)).cov_scale == 0.8
    assert recipe(name).model.mode_spread == 1.0 and recipe(name).model.cov_scale == 1.0
    info["calibration"].update(own_spread=0.9, own_cov_scale=1.2)  # a run trained otherwise gets its own back
    assert recipe(name).model.mode_spread == 0.9 and recipe(name).model.cov_scale == 1.2


def test_train_recipe_on_the_command_line(monkeypatch, tmp_path, capsys):
    import hstorch.train.data as train_data
    import hstorch.train.trainer as trainer
    from hstorch.cli import main
    from hstorch.train.recipe import recipe

    seen = {}

    class Empty:  # windows enough for a batch, none read
        num_scored, dt = 0, 0.4

        def __len__(self) -> int:
            return 1000

    def datasets(root, scene, model_cfg, cfg):
        seen.update(scene=scene, model=model_cfg, train=cfg)
        return Empty(), Empty()

    monkeypatch.setattr(train_data, "eth_ucy_datasets", datasets)
    monkeypatch.setattr(trainer, "train", lambda *a, **k: {"step": 0, "best_val": math.nan, "elapsed_s": 0.0})
    out = str(tmp_path / "run")
    assert main(["train", "--recipe", "eth_ucy-zara1", "--data-root", str(tmp_path), "--out", out,
                 "--max-steps", "3", "--set", "dropout=0.2"]) == 0
    want = recipe("eth_ucy-zara1", {"dropout": 0.2}, {"max_steps": 3})
    assert seen == {"scene": "zara1", "model": want.model, "train": want.train}
    assert "the recipe of eth_ucy-zara1: 3 steps" in capsys.readouterr().out
    assert main(["train", "--recipe", "eth_ucy-zara1", "--scene", "eth", "--data-root", str(tmp_path),
                 "--out", out]) == 0 and seen["scene"] == "eth"  # another held-out scene, the same recipe
    for extra, match in ((["--config", "eth_ucy"], "drop --config"), (["--resume"], "--recipe starts a new run"),
                         (["--dataset", "table"], "needs --train-files"),
                         (["--dataset", "jrdb"], "not --dataset jrdb")):
        with pytest.raises(SystemExit, match=match):
            main(["train", "--recipe", "eth_ucy-zara1", "--data-root", str(tmp_path), "--out", out, *extra])
    with pytest.raises(SystemExit, match="unknown pretrained"):
        main(["train", "--recipe", "eth_ucy-mars", "--data-root", str(tmp_path), "--out", out])

    def tables(train_files, val_files, model_cfg, cfg, dt, grid, split_jumps=False):
        seen.update(files=(list(train_files), list(val_files)), model=model_cfg, train=cfg)
        return Empty(), Empty()

    monkeypatch.setattr(train_data, "table_datasets", tables)
    capsys.readouterr()
    assert main(["train", "--recipe", "eth_ucy-zara1", "--train-files", "a.csv", "--out", out, "--overwrite",
                 "--max-steps", "3"]) == 0  # the recipe on your recordings
    want = recipe("eth_ucy-zara1", None, {"max_steps": 3})
    assert seen["files"] == (["a.csv"], []) and seen["model"] == want.model and seen["train"] == want.train
    said = capsys.readouterr().out
    assert "the recipe of eth_ucy-zara1 (a model of eth_ucy) on your recordings: 3 steps" in said
    assert "--files VAL_FILES" in said  # no validation recordings of its own to calibrate on
    # your recordings with no model named: that recipe, said so; --config names the authors' preset instead
    assert main(["train", "--train-files", "a.csv", "--out", out, "--overwrite", "--max-steps", "3"]) == 0
    assert seen["model"] == want.model and seen["train"] == want.train
    assert "no --config: trained with --recipe eth_ucy-zara1" in capsys.readouterr().out
    assert main(["train", "--config", "eth_ucy", "--train-files", "a.csv", "--out", out, "--overwrite",
                 "--max-steps", "3"]) == 0
    assert seen["model"] != want.model and "--recipe" not in capsys.readouterr().out.split("note:")[0]


def test_a_loaded_model_refuses_a_batch_of_other_steps():
    """The README's Python example with a 10 Hz recording gave 0.1 s windows to a 0.4 s model, predicted
    wrong in silence."""
    import torch

    from hstorch import Predictor, SceneBatch

    m = create_model("hst", pretrained="eth_ucy-zara1")
    assert m.dt == 0.4
    walk = torch.arange(8.0)[None, None, :, None].expand(1, 2, 8, 2) * 0.5

    def batch(dt: float) -> SceneBatch:
        return SceneBatch(walk.clone(), torch.ones(1, 2, dtype=torch.bool), num_hist=8, dt=dt)

    assert m.forecast(batch(0.4)).means.shape == (1, 2, 12, 20, 2)
    with pytest.raises(ValueError, match=r"steps are 0.1 s; this model was trained on steps of 0.4 s.*resample"):
        m.forecast(batch(0.1))
    with pytest.raises(ValueError, match="trained on steps of 0.4 s"):
        m(batch(0.1))  # the module call too
    assert Predictor(m).dt == 0.4  # a Predictor takes the model's step
    with pytest.raises(ValueError, match="dt=0.1: this model was trained on steps of 0.4 s"):
        Predictor(m, dt=0.1)
    m.dt = None  # the caller's word that it is meant
    assert m.forecast(batch(0.1)).means.isfinite().all()
    with pytest.raises(ValueError, match="records no dt; pass dt="):
        Predictor(m)


def test_a_misspelt_pretrained_name_is_refused_with_the_names_and_a_suggestion(tmp_path, monkeypatch):
    from hstorch.train.checkpoint import resolve_weights

    monkeypatch.chdir(tmp_path)  # no run folder of that name here
    with pytest.raises(FileNotFoundError, match=r"nor is 'eth_ucy-zar1' a pretrained name "
                                                r"\(crowd-.*, eth_ucy-eth, .*\); did you mean 'eth_ucy-zara1'"):
        resolve_weights("eth_ucy-zar1")
    with pytest.raises(FileNotFoundError) as e:
        resolve_weights("xyzzy")
    assert "did you mean" not in str(e.value)
