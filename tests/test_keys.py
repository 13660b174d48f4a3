"""Learned keys: the supervised contrastive loss, the key learner's training and publishing, a DQN-DMM run
with learned keys (the memory keyed by the trained encoder, resumed bit for bit) and its refusals."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from tensordict import TensorDict
from test_checkpoint import assert_resumes_bit_for_bit

from dmm_rl import FailureMemory
from dmm_rl.agents import dqn, ppo
from dmm_rl.agents.dqn import DQNConfig
from dmm_rl.agents.keys import KeyLearner, make_metric, neighbourhood_components, supervised_contrastive
from dmm_rl.agents.outcomes import OutcomeLabels
from dmm_rl.runs.config import DMMConfig, KeysConfig, ShieldConfig


def test_supervised_contrastive_rewards_separated_outcomes():
    labels = torch.tensor([1.0, 1.0, 0.0, 0.0])
    apart = torch.tensor([[1.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [-1.0, 0.0]])
    mixed = torch.tensor([[1.0, 0.0], [-1.0, 0.0], [1.0, 0.0], [-1.0, 0.0]])
    assert supervised_contrastive(apart, labels, 0.1) < supervised_contrastive(mixed, labels, 0.1)


def labelled_batch(n: int = 400) -> dict:
    """A stream of one env's steps: state x in R^2, a failure whenever x[0] > 1.5 (its episode ends)."""
    g = torch.Generator().manual_seed(0)
    states = torch.randn(n, 2, generator=g)
    failed = states[:, 0] > 1.5
    return TensorDict(
        {
            "observation": states,
            "action": torch.ones(n, 1),
            "next": {"failure": failed[:, None], "done": failed[:, None]},
        },
        [n],
    )


def test_outcome_labels_of_pairs_keep_the_action():
    data = labelled_batch(50)
    data["action"] = torch.arange(50.0)[:, None]
    labels = OutcomeLabels(radius=2, buffer_size=100, batch_size=4, action_key="action")
    labels.observe(data)
    danger = labels.danger.storage[: len(labels.danger)]
    assert danger.shape[1] == 3
    failed = data["next", "failure"].reshape(-1).nonzero().reshape(-1)
    want = {float(i) for f in failed.tolist() for i in (f - 1, f) if i >= 0}
    assert set(danger[:, 2].tolist()) <= want and len(danger) > 0


def test_nca_prefers_a_metric_whose_neighbours_share_the_outcome():
    labels = torch.tensor([1.0, 1.0, 0.0, 0.0])
    apart = torch.tensor([[0.0], [0.1], [5.0], [5.1]])
    mixed = torch.tensor([[0.0], [5.0], [0.1], [5.1]])
    assert neighbourhood_components(apart, labels, 0.3) < neighbourhood_components(mixed, labels, 0.3)


def test_nca_starts_at_the_fixed_scale_kernel():
    scale = (2.0, 0.5, 1.0, 4.0)
    metric = make_metric(KeysConfig(design="nca", init_scale=scale), 4, seed=0)
    keyed = FailureMemory(4, 2, sigma=0.3, aggregate="max", metric=metric)
    fixed = FailureMemory(4, 2, sigma=0.3, aggregate="max", state_scale=scale)
    g = torch.Generator().manual_seed(0)
    states, actions = torch.randn(20, 4, generator=g), torch.eye(2)[torch.randint(2, (20,), generator=g)]
    for memory in (keyed, fixed):
        memory.add(states, actions)
    q = torch.randn(6, 4, generator=g), torch.eye(2)[torch.randint(2, (6,), generator=g)]
    assert torch.allclose(keyed.penalty(*q), fixed.penalty(*q), atol=1e-6)
    with pytest.raises(ValueError, match="'nca'"):
        KeysConfig(init_scale=scale)


@pytest.mark.parametrize("pairs", [False, True], ids=["states", "pairs"])
@pytest.mark.parametrize("design", ["classifier", "contrastive", "nca"])
def test_key_learner_trains_and_publishes(design, pairs):
    config = KeysConfig(
        pairs=pairs,
        design=design,
        radius=1,
        key_dim=2,
        hidden=(16,),
        batch_size=32,
        steps_per_frame=1.0,
        publish_every=200,
        lr=1e-2,
    )
    memory = FailureMemory(2, 1, sigma=0.3, aggregate="max", metric=make_metric(config, 2, seed=0))
    memory.add(torch.tensor([[2.0, 0.0]]), torch.tensor([[1.0]]))
    learner = KeyLearner(config, memory)
    initial = memory.metric.weights.clone()
    data = labelled_batch()
    for _ in range(3):
        learner.observe(data)
    logs = {}
    for _ in range(3):
        logs = learner.learn(200)
    assert logs["keys/rekeyed"] == 1 and not torch.equal(memory.metric.weights, initial)
    assert torch.allclose(memory.keys[:1], learner.keys(memory.states[:1]).detach(), atol=1e-6)
    # the learned space puts dangerous states near the failure, safe ones far
    near = memory.penalty(torch.tensor([[2.5, -1.0]]), torch.tensor([[1.0]]))
    far = memory.penalty(torch.tensor([[-2.0, 1.0]]), torch.tensor([[1.0]]))
    assert float(near) > float(far)


def test_key_learner_needs_a_metric():
    with pytest.raises(ValueError, match="no metric"):
        KeyLearner(KeysConfig(), FailureMemory(2, 1))


def test_keys_config_refusals():
    with pytest.raises(ValueError, match="design"):
        KeysConfig(design="nearest")
    with pytest.raises(ValueError, match="state_scale=None"):
        DMMConfig(keys=KeysConfig(), state_scale=(1.0,))
    with pytest.raises(ValueError, match="rule 'kernel'"):
        DMMConfig(keys=KeysConfig(), aggregate="sum", shield=ShieldConfig(rule="rate"))
    keyed = DMMConfig(keys=KeysConfig())
    with pytest.raises(ValueError, match="async_collection=False"):
        DQNConfig(dmm=keyed, async_collection=True)
    with pytest.raises(ValueError, match="DQN agents only"):
        ppo.PPOConfig(dmm=keyed)


SHORT = DQNConfig(
    max_frames=768,
    learning_starts=128,
    frames_per_batch=128,
    updates_per_batch=4,
    target_update_every=8,
    eval_every=256,
    eval_episodes=1,
    test_episodes=1,
    hidden=(16, 16),
    target_return=None,
    progress=False,
    log_dir=None,
    dmm=DMMConfig(
        sigma=0.3,
        lam=0.5,
        aggregate="max",
        shield=ShieldConfig(),
        keys=KeysConfig(
            radius=3, key_dim=4, hidden=(8,), batch_size=8, steps_per_frame=0.05, publish_every=256
        ),
    ),
)


@pytest.mark.slow  # a training run
def test_a_dqn_run_learns_its_keys():
    result = dqn.train(SHORT)
    memory = result.memory
    assert memory.metric is not None and len(memory) > 0
    initial = make_metric(SHORT.dmm.keys, 4, seed=SHORT.seed)
    assert not torch.equal(memory.metric.weights, initial.weights)  # published at least once
    assert torch.allclose(memory.keys[: len(memory)], memory.metric(memory.states[: len(memory)]), atol=1e-6)


@pytest.mark.slow  # training runs
def test_resume_equals_uninterrupted_run(tmp_path, monkeypatch):
    base = dataclasses.replace(SHORT, name="dmm-keys")
    assert_resumes_bit_for_bit(dqn.train, base, tmp_path, monkeypatch, every=256, crash=512)
