"""Shared fixtures: SUMO envs that are always closed (libsumo holds one simulation per process,
so a test that left one running would make the next one fail)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import pytest
import torch
from microtraffic_sumo import SumoEnv, make_sumo_roundabout


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)  # the machine's cores are shared


@pytest.fixture
def roundabout() -> Iterator[Callable[..., SumoEnv]]:
    """``roundabout(**kwargs)`` builds the SUMO twin; every env built is closed afterwards."""
    built: list[Any] = []

    def make(**kwargs: Any) -> SumoEnv:
        kwargs.setdefault("dt", 0.4)
        env = make_sumo_roundabout(**kwargs)
        built.append(env)
        return env

    yield make
    for env in built:
        env.close(raise_if_closed=False)


def close_all(*envs: Any) -> None:
    for env in envs:
        env.close(raise_if_closed=False)
