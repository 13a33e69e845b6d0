import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hstorch.data.readers import read_eth_ucy_file, read_recording, read_table_file, write_table_csv
from hstorch.data.schema import KEYPOINT_COLUMNS, DataFormatError, Recording, infer_dt


def write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_eth_ucy_reader_infers_dt_and_keeps_frames(tmp_path):
    p = write(tmp_path, "a.txt", "780\t1.0\t8.46\t3.59\n790\t1.0\t9.57\t3.79\n790\t2.0\t1.0\t2.0\n")
    rec = read_eth_ucy_file(p)
    assert rec.dt == pytest.approx(0.4)
    assert "frame step 10" in rec.meta["dt_source"]
    assert rec.tracks["frame"].tolist() == [780, 790, 790]
    assert rec.tracks["timestamp"].tolist() == pytest.approx([31.2, 31.6, 31.6])
    assert rec.tracks["agent_id"].dtype == np.int64
    assert rec.steps().tolist() == [0, 1, 1]


def test_eth_ucy_reader_explicit_dt(tmp_path):
    p = write(tmp_path, "a.txt", "0 1 0 0\n6 1 1 0\n12 1 2 0\n")
    rec = read_eth_ucy_file(p, dt=0.5)
    assert rec.dt == 0.5 and rec.meta["dt_source"] == "explicit"
    assert rec.tracks["timestamp"].tolist() == pytest.approx([0.0, 0.5, 1.0])


@pytest.mark.parametrize("text, line, column, words", [
    ("0\t1\t1.0\t2.0\n10\t1\tabc\t2.0\n", 2, "x", "non-numeric"),
    ("0\t1\t1.0\t2.0\n10\t1\tinf\t2.0\n", 2, "x", "infinite"),
    ("0\t1\t1.0\t2.0\n0\t1\t1.5\t2.0\n", 2, "agent_id", "duplicate"),
    ("10\t1\t1.0\t2.0\n0\t2\t1.5\t2.0\n", 2, "timestamp", "backwards"),
    ("0\t1\t1.0\t2.0\n\n5.5\t1\t1.0\t2.0\n", 3, "frame", "whole number"),
])
def test_eth_ucy_reader_errors_name_file_line_column(tmp_path, text, line, column, words):
    p = write(tmp_path, "bad.txt", text)
    with pytest.raises(DataFormatError) as e:
        read_eth_ucy_file(p)
    msg = str(e.value)
    assert str(p) in msg and f"line {line}" in msg and f"'{column}'" in msg and words in msg
    assert e.value.line == line and e.value.column == column


@pytest.mark.parametrize("text, line, fields", [
    ("0 1 1 2\n10 1 1 2 9\n", 2, 5),  # a later line longer
    ("0 1 1 2\n\n10 1 1\n", 3, 3),  # a later line cut short
    ("780 1 8 3 0\n790 1 8 3 0\n", 1, 5),  # every line longer: pandas took the first field for an index
    ("780 1 8.45 0 3.58 0.1 0 0.2\n", 1, 8),  # a BIWI obsmat.txt
    ("780 1 8.45\n790 1 8.5\n", 1, 3),
])
def test_eth_ucy_lines_of_other_than_four_fields_are_refused_by_line(tmp_path, text, line, fields):
    p = write(tmp_path, "bad.txt", text)
    with pytest.raises(DataFormatError, match=f"{fields} fields; the eth_ucy format has 4") as e:
        read_eth_ucy_file(p)
    assert e.value.line == line and str(p) in str(e.value)
    assert ("obsmat" in str(e.value)) == (fields == 8)


def test_empty_files(tmp_path):
    with pytest.warns(UserWarning, match="no data rows"):
        rec = read_eth_ucy_file(write(tmp_path, "e.txt", ""))
    assert rec.num_rows == 0 and rec.dt == 0.4
    with pytest.warns(UserWarning, match="no data rows"):
        rec = read_table_file(write(tmp_path, "e.csv", "timestamp,agent_id,x,y\n"))
    assert rec.num_rows == 0 and rec.dt is None
    with pytest.raises(DataFormatError, match="header"):
        read_table_file(write(tmp_path, "e2.csv", ""))


def test_table_reader_aliases_and_optional_columns(tmp_path):
    p = write(tmp_path, "t.csv", "time,id,x,y,yaw\n0.0,a,1,2,0.5\n0.1,a,1.1,2,\n0.1,b,3,4,0.1\n")
    rec = read_table_file(p)
    assert rec.dt == pytest.approx(0.1)
    assert rec.tracks["agent_id"].tolist() == ["a", "a", "b"]
    assert rec.tracks["frame"].tolist() == [0, 1, 1]
    assert math.isnan(rec.tracks["head_yaw"].iloc[1])
    assert rec.has_head_yaw and not rec.has_keypoints


def test_table_reader_frame_only_needs_dt(tmp_path):
    p = write(tmp_path, "t.csv", "frame,agent_id,x,y\n0,1,0,0\n2,1,1,0\n")
    with pytest.raises(DataFormatError, match="pass dt"):
        read_table_file(p)
    rec = read_table_file(p, dt=0.2)
    assert rec.tracks["timestamp"].tolist() == pytest.approx([0.0, 0.4])


@pytest.mark.parametrize("text, line, column, words", [
    ("timestamp,agent_id,x\n0,1,2\n", 1, "y", "missing required"),
    ("timestamp,agent_id,x,y,head_yw\n0,1,2,3,4\n", 1, "head_yw", "did you mean 'head_yaw'?"),
    ("timestap,agent_id,x,y\n0,1,2,3\n", 1, "timestap", "did you mean 'timestamp'?"),
    ("timestamp,agent_id,x,y\n0,1,2,3\n0.1,1,2,x3\n", 3, "y", "non-numeric"),
    ("timestamp,agent_id,x,y\n0,1,2,3\n0.1,1,-inf,3\n", 3, "x", "infinite"),
    ("timestamp,agent_id,x,y\n0,1,2,3\n0.1,,2,3\n", 3, "agent_id", "missing agent id"),
    ("timestamp,agent_id,x,y\n0,1,2,3\n,1,2,3\n", 3, "timestamp", "missing value"),
    ("timestamp,agent_id,x,y\n0.1,1,2,3\n0.0,1,2,3\n", 3, "timestamp", "backwards for agent 1"),
    ("timestamp,agent_id,x,y\n0.0,2,0,0\n0.4,2,0,0\n0.0,1,2,3\n0.4,1,2,3\n0.4,1,2,4\n", 6, "agent_id", "duplicate"),
    ("timestamp,agent_id,x,y\n0.1,1,2,3\n0.2,1,2,3\n0.2,1,2,4\n", 4, "agent_id", "duplicate"),
])
def test_table_reader_errors(tmp_path, text, line, column, words):
    p = write(tmp_path, "bad.csv", text)
    with pytest.raises(DataFormatError) as e:
        read_table_file(p)
    msg = str(e.value)
    assert str(p) in msg and f"line {line}" in msg and f"'{column}'" in msg and words in msg


@pytest.mark.parametrize("last", ["0.8,1,2.2", "0.8,1", "0.8"])
def test_a_line_cut_short_is_refused_but_empty_fields_are_missing_values(tmp_path, last):
    good = "timestamp,agent_id,x,y\n0.0,1,2,3\n\n0.4,1,,\n"  # a blank line, then a missing observation
    rec = read_table_file(write(tmp_path, "ok.csv", good + "0.8,1,2.4,3\n"))
    assert rec.num_rows == 3 and np.isnan(rec.tracks["x"].iloc[1])
    with pytest.raises(DataFormatError) as e:
        read_table_file(write(tmp_path, "cut.csv", good + last + "\n"))
    n = last.count(",") + 1
    assert f"cut.csv, line 5: {n} fields where the header has 4 (timestamp, agent_id, x, y)" in str(e.value)
    quoted = 'timestamp,agent_id,x,y\n0.0,"a,b",2,3\n'  # a separator inside quotes is no field of its own
    assert read_table_file(write(tmp_path, "q.csv", quoted)).tracks["agent_id"].tolist() == ["a,b"]


def test_a_trackers_own_columns_are_dropped_with_a_warning(tmp_path, caplog):
    p = write(tmp_path, "own.csv", "timestamp,track_id,x,y,vx,vy,confidence,class\n0,1,2,3,1,0,0.9,person\n"
                                   "0.1,1,2.1,3,1,0,0.8,person\n")
    with caplog.at_level("WARNING", logger="hstorch.data.readers"):
        rec = read_table_file(p)
    assert "own.csv: ignoring column(s) 'vx', 'vy', 'confidence', 'class'" in caplog.text
    assert list(rec.tracks.columns) == ["timestamp", "frame", "agent_id", "x", "y"] and rec.num_rows == 2


def test_head_yaw_in_degrees_gets_a_warning_and_radians_none(tmp_path, caplog):
    """90 degrees read as 90 rad points another way; the model reads yaw through its sine and cosine, so an
    unwrapped yaw beyond 2 pi (a person turning round) is fine and gets no warning."""
    t = np.arange(40) * 0.4
    deg = np.linspace(-170.0, 175.0, 40)
    df = pd.DataFrame({"timestamp": t, "agent_id": 1, "x": 0.5 * t, "y": 0.0, "head_yaw": deg})
    for name, yaw, warned in (("deg", deg, True), ("rad", np.deg2rad(deg), False),
                              ("unwrapped", np.linspace(0.0, 4 * np.pi, 40), False)):
        df.assign(head_yaw=yaw).to_csv(tmp_path / f"{name}.csv", index=False)
        caplog.clear()
        with caplog.at_level("WARNING", logger="hstorch.data.readers"):
            rec = read_recording(tmp_path / f"{name}.csv")
        np.testing.assert_allclose(rec.tracks.head_yaw, yaw, rtol=1e-6)  # read as given either way
        assert (f"{name}.csv: head_yaw looks like degrees (" in caplog.text) is warned, name
        if warned:
            assert "up to 175): it must be radians; convert with numpy.deg2rad" in caplog.text


def test_half_a_position_is_a_missing_observation_with_a_warning(tmp_path, caplog):
    p = write(tmp_path, "h.csv", "timestamp;agent_id;x;y\n0.0;1;2;3\n0.4;1;;3,5\n0.8;1;2,5;\n1.2;1;3;3\n")
    with caplog.at_level("WARNING", logger="hstorch.data.readers"):
        rec = read_table_file(p)
    assert "h.csv: 2 row(s) with one coordinate and not the other, e.g. y 3.5 without x (line 3)" in caplog.text
    assert rec.num_rows == 4 and np.isnan(rec.tracks["x"].iloc[1]) and np.isnan(rec.tracks["y"].iloc[2])


def test_float32_epoch_timestamps_are_refused(tmp_path):
    """Seconds since the epoch in float32 are 128 s apart: every row of a minute would share one time."""
    t = np.arange(20) * 0.1
    df = pd.DataFrame({"timestamp": (1.7e9 + t).astype(np.float32), "agent_id": 1, "x": t, "y": 0.0})
    df.to_parquet(tmp_path / "epoch32.parquet")
    with pytest.raises(DataFormatError, match=r"timestamps are float32, which near 1.7e\+09 s resolve only 128 s"):
        read_recording(tmp_path / "epoch32.parquet")
    df.assign(timestamp=t.astype(np.float32)).to_parquet(tmp_path / "short32.parquet")  # fine near 0
    assert read_recording(tmp_path / "short32.parquet").dt == pytest.approx(0.1)


def test_float32_utm_positions_warn(tmp_path, caplog):
    t = np.arange(20) * 0.1
    df = pd.DataFrame({"timestamp": t, "agent_id": 1, "x": (5e5 + t).astype(np.float32),
                       "y": (4e6 + t).astype(np.float32)})
    df.to_parquet(tmp_path / "utm32.parquet")
    with caplog.at_level("WARNING", logger="hstorch.data.readers"):
        read_recording(tmp_path / "utm32.parquet")
    assert "column 'y' is float32, which near 4e+06 m resolves only 0.25 m" in caplog.text
    assert "column 'x' is float32, which near 500002 m resolves only 0.03125 m" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="hstorch.data.readers"):
        read_recording(write(tmp_path, "local.csv", "timestamp,agent_id,x,y\n0,1,2,3\n0.1,1,2.1,3\n"))
    assert "float32" not in caplog.text


def test_parquet_errors_name_rows(tmp_path):
    df = pd.DataFrame({"timestamp": [0.0, 0.1], "agent_id": [1, 1], "x": [0.0, np.inf], "y": [0.0, 0.0]})
    p = tmp_path / "bad.parquet"
    df.to_parquet(p)
    with pytest.raises(DataFormatError, match=r"infinite value inf \(row 1\)"):
        read_recording(p)


def test_partial_keypoint_columns_rejected(tmp_path):
    p = write(tmp_path, "k.csv", "timestamp,agent_id,x,y,kp00_x\n0,1,0,0,1\n")
    with pytest.raises(DataFormatError, match="99 columns"):
        read_table_file(p)


def test_scene_points_come_from_the_meta_and_bad_ones_name_the_file(tmp_path):
    df = pd.DataFrame({"timestamp": [0.0], "frame": [0], "agent_id": [1], "x": [0.0], "y": [0.0]})
    rec = Recording(df, dt=0.5, name="r", meta={"scene_points": {"x": [1.0, 2.0], "y": [3.0, 4.0]}})
    back = Recording.from_parquet(rec.to_parquet(tmp_path / "r.parquet"))
    np.testing.assert_array_equal(back.scene_points(), [[1.0, 3.0], [2.0, 4.0]])
    assert Recording(df, dt=0.5).scene_points() is None
    for bad in ({"x": [1.0, 2.0], "y": [3.0]}, {"x": [1.0]}, [1.0, 2.0], {"x": ["a"], "y": [1.0]}):
        with pytest.raises(DataFormatError, match="walls.parquet.*meta.scene_points"):
            Recording(df, dt=0.5, source="walls.parquet", meta={"scene_points": bad}).scene_points()


def test_parquet_roundtrip_keeps_metadata_and_keypoints(tmp_path):
    rng = np.random.default_rng(0)
    df = pd.DataFrame({"timestamp": [0.0, 0.0, 0.5], "frame": [0, 0, 1], "agent_id": [3, 4, 3],
                       "x": [0.0, 1.0, np.nan], "y": [0.0, 1.0, 2.0]})
    kp = pd.DataFrame(rng.normal(0, 0.3, size=(3, 99)).astype(np.float32), columns=list(KEYPOINT_COLUMNS))
    df = pd.concat([df, kp], axis=1)
    rec = Recording(df, dt=0.5, name="r", meta={"note": "x"})
    back = Recording.from_parquet(rec.to_parquet(tmp_path / "r.parquet"))
    assert back.dt == 0.5 and back.name == "r" and back.meta == {"note": "x"}
    pd.testing.assert_frame_equal(back.tracks, df)
    assert back.keypoints().shape == (3, 33, 3)
    # and the generic reader accepts the canonical Parquet it wrote
    again = read_recording(tmp_path / "r.parquet")
    np.testing.assert_array_equal(again.keypoints(), back.keypoints())


@pytest.mark.parametrize("suffix", ["csv", "parquet"])
def test_keypoints_out_of_a_bodys_reach_are_refused_by_line_and_column(tmp_path, suffix):
    """Keypoints are metres about the mid-hip point. A table in millimetres or in world coordinates was
    read as it was and fed to the model as a posture; it is refused, naming the row and the column."""
    rng = np.random.default_rng(1)
    df = pd.DataFrame({"timestamp": [0.0, 0.0, 0.4, 0.4], "agent_id": [1, 2, 1, 2], "x": [0.0, 5.0, 0.5, 5.0],
                       "y": [0.0, 1.0, 0.0, 1.2]})
    kp = pd.DataFrame(rng.uniform(-0.9, 0.9, size=(4, 99)), columns=list(KEYPOINT_COLUMNS))
    good = pd.concat([df, kp], axis=1)
    path = tmp_path / f"t.{suffix}"
    write = (lambda d: d.to_csv(path, index=False)) if suffix == "csv" else (lambda d: d.to_parquet(path))
    write(good)
    assert read_recording(path, dt=0.4).has_keypoints
    bad = good.copy()
    bad.loc[2, ["kp00_x", "kp00_y", "kp00_z"]] = (5.0, 0.4, 1.6)  # agent 1's nose at its world position
    write(bad)
    where, row = ("line 4, column 'kp00_x'", "") if suffix == "csv" else ("column 'kp00_x'", r" \(row 2\)")
    with pytest.raises(DataFormatError, match=rf"{where}: keypoint kp00 \(nose\) is at \(5, 0.4, 1.6\), 5.26 m from "
                                              rf"the body centre{row}, and no body reaches 3 m.*Subtract the mid-hip"):
        read_recording(path, dt=0.4)


def test_keypoints_out_of_reach_past_the_first_block_of_rows_name_their_row(tmp_path):
    """The check reads the keypoints in blocks of 65,536 rows (a whole table's may be gigabytes): a bad row
    in a later block is named by its own row and the coordinate that is out of reach."""
    n = 70_000
    t = np.repeat(np.arange(n // 2) * 0.4, 2)
    df = pd.DataFrame({"timestamp": t, "agent_id": np.tile([1, 2], n // 2), "x": 0.5 * t,
                       "y": np.tile([0.0, 3.0], n // 2)})
    kp = np.random.default_rng(2).uniform(-0.8, 0.8, size=(n, 99)).astype(np.float32)
    kp[66_001, 3 * 25 + 2] = -480.0  # the left knee's z in millimetres
    pd.concat([df, pd.DataFrame(kp, columns=list(KEYPOINT_COLUMNS))], axis=1).to_parquet(tmp_path / "long.parquet")
    with pytest.raises(DataFormatError, match=r"column 'kp25_z': keypoint kp25 \(left_knee\) .* \(row 66001\)"):
        read_recording(tmp_path / "long.parquet", dt=0.4)


def test_the_pose_estimator_drops_a_result_out_of_a_bodys_reach():
    """What hst pose writes, the readers read: a BlazePose result with a landmark more than 3 m from the
    body centre becomes NaN (a failed estimate), as a low-confidence one does. (A stand-in for mediapipe.)"""
    from hstorch.pose.extract import PoseEstimator

    class Stub(PoseEstimator):
        def __init__(self) -> None:  # no mediapipe: estimate_one gives the result to filter
            self.min_confidence = 0.5

        def estimate_one(self, image):
            pts = np.random.default_rng(int(image[0, 0, 0])).uniform(-0.5, 0.5, (33, 3))
            pts[31, 1] = 3.2 if image[0, 0, 0] == 1 else pts[31, 1]  # a foot 3.2 m below the hips
            return pts, np.ones(33)

    crops = [np.full((4, 4, 3), i, np.uint8) for i in range(3)]
    kp = Stub().estimate(crops).keypoints
    assert np.isnan(kp[1]).all() and np.isfinite(kp[[0, 2]]).all()


def test_off_grid_timestamps_fail_at_windowing():
    df = pd.DataFrame({"timestamp": [0.0, 0.4, 0.61], "frame": [0, 1, 2], "agent_id": [1, 1, 1],
                       "x": [0.0, 1.0, 2.0], "y": [0.0, 0.0, 0.0]})
    with pytest.raises(DataFormatError, match="not on the dt"):
        Recording(df, dt=0.4).steps()


def test_infer_dt_ignores_gaps():
    assert infer_dt(np.array([0, 0.4, 0.8, 2.0, 2.4, 2.8])) == pytest.approx(0.4)
    assert infer_dt(np.array([1.0])) is None


tables = st.integers(1, 30).flatmap(lambda n: st.tuples(
    st.lists(st.integers(0, 5), min_size=n, max_size=n),  # agent ids
    st.lists(st.floats(-1e4, 1e4) | st.just(math.nan), min_size=2 * n, max_size=2 * n),
    st.sampled_from([0.1, 0.4, 1 / 3, 1 / 15]),
))


@settings(max_examples=60, deadline=None)
@given(tables)
def test_csv_roundtrip_property(tmp_path_factory, table):
    ids, xy, dt = table
    steps, agents = [], []
    for i, a in enumerate(ids):  # frames increase; one row per (frame, agent)
        steps.append(i // 2)
        agents.append(a + 10 * (i % 2))
    df = pd.DataFrame({"timestamp": np.array(steps) * dt, "frame": steps, "agent_id": agents,
                       "x": xy[0::2], "y": xy[1::2]}).astype({"frame": np.int64, "agent_id": np.int64})
    rec = Recording(df, dt=dt)
    path = write_table_csv(rec, tmp_path_factory.mktemp("rt") / "t.csv")
    back = read_table_file(path)
    pd.testing.assert_frame_equal(back.tracks, df)
    if len(set(steps)) > 1:
        assert back.dt == pytest.approx(dt)


def test_table_with_timestamps_on_no_grid_reads_with_its_median_step(tmp_path):
    """A robot log timestamped detection by detection: no common grid, so dt is the median gap within
    tracks (not the tiny gap between two tracks' times); frames number the distinct timestamps, so two
    detections close in time are not taken for duplicates; cutting windows from it names the fix."""
    from test_resample import jittered_log

    df = jittered_log(4, 30, 0.1, 0.01, seed=3).drop(columns="frame")
    path = tmp_path / "robot.csv"
    df.to_csv(path, index=False)
    rec = read_table_file(path)
    assert rec.dt == pytest.approx(0.1) and "no grid" in rec.meta["dt_source"]
    assert not rec.on_grid() and not rec.tracks.duplicated(["frame", "agent_id"]).any()
    assert infer_dt(df.timestamp.to_numpy()) < 0.01  # what the gap between distinct timestamps says
    with pytest.raises(DataFormatError, match=r"robot\.csv.*--resample 0\.1"):
        rec.steps()
    regular = tmp_path / "regular.csv"
    pd.DataFrame({"timestamp": [0.0, 0.4, 0.8, 0.8], "agent_id": [1, 1, 1, 2], "x": 0.0, "y": 0.0}).to_csv(
        regular, index=False)
    rec = read_table_file(regular)
    assert rec.dt == pytest.approx(0.4) and rec.on_grid() and "most common gap" in rec.meta["dt_source"]


@settings(max_examples=40, deadline=None)
@given(st.sampled_from([1.0, 2.5, 3.0, 7.5, 10.0, 12.0, 15.0, 30.0]), st.floats(0.0, 0.45), st.floats(0.0, 0.03),
       st.integers(0, 10 ** 6))
def test_a_log_with_no_grid_reads_with_its_rate_despite_missed_detections(hz, dropped, jitter, seed):
    """A tracker's log at a common rate, each detection stamped with its own time (jitter up to 3% of a
    step), with up to 45% of its detections missing: dt is that rate's step, exactly, not the median of
    all gaps (which missed detections pull up: a 3 Hz log with a fifth of them missing read 0.34 s)."""
    from test_resample import jittered_log

    from hstorch.data.schema import infer_step, track_step

    step = 1.0 / hz
    df = jittered_log(6, 60, step, jitter * step, seed)
    keep = np.random.default_rng(seed + 1).random(len(df)) >= dropped
    keep[df.groupby("agent_id").head(2).index] = True  # every track keeps two detections
    df = df[keep].reset_index(drop=True)
    dt, source = infer_step(df)
    assert dt == pytest.approx(step, rel=1e-12, abs=0.0), (dt, step)
    assert "no grid" in source and f"{hz:g} Hz" in source
    assert track_step(df) == pytest.approx(step, rel=0.03)


def test_round_step_keeps_steps_that_are_no_round_rate():
    from hstorch.data.schema import round_step

    assert round_step(0.34) == 0.34 and round_step(0.4) == 0.4 and round_step(2.5) == 2.5
    assert round_step(0.0667) == pytest.approx(1 / 15) and round_step(0.1332) == pytest.approx(1 / 7.5)
    assert round_step(0.1003) == 0.1 and round_step(0.012) == 0.012 and round_step(0.335) == pytest.approx(1 / 3)
    assert round_step(5.0) == 5.0 and round_step(1 / 30 * 1.008) == pytest.approx(1 / 30)
    with pytest.raises(ValueError, match="positive"):
        round_step(0.0)


def test_read_on_grid_resamples_what_is_off_the_grid_and_says_so(tmp_path, caplog):
    from test_resample import jittered_log

    from hstorch.data.readers import read_on_grid

    jittered_log(3, 30, 0.1, 0.01, seed=1).drop(columns="frame").to_csv(tmp_path / "log.csv", index=False)
    grid = pd.DataFrame({"timestamp": np.repeat(np.arange(40) * 0.1, 2), "agent_id": np.tile([1, 2], 40),
                         "x": np.repeat(np.arange(40) * 0.1, 2), "y": 0.0})
    grid.to_csv(tmp_path / "grid.csv", index=False)
    files = [tmp_path / "log.csv", tmp_path / "grid.csv"]
    with caplog.at_level("WARNING"):
        log_rec, grid_rec = read_on_grid(files)
    assert log_rec.on_grid() and log_rec.dt == pytest.approx(0.1) and grid_rec.num_rows == 80
    assert [r.message.split(":")[0] for r in caplog.records] == [str(files[0])]  # only the log changed
    caplog.clear()
    with caplog.at_level("WARNING"):
        coarse = read_on_grid(files, resample=0.4)
    assert all(r.dt == 0.4 and r.on_grid() for r in coarse) and len(caplog.records) == 2
    np.testing.assert_allclose(coarse[1].tracks.x, coarse[1].tracks.timestamp, atol=1e-9)


@settings(max_examples=80, deadline=None)
@given(st.sampled_from([0.0, 3.5e3, 1.7e9]), st.sampled_from([0.1, 0.4, 1 / 3, 1 / 15, 0.05, 1 / 30]),
       st.integers(2, 30000), st.integers(0, 20))
def test_a_regular_log_is_on_its_grid_whatever_its_epoch(t0, dt, n, skip):
    """Timestamps since the epoch carry about 2e-7 s, so one gap of a 10 Hz log reads 0.0999999 or 0.1000001;
    the step is still found to 1e-9 from the span, and every timestamp lies on its grid (no resampling)."""
    k = np.arange(n)
    k = k[(k % 7 != 3) | (k < skip)]  # gaps in the log
    t = t0 + dt * k
    found = infer_dt(t)
    assert abs(found - dt) * k[-1] < 1e-4 * dt  # over the whole log, a tenth of the grid's tolerance
    if k[-1] >= 1000:
        assert found == pytest.approx(dt, rel=1e-8)
    df = pd.DataFrame({"timestamp": t, "frame": k, "agent_id": 1, "x": 0.1 * k, "y": 0.0})
    assert Recording(df, dt=found).on_grid()


def test_an_epoch_stamped_10hz_log_reads_on_its_grid(tmp_path):
    k = np.arange(12000)  # 20 minutes
    pd.DataFrame({"timestamp": 1.7e9 + 0.1 * k, "agent_id": k // 600, "x": 0.12 * k, "y": 0.0}).to_csv(
        tmp_path / "log.csv", index=False)
    rec = read_table_file(tmp_path / "log.csv")
    assert rec.dt == 0.1 and rec.on_grid() and "no grid" not in rec.meta["dt_source"]
    np.testing.assert_array_equal(rec.tracks.frame, k)


@pytest.mark.parametrize("unit, factor", [("ms", 1e3), ("us", 1e6), ("ns", 1e9)])
def test_timestamps_in_another_unit_are_refused_with_the_fix_and_converted_by_time_unit(tmp_path, unit, factor):
    k = np.arange(50)
    seconds = 1.7e9 + 0.4 * k
    df = pd.DataFrame({"timestamp": np.rint(seconds * factor).astype(np.int64), "agent_id": k % 2,
                       "x": 0.5 * k, "y": 1.0})
    df.to_csv(tmp_path / "log.csv", index=False)
    with pytest.raises(DataFormatError, match=rf"log.csv, line 1, column 'timestamp'.*--time-unit {unit}\b"):
        read_table_file(tmp_path / "log.csv")
    rec = read_recording(tmp_path / "log.csv", time_unit=unit)
    assert rec.dt == pytest.approx(0.4) and rec.on_grid()
    np.testing.assert_allclose(rec.tracks.timestamp, seconds, rtol=0, atol=1e-6)
    assert read_table_file(tmp_path / "log.csv", dt=400.0 * factor / 1e3).dt == 400.0 * factor / 1e3  # explicit
    with pytest.raises(ValueError, match="time_unit"):
        read_recording(tmp_path / "log.csv", time_unit="min")


def test_semicolons_tabs_decimal_commas_and_header_case(tmp_path):
    df = pd.DataFrame({"timestamp": [0.0, 0.4, 0.8], "agent_id": ["a", "a", "b"], "x": [1.25, 1.5, -2.0],
                       "y": [0.0, 0.5, 3.75]})
    df.to_csv(tmp_path / "comma.csv", index=False)
    (tmp_path / "semi.csv").write_text("Timestamp;Agent_ID;X;Y\n0;a;1,25;0\n0,4;a;1,5;0,5\n0,8;b;-2;3,75\n")
    (tmp_path / "tab.csv").write_text("timestamp\tagent_id\tx\ty\n0\ta\t1.25\t0\n0.4\ta\t1.5\t0.5\n0.8\tb\t-2\t3.75\n")
    ref = read_table_file(tmp_path / "comma.csv").tracks
    for name in ("semi.csv", "tab.csv"):
        pd.testing.assert_frame_equal(read_table_file(tmp_path / name).tracks, ref)
    (tmp_path / "bad.csv").write_text("timestamp;agent_id;x;y\n0;a;1,2,5;0\n")
    with pytest.raises(DataFormatError, match=r"bad.csv, line 2, column 'x'"):
        read_table_file(tmp_path / "bad.csv")


@settings(max_examples=30, deadline=None)
@given(st.lists(st.sampled_from(["# exported by tracker v2", "#", "", "  # frame_id: map"]), max_size=4),
       st.booleans(), st.booleans(), st.sampled_from([",", ";"]))
def test_comment_lines_before_the_header_and_trailing_separators(tmp_path_factory, preamble, trailing, bom, sep):
    """A logger's '#' lines before the header are skipped, as is an unnamed empty column (a separator at
    every line's end); the errors still name the file's own line."""
    tmp = tmp_path_factory.mktemp("pre")
    end = sep if trailing else ""
    body = [f"timestamp{sep}agent_id{sep}x{sep}y{end}"] + [
        f"{t * 0.4:.1f}{sep}{a}{sep}{t + a}{sep}0{end}" for t in range(5) for a in (1, 2)]
    text = "\n".join([*preamble, *body]) + "\n"
    (tmp / "log.csv").write_text(("\ufeff" if bom else "") + text, encoding="utf-8")
    ref = pd.DataFrame({"timestamp": [t * 0.4 for t in range(5) for _ in (1, 2)], "agent_id": [1, 2] * 5,
                        "x": [float(t + a) for t in range(5) for a in (1, 2)], "y": [0.0] * 10})
    got = read_table_file(tmp / "log.csv")
    pd.testing.assert_frame_equal(got.tracks[["timestamp", "agent_id", "x", "y"]], ref, check_dtype=False)
    assert got.dt == pytest.approx(0.4)
    bad = text.replace(f"0.8{sep}2{sep}4{sep}", f"0.8{sep}2{sep}zz{sep}")
    (tmp / "bad.csv").write_text(bad, encoding="utf-8")
    line = bad.splitlines().index(next(x for x in bad.splitlines() if "zz" in x)) + 1
    with pytest.raises(DataFormatError, match=rf"bad.csv, line {line}, column 'x': non-numeric value 'zz'"):
        read_table_file(tmp / "bad.csv")


@pytest.mark.parametrize("sep", [",", ";", "\t"])
def test_a_spreadsheets_sep_line_names_the_separator(tmp_path, sep):
    """Excel writes `sep=;` above the header of a CSV it exports; the separator it names is used, decimal
    commas with ';' too, and errors still name the file's own lines."""
    dec = (lambda v: v.replace(".", ",")) if sep == ";" else (lambda v: v)
    lines = [f"sep={sep}", sep.join(["timestamp", "agent_id", "x", "y"]),
             *(sep.join([dec(f"{0.4 * k:.1f}"), "7", dec(f"{0.5 * k:.2f}"), "1"]) for k in range(4))]
    p = write(tmp_path, "sheet.csv", "\n".join(lines) + "\n")
    rec = read_table_file(p)
    assert rec.dt == pytest.approx(0.4) and rec.tracks["x"].tolist() == pytest.approx([0.0, 0.5, 1.0, 1.5])
    bad = write(tmp_path, "bad.csv", "\n".join([*lines, sep.join(["1.6", "7", "oops", "1"])]) + "\n")
    with pytest.raises(DataFormatError) as e:
        read_table_file(bad)
    assert e.value.line == 7 and e.value.column == "x"


def test_a_file_of_comments_only_is_an_empty_file(tmp_path):
    (tmp_path / "c.csv").write_text("# nothing logged\n# yet\n")
    with pytest.raises(DataFormatError, match="empty file: a table needs at least a header line"):
        read_table_file(tmp_path / "c.csv")


def test_positions_in_millimetres_are_warned_about(tmp_path, caplog):
    k = np.arange(30)
    for name, scale in (("m.csv", 1.0), ("mm.csv", 1000.0)):
        pd.DataFrame({"timestamp": 0.4 * k, "agent_id": 1, "x": 0.5 * k * scale, "y": 0.0}).to_csv(
            tmp_path / name, index=False)
    with caplog.at_level("WARNING", logger="hstorch.data.readers"):
        read_table_file(tmp_path / "m.csv")
        assert not caplog.records
        read_table_file(tmp_path / "mm.csv")
    assert "mm.csv" in caplog.text and "1.25e+03 m/s" in caplog.text and "millimetres" in caplog.text


def test_folders_stand_for_the_recordings_under_them(tmp_path):
    from hstorch.data.readers import read_on_grid, recording_files

    k = np.arange(30)
    for sub, name in (("b", "2.csv"), ("a", "1.parquet"), ("a/deep", "3.csv")):
        (tmp_path / sub).mkdir(parents=True, exist_ok=True)
        df = pd.DataFrame({"timestamp": 0.4 * k, "agent_id": 1, "x": 0.3 * k, "y": float(len(name))})
        (df.to_parquet if name.endswith("parquet") else df.to_csv)(tmp_path / sub / name, index=False)
    (tmp_path / "a" / "notes.md").write_text("not a recording")
    files = recording_files([tmp_path])
    assert [f.relative_to(tmp_path).as_posix() for f in files] == ["a/1.parquet", "a/deep/3.csv", "b/2.csv"]
    assert recording_files([tmp_path / "b" / "2.csv", tmp_path / "a" / "deep"]) == [
        tmp_path / "b" / "2.csv", tmp_path / "a" / "deep" / "3.csv"]
    assert [r.name for r in read_on_grid([tmp_path])] == ["1", "3", "2"]
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="empty: a folder with no"):
        recording_files([tmp_path / "empty"])
    with pytest.raises(DataFormatError, match="a folder, not a recording"):
        read_recording(tmp_path / "a")


def test_a_canonical_parquet_keeps_the_dt_it_records(tmp_path):
    k = np.arange(40)
    df = pd.DataFrame({"timestamp": k / 3, "frame": k, "agent_id": 1, "x": 0.3 * k, "y": 0.0})
    Recording(df, dt=1 / 3).to_parquet(tmp_path / "rec.parquet")
    rec = read_table_file(tmp_path / "rec.parquet")
    assert rec.dt == 1 / 3 and rec.meta["dt_source"] == "recorded in the file"
    Recording(df.assign(timestamp=0.5 * k), dt=1 / 3).to_parquet(tmp_path / "edited.parquet")  # no longer fits
    rec = read_table_file(tmp_path / "edited.parquet")
    assert rec.dt == 0.5 and rec.meta["dt_source"].startswith("inferred")
    # and its meta: the robot's path and scene points of a JRDB conversion or a synthetic crowd
    robot = {"timestamp": [0.0, 13.0], "x": [0.0, 5.0], "y": [1.0, 1.0]}
    Recording(df, dt=1 / 3, meta={"robot": robot, "scene_points": {"x": [1.0], "y": [2.0]},
                                  "dt_source": "old"}).to_parquet(tmp_path / "robot.parquet")
    rec = read_recording(tmp_path / "robot.parquet")
    assert rec.meta["robot"] == robot and rec.meta["scene_points"] == {"x": [1.0], "y": [2.0]}
    assert rec.meta["dt_source"] == "recorded in the file"  # the reader's own, not the file's
    df.to_parquet(tmp_path / "plain.parquet")  # a Parquet file of someone else's: no meta
    assert set(read_recording(tmp_path / "plain.parquet").meta) == {"dt_source"}


def test_a_table_written_track_by_track_is_sorted_by_time(tmp_path):
    """Rows in blocks per track (each in time order): sorted by time, stably, with nothing lost; the extra
    columns of read_table_with follow their rows."""
    from hstorch.data.readers import read_table_with

    by_time = pd.DataFrame({"timestamp": [0.0, 0.0, 0.4, 0.4, 0.8], "agent_id": [1, 2, 1, 2, 2],
                            "x": [0.0, 5.0, 0.4, 5.4, 5.8], "y": 0.0, "image": ["a", "b", "c", "d", "e"]})
    blocks = by_time.iloc[[1, 3, 4, 0, 2]]  # track 2's rows, then track 1's
    for name, write_table in (("t.csv", lambda d, f: d.to_csv(f, index=False)),
                              ("t.parquet", lambda d, f: d.to_parquet(f, index=False))):
        write_table(by_time.drop(columns="image"), tmp_path / ("ref_" + name))
        write_table(blocks, tmp_path / name)
        rec, extra = read_table_with(tmp_path / name, ("image",))
        ref = read_table_file(tmp_path / ("ref_" + name))
        assert (np.diff(rec.tracks.timestamp) >= 0).all()

        def canon(d: pd.DataFrame) -> pd.DataFrame:
            return d.sort_values(["timestamp", "agent_id"], ignore_index=True)

        pd.testing.assert_frame_equal(canon(rec.tracks), canon(ref.tracks))
        assert extra["image"].tolist() == ["b", "a", "d", "c", "e"]  # stable: within a time, file order
    blocks.iloc[[0, 1, 2, 3, 3]].drop(columns="image").to_parquet(tmp_path / "dup.parquet", index=False)
    with pytest.raises(DataFormatError, match=r"duplicate row for timestamp 0 \(frame 0\), agent 1 "
                                              r"\(first at row 3\) \(row 4\)"):
        read_table_file(tmp_path / "dup.parquet")


def test_a_table_in_memory_reads_as_its_file_does(tmp_path):
    from hstorch.data.readers import recording_from_table

    k = np.arange(12)
    df = pd.DataFrame({"Time": 1.7e9 + 0.1 * k, "track_id": k % 3, "X": 0.2 * k, "Y": -0.1 * k})
    df.to_csv(tmp_path / "t.csv", index=False)
    rec, ref = recording_from_table(df, name="mine"), read_table_file(tmp_path / "t.csv")
    pd.testing.assert_frame_equal(rec.tracks, ref.tracks)
    assert rec.dt == ref.dt == 0.1 and rec.name == "mine"
    with pytest.raises(DataFormatError, match=r"mine, column 'x': non-numeric value 'a' \(row 2\)"):
        recording_from_table(df.assign(X=[0.0, 0.1, "a", *[0.0] * 9]), name="mine")


def test_date_time_timestamps_are_seconds_since_the_epoch(tmp_path):
    """ISO 8601 text (UTC without a zone) and datetime columns read as seconds since the Unix epoch."""
    k = np.arange(20)
    stamps = pd.Timestamp("2026-12-21T10:00:00", tz="UTC") + pd.to_timedelta(0.4 * k, unit="s")
    seconds = (stamps - pd.Timestamp(0, tz="UTC")) / pd.Timedelta(seconds=1)
    df = pd.DataFrame({"timestamp": stamps, "agent_id": 1, "x": 0.3 * k, "y": 0.0})
    df.assign(timestamp=[s.isoformat() for s in stamps.tz_localize(None)]).to_csv(tmp_path / "iso.csv", index=False)
    df.to_parquet(tmp_path / "aware.parquet")
    df.assign(timestamp=stamps.tz_localize(None)).to_parquet(tmp_path / "naive.parquet")
    for name in ("iso.csv", "aware.parquet", "naive.parquet"):
        rec = read_table_file(tmp_path / name)
        np.testing.assert_allclose(rec.tracks.timestamp, seconds, rtol=0, atol=1e-6)
        assert rec.dt == pytest.approx(0.4) and rec.on_grid()
    text = [s.isoformat() for s in stamps.tz_localize(None)]
    text[4] = "soon"
    df.assign(timestamp=text).to_csv(tmp_path / "bad.csv", index=False)
    with pytest.raises(DataFormatError, match=r"bad.csv, line 6, column 'timestamp': timestamp 'soon' is not an ISO"):
        read_table_file(tmp_path / "bad.csv")


@pytest.mark.parametrize("fmt", ["table", "eth_ucy"])
def test_a_placeholder_position_for_a_lost_track_is_refused_by_line(fmt, tmp_path):
    """A tracker's 1e9 for a lost track read as a position: in float32 about the scene's mean it took every
    other person's precision in each window it was in. Positions at UTM scale stay fine."""
    n = 12
    rows = [(10 * i, a, x0 + 0.5 * i * (a == 1), y0 + 0.4 * i * (a == 2)) for i in range(n) for a in (1, 2)
            for x0, y0 in [(5e5, 4e6)]]  # two walkers at UTM coordinates

    def write(rs: list) -> str:
        f = tmp_path / ("t.csv" if fmt == "table" else "t.txt")
        if fmt == "table":
            f.write_text("frame,agent_id,x,y\n" + "".join(f"{r[0]},{r[1]},{r[2]!r},{r[3]!r}\n" for r in rs))
        else:
            f.write_text("".join(f"{r[0]}\t{r[1]}\t{r[2]!r}\t{r[3]!r}\n" for r in rs))
        return str(f)

    def read(path: str) -> Recording:
        return read_recording(path, format=fmt, dt=0.4 if fmt == "table" else None)

    assert len(read(write(rows)).tracks) == 2 * n
    head = 1 if fmt == "table" else 0
    bad = list(rows)
    bad[11] = (bad[11][0], bad[11][1], 1e9, 1e9)  # agent 2's 6th row
    with pytest.raises(DataFormatError, match=rf"line {12 + head}, column 'x': position \(1e\+09, 1e\+09\) is "
                                              rf"1.\d+e\+09 m from the same track's observation before "
                                              rf"\(line {10 + head}\).*placeholder"):
        read(write(bad))
    lost = rows + [(10 * i, 3, -1e9, -1e9) for i in range(n)]  # a track that is all placeholder
    lost.sort(key=lambda r: r[0])
    with pytest.raises(DataFormatError, match=rf"line {3 + head}, .*position \(-1e\+09, -1e\+09\) is 1.\d+e\+09 m "
                                              "from the median of its frame's rows"):
        read(write(lost))


def test_extra_columns_are_named_in_the_readers_column_messages(tmp_path, caplog):
    """``hst pose`` reads its box columns beside the track columns: a typo of one is caught with the right
    name, and columns it ignores are told what it would have read."""
    from hstorch.data.readers import read_table_with

    boxes = ("image", "box_u0", "box_v0", "box_u1", "box_v1")
    (tmp_path / "typo.csv").write_text("frame,agent_id,x,y,image,box_u0,box_v0,box_u1,boxv1\n0,1,0,0,a.png,0,0,9,9\n")
    with pytest.raises(DataFormatError, match=r"typo.csv, line 1, column 'boxv1': .*did you mean 'box_v1'\?"):
        read_table_with(tmp_path / "typo.csv", boxes, dt=0.4)
    (tmp_path / "other.csv").write_text("frame,agent_id,x,y,image,left,top\n0,1,0,0,a.png,0,0\n")
    with caplog.at_level("WARNING"):
        rec, extra = read_table_with(tmp_path / "other.csv", boxes, dt=0.4)
    assert "ignoring column(s) 'left', 'top'" in caplog.text and "also image, box_u0, box_v0" in caplog.text
    assert list(extra.columns) == ["image"] and len(rec.tracks) == 1


def test_a_track_that_jumps_gets_a_warning_naming_its_lines(tmp_path, caplog):
    """An id switch (one id, two people 20 m apart) would reach the model as a walk at 50 m/s; a brisk
    walk across a gap and a noisy step over a short gap are people and get no warning."""
    t = np.arange(10) * 0.4
    walk = pd.DataFrame({"timestamp": t, "agent_id": 7, "x": 1.4 * t, "y": 0.0})
    jump = walk.assign(x=np.where(t > 1.8, 1.4 * t + 20.0, 1.4 * t))
    gap = walk.drop(index=[3, 4, 5]).assign(x=lambda d: np.where(d.timestamp > 1.8, 1.4 * d.timestamp + 4.0,
                                                               1.4 * d.timestamp))  # 4 m more in 1.6 s
    noisy = pd.DataFrame({"timestamp": np.arange(20) / 15, "agent_id": 1,
                          "x": 0.9 * (np.arange(20) % 2), "y": 0.0})  # 0.9 m in 1/15 s: 13.5 m/s, under 1.5 m
    for name, df, warned in (("jump", jump, True), ("walk", walk, False), ("gap", gap, False),
                             ("noisy", noisy, False)):
        df.to_csv(tmp_path / f"{name}.csv", index=False)
        caplog.clear()
        with caplog.at_level("WARNING", logger="hstorch.data.readers"):
            rec = read_recording(tmp_path / f"{name}.csv")
        np.testing.assert_allclose(rec.tracks.x, df.x)  # read as given either way
        assert ("faster than anyone walks" in caplog.text) is warned, name
    caplog.clear()
    with caplog.at_level("WARNING", logger="hstorch.data.readers"):
        read_recording(tmp_path / "jump.csv")
    assert ("jump.csv: 1 jump(s) faster than anyone walks or runs, the first by agent 7: 20.6 m in 0.4 s (51.4 m/s) "
            "from line 6 to line 7") in caplog.text
    (tmp_path / "jump.txt").write_text("".join(f"{10 * k}\t7\t{x:.3f}\t0.0\n" for k, x in enumerate(jump.x)))
    caplog.clear()
    with caplog.at_level("WARNING", logger="hstorch.data.readers"):
        read_recording(tmp_path / "jump.txt")  # the ETH/UCY format too
    assert "jump.txt: 1 jump(s) faster than anyone walks or runs" in caplog.text and "to line 6" in caplog.text


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 3), st.integers(0, 12), st.booleans(), st.booleans()), min_size=1,
                max_size=60, unique_by=lambda r: (r[0], r[1])))
def test_split_at_jumps_cuts_every_jump_and_nothing_else(rows):
    """Rows (track, step, jump here, seen): after the cut no track jumps, every row keeps its place and
    values, each new track lies within one old one, and there is one new track per cut."""
    from hstorch.data.schema import split_at_jumps, track_jumps

    rows = sorted(rows, key=lambda r: (r[1], r[0]))
    shift = {}
    data = []
    for a, k, jumps, seen in rows:
        shift[a] = shift.get(a, 0.0) + (30.0 if jumps else 0.0)
        data.append((0.4 * k, a, 0.5 * k + shift[a] if seen else np.nan, float(a)))
    df = pd.DataFrame(data, columns=["timestamp", "agent_id", "x", "y"])
    out, cuts = split_at_jumps(df)
    assert cuts == track_jumps(df)[0].size
    assert not track_jumps(out)[0].size
    pd.testing.assert_frame_equal(out.drop(columns="agent_id"), df.drop(columns="agent_id"))
    old = df["agent_id"].astype(str)
    assert (out["agent_id"].astype(str).str.split("~").str[0] == old).all()
    assert out["agent_id"].nunique() == df["agent_id"].nunique() + cuts
    if not cuts:
        assert out is df
