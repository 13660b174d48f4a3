"""highway-env's highway-fast-v0 as a task: its crashes are the failures, for our agents and for SB3's."""

from __future__ import annotations

import json

import pytest
from torchrl.envs.utils import check_env_specs

from dmm_rl import cli
from dmm_rl.transforms import failure_mask

highway_env = pytest.importorskip("highway_env", reason='needs the extra: pip install "dmm_rl[highway]"')
pytestmark = pytest.mark.slow  # highway-env steps at tens a second

from dmm_rl.experiments import highway  # noqa: E402


def test_the_env_reads_the_crashes_into_its_data():
    env = highway.torchrl_env(highway.SOURCE)
    check_env_specs(env)
    env.set_seed(0)
    data = env.rollout(60, break_when_any_done=False)  # random actions crash within a few steps
    crashed = failure_mask(highway.BASE.failure, data)
    assert data["observation"].shape[-1] == 25 and crashed.any()
    assert (crashed <= data["next", "terminated"].squeeze(-1)).all()  # a crash ends the episode


def test_a_short_comparison_counts_every_agents_collisions(tmp_path):
    out = tmp_path / "highway"
    argv = ["compare", "highway", "--agents", "dqn", "sb3", "--seeds", "0", "--frames", "250"]
    assert cli.main([*argv, "--workers", "1", "--out", str(out)]) == 0
    saved = json.loads((out / "results.json").read_text())
    assert saved["protocol"]["threshold"] is None
    for run in saved["runs"]:
        ended = [ret for _, ret in run["train_episodes"]]
        assert 0 < run["failures"] <= len(ended) + 1 and len(run["test_returns"]) == 20
        assert run["test_failures"] is not None
