"""Shared pytest setup: the ``ros`` marker skips its tests when rclpy is not importable."""

import importlib.util
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
MODELS = REPO.parent / "shared" / "data" / "models"

HAVE_RCLPY = importlib.util.find_spec("rclpy") is not None


def pytest_configure(config):
    config.addinivalue_line("markers", "ros: needs rclpy (skipped when it is missing)")
    config.addinivalue_line("markers", "slow: takes more than a few seconds")


def pytest_collection_modifyitems(config, items):
    if HAVE_RCLPY:
        return
    skip = pytest.mark.skip(reason="rclpy is not installed")
    for item in items:
        if "ros" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def models_dir():
    """Return the shared test models' folder (Y-up, unitless); tests that need them skip when absent."""
    if not MODELS.is_dir():
        pytest.skip(f"test models not found at {MODELS}")
    return MODELS


def _console_script(name):
    exe = Path(sys.executable).parent / name
    if not exe.exists():
        pytest.skip(f"{name} is not installed next to {sys.executable} (pip install -e .)")
    return str(exe)


@pytest.fixture(scope="session")
def tet_adaptive_exe():
    """Return the installed ``tet-adaptive`` console script next to this interpreter."""
    return _console_script("tet-adaptive")


@pytest.fixture(scope="session")
def sim_node_exe():
    """Return the installed ``sim_node`` console script (the ROS 2 node) next to this interpreter."""
    return _console_script("sim_node")
