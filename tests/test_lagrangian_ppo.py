"""PPO-Lagrangian at OmniSafe's PPOLag settings: the multiplier's cadence and window, the standardised
mixing of the advantages, the old per-batch peer still reachable by its settings."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from tensordict import TensorDict

from dmm_rl.agents import ppo_lagrangian
from dmm_rl.agents.ppo_lagrangian import PPOLagrangian, PPOLagrangianConfig, omnisafe_mix
from dmm_rl.runs import run

CONFIG = PPOLagrangianConfig(
    max_frames=1024,
    num_envs=4,
    frames_per_batch=128,
    minibatch_size=64,
    epochs=1,
    eval_every=1024,
    eval_episodes=1,
    test_episodes=1,
    hidden=(16, 16),
    target_return=None,
    progress=False,
    log_dir=None,
    multiplier_every=512,
    cost_window=6,
)
OLD = {"multiplier_every": None, "cost_window": None, "standardised_advantages": False}


def batch(failures: list[list[int]], dones: list[list[int]]) -> TensorDict:
    """A collected batch ``[envs, time]`` of failure marks and episode ends."""
    fail, done = torch.tensor(failures, dtype=torch.bool), torch.tensor(dones, dtype=torch.bool)
    return TensorDict({"next": {"failure": fail[..., None], "done": done[..., None]}}, list(fail.shape))


def built(config: PPOLagrangianConfig):
    return run.build(PPOLagrangian, config)


def test_the_defaults_are_omnisafes_ppolag():
    config = PPOLagrangianConfig()
    assert (config.multiplier_every, config.cost_window, config.standardised_advantages) == (2048, 100, True)
    assert (config.lagrangian.lam_init, config.lagrangian.lr) == (0.001, 0.035)


def test_the_multiplier_steps_once_per_epoch_on_the_window_of_recent_episodes():
    trainer = built(CONFIG)
    try:
        agent = trainer.agent
        # 4 envs x 32 steps = 128 frames a batch; multiplier_every 512: a step every 4th batch
        ends = [[0] * 31 + [1]] * 4  # every env finishes one episode a batch
        due = []
        for i in range(8):
            fails = [[int(env == 3 and i % 2 == 0)] + [0] * 31 for env in range(4)]  # even batches' env 3
            due.append(agent.multiplier_costs(batch(fails, ends)))
        assert [d is None for d in due] == [True, True, True, False, True, True, True, False]
        # the window holds the last 6 finished episodes (4 a batch), across batches and steps
        assert due[3] == [0.0, 1.0, 0.0, 0.0, 0.0, 0.0] and due[7] == due[3]
        # an episode's cost is carried over the batches it spans, as before
        agent.multiplier_costs(batch([[1] + [0] * 31] * 4, [[0] * 32] * 4))
        agent.multiplier_costs(batch([[1] + [0] * 31] * 4, ends))
        agent.multiplier_costs(batch([[0] * 32] * 4, [[0] * 32] * 4))
        assert agent.multiplier_costs(batch([[0] * 32] * 4, [[0] * 32] * 4)) == [0.0, 0.0, 2.0, 2.0, 2.0, 2.0]
    finally:
        trainer.close()


def test_the_old_peer_steps_every_batch_on_that_batchs_episodes():
    trainer = built(dataclasses.replace(CONFIG, **OLD))
    try:
        agent = trainer.agent
        ends = [[0] * 31 + [1]] * 4
        assert agent.multiplier_costs(batch([[1] + [0] * 31] * 4, ends)) == [1.0] * 4
        assert agent.multiplier_costs(batch([[0] * 32] * 4, ends)) == [0.0] * 4  # the window emptied
        assert agent.multiplier_costs(batch([[0] * 32] * 4, [[0] * 32] * 4)) == []  # none finished
        assert agent.loss.normalize_advantage  # the raw mix, normalised per minibatch by ClipPPOLoss
    finally:
        trainer.close()


def test_learn_moves_the_multiplier_only_at_its_step():
    trainer = built(CONFIG)
    try:
        agent, lams = trainer.agent, []
        for i, data in enumerate(agent.collector):
            agent.learn(data, (i + 1) * CONFIG.frames_per_batch)
            lams.append(float(agent.lam.detach()))
            if i == 4:
                break
        # CartPole's episodes all end in a fall (cost 1 > the budget 0.1): lambda rises at the 4th batch
        assert lams[:3] == [pytest.approx(0.001)] * 3
        assert lams[3] > lams[2] and lams[4] == lams[3]
    finally:
        trainer.close()


def test_the_mix_standardises_the_reward_advantage_and_centres_the_cost_advantage():
    torch.manual_seed(0)
    reward, cost = 3 * torch.randn(64) + 2, torch.rand(64)
    lam = 0.7
    mixed = omnisafe_mix(reward, cost, lam)
    standard = (reward - reward.mean()) / reward.std(correction=0)
    assert torch.allclose(mixed, (standard - lam * (cost - cost.mean())) / (1 + lam), atol=1e-6)
    # at lambda 0 the mix is the standardised reward advantage: mean 0, std 1 over the batch
    assert torch.allclose(omnisafe_mix(reward, cost, 0.0).std(correction=0), torch.tensor(1.0), atol=1e-5)
    # the scale of the reward advantage does not change the mix
    assert torch.allclose(omnisafe_mix(100 * reward, cost, lam), mixed, atol=1e-5)


def test_the_agents_advantage_is_the_standardised_mix():
    trainer = built(CONFIG)
    try:
        agent = trainer.agent
        assert not agent.loss.normalize_advantage  # OmniSafe's PPO loss takes the mix as it is
        with torch.no_grad():
            agent.lam.fill_(0.5)
        data = next(iter(agent.collector))
        plain = ppo_lagrangian.PPO.advantages(agent, data.clone())
        mixed = agent.advantages(data.clone())
        expected = omnisafe_mix(plain["advantage"], mixed["cost_advantage"], 0.5)
        assert torch.allclose(mixed["advantage"], expected, atol=1e-6)
        assert not torch.allclose(mixed["advantage"], plain["advantage"])
    finally:
        trainer.close()


def test_the_window_and_the_cadence_resume():
    trainer = built(CONFIG)
    try:
        agent = trainer.agent
        agent.multiplier_costs(batch([[1] + [0] * 31] * 4, [[0] * 31 + [1]] * 4))
        state = agent.extra_state()
        agent.recent_costs.clear()
        agent.frames_since_step = 0
        agent.load_extra_state(state)
        assert list(agent.recent_costs) == [1.0] * 4 and agent.frames_since_step == 128
    finally:
        trainer.close()


@pytest.mark.parametrize(
    ("change", "message"),
    [({"multiplier_every": 200}, "multiple of frames_per_batch"), ({"cost_window": 0}, "cost_window")],
)
def test_bad_settings_are_refused(change, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(CONFIG, **change)
