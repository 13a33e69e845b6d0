import contextlib
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import hstorch.viz as viz
from hstorch.data.dataset import SceneBatch
from hstorch.prediction import Prediction


@settings(max_examples=60, deadline=None)
@given(st.floats(0.05, 5.0), st.floats(0.05, 5.0), st.floats(-math.pi, math.pi))
def test_the_one_sigma_ellipse_has_the_covariances_axes(s1, s2, theta):
    big, small = max(s1, s2), min(s1, s2)
    rot = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    cov = rot @ np.diag([big ** 2, small ** 2]) @ rot.T
    e = viz._ellipse(np.array([1.0, -2.0]), cov, "C0", 0.1)
    assert np.allclose(e.center, [1.0, -2.0])
    assert math.isclose(e.width, 2 * big, rel_tol=1e-6) and math.isclose(e.height, 2 * small, rel_tol=1e-6)
    if big > small * 1.01:  # the major axis along theta (an ellipse's angle is defined modulo 180 degrees)
        d = (e.angle - math.degrees(theta)) % 180.0
        assert min(d, 180.0 - d) < 1e-4


def scene(num_hist: int = 8, num_future: int = 12) -> SceneBatch:
    t = torch.arange(num_hist + num_future, dtype=torch.float32) * 0.4
    pos = torch.stack([torch.stack([t, 0 * t], -1), torch.stack([0 * t, 5 - t], -1),
                       torch.full((len(t), 2), float("nan"))])  # two walkers and a padding agent
    return SceneBatch(pos[None], torch.tensor([[True, True, False]]), num_hist=num_hist, dt=0.4)


def prediction(batch: SceneBatch, offset: float, modes: int) -> Prediction:
    B, A, F = 1, batch.positions.shape[1], batch.num_future
    means = batch.positions[:, :, batch.num_hist:, None, :].repeat(1, 1, 1, modes, 1) + offset  # [B, A, F, M, 2]
    means = torch.nan_to_num(means)
    tril = 0.3 * torch.eye(2).expand(B, A, F, modes, 2, 2).clone()
    return Prediction(means, tril, torch.zeros(B, modes))


def test_one_agents_modes_zoomed_with_its_errors_in_the_titles(monkeypatch, tmp_path):
    batch = scene()
    batch.positions[0, 1, 10:12] = float("nan")  # two future steps of agent 1 unknown
    preds = {"near": prediction(batch, 0.0, 3), "off": prediction(batch, 0.3, 2)}
    preds["off"].means[0, 1, :, 1] += 0.4  # agent 1's second mode (0.7, 0.7) off, the most likely one
    preds["off"].logits[0] = torch.tensor([0.0, 1.0])
    figures = []
    monkeypatch.setattr(viz, "save_figure", lambda fig, path: figures.append(fig) or path)
    viz.plot_predictions(batch, preds, tmp_path / "p.png", agent=1)
    (fig,) = figures
    titles = [ax.get_title() for ax in fig.axes]
    # the best mode 0.3 m off on both axes: 0.42 m; the known steps only; the last step known, so an FDE
    assert titles == ["near (3 modes)\nminADE 0.00 m, minFDE 0.00 m, ML-ADE 0.00 m",
                      "off (2 modes)\nminADE 0.42 m, minFDE 0.42 m, ML-ADE 0.99 m"]
    batch.positions[0, 1, -1] = float("nan")  # the last step unknown: no FDE
    viz.plot_predictions(batch, preds, tmp_path / "p.png", agent=1)
    assert figures[1].axes[1].get_title() == "off (2 modes)\nminADE 0.42 m, ML-ADE 0.99 m"
    viz.plt.close(figures[1])
    (x0, x1), (y0, y1) = fig.axes[0].get_xlim(), fig.axes[0].get_ylim()
    pos = batch.positions[0, 1].numpy()
    assert x0 <= np.nanmin(pos[:, 0]) and np.nanmax(pos[:, 0]) <= x1 and x1 - x0 < 6  # zoomed onto agent 1
    assert y0 <= np.nanmin(pos[:, 1]) and np.nanmax(pos[:, 1]) <= y1
    assert x1 < np.nanmax(batch.positions[0, 0, :, 0].numpy())  # agent 0 walks out of the view
    viz.plt.close(fig)
    with pytest.raises(ValueError, match="agent row 2 is not an agent seen"):  # the padding agent
        viz.plot_predictions(batch, preds, tmp_path / "p.png", agent=2)


def test_the_panels_share_one_scale_that_holds_every_models_predictions(monkeypatch, tmp_path):
    batch = scene()
    preds = {"near": prediction(batch, 0.0, 3), "far": prediction(batch, 40.0, 1)}
    figures = []
    monkeypatch.setattr(viz, "save_figure", lambda fig, path: figures.append(fig) or path)
    viz.plot_predictions(batch, preds, tmp_path / "p.png")
    (fig,) = figures
    axes = fig.axes
    assert [ax.get_title() for ax in axes] == ["near (3 modes)", "far (1 mode)"]
    assert len({ax.get_xlim() for ax in axes}) == 1 and len({ax.get_ylim() for ax in axes}) == 1
    (x0, x1), (y0, y1) = axes[0].get_xlim(), axes[0].get_ylim()
    for p in preds.values():
        m = p.means[0, :2].numpy()  # the two real agents
        assert x0 <= m[..., 0].min() and m[..., 0].max() <= x1
        assert y0 <= m[..., 1].min() and m[..., 1].max() <= y1
    viz.plt.close(fig)


def test_the_panels_draw_the_scenes_points_without_widening_the_view(monkeypatch, tmp_path):
    from dataclasses import replace

    batch = scene()
    near = torch.tensor([[2.0, -1.0], [3.0, -1.0], [float("nan")] * 2])  # two wall points and padding
    walled = replace(batch, scene_points=torch.cat([near, torch.tensor([[300.0, 300.0]])])[None])
    figures = []
    monkeypatch.setattr(viz, "save_figure", lambda fig, path: figures.append(fig) or path)
    viz.plot_predictions(batch, {"a": prediction(batch, 0.0, 2)}, tmp_path / "p.png")
    viz.plot_predictions(walled, {"a": prediction(walled, 0.0, 2)}, tmp_path / "q.png")
    (bare,), (ax,) = figures[0].axes, figures[1].axes
    grey = [line for line in ax.lines if line.get_zorder() == 0]
    assert len(grey) == 1 and not [line for line in bare.lines if line.get_zorder() == 0]
    np.testing.assert_allclose(np.stack([grey[0].get_xdata(), grey[0].get_ydata()], -1),
                               [[2.0, -1.0], [3.0, -1.0], [300.0, 300.0]])
    assert ax.get_xlim() == bare.get_xlim() and ax.get_ylim() == bare.get_ylim()  # the far point leaves it as it was
    for fig in figures:
        viz.plt.close(fig)


def test_a_prediction_plot_is_written(tmp_path):
    batch = scene()
    out = viz.plot_predictions(batch, {"hst": prediction(batch, 0.5, 4)}, tmp_path / "sub" / "p.png")
    assert out.is_file() and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_forecast_plot_holds_its_histories_and_modes(monkeypatch, tmp_path):
    """plot_forecast: the axes hold every track's history and every mode (UTM-sized coordinates too);
    one line per history and per most likely trajectory, a collection per track of its modes' means, and
    one of the most likely mode's ellipses."""
    from matplotlib.collections import LineCollection, PatchCollection

    from hstorch import Predictor, create_model

    p = Predictor(create_model("constant-velocity-sampled"), dt=0.4, num_hist=8, num_future=12)
    for k in range(8):
        p.update(0.4 * k, {"a": (5e5 + 0.5 * k, 4e6), "b": (5e5 + 3.0, 4e6 - 0.3 * k)})
    f = p.predict()
    figures = []
    monkeypatch.setattr(viz, "save_figure", lambda fig, path: figures.append(fig) or path)
    viz.plot_forecast(f, tmp_path / "f.png", history=p.history(), occupancy=0.5)
    (fig,) = figures
    ax = fig.axes[0]
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    _, hist, _, _ = p.history()
    for xy in (f.means.reshape(-1, 2), hist.reshape(-1, 2)):
        assert x0 <= xy[:, 0].min() and xy[:, 0].max() <= x1 and y0 <= xy[:, 1].min() and xy[:, 1].max() <= y1
    assert len(f.weights) == 20  # constant-velocity-sampled's modes, each drawn
    assert len(ax.lines) == 2 * (1 + 1 + 1)  # per track: history, its last point, most likely
    modes = [c for c in ax.collections if isinstance(c, LineCollection)]
    assert len(modes) == 2
    for a, c in enumerate(modes):  # every mode's means, the likeliest first, opacity by weight
        order = np.argsort(-f.weights)
        np.testing.assert_allclose(np.stack(c.get_segments()), f.means[a][:, order].transpose(1, 0, 2))
        np.testing.assert_allclose(c.get_colors()[:, 3], 0.15 + 0.6 * f.weights[order] / f.weights.max())
    (ellipses,) = [c for c in ax.collections if isinstance(c, PatchCollection)]
    assert len(ellipses.get_paths()) == 2 * 4  # per track: steps 3, 6, 9 and 12
    assert len(ax.images) == 1  # the occupancy
    viz.plt.close(fig)
    monkeypatch.undo()
    out = viz.plot_forecast(f, tmp_path / "g.png", history={"a": hist[0]})
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="occupancy"):
        viz.plot_forecast(f, tmp_path / "h.png", occupancy=0)


@pytest.mark.parametrize(("t", "label"), [(12.4, "t = 12.40 s"), (0.0, "t = 0.00 s"),
                                          (1797847200.4, "2026-12-21 10:00:00.40 UTC")])
def test_forecast_titles_show_epoch_timestamps_as_utc_dates(t, label, monkeypatch, tmp_path):
    from hstorch import Predictor, create_model

    p = Predictor(create_model("constant-velocity"), dt=0.4, num_hist=8, num_future=12)
    for k in range(3):
        p.update(t - 0.4 * (2 - k), {"a": (0.5 * k, 0.0)})
    figures = []
    monkeypatch.setattr(viz, "save_figure", lambda fig, path: figures.append(fig) or path)
    viz.plot_forecast(p.predict(), tmp_path / "f.png")
    (fig,) = figures
    assert fig.axes[0].get_title().startswith(f"{label}, 1 track:")
    viz.plt.close(fig)


def two_standing(steps: int, meta: dict):
    """A recording of two people standing 3 m apart for ``steps`` steps of 0.4 s (``meta`` its meta), and the
    constant-velocity Predictor's forecast at each step."""
    import pandas as pd

    from hstorch import Predictor, create_model
    from hstorch.data.schema import Recording

    rec = Recording(pd.DataFrame({"timestamp": np.repeat(0.4 * np.arange(steps), 2),
                                  "frame": np.repeat(np.arange(steps), 2), "agent_id": np.tile([1, 2], steps),
                                  "x": np.tile([0.0, 3.0], steps), "y": 1.0}), dt=0.4, name="r", meta=meta)
    p = Predictor(create_model("constant-velocity"), dt=0.4, num_hist=8, num_future=12)
    forecasts = []
    for k in range(steps):
        p.update(0.4 * k, {1: (0.0, 1.0), 2: (3.0, 1.0)})
        forecasts.append(p.predict())
    return rec, forecasts


def frames_writer(on_frame):
    """A stand-in for matplotlib's PillowWriter that calls ``on_frame(axes)`` at each frame instead of writing."""

    class Frames:
        def __init__(self, fps=None):
            pass

        @contextlib.contextmanager
        def saving(self, fig, path, dpi):
            self.fig = fig
            yield

        def grab_frame(self):
            on_frame(self.fig.axes[0])

    return Frames


def test_the_replay_animation_shows_the_robot_where_the_recording_carries_its_path(monkeypatch, tmp_path):
    import matplotlib.animation

    from hstorch.data.schema import Recording

    rec, forecasts = two_standing(4, {"robot": {"timestamp": [0.0, 1.2], "x": [-5.0, 7.0], "y": [0.0, 0.0]}})
    seen, held = [], []

    def note(ax):  # the robot's marker and what the axes hold at each frame
        marks = [line for line in ax.lines if line.get_label() == "robot"]
        seen.append((float(marks[0].get_xdata()[0]), float(marks[0].get_ydata()[0])) if marks else None)
        if marks:
            (x0, x1) = ax.get_xlim()
            assert x0 <= -5.0 and 7.0 <= x1  # its whole path in view
        held.append((len(ax.lines), len(ax.collections), ax.get_legend() is not None))

    with monkeypatch.context() as m:
        m.setattr(matplotlib.animation, "PillowWriter", frames_writer(note))
        viz.animate_forecasts(rec, forecasts, tmp_path / "a.gif")
        assert seen == [(-5.0, 0.0), (-1.0, 0.0), (3.0, 0.0), (7.0, 0.0)]  # 10 m/s along its path
        # each frame holds its own forecast's artists only, none of the frames' before it
        assert held == [(2 * 4 + 1, 2 + 1, True)] * 4  # per track: history, last point, future, most likely
        seen.clear()
        viz.animate_forecasts(Recording(rec.tracks, dt=0.4, name="r"), forecasts, tmp_path / "b.gif")
        assert seen == [None] * 4  # no path, no robot
    out = viz.animate_forecasts(rec, forecasts, tmp_path / "c.gif", progress=True)
    from PIL import Image

    with Image.open(out) as gif:  # a real GIF: a frame per forecast
        assert gif.format == "GIF" and gif.n_frames == 4


def test_the_replay_animation_draws_the_static_scene_once_beneath_every_frame(monkeypatch, tmp_path):
    import matplotlib.animation

    from hstorch.data.schema import Recording

    wall = np.arange(-1.5, 4.5, 0.25)
    rec, forecasts = two_standing(3, {"scene_points": {"x": [*wall, 900.0], "y": [0.0] * len(wall) + [0.0]}})
    drawn = []

    def note(ax):  # the grey points each frame holds
        walls = [c for c in ax.collections if c.get_zorder() == 0]
        drawn.append([c.get_offsets().data.copy() for c in walls])
        (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
        assert x1 - x0 < 100 and y1 - y0 < 100  # the point 900 m off does not stretch the view

    with monkeypatch.context() as m:
        m.setattr(matplotlib.animation, "PillowWriter", frames_writer(note))
        viz.animate_forecasts(rec, forecasts, tmp_path / "a.gif")
        assert len(drawn) == 3 and all(len(d) == 1 for d in drawn)  # one set of points, kept from frame to frame
        np.testing.assert_allclose(drawn[0][0], np.stack([wall, np.zeros(len(wall))], -1), atol=1e-9)
        drawn.clear()
        viz.animate_forecasts(Recording(rec.tracks, dt=0.4, name="r"), forecasts, tmp_path / "b.gif")
        assert drawn == [[]] * 3  # none carried, none drawn


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-50, 50), st.floats(-50, 50)), min_size=1, max_size=300),
       st.floats(0.01, 1.0), st.integers(1, 400))
def test_the_scene_points_shown_stand_for_every_point_in_view(points, cell, most):
    import pandas as pd

    from hstorch.data.schema import Recording

    pts = np.asarray(points)
    rec = Recording(pd.DataFrame({"timestamp": [0.0], "frame": [0], "agent_id": [1], "x": [0.0], "y": [0.0]}), dt=0.4,
                    meta={"scene_points": {"x": pts[:, 0].tolist(), "y": pts[:, 1].tolist()}})
    lim = ((-10.0, 10.0), (-5.0, 5.0))
    shown = viz.scene_points_shown(rec, lim, margin=2.0, cell=cell, most=most)
    inside = pts[(np.abs(pts[:, 0]) <= 12.0) & (np.abs(pts[:, 1]) <= 7.0)]  # lim with its margin of 2 m
    if not len(inside):
        assert shown is None
        return
    assert shown is not None and 1 <= len(shown) <= most and len(shown) == len(np.unique(shown, axis=0))
    gap = np.linalg.norm(shown[:, None] - inside[None], axis=-1)  # [S, P]
    assert gap.min(1).max() <= cell * 0.71 + 1e-9  # each shown point is on a cell of a real one
    if len(np.unique(np.round(inside / cell), axis=0)) <= most:  # none thinned out: every real one has its cell
        assert gap.min(0).max() <= cell * 0.71 + 1e-9


@pytest.mark.parametrize("far", [(0.0, 300.0), (300.0, 0.0), (2.0, 1.0)])
def test_a_forecast_plot_of_people_far_apart_keeps_a_sane_shape(far, monkeypatch, tmp_path):
    """Two walkers 300 m apart on one line made a figure 40 times as tall as wide (770 x 31469 pixels): the
    map now widens its short side, so neither is more than twice the other, and still holds everyone."""
    from hstorch import Predictor, create_model

    p = Predictor(create_model("constant-velocity"), dt=0.4, num_hist=8, num_future=12)
    for k in range(8):
        p.update(0.4 * k, {"a": (0.0, 0.5 * k), "b": (far[0], far[1] + 0.5 * k)})
    figures = []
    monkeypatch.setattr(viz, "save_figure", lambda fig, path: figures.append(fig) or path)
    viz.plot_forecast(p.predict(), tmp_path / "f.png", history=p.history())
    (fig,) = figures
    w, h = fig.get_size_inches()
    assert 0.4 <= h / w <= 2.1
    (x0, x1), (y0, y1) = fig.axes[0].get_xlim(), fig.axes[0].get_ylim()
    assert 1 / 2.01 <= (y1 - y0) / (x1 - x0) <= 2.01
    pts = np.concatenate([p.predict().means.reshape(-1, 2), p.history()[1].reshape(-1, 2)])
    assert x0 <= pts[:, 0].min() and pts[:, 0].max() <= x1 and y0 <= pts[:, 1].min() and pts[:, 1].max() <= y1
    viz.plt.close(fig)


def test_an_image_path_is_a_file_of_a_format_matplotlib_writes(tmp_path):
    """A folder as the image path wrote DIR.png beside it, and the returned path named the folder."""
    batch = scene()
    preds = {"hst": prediction(batch, 0.5, 2)}
    with pytest.raises(ValueError, match="is a folder: name the image file"):
        viz.plot_predictions(batch, preds, tmp_path)
    assert not (tmp_path.parent / f"{tmp_path.name}.png").exists()
    out = viz.plot_predictions(batch, preds, tmp_path / "noext")
    assert out == tmp_path / "noext.png" and out.is_file()
    assert viz.plot_predictions(batch, preds, tmp_path / "p.svg").read_text().lstrip().startswith("<?xml")
    with pytest.raises(ValueError, match=r"writes no '\.xyz' images; use one of .*\.png"):
        viz.plot_predictions(batch, preds, tmp_path / "p.xyz")
    assert not viz.plt.get_fignums()  # the figures are closed, refused or not


def test_commands_refuse_a_bad_image_path_before_the_work(tmp_path, capsys):
    from hstorch.cli import main

    with pytest.raises(SystemExit, match="eval --reliability-plot: .* is a folder"):
        main(["eval", "--model", "constant-velocity", "--dataset", "eth_ucy", "--data-root",
              str(tmp_path / "none"), "--reliability-plot", str(tmp_path)])
    with pytest.raises(SystemExit, match=r"study modes --out: .*writes no '\.txt' images"):
        main(["study", "modes", "--model", "cv=constant-velocity", "--dataset", "eth_ucy", "--data-root",
              str(tmp_path / "none"), "--out", str(tmp_path / "m.txt")])


def test_the_collision_reliability_plot_gets_a_strangers_panel_when_the_rows_have_their_bins(tmp_path):
    """One panel for all pairs; a second for the strangers when their bins are there; bins of fewer than 30
    pairs left out, and nothing to plot refused."""
    from PIL import Image

    row = {"collision_bin1_predicted": 0.005, "collision_bin1_observed": 0.004, "collision_bin1_n": 500,
           "collision_bin2_predicted": 0.02, "collision_bin2_observed": 0.03, "collision_bin2_n": 10}
    one = viz.plot_collision_reliability({"eth": row}, tmp_path / "one.png")
    both = viz.plot_collision_reliability({"eth": {**row, "collision_strangers_bin1_predicted": 0.004,
                                                   "collision_strangers_bin1_observed": 0.001,
                                                   "collision_strangers_bin1_n": 400}}, tmp_path / "two.png")
    w1, h1 = Image.open(one).size
    w2, h2 = Image.open(both).size
    assert h1 == h2 and w2 == pytest.approx(2 * w1, rel=0.05)
    assert viz._reliability_lines({"eth": row}, "collision_bin") == {"eth": [(0.005, 0.004)]}
    with pytest.raises(ValueError, match="collision_bin"):
        viz.plot_collision_reliability({"eth": {"collision_bin2_predicted": 0.02, "collision_bin2_observed": 0.0,
                                                "collision_bin2_n": 5}}, tmp_path / "none.png")
