"""dmm_rl.experiments.shower: the optimum it targets (against brute force), its eval env, a tiny run."""

from __future__ import annotations

import importlib
import itertools
import json
import math
import sys
from pathlib import Path
from types import ModuleType

import pytest
import torch
from tensordict.nn import TensorDictModule

from dmm_rl.agents.dqn import evaluate
from dmm_rl.envs.shower import ShowerParams


@pytest.fixture(scope="module")
def recipe() -> ModuleType:
    return importlib.import_module("dmm_rl.experiments.shower")


def brute_force_return(params: ShowerParams, start: float) -> float:
    """The best return over every action sequence, with the rules written out here (no env code)."""
    best = -math.inf
    for actions in itertools.product(range(params.num_actions), repeat=params.episode_len):
        temperature, total = start, 0.0
        for a in actions:
            temperature += params.step_sizes[a]
            total += 1.0 if params.band[0] <= temperature <= params.band[1] else -1.0
            low, high = params.terminate_outside or (-math.inf, math.inf)
            if not low <= temperature <= high:
                break
        best = max(best, total)
    return best


@pytest.mark.parametrize(
    "params",
    [
        ShowerParams(episode_len=6),
        ShowerParams(episode_len=7, band=(36.0, 37.0)),
        ShowerParams(episode_len=6, step_sizes=(-2.0, 0.0, 1.0)),
        ShowerParams(episode_len=6, terminate_outside=(35.0, 41.0)),
        ShowerParams(episode_len=5, step_sizes=(-1.0, 1.0)),
    ],
    ids=["default-rules", "narrow-band", "asymmetric-steps", "terminate-outside", "no-hold"],
)
def test_optimal_return_matches_brute_force(recipe: ModuleType, params: ShowerParams) -> None:
    for start in range(33, 44):
        if params.terminate_outside and not 35 <= start <= 41:
            continue
        assert recipe.optimal_return(params, float(start)) == brute_force_return(params, float(start)), start


def test_default_target(recipe: ModuleType) -> None:
    assert recipe.STARTS == [35.0, 36.0, 37.0, 38.0, 39.0, 40.0, 41.0]
    returns = [recipe.optimal_return(recipe.PARAMS, s) for s in recipe.STARTS]
    assert returns == [58.0, 60.0, 60.0, 60.0, 60.0, 60.0, 58.0]
    assert recipe.TARGET == pytest.approx(416 / 7, abs=1e-5) and recipe.TARGET < 416 / 7


def test_eval_env_scores_every_start_and_the_optimal_policy_hits_the_target(recipe: ModuleType) -> None:
    env = recipe.make_env(recipe.EveryStartShower, 38.0, 3.0)
    starts = env.reset()["observation"].squeeze(-1) * 3.0 + 38.0  # (T - 38) / 3 undone
    assert starts.tolist() == pytest.approx(recipe.STARTS)

    def move_to_band(observation: torch.Tensor) -> torch.Tensor:  # raise below 37, lower above 39, else hold
        temperature = observation * 3.0 + 38.0
        index = torch.where(temperature < 37, 2, torch.where(temperature > 39, 0, 1)).squeeze(-1)
        return torch.nn.functional.one_hot(index, 3)

    policy = TensorDictModule(move_to_band, in_keys=["observation"], out_keys=["action"])
    returns = evaluate(env, policy, episodes=2)
    assert returns == [58.0, 60.0, 60.0, 60.0, 60.0, 60.0, 58.0] * 2
    assert sum(returns) / len(returns) >= recipe.TARGET


@pytest.mark.slow
@pytest.mark.parametrize(
    "flags", [[], ["--no-stop", "--raw-obs", "--agent", "dmm"]], ids=["default", "no-stop-raw-obs"]
)
def test_recipe_runs_end_to_end(
    recipe: ModuleType, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, flags: list[str]
) -> None:
    argv = ["shower.py", "--seeds", "0", "--frames", "300", "--workers", "1", "--out", str(tmp_path), *flags]
    monkeypatch.setattr(sys, "argv", argv)
    recipe.main()
    for name in ("runs.csv", "summary.md", "results.json", "curves.png", "evidence.md", "evidence.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    runs = json.loads((tmp_path / "results.json").read_text())["runs"]
    assert [r["agent"] for r in runs] == (["dmm"] if flags else ["dqn", "dmm"])
    for run in runs:
        assert len(run["test_returns"]) == 7 and run["eval_history"]
        # every failed step (reward -1): those of the finished episodes, and of an unfinished last one
        finished = sum(60 - ret for _, ret in run["train_episodes"]) // 2
        assert 0 < finished <= run["failures"] <= finished + 60
        if "--no-stop" in flags:
            assert run["frames"] == 300
