"""Shared fixtures: the third-party test plugin, installed for real for the session."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
from pathlib import Path

import pytest

FIXTURES = Path(__file__).parent / "fixtures"


def pip(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "pip", "--disable-pip-version-check", "-q", *args],
                   check=True)


@pytest.fixture(scope="session")
def test_plugin() -> str:
    """Install ``mt-test-plugin`` (its own pyproject.toml) and remove it afterwards."""
    pip("install", "--no-deps", "--no-build-isolation", "--no-index",
        str(FIXTURES / "mt_test_plugin"))
    importlib.invalidate_caches()
    yield "mt-test-plugin"
    pip("uninstall", "-y", "mt-test-plugin")
    importlib.invalidate_caches()


@pytest.fixture
def test_seed() -> int:
    """The seed of the learning tests: ``MICROTRAFFIC_TEST_SEED`` (default 0), so each can be
    run with several seeds before its threshold is trusted."""
    return int(os.environ.get("MICROTRAFFIC_TEST_SEED", "0"))


@pytest.fixture
def one_thread():
    """Single-threaded torch (``pytestmark = pytest.mark.usefixtures("one_thread")``): on shared
    cores, oversubscribed threads made the PettingZoo and returns tests 10x slower."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
