"""recipes/versus_table.py: new runs against a curated evidence.md's runs, seed for seed."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("versus_table", ROOT / "recipes" / "versus_table.py")
versus_table = importlib.util.module_from_spec(spec)
spec.loader.exec_module(versus_table)


def test_it_reads_the_curated_runs_and_names_the_measures_that_are_worse(tmp_path) -> None:
    runs = versus_table.table_runs(ROOT / "recipes" / "results" / "cartpole" / "evidence.md")
    dqn = [r for r in runs if r["agent"] == "dqn"]
    dmm = [r for r in runs if r["agent"] == "dmm"]
    assert [r["seed"] for r in dqn] == list(range(10)) and dqn[0]["failures"] == 528
    row, worse = versus_table.versus(dqn, dmm, "dqn")  # DQN against DMM: fewer AUC, more failures
    assert worse == ["auc", "failures"] and row["stays solved (table / dqn)"] == "9 / 6"
    assert versus_table.versus(dmm, dqn, "dmm")[1] == []
    (tmp_path / "evidence.md").write_text("# no run table\n")
    with pytest.raises(ValueError, match="no per-run table"):
        versus_table.table_runs(tmp_path / "evidence.md")
