import numpy as np
import pandas as pd
import pytest
import torch
from torch.utils.data import DataLoader

from hstorch.data.dataset import SceneBatch, WindowDataset, collate_scenes
from hstorch.data.schema import Recording
from hstorch.data.synthetic import make_demo_recording
from hstorch.data.transforms import training_transforms
from hstorch.data.windows import Scene, WindowSpec


def scene(A: int, kp: bool = False) -> Scene:
    pos = np.arange(A * 20 * 2, dtype=np.float32).reshape(A, 20, 2)
    return Scene(pos, np.ones(A, bool), np.arange(A), 8, 0.4,
                 keypoints=np.ones((A, 20, 33, 3), np.float32) if kp else None)


def test_collate_pads_with_nan_agents():
    b = collate_scenes([scene(2, kp=True), scene(5)])
    assert b.positions.shape == (2, 5, 20, 2) and b.keypoints.shape == (2, 5, 20, 33, 3)
    assert b.head_yaw is None
    assert torch.isnan(b.positions[0, 2:]).all() and torch.isnan(b.keypoints[1]).all()
    assert b.score_mask.tolist() == [[True, True, False, False, False], [True] * 5]
    assert b.agent_mask.tolist() == b.score_mask.tolist()
    assert b.num_future == 12 and b.history().shape == (2, 5, 8, 2) and b.future().shape == (2, 5, 12, 2)
    assert b.future_mask().sum() == 7 * 12


def test_collate_rejects_mixed_specs():
    other = scene(2)
    other.num_hist = 7
    with pytest.raises(ValueError, match="same num_hist"):
        collate_scenes([scene(2), other])
    with pytest.raises(ValueError):
        collate_scenes([])


def test_dataset_with_loader_and_transforms():
    rec = make_demo_recording(seed=1)
    ds = WindowDataset([rec, make_demo_recording(seed=2)], WindowSpec(8, 12),
                       transform=training_transforms(max_agents=4), seed=3)
    assert len(ds) == len(ds.agent_counts()) > 0
    batches = list(DataLoader(ds, batch_size=8, collate_fn=collate_scenes))
    assert sum(b.positions.shape[0] for b in batches) == len(ds)
    assert max(b.positions.shape[1] for b in batches) <= 4
    again = list(DataLoader(WindowDataset([rec, make_demo_recording(seed=2)], WindowSpec(8, 12),
                                          transform=training_transforms(max_agents=4), seed=3),
                            batch_size=8, collate_fn=collate_scenes))
    torch.testing.assert_close(batches[0].positions, again[0].positions, equal_nan=True)
    with pytest.raises(IndexError):
        ds.scene(len(ds))


def test_a_window_is_found_by_its_recording_and_the_time_of_its_current_step():
    recs = [make_demo_recording(seed=1), make_demo_recording(seed=2)]
    ds = WindowDataset(recs, WindowSpec(8, 12))
    for i in (0, 7, len(ds) - 1):
        s = ds.scene(i)
        assert ds.find(s.recording, s.timestamp) == i
        assert ds.find(s.recording, s.timestamp + 0.15) == i  # within half a step
    r = 1
    times = ds.indices[r].timestamps()
    assert list(times) == [ds.scene(i).timestamp for i in ds.windows_of(r)]
    with pytest.raises(KeyError, match=r"no recording 'nope' here \(recordings: demo-seed1, demo-seed2\)"):
        ds.find("nope", 0.0)
    with pytest.raises(KeyError, match=r"demo-seed2' has no window at 0.1 s .*nearest to it: .*in all"):
        ds.find("demo-seed2", 0.1)


def test_a_model_that_reads_scene_points_is_refused_recordings_without_them():
    """require_scene_points names the recordings whose windows hold no scene points, for a scene-points model
    only, and only those whose windows are used (a Subset); a scene memory counts as points."""
    import dataclasses

    from torch.utils.data import Subset

    from hstorch.data.dataset import require_scene_points
    from hstorch.models.hst import HSTConfig

    walls = {"x": [0.0, 1.0, 2.0], "y": [5.0, 5.0, 5.0]}
    with_walls = dataclasses.replace(make_demo_recording(seed=1), meta={"scene_points": walls})
    bare = make_demo_recording(seed=2)
    ds = WindowDataset([with_walls, bare], WindowSpec(8, 12))
    reads = HSTConfig(scene_encoder="points", layers=("fsa", "scene", "mi", "fsa", "mode"))
    named = r"hold none \(meta scene_points\): demo-seed2 \(hstorch.data.synthetic\)\. Give each"
    with pytest.raises(ValueError, match=named):
        require_scene_points(reads, ds)
    with pytest.raises(ValueError, match="demo-seed2.*--map-topic /map"):  # (and how a bag's map gives them)
        require_scene_points(reads, None, Subset(ds, [0, len(ds) - 1]))  # the last window is bare's
    require_scene_points(reads, Subset(ds, list(ds.windows_of(0))))  # with_walls' windows alone
    require_scene_points(HSTConfig(), ds)  # a model without a scene encoder reads none
    require_scene_points(reads, WindowDataset([bare], WindowSpec(8, 12, memory_cell=1.0)))  # a scene memory's


def test_dataset_rejects_mixed_dt():
    df = make_demo_recording().tracks
    with pytest.raises(ValueError, match="one dt"):
        WindowDataset([Recording(df, dt=0.4), Recording(df.assign(timestamp=df.timestamp / 2), dt=0.2)],
                      WindowSpec(8, 12))


def test_dataset_keeps_its_recordings_step_to_the_last_digit(tmp_path, caplog):
    """A 1/3 s step inferred from stamps as 0.333333333334 stays that (it was rounded to 0.333333333, and
    validation files of that very grid were then resampled onto the rounded one, with a warning)."""
    from hstorch.data.readers import read_on_grid

    step = 0.333333333334
    df = make_demo_recording().tracks
    rec = Recording(df.assign(timestamp=df.frame * step), dt=step)
    assert WindowDataset([rec], WindowSpec(8, 12)).dt == step
    rec.to_parquet(tmp_path / "a.parquet")
    with caplog.at_level("WARNING", logger="hstorch"):
        back, = read_on_grid([tmp_path / "a.parquet"], resample=WindowDataset([rec], WindowSpec(8, 12)).dt)
    assert "resampled" not in caplog.text and back.tracks is not None and back.dt == step


def test_synthetic_is_deterministic():
    pd.testing.assert_frame_equal(make_demo_recording(seed=4).tracks, make_demo_recording(seed=4).tracks)
    assert not make_demo_recording(seed=4).tracks.equals(make_demo_recording(seed=5).tracks)


def test_collate_keeps_an_empty_point_set_as_one_padding_point():
    """Scenes whose scene memory is still empty give a [B, 1, 2] all-NaN set, not None (which a points
    model refuses); a batch without any point set has none."""
    a, b = scene(2), scene(3)
    a.scene_points = b.scene_points = np.zeros((0, 2), np.float32)
    pts = collate_scenes([a, b]).scene_points
    assert pts.shape == (2, 1, 2) and torch.isnan(pts).all()
    b.scene_points = np.array([[1.0, 2.0], [3.0, 4.0]], np.float32)
    pts = collate_scenes([a, b]).scene_points
    assert pts.shape == (2, 2, 2) and torch.isnan(pts[0]).all() and pts[1].tolist() == [[1, 2], [3, 4]]
    assert collate_scenes([scene(2)]).scene_points is None


def test_containers_print_their_shapes_not_their_numbers():
    from hstorch.models.baselines import ConstantVelocity

    rec = make_demo_recording(num_agents=6, num_steps=40, seed=0)
    ds = WindowDataset([rec], WindowSpec(8, 12), transform=training_transforms(max_agents=4))
    batch = collate_scenes([ds.scene(0), ds.scene(1)])
    pred = ConstantVelocity().forecast(batch)
    A = batch.positions.shape[1]
    texts = {"rec": repr(rec), "ds": repr(ds), "scene": repr(ds.scene(0)), "batch": repr(batch),
             "pred": repr(pred)}
    for name, text in texts.items():
        assert "\n" not in text and len(text) < 400, (name, text)
    assert texts["rec"].startswith(f"Recording({rec.name!r}, dt 0.4 s, {len(rec.tracks)} rows, 6 tracks")
    assert texts["ds"] == (f"WindowDataset(1 recording, {len(ds)} windows, {ds.num_scored} scored agents, "
                           "8 observed -> 12 predicted, dt 0.4 s, augmented)")
    assert f"positions=[2, {A}, 20, 2] float32" in texts["batch"] and "keypoints" not in texts["batch"]
    assert texts["pred"].startswith(f"Prediction(means=[2, {A}, 12, 1, 2] float32, scale_tril=[2, {A}, 12, 1, 2, 2]")
    assert "positions=[" in texts["scene"] and "score_mask=[" in texts["scene"]


@pytest.mark.parametrize(("field", "value", "match"), [
    ("positions", torch.zeros(1, 3, 20), r"positions: want a float tensor \[B, A, T, 2\]"),
    ("positions", torch.zeros(1, 3, 20, 3), r"positions.*got \(1, 3, 20, 3\)"),
    ("positions", torch.zeros(1, 3, 20, 2, dtype=torch.long), "positions.*int64"),
    ("score_mask", torch.ones(1, 4, dtype=torch.bool), r"score_mask: want a bool tensor \[B, A\] = \[1, 3\]"),
    ("score_mask", torch.ones(1, 3), "score_mask.*float32"),
    ("num_hist", 0, "num_hist: want an int from 1 to the 20 steps"),
    ("num_hist", 21, "num_hist"),
    ("num_hist", 8.0, "num_hist"),
    ("dt", True, "dt"),
    ("dt", 0.0, "dt: want a positive number"),
    ("dt", float("nan"), "dt"),
    ("keypoints", torch.zeros(1, 3, 20, 17, 3), r"keypoints: want \[1, 3, 20, 33, 3\].*got \(1, 3, 20, 17, 3\)"),
    ("head_yaw", torch.zeros(1, 3, 20), r"head_yaw: want \[1, 3, 20, 1\]"),
    ("scene_points", torch.zeros(2, 5, 2), r"scene_points: want \[B=1, P, 2\]"),
    ("grid", torch.zeros(1, 8, 8), "grid: want"),
    ("grid_origin", torch.zeros(2), r"grid_origin: want \[B=1, 2\]"),
])
def test_scene_batch_refuses_wrong_shapes_by_field(field, value, match):
    good = dict(positions=torch.zeros(1, 3, 20, 2), score_mask=torch.ones(1, 3, dtype=torch.bool), num_hist=8,
                dt=0.4, keypoints=torch.zeros(1, 3, 20, 33, 3), head_yaw=torch.zeros(1, 3, 20, 1),
                scene_points=torch.zeros(1, 5, 2), grid=torch.zeros(1, 1, 8, 8), grid_origin=torch.zeros(1, 2))
    SceneBatch(**good)  # the shapes the model reads
    SceneBatch(**{**good, "num_hist": np.int64(8), "dt": np.float32(0.4)})  # numpy scalars are numbers too
    with pytest.raises(ValueError, match=match):
        SceneBatch(**{**good, field: value})

