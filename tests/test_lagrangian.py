"""The Lagrangian DQN peer: r - lambda * c with lambda >= 0 by projected dual ascent, one step per episode."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from tensordict import TensorDict

from dmm_rl.agents import lagrangian
from dmm_rl.agents.dqn import DQNConfig
from dmm_rl.agents.lagrangian import LagrangianConfig, LagrangianDQN, LagrangianDQNConfig
from dmm_rl.runs.run import gym_env

SHORT = DQNConfig(
    max_frames=768,
    learning_starts=256,
    frames_per_batch=128,
    updates_per_batch=4,
    target_update_every=8,
    buffer_size=2048,
    eval_every=512,
    eval_episodes=1,
    test_episodes=1,
    hidden=(16,),
    target_return=None,
    log_dir=None,
    progress=False,
    name="dqn-lagrangian",
)


def batch(failures: list[bool], dones: list[bool]) -> TensorDict:
    n = len(failures)
    nxt = {"failure": torch.tensor(failures)[:, None], "done": torch.tensor(dones)[:, None]}
    return TensorDict({"next": nxt}, [n])


def test_the_multiplier_takes_one_projected_step_per_finished_episode():
    config = LagrangianDQNConfig(**{**vars(SHORT)}, lagrangian=LagrangianConfig(budget=0.5, lr=0.1))
    agent = LagrangianDQN(config, gym_env("CartPole-v1"))
    try:
        assert agent.lam == 0.0
        # an episode of 2 failures ends; the next one is under way with 1 failure
        agent.collected(batch([True, False, True, False, True], [False, False, True, False, False]))
        assert agent.lam == pytest.approx(0.1 * (2 - 0.5)) and agent.episode_cost == 1
        # it ends with no more failure (cost 1), another ends with none (cost 0): two steps
        agent.collected(batch([False, False], [True, True]))
        assert agent.lam == pytest.approx(0.15 + 0.1 * 0.5 - 0.1 * 0.5)
        lam = agent.lam
        transitions = TensorDict(
            {
                "observation": torch.zeros(2, 4),
                "action": torch.eye(2).long(),
                "next": {
                    "observation": torch.zeros(2, 4),
                    "reward": torch.ones(2, 1),
                    "failure": torch.tensor([[True], [False]]),
                    "done": torch.tensor([[True], [False]]),
                    "terminated": torch.tensor([[True], [False]]),
                },
            },
            [2],
        )
        agent.buffer.extend(transitions)  # the replay buffer shapes with the multiplier as it is now
        assert agent.buffer[:]["next", "reward"].flatten().tolist() == pytest.approx([1 - lam, 1.0])
        for _ in range(10):  # episodes within the budget bring it down, never below 0
            agent.collected(batch([False], [True]))
        assert agent.lam == 0.0
        assert agent.buffer[:]["next", "reward"].flatten().tolist() == [1.0, 1.0]
    finally:
        agent.collector.shutdown()


def test_bad_settings_are_refused():
    for bad in ({"budget": -1}, {"lr": 0}, {"lam_init": 20.0}, {"lam_max": float("inf")}):
        with pytest.raises(ValueError, match=list(bad)[0]):
            LagrangianConfig(**bad)


@pytest.mark.slow  # a training run
def test_a_run_trains_on_the_shaped_reward_and_logs_the_multiplier():
    config = dataclasses.replace(SHORT, seed=1)
    result = lagrangian.train(config, lagrangian=LagrangianConfig(budget=0.0, lr=0.05))
    assert result.failures > 0 and len(result.train_episode_failures) == len(result.train_episodes)
    assert result.agent == "dqn-lagrangian" and result.losses
