#!/usr/bin/env bash
# The ROS 1 node's test (tests/test_ros1_node.py) against a real ROS 1: a rosmaster, tf2 and rospy
# messages, from Debian's packages of ROS Noetic. Where they are missing, HSTORCH_INSTALL_ROS1=1 (as root,
# on Debian or Ubuntu; CI sets it) installs them; otherwise the test is skipped, saying so.
set -euo pipefail
cd "$(dirname "$0")/.."
PACKAGES=(python3-rospy python3-rosmaster python3-tf2-ros python3-visualization-msgs python3-geometry-msgs)
have_ros1() { command -v rosmaster >/dev/null && /usr/bin/python3 -c "import rospy, tf2_ros, visualization_msgs.msg" 2>/dev/null; }
if ! have_ros1; then
  if [ "${HSTORCH_INSTALL_ROS1:-}" = 1 ] && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    install() { DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends "${PACKAGES[@]}" >/dev/null 2>&1; }
    install || { apt-get update -q >/dev/null 2>&1 && install; } || true
  fi
  if ! have_ros1; then
    echo "scripts/test-ros1.sh: no ROS 1 here, its test skipped (install: apt install ${PACKAGES[*]};" \
         "or run this as root with HSTORCH_INSTALL_ROS1=1)"
    exit 0
  fi
fi
# -o addopts: one test file, no need for pytest-xdist's workers
HSTORCH_REQUIRE_ROS1=1 python -m pytest -q -p no:cacheprovider -o addopts=-ra tests/test_ros1_node.py
