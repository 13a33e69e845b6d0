#!/usr/bin/env bash
# The pose extra's tests, in their own environment: mediapipe 0.10.21 pins numpy<2 and protobuf 4, which the
# core package does not. HSTORCH_REQUIRE_POSE=1 makes a missing extra fail instead of skip.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv-pose
.venv-pose/bin/pip install -q torch==2.13.0
.venv-pose/bin/pip install -q -e ".[pose,ros]"
# -o addopts: the project's addopts ask for pytest-xdist, which this environment does not need
HSTORCH_REQUIRE_POSE=1 .venv-pose/bin/python -m pytest -q -p no:cacheprovider -o addopts=-ra tests/test_pose.py
