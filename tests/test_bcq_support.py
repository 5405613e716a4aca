"""The BCQ mask-width benchmark measures what the model's own mask says, and writes its rows."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmarks import bcq_support


@pytest.mark.parametrize("threshold", [0.0, 1.0])
def test_threshold_ends_are_exact(threshold: float) -> None:
    row = bcq_support.mask_width("CartPole-v1", 1, threshold, seed=0)
    # 0 keeps every action; 1 keeps only the most likely one (ties aside, which a fitted network does not make)
    assert row["one_action"] == (0.0 if threshold == 0.0 else 1.0)
    assert row["mean_kept"] == pytest.approx(2.0 if threshold == 0.0 else 1.0)


def test_main_writes_one_row_per_run(tmp_path: Path) -> None:
    out = tmp_path / "bcq.json"
    rows = bcq_support.main(
        [
            "--envs",
            "MountainCar-v0",
            "--n-trajectories",
            "1",
            "--thresholds",
            "0.5",
            "--seeds",
            "0",
            "1",
            "--out",
            str(out),
        ]
    )
    assert len(rows) == 2 and json.loads(out.read_text())["rows"] == rows
    assert all(0.0 <= r["one_action"] <= 1.0 and 1.0 <= r["mean_kept"] <= 3.0 for r in rows)
    assert all(r["states"] > 0 for r in rows)
