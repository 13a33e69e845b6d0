#!/usr/bin/env bash
# The ROS 2 node on a real rclpy (tests/test_ros2_live.py): the ROS 2 wheels on PyPI (rclpy, Fast DDS,
# the message packages; CPython 3.11 on x86-64 Linux), installed into the active environment (the
# README's .venv; they add PyYAML, empy and lark-parser). Where they cannot be installed the test is
# skipped, saying so; HSTORCH_NEED_ROS2=1 (CI sets it) makes that a failure.
set -euo pipefail
cd "$(dirname "$0")/.."
WHEELS=(ros-rclpy ros-rmw-fastrtps-cpp ros-visualization-msgs ros-geometry-msgs)
if ! python -m pip install -q "${WHEELS[@]}"; then
  if [ "${HSTORCH_NEED_ROS2:-}" = 1 ]; then
    echo "scripts/test-ros2.sh: the ROS 2 wheels (${WHEELS[*]}) could not be installed" >&2
    exit 1
  fi
  echo "scripts/test-ros2.sh: the ROS 2 wheels (${WHEELS[*]}) could not be installed here; the test is skipped"
  exit 0
fi
# -o addopts: one test file, no need for pytest-xdist's workers
HSTORCH_REQUIRE_ROS2=1 python -m pytest -q -p no:cacheprovider -o addopts=-ra tests/test_ros2_live.py
