"""The docs' generated results pages: current with benchmarks/results/, and loud about a misplaced block."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _gen_results() -> ModuleType:
    """Import docs/gen_results.py (a script beside the docs, not part of the package)."""
    spec = importlib.util.spec_from_file_location("gen_results", ROOT / "docs" / "gen_results.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["gen_results"] = module
    spec.loader.exec_module(module)
    return module


def test_readme_is_short() -> None:
    """The README is for users: at most 250 lines (the details live in docs/)."""
    assert len((ROOT / "README.md").read_text().splitlines()) <= 250


def test_committed_results_pages_are_current() -> None:
    """Every committed docs/results/*.md is what the result files and the prose give today."""
    gen = _gen_results()
    assert gen.write_pages(check=True) == [], "run `python docs/gen_results.py` and commit docs/results/"


def test_pages_hold_the_numbers_of_the_result_files() -> None:
    """A figure on a page is the result file's: the grid's cell count and the speed benchmark's SB3 throughput."""
    gen = _gen_results()
    speed = gen._load("speed.json")
    assert f"| {speed['throughput']['sb3_dqn_train']:.0f} | 1.00 |" in gen.render("speed")
    runs = gen._rows("grid/runs.csv")
    assert f"{len(runs)} runs in `runs.csv`" in gen.render("grid")


def test_unknown_marker_and_unplaced_block_are_errors(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A marker with no block, or a block no marker places, stops the build instead of dropping a table."""
    gen = _gen_results()
    monkeypatch.setattr(gen, "PAGES", {"page": lambda: {"table": "| a |\n|---|\n| 1 |"}})
    monkeypatch.setattr(gen, "TEXT", tmp_path)
    (tmp_path / "page.md").write_text("# Page\n\n<!-- gen: table -->\n")
    assert "| 1 |" in gen.render("page")
    (tmp_path / "page.md").write_text("# Page\n\n<!-- gen: table -->\n<!-- gen: figure -->\n")
    with pytest.raises(KeyError, match="no block 'figure'"):
        gen.render("page")
    (tmp_path / "page.md").write_text("# Page\n")
    with pytest.raises(KeyError, match="does not place the blocks"):
        gen.render("page")


def test_block_in_a_list_item_keeps_its_indent(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A marker indented under a list item yields the block indented the same way, so the item continues."""
    gen = _gen_results()
    monkeypatch.setattr(gen, "PAGES", {"page": lambda: {"fact": "first line\nsecond line"}})
    monkeypatch.setattr(gen, "TEXT", tmp_path)
    (tmp_path / "page.md").write_text("- item\n  <!-- gen: fact -->\n")
    assert gen.render("page").endswith("- item\n  first line\n  second line\n")


def test_later_pages_hold_the_numbers_of_the_result_files() -> None:
    """The scale page's 1e6 and 1e7 wall times and the ranking page's count of default models come from their
    files."""
    gen = _gen_results()
    page = gen.render("scale")
    for path, n in (("scale/scale.json", 1_000_000), ("scale/scale_1e7.json", 10_000_000)):
        row = next(r for r in gen._load(path)["rows"] if r["transitions"] == n)
        assert f"| {row['learn_seconds']:.1f} s |" in page
    default = gen._load("reward_ranking/summary.json")["default"]
    assert f"in {default['ranked']} of {default['models']} models" in gen.render("reward_ranking")


def test_the_contrast_page_counts_the_result_files_rows() -> None:
    """The contrast diagnostics page's per-task counts come from its summary file."""
    gen = _gen_results()
    summary = gen._load("contrast_diagnostics/summary.json")
    tail = summary["settings"]["default_reward_tail"]
    rows = [r for r in summary["rows"] if r["env"] == "Acrobot-v1" and r["reward_tail"] == tail]
    default = [r for r in rows if not {k for k in r["overrides"] if k != "reward_tail"}]
    episodes = max(r["episodes"] for r in default)
    default = [r for r in default if r["episodes"] == episodes]
    line = (
        f"ordered on the model's roll-outs in {sum(r['model_ordered'] for r in default)}, on the simulator "
        f"({episodes} episodes per policy) in {sum(r['sim_ordered'] for r in default)}, at a fixed horizon in "
        f"{sum(r['fh_ordered'] for r in default)};"
    )
    assert line in gen.render("contrast_diagnostics")
