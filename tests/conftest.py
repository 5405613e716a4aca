"""Shared fixtures: tiny synthetic demonstration buffers with known structure."""

from __future__ import annotations

import os

import numpy as np
import pytest
from gymnasium import spaces
from hypothesis import settings

from sb3_batchirl.data import DemonstrationBuffer, Trajectory

# Property tests draw the same examples on every run, so a CI run cannot fail by chance;
# HYPOTHESIS_PROFILE=explore draws fresh ones when hunting for new failures.
settings.register_profile("ci", derandomize=True, print_blob=True)
settings.register_profile("explore", derandomize=False, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

BOX = spaces.Box(low=-10.0, high=10.0, shape=(3,), dtype=np.float32)
ACTS = spaces.Discrete(2)


def make_trajectories(n: int = 4, length: int = 5, seed: int = 0, terminal_every: int = 2) -> list[Trajectory]:
    """``n`` random trajectories; every ``terminal_every``-th one ends terminal, the others truncated."""
    rng = np.random.default_rng(seed)
    return [
        Trajectory(
            obs=rng.uniform(-1, 1, size=(length + 1, 3)).astype(np.float32),
            acts=rng.integers(0, 2, size=length),
            terminal=k % terminal_every == 0,
            rewards=rng.normal(size=length).astype(np.float32),
            traj_id=100 + k,
        )
        for k in range(n)
    ]


@pytest.fixture
def trajectories() -> list[Trajectory]:
    return make_trajectories()


@pytest.fixture
def buffer(trajectories: list[Trajectory]) -> DemonstrationBuffer:
    return DemonstrationBuffer.from_trajectories(trajectories, BOX, ACTS, env_id="Toy-v0", expert_return=1.5)
