"""What the live node tests (tests/test_ros1_node.py, tests/test_ros2_live.py) check of a node's markers:
at every frame a driver sent, the forecast a Predictor gives for the same people in the fixed frame."""

from pathlib import Path

import numpy as np
import yaml

from hstorch import Predictor
from hstorch.deploy.predictor import Forecast

EXAMPLE_PARAMS = Path(__file__).resolve().parents[1] / "examples" / "ros" / "hst_params.yaml"


def example_params(**changes: object) -> dict:
    """The nodes' parameters as examples/ros/hst_params.yaml gives them (its mapping under ros__parameters),
    with ``changes``; a name the file lacks is an error."""
    params = yaml.safe_load(EXAMPLE_PARAMS.read_text())["/**"]["ros__parameters"]
    assert set(changes) <= set(params), set(changes) - set(params)
    return params | changes


def assert_markers_are_the_forecast(out: dict, modes: int, frame: str = "odom",
                                    reference: Predictor | None = None) -> None:
    """``out``: a driver's JSON, ``sent`` (``t`` and ``world``, the people's fixed-frame positions) and
    ``markers`` (each array the node published, in order). Each array is the forecast of a Predictor
    (``reference``, the node's default model's by default) given the same people (:func:`assert_array_draws`)."""
    reference = reference or Predictor.from_pretrained("eth_ucy-zara1")
    assert len(out["markers"]) == len(out["sent"])
    for sent, array in zip(out["sent"], out["markers"], strict=True):
        reference.update(sent["t"], {int(i): tuple(p) for i, p in sent["world"].items()})
        assert_array_draws(array, reference.predict(), sent["t"], modes, frame)


def assert_array_draws(array: list[dict], forecast: Forecast, stamp: float, modes: int, frame: str = "odom") -> None:
    """One published array (its markers as a driver writes them: ns, id, action, frame, stamp, points,
    position) leads with a DELETEALL, lies in ``frame`` at ``stamp``, and draws ``forecast`` (1e-4 m): a
    line strip through the means of each of the ``modes`` likeliest modes and a sphere at the most likely
    end, per person."""
    people = len(forecast.track_ids)
    assert array[0]["action"] == 3 and {m["frame"] for m in array} == {frame}  # DELETEALL first
    np.testing.assert_allclose([m["stamp"] for m in array], stamp, atol=1e-6)  # the people's stamp
    spheres = {m["id"]: m["position"] for m in array if m["ns"] == "hst_most_likely"}
    assert sorted(spheres) == list(range(people))
    np.testing.assert_allclose([spheres[a] for a in range(people)], forecast.most_likely[:, -1], atol=1e-4)
    lines = {m["id"]: m["points"] for m in array if m["ns"] == "hst_modes"}
    for a in range(people):
        for j, m in enumerate(forecast.likeliest_modes(modes)):
            np.testing.assert_allclose(lines[a * modes + j], forecast.means[a, :, m], atol=1e-4)


def assert_collisions_are_the_plans(out: dict, speed: float, radius: float, ros1: bool) -> None:
    """``out``: a driver's JSON with ``plan`` (the path it published in odom, its poses not stamped, the
    path stamped at the first frame) and the node's ``risk`` and ``collision_steps`` at each frame: those
    of a bridge given the same people and plan (std_msgs' Float32: 1e-6), and not all near nothing."""
    from test_ros_bridge import TYPES, nav_path, people
    from test_rosbag import typestore

    from hstorch.deploy.ros import RosBridge

    assert len(out["risk"]) == len(out["collision_steps"]) == len(out["sent"])
    reference = RosBridge(Predictor.from_pretrained("eth_ucy-zara1"))
    ts = typestore(ros1)
    reference.on_plan(nav_path(ts, "odom", out["plan"], t=out["sent"][0]["t"]), speed=speed)
    for sent, risk, per_step in zip(out["sent"], out["risk"], out["collision_steps"], strict=True):
        reference.forecast_markers(people(ts, sent["t"], "odom", {int(i): p for i, p in sent["world"].items()}),
                                   TYPES)
        want = reference.collision(radius)
        assert abs(risk - want.worst) < 1e-6, (risk, want.worst)
        np.testing.assert_allclose(per_step, want.anyone, atol=1e-6)
    assert max(out["risk"]) > 0.01
