"""The DMM in other TorchRL pipelines: continuous actions (SAC, TD3), prioritized replay, loggers, CUDA."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import GymEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.modules import MLP, TanhModule, ValueOperator
from torchrl.objectives import TD3Loss

from dmm_rl import DMMReward, FailureMemory, FailureRecorder
from dmm_rl.agents.dqn import DQNConfig
from dmm_rl.agents.dqn import train as train_dqn
from dmm_rl.agents.sac import SACConfig, make_actor
from dmm_rl.agents.sac import train as train_sac
from dmm_rl.runs.config import DMMConfig
from dmm_rl.runs.run import gym_env

TINY_SAC = SACConfig(
    max_frames=300,
    learning_starts=100,
    frames_per_batch=50,
    updates_per_batch=4,
    batch_size=32,
    hidden=(32, 32),
    eval_every=150,
    eval_episodes=1,
    test_episodes=1,
    target_return=None,
    log_dir=None,
    progress=False,
)
PENDULUM_DMM = DMMConfig(sigma=0.3, lam=0.5, state_scale=(1.0, 0.2, 1.0, 2.0))


def pendulum_data(memory: FailureMemory, steps: int = 400):
    """A random rollout of InvertedPendulum-v5 (continuous action in [-3, 3]) with its falls recorded."""
    env = TransformedEnv(gym_env("InvertedPendulum-v5"), FailureRecorder(memory))
    env.set_seed(0)
    return env, env.rollout(steps, break_when_any_done=False)


@pytest.mark.slow
@pytest.mark.parametrize("dmm", [None, PENDULUM_DMM], ids=["sac", "sac-dmm"])
def test_sac_runs_on_the_same_run_layer(dmm):
    result = train_sac(dataclasses.replace(TINY_SAC, dmm=dmm))
    assert result.agent == ("sac" if dmm is None else "dmm") and result.frames == 300
    assert result.losses and result.eval_history and result.test_returns and result.failures > 0
    if dmm is not None:
        assert len(result.memory) == result.failures  # one predicate: what the run counts, the memory holds


def test_continuous_penalty_in_a_replay_buffer_with_sac_and_td3():
    memory = FailureMemory(4, 1, sigma=0.3, aggregate="max", state_scale=(1.0, 0.2, 1.0, 2.0))
    env, data = pendulum_data(memory)
    assert len(memory) == int(data["next", "failure"].sum()) > 0
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), batch_size=128)
    buffer.append_transform(DMMReward(memory, lam=0.5))
    buffer.extend(data)
    batch = buffer.sample()
    penalty = memory.penalty(batch["observation"], batch["action"])
    assert torch.allclose(batch["next", "reward"][:, 0], batch["next", "env_reward"][:, 0] - 0.5 * penalty)
    # TD3's deterministic actor and twin critics train on the shaped batch
    spec = env.action_spec
    actor = TensorDictSequential(
        TensorDictModule(MLP(out_features=1, num_cells=[32]), in_keys=["observation"], out_keys=["param"]),
        TanhModule(in_keys=["param"], out_keys=["action"], spec=spec),
    )
    qvalue = ValueOperator(MLP(out_features=1, num_cells=[32]), in_keys=["observation", "action"])
    actor(batch.clone()), qvalue(batch.clone())
    loss = TD3Loss(actor, qvalue, action_spec=spec)
    losses = loss(batch)
    assert all(torch.isfinite(losses[k]) for k in ("loss_actor", "loss_qvalue"))
    assert make_actor(env, (8,)) is not None  # the SAC actor builds on the same spec


def test_recorder_in_a_continuous_env_keeps_its_specs():
    check_env_specs(TransformedEnv(gym_env("InvertedPendulum-v5"), FailureRecorder(FailureMemory(4, 1))))


def test_dmm_reward_in_a_prioritized_replay_buffer():
    from torchrl.data import TensorDictPrioritizedReplayBuffer

    try:
        buffer = TensorDictPrioritizedReplayBuffer(
            alpha=0.7, beta=0.5, storage=LazyTensorStorage(1000), batch_size=64
        )
    except RuntimeError as err:  # torchrl's compiled segment trees do not load against this torch
        pytest.skip(f"torchrl's C++ extension is not available here ({err}); see the README's pipeline table")
    memory = FailureMemory(4, 2, sigma=0.5, aggregate="max")
    env = TransformedEnv(GymEnv("CartPole-v1"), FailureRecorder(memory))
    buffer.append_transform(DMMReward(memory, lam=0.5))
    buffer.extend(env.rollout(500, break_when_any_done=False))
    batch = buffer.sample()
    penalty = memory.penalty(batch["observation"], batch["action"])
    assert torch.allclose(batch["next", "reward"][:, 0], batch["next", "env_reward"][:, 0] - 0.5 * penalty)
    assert "priority_weight" in batch.keys() and "index" in batch.keys()
    buffer.update_priority(batch["index"], torch.rand(len(batch)) + 0.1)
    assert buffer.sample()["priority_weight"].isfinite().all()


@pytest.mark.slow
@pytest.mark.parametrize(
    "logger, produced", [("tensorboard", "events.out.tfevents"), ("wandb", "offline-run")]
)
def test_other_loggers(logger, produced, tmp_path, monkeypatch):
    pytest.importorskip(logger)
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    config = DQNConfig(
        max_frames=512,
        learning_starts=256,
        updates_per_batch=4,
        eval_every=256,
        eval_episodes=1,
        test_episodes=1,
        progress=False,
        log_dir=str(tmp_path),
        logger=logger,
    )
    train_dqn(config)
    assert any(produced in str(p) for p in Path(tmp_path).rglob("*"))
    with pytest.raises(ValueError, match="logger must be one of"):
        DQNConfig(logger="neptune")


cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


@cuda
def test_memory_and_reward_on_cuda():
    cpu = FailureMemory(4, 2, sigma=0.5, aggregate="max")
    cpu.add(torch.randn(50, 4), torch.eye(2)[torch.randint(2, (50,))])
    gpu = FailureMemory(4, 2, sigma=0.5, aggregate="max").to("cuda")
    gpu.load_state_dict(cpu.state_dict())
    states, actions = torch.randn(64, 4), torch.eye(2)[torch.randint(2, (64,))]
    got = gpu.penalty(states.cuda(), actions.cuda())
    assert got.device.type == "cuda" and torch.allclose(got.cpu(), cpu.penalty(states, actions), atol=1e-6)
    reward = DMMReward(gpu, lam=0.5).to("cuda")
    shaped = reward.shaped(states.cuda(), actions.cuda(), torch.ones(64, 1, device="cuda"))
    assert shaped.device.type == "cuda"
    gpu.add(states[:3].cuda(), actions[:3].cuda())
    assert len(gpu) == 53
