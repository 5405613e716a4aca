"""The speed benchmark's throughput part runs, measures every update, and writes its JSON (tiny budgets)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmarks import speed


@pytest.mark.slow
def test_throughput_measures_every_update() -> None:
    rates = speed.throughput(steps=20)
    assert set(rates) == {
        "sb3_dqn_train",
        "offline_ddqn_none",
        "bare_ddqn_none",
        "offline_ddqn_bcq",
        "bare_ddqn_bcq",
        "dsfn_plain",
        "bare_dsfn_plain",
        "dsfn_robust",
        "bare_dsfn_robust",
    }
    assert all(rate > 0 for rate in rates.values())


def test_interleaved_rates_time_every_update_in_turn() -> None:
    calls: list[tuple[str, int]] = []
    updates = {name: (lambda n, name=name: calls.append((name, n))) for name in ("a", "b")}
    rates = speed.interleaved_rates(updates, steps=7, warmup=2, repeats=3)
    assert set(rates) == {"a", "b"} and all(rate > 0 for rate in rates.values())
    # one warm-up each, then rounds of a, b: a slow spell cannot fall on one update's timings alone
    assert calls == [("a", 2), ("b", 2)] + [("a", 7), ("b", 7)] * 3


@pytest.mark.slow
def test_main_writes_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "speed.json"
    speed.main(["--steps", "10", "--sizes", "--out", str(out)])
    data = json.loads(out.read_text())
    assert data["end_to_end"] == [] and data["environment"]["torch_threads"] == 1
    assert "vs SB3 DQN.train" in capsys.readouterr().out


def test_peak_rss_is_positive() -> None:
    assert speed._peak_rss_mb() > 10  # python plus torch is well above 10 MB
