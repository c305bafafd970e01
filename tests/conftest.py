"""Shared test setup: the `slow` marker is opt-in (`pytest --runslow`)."""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SPECS = ROOT / "tasks"
sys.path.insert(0, str(Path(__file__).resolve().parent))  # `from strategies import ...`
sys.path.insert(0, str(ROOT))  # the package of this checkout, whichever one the environment installed


def require_system(tool: str, package: str) -> None:
    """Skip a test whose system tool is missing, but fail it under ``CI=true``: CI installs the tool
    (`make system-deps`), and a skip there would hide a failed install behind a green run."""
    if shutil.which(tool) is not None:
        return
    message = f"{tool} is not installed (`make system-deps` installs {package})"
    if os.environ.get("CI", "").lower() in ("true", "1"):
        pytest.fail(f"{message}; under CI=true a missing system dependency fails the run")
    pytest.skip(message)


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False, help="run tests marked slow")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="slow: run with --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    # The tests run many tiny tensor operations, for which thread hand-offs cost more than they save
    # on a small (2-core) machine; torch's default would use every core.
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
