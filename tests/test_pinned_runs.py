"""Behaviour is pinned: a CartPole run of ``dqn`` and of the bounded ``dmm`` (seed 0, 6,000 frames, no stop)
gives, bit for bit, the evaluation returns, training episodes, test returns and losses recorded at commit
63c8c11, before the architecture was redesigned (``tests/fixtures/pinned_cartpole_63c8c11.json``)."""

import json
from pathlib import Path

import pytest

from dmm_rl.dqn import DMMConfig, DQNConfig, train

PINNED = json.loads((Path(__file__).parent / "fixtures" / "pinned_cartpole_63c8c11.json").read_text())
AGENTS = {
    "dqn": None,
    "dmm": DMMConfig(sigma=0.3, lam=0.5, aggregate="max", state_scale=(2.4, 3.0, 0.21, 3.0)),
}


@pytest.mark.parametrize("agent", sorted(AGENTS))
def test_run_is_bit_for_bit_the_recorded_one(agent):
    config = DQNConfig(
        env_id="CartPole-v1",
        seed=0,
        max_frames=6000,
        target_return=None,
        log_dir=None,
        progress=False,
        name=agent,
        dmm=AGENTS[agent],
    )
    result = train(config)
    want = PINNED[agent]
    assert result.frames == want["frames"]
    assert [list(p) for p in result.eval_history] == want["eval_history"]
    assert [list(p) for p in result.train_episodes] == want["train_episodes"]
    assert result.test_returns == want["test_returns"]
    assert result.losses == want["losses"]
    assert result.failures == want["failures"]
    assert (None if result.memory is None else len(result.memory)) == want["memory"]
