import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def _find_shared() -> Path | None:
    # CI and developers have shared/ beside the repository; git worktrees sit one level deeper
    for base in (ROOT.parent, ROOT.parent.parent):
        p = base / "shared" / "data"
        if p.is_dir():
            return p
    return None


@pytest.fixture(scope="session")
def shared_data() -> Path:
    p = _find_shared()
    if p is None:
        pytest.skip("../shared/data is not available")
    return p


@pytest.fixture(scope="session")
def lh(shared_data) -> Path:
    """The real Lighthouse captures and recordings (../shared/data/lighthouse)."""
    d = shared_data / "lighthouse"
    if not d.is_dir():
        pytest.skip("no lighthouse data")
    return d


def pytest_addoption(parser):
    parser.addoption("--slow", action="store_true",
                     help="long fuzz campaigns: 10^4 inputs per parser (tests/test_fuzz_*.py)")


def pytest_configure(config):
    if config.getoption("--slow"):
        os.environ["SCANMAP_FUZZ_SLOW"] = "1"


def pytest_runtest_teardown(item):
    harness = sys.modules.get("fuzz_harness")
    if harness is not None and os.environ.get("SCANMAP_FUZZ_SLOW") == "1":
        harness.write_report()


def pytest_sessionfinish(session):
    harness = sys.modules.get("fuzz_harness")
    if harness is not None and os.environ.get("SCANMAP_FUZZ_SLOW") == "1":
        harness.write_report()
