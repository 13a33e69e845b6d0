#!/usr/bin/env bash
# The ROS 2 node on a real rclpy (tests/test_ros2_live.py): the ROS 2 wheels on PyPI (rclpy, Fast DDS,
# the message packages; CPython 3.11 on x86-64 Linux) in .venv-ros2, an environment of their own that
# also sees the active one (torch, hstorch, pytest; nothing installed twice). Their message packages
# stay out of the active environment, where they would hide ROS 1's from the ROS 1 node's test. Where
# they cannot be installed the test is skipped, saying so; HSTORCH_NEED_ROS2=1 (CI sets it) makes that
# a failure.
set -euo pipefail
cd "$(dirname "$0")/.."
WHEELS=(ros-rclpy ros-rmw-fastrtps-cpp ros-visualization-msgs ros-geometry-msgs ros-nav-msgs)
MAIN=$(python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")  # the active environment's
python3 -m venv .venv-ros2
OWN=$(.venv-ros2/bin/python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")
echo "import site; site.addsitedir('$MAIN')" > "$OWN/hstorch-active-env.pth"  # after its own packages
if ! .venv-ros2/bin/python -m pip install -q "${WHEELS[@]}"; then
  if [ "${HSTORCH_NEED_ROS2:-}" = 1 ]; then
    echo "scripts/test-ros2.sh: the ROS 2 wheels (${WHEELS[*]}) could not be installed" >&2
    exit 1
  fi
  echo "scripts/test-ros2.sh: the ROS 2 wheels (${WHEELS[*]}) could not be installed here; the test is skipped"
  exit 0
fi
# -o addopts: one test file, no need for pytest-xdist's workers
HSTORCH_REQUIRE_ROS2=1 .venv-ros2/bin/python -m pytest -q -p no:cacheprovider -o addopts=-ra tests/test_ros2_live.py
