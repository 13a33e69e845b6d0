import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hstorch.data.resample import resample
from hstorch.data.schema import Recording


def track(times, x0, vx, agent=0, yaw=None):
    t = np.asarray(times, float)
    d = {"timestamp": t, "frame": np.rint(t / 0.4).astype(int), "agent_id": agent, "x": x0 + vx * t, "y": -vx * t}
    if yaw is not None:
        d["head_yaw"] = yaw
    return pd.DataFrame(d)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.integers(0, 40), min_size=2, max_size=30, unique=True), st.floats(-5, 5), st.floats(-2, 2),
       st.sampled_from([0.25, 0.4, 2 / 3, 1.0]))
def test_linear_motion_stays_exact_and_gaps_stay_gaps(steps, x0, vx, new_dt):
    steps = sorted(steps)
    rec = Recording(track(np.array(steps) * 0.4, x0, vx), dt=0.4)
    out = resample(rec, new_dt)
    t = out.tracks.timestamp.to_numpy()
    np.testing.assert_allclose(out.tracks.x, x0 + vx * t, atol=1e-9)
    np.testing.assert_allclose(out.tracks.y, -vx * t, atol=1e-9)
    out.steps()  # on the new grid
    # no new time lies inside a gap longer than 2 old steps
    s = np.array(steps) * 0.4
    for ti in t:
        i = np.searchsorted(s, ti + 1e-9) - 1
        assert abs(ti - s[i]) < 1e-9 or s[i + 1] - s[i] <= 0.8 + 1e-9


def test_same_step_is_identity_and_yaw_takes_the_short_arc():
    yaw = np.array([3.0, -3.0, -2.9])
    rec = Recording(track([0.0, 0.4, 0.8], 1.0, 1.0, yaw=yaw), dt=0.4)
    same = resample(rec, 0.4)
    pd.testing.assert_frame_equal(same.tracks[["timestamp", "x", "y"]], rec.tracks[["timestamp", "x", "y"]])
    half = resample(rec, 0.2)
    mid = half.tracks.head_yaw[1]  # between 3.0 and -3.0 the short way is through pi
    assert math.cos(mid - math.pi) > 0.999
    with pytest.raises(ValueError):
        resample(Recording(rec.tracks, dt=None), 0.2)
