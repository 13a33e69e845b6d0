"""What the live node tests (tests/test_ros1_node.py, tests/test_ros2_live.py) check of a node's markers:
at every frame a driver sent, the forecast a Predictor gives for the same people in the fixed frame."""

import numpy as np

from hstorch import Predictor


def assert_markers_are_the_forecast(out: dict, modes: int, frame: str = "odom") -> None:
    """``out``: a driver's JSON, ``sent`` (``t`` and ``world``, the people's fixed-frame positions) and
    ``markers`` (each array the node published, in order). Each array leads with a DELETEALL, lies in
    ``frame`` at the people's stamp, and draws the forecast (1e-4 m): a line strip through the means of
    each of the ``modes`` likeliest modes and a sphere at the most likely end, per person."""
    reference = Predictor.from_pretrained("eth_ucy-zara1")
    assert len(out["markers"]) == len(out["sent"])
    for sent, array in zip(out["sent"], out["markers"], strict=True):
        reference.update(sent["t"], {int(i): tuple(p) for i, p in sent["world"].items()})
        forecast = reference.predict()
        people = len(sent["world"])
        assert array[0]["action"] == 3 and {m["frame"] for m in array} == {frame}  # DELETEALL first
        np.testing.assert_allclose([m["stamp"] for m in array], sent["t"], atol=1e-6)  # the people's stamp
        spheres = {m["id"]: m["position"] for m in array if m["ns"] == "hst_most_likely"}
        np.testing.assert_allclose([spheres[a] for a in range(people)], forecast.most_likely[:, -1], atol=1e-4)
        lines = {m["id"]: m["points"] for m in array if m["ns"] == "hst_modes"}
        for a in range(people):
            for j, m in enumerate(forecast.likeliest_modes(modes)):
                np.testing.assert_allclose(lines[a * modes + j], forecast.means[a, :, m], atol=1e-4)
