"""examples/ros/hst_params.yaml: every parameter of the ROS nodes at its default, of its default's type (ROS 2
refuses a parameter of another type than its declared default's). The nodes read it for real in
tests/test_ros2_live.py (``--params-file``) and tests/test_ros1_node.py (on the master)."""

import re

import yaml
from live_markers import EXAMPLE_PARAMS, example_params

from hstorch.deploy.ros import NODE_PARAMETERS


def test_the_example_holds_every_node_parameter_at_its_default():
    params = example_params()
    assert params == NODE_PARAMETERS
    assert {k: type(v) for k, v in params.items()} == {k: type(v) for k, v in NODE_PARAMETERS.items()}
    assert list(yaml.safe_load(EXAMPLE_PARAMS.read_text())) == ["/**"]  # any node name


def test_the_example_says_what_every_parameter_is():
    """Each parameter's line, or a comment line just above it, explains it."""
    lines = EXAMPLE_PARAMS.read_text().splitlines()
    for name in NODE_PARAMETERS:
        (i,) = [k for k, line in enumerate(lines) if re.match(rf"\s+{name}:", line)]
        assert "#" in lines[i] or lines[i - 1].strip().startswith("#"), name
