import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
ETH_UCY = Path(os.environ.get("HSTORCH_ETH_UCY", REPO.parent / "shared" / "data" / "eth_ucy"))


@pytest.fixture(scope="session")
def eth_ucy_root() -> Path:
    if not (ETH_UCY / "eth" / "test").is_dir():
        pytest.skip(f"ETH/UCY data not found at {ETH_UCY} (set HSTORCH_ETH_UCY to its folder)")
    return ETH_UCY
