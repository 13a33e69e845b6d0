#!/usr/bin/env bash
# The ROS 2 node on a real rclpy (tests/test_ros2_live.py), in its own environment: the ROS 2 wheels on
# PyPI (rclpy, Fast DDS, the message packages; CPython 3.11 on x86-64 Linux). Where they cannot be
# installed the test is skipped, saying so; HSTORCH_NEED_ROS2=1 (CI sets it) makes that a failure.
set -euo pipefail
cd "$(dirname "$0")/.."
WHEELS=(ros-rclpy ros-rmw-fastrtps-cpp ros-visualization-msgs ros-geometry-msgs)
python3 -m venv .venv-ros2
.venv-ros2/bin/pip install -q torch==2.13.0
.venv-ros2/bin/pip install -q -e . pytest
if ! .venv-ros2/bin/pip install -q "${WHEELS[@]}"; then
  if [ "${HSTORCH_NEED_ROS2:-}" = 1 ]; then
    echo "scripts/test-ros2.sh: the ROS 2 wheels (${WHEELS[*]}) could not be installed" >&2
    exit 1
  fi
  echo "scripts/test-ros2.sh: the ROS 2 wheels (${WHEELS[*]}) could not be installed here; the test is skipped"
  exit 0
fi
# -o addopts: one test file, no need for pytest-xdist's workers
HSTORCH_REQUIRE_ROS2=1 .venv-ros2/bin/python -m pytest -q -p no:cacheprovider -o addopts=-ra tests/test_ros2_live.py
