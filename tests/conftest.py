import os
from pathlib import Path

import pytest

try:  # the pose tests run in an environment of their own, without the dev extras
    from hypothesis import settings
except ImportError:
    settings = None
if settings is not None:
    # CI runs the same examples every time (a red run must mean a change broke something, not a draw);
    # elsewhere hypothesis explores new ones on every run.
    settings.register_profile("ci", derandomize=True)
    # `pytest --hypothesis-profile deep`: ten times the examples, to look for what the usual runs miss
    settings.register_profile("deep", max_examples=1000, deadline=None)
    if os.environ.get("CI"):
        settings.load_profile("ci")

REPO = Path(__file__).resolve().parents[1]
ETH_UCY = Path(os.environ.get("HSTORCH_ETH_UCY", REPO.parent / "shared" / "data" / "eth_ucy"))


@pytest.fixture(scope="session")
def eth_ucy_root() -> Path:
    if not (ETH_UCY / "eth" / "test").is_dir():
        pytest.skip(f"ETH/UCY data not found at {ETH_UCY} (set HSTORCH_ETH_UCY to its folder)")
    return ETH_UCY


def pytest_configure(config: pytest.Config) -> None:
    """Under pytest-xdist, split the cores between the workers instead of every worker using all of them."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if workers > 1:
        import torch

        torch.set_num_threads(max(1, (os.cpu_count() or 1) // workers))
