"""dmm_rl.experiments.peg_insertion: its evaluation env, its episode counts and a tiny end-to-end run."""

from __future__ import annotations

import csv
import dataclasses
import importlib
import json
import sys
from pathlib import Path
from types import ModuleType

import pytest
import torch
from tensordict.nn import TensorDictModule

from dmm_rl.agents.dqn import TrainResult, evaluate

pytestmark = pytest.mark.slow  # MuJoCo training runs


@pytest.fixture(scope="module")
def recipe() -> ModuleType:
    return importlib.import_module("dmm_rl.experiments.peg_insertion")


def test_eval_env_starts_every_start_and_a_scripted_policy_solves_it(recipe: ModuleType) -> None:
    env = recipe.make_env(recipe.FixedStartPeg)
    scale = torch.tensor(recipe.SCALE)
    starts = []
    for _ in recipe.STARTS:
        obs = env.reset()["observation"] * scale
        starts.append((round(float(obs[1])), float(obs[2])))
        assert float(obs[0]) == pytest.approx(0.0, abs=1e-3)  # at rest in free air: tared force 0
    assert starts == recipe.STARTS and len(set(starts)) == 3 * 21

    def scripted(observation: torch.Tensor) -> torch.Tensor:  # go to the square hole, rotate toward 0
        _, hole, angle = (observation * scale).tolist()
        index = 2 if round(hole) != 0 or abs(angle) <= 2 else (1 if angle > 0 else 0)
        return torch.nn.functional.one_hot(torch.tensor(index), 5)

    policy = TensorDictModule(scripted, in_keys=["observation"], out_keys=["action"])
    returns = evaluate(env, policy, episodes=len(recipe.STARTS))
    assert returns == [1.0] * len(recipe.STARTS)  # 1 on insertion, no step cost: the success rate
    assert sum(returns) / len(returns) >= recipe.TARGET


def test_episode_row_counts_successes_and_blocked_pushes(recipe: ModuleType) -> None:
    # scores 1 - 0.01 * steps on success, -0.01 * 30 otherwise: 3 steps (2 blocked), 30 (30), 1 (0)
    episodes = [(3, 0.97), (33, -0.3), (34, 0.99)]
    result = TrainResult("dqn", 0, 40, None, eval_history=[(20, 0.5), (33, 1.0)], train_episodes=episodes)
    row = recipe.episode_row(result)
    assert row["blocked"] == row["blocked_first175"] == 32
    assert row["success_first175"] == round(2 / 3, 3) and row["score_first175"] == round(1.66 / 3, 3)
    assert row["episodes"] == 3 and row["episodes_to_solve"] == 2
    table = recipe.mean_rows([row, {**row, "seed": 1, "blocked": 30, "episodes_to_solve": None}])
    assert table[0]["blocked"] == "31 +- 1" and table[0]["episodes_to_solve"] == "2 (1 runs)"


def test_recipe_runs_end_to_end(recipe: ModuleType, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    argv = ["peg_insertion.py", "--seeds", "0", "--frames", "200", "--workers", "1", "--out", str(tmp_path)]
    monkeypatch.setattr(sys, "argv", argv)
    monkeypatch.setattr(recipe, "BASE", dataclasses.replace(recipe.BASE, test_episodes=5))  # 5 of the starts
    recipe.main()
    for name in ("runs.csv", "summary.md", "results.json", "curves.png", "episodes.png", "evidence.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    assert "success_first175" in (tmp_path / "summary.md").read_text()
    runs = json.loads((tmp_path / "results.json").read_text())["runs"]
    assert [r["agent"] for r in runs] == ["dqn", "dmm"]
    for run in runs:
        assert run["frames"] == 208 and len(run["test_returns"]) == 5
        assert set(run["test_returns"]) <= {0.0, 1.0}
        # the run counts every blocked push, also those of the unfinished last episode (< 30 steps),
        # which the episode table (read from finished episodes' scores) cannot see
        assert 0 <= run["failures"] - recipe.episode_row(TrainResult(**run))["blocked"] < 30
        assert run["failures"] > 0 and run["failure_history"][-1] == [208, run["failures"]]
    # DQN-DMM's memory holds exactly the failures its run counted: one predicate
    log = tmp_path / "logs" / "dmm_seed0" / "scalars" / "dmm" / "failures_in_memory.csv"
    assert float(list(csv.reader(log.open()))[-1][1]) == runs[1]["failures"]
