import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
SCENES = REPO / "configs" / "scenes"


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False, help="run tests marked slow")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--runslow") or os.environ.get("VAT_SLOW") == "1":
        return
    skip = pytest.mark.skip(reason="slow end-to-end test: run with --runslow or VAT_SLOW=1")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def tiny_workspace(tmp_path_factory):
    """The tiny scene simulated once per test session (read-only for tests: copy to modify)."""
    from vat.simulate import simulate
    ws = tmp_path_factory.mktemp("tiny") / "ws"
    simulate(SCENES / "tiny.yaml", ws, log=lambda *a: None)
    return ws


def shared(*parts) -> Path:
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"shared data {p} not present")
    return p
