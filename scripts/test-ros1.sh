#!/usr/bin/env bash
# The tests against a real ROS 1, from Debian's packages of ROS Noetic: the ROS 1 node with a rosmaster,
# tf2 and rospy messages (tests/test_ros1_node.py), and bags written by ROS 1's own rosbag library
# (tests/test_ros1_bag.py). Where they are missing, HSTORCH_INSTALL_ROS1=1 (as root,
# on Debian or Ubuntu; CI sets it) installs them; otherwise the tests are skipped, saying so.
set -euo pipefail
cd "$(dirname "$0")/.."
PACKAGES=(python3-rospy python3-rosmaster python3-tf2-ros python3-visualization-msgs python3-geometry-msgs
          python3-sensor-msgs python3-nav-msgs python3-std-msgs python3-rosbag python3-roslz4)
have_ros1() { command -v rosmaster >/dev/null &&
              /usr/bin/python3 -c "import rospy, rosbag, roslz4, tf2_ros, visualization_msgs.msg, sensor_msgs.msg, nav_msgs.msg, std_msgs.msg" 2>/dev/null; }
if ! have_ros1; then
  if [ "${HSTORCH_INSTALL_ROS1:-}" = 1 ] && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    install() { DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends "${PACKAGES[@]}" >/dev/null 2>&1; }
    install || { apt-get update -q >/dev/null 2>&1 && install; } || true
  fi
  if ! have_ros1; then
    echo "scripts/test-ros1.sh: no ROS 1 here, its tests skipped (install: apt install ${PACKAGES[*]};" \
         "or run this as root with HSTORCH_INSTALL_ROS1=1)"
    exit 0
  fi
fi
# -o addopts: two test files, no need for pytest-xdist's workers
HSTORCH_REQUIRE_ROS1=1 python -m pytest -q -p no:cacheprovider -o addopts=-ra tests/test_ros1_node.py \
    tests/test_ros1_bag.py
