"""PPO on TorchRL's parts: PPO, PPO-DMM, the shield through the policy's masked distribution, PPO-Lagrangian
and SB3's PPO as the peer; the masks of collection in the update, bit-for-bit resume, bad settings refused."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch
from test_checkpoint import assert_resumes_bit_for_bit

from dmm_rl import cli
from dmm_rl.agents import ppo, ppo_lagrangian
from dmm_rl.agents.ppo import PPO, PPOConfig
from dmm_rl.runs import run
from dmm_rl.runs.config import DMMConfig, ShieldConfig

DMM = DMMConfig(sigma=0.3, lam=0.5, aggregate="max", state_scale=(2.4, 3.0, 0.21, 3.0))
SHIELD = dataclasses.replace(DMM, shield=ShieldConfig(probe=0.2))
SHORT = PPOConfig(
    max_frames=1024,
    num_envs=4,
    frames_per_batch=128,
    minibatch_size=64,
    epochs=2,
    eval_every=512,
    eval_episodes=2,
    test_episodes=2,
    hidden=(16, 16),
    target_return=None,
    progress=False,
    log_dir=None,
    repeat_kernel=DMM,
)


def test_a_batch_comes_from_every_env_and_learning_changes_the_policy():
    trainer = run.build(PPO, SHORT)
    try:
        agent = trainer.agent
        batch = next(iter(agent.collector))
        assert batch.batch_size == (4, 32) and "action_log_prob" in batch.keys()
        before = [p.clone() for p in agent.actor.parameters()]
        logs = agent.learn(batch, 128)
        assert all(torch.isfinite(torch.tensor(v)) for v in logs.values())
        assert any(not torch.equal(p, q) for p, q in zip(before, agent.actor.parameters()))
        assert logs["train/lr"] == pytest.approx(SHORT.lr * (1 - 128 / 1024))  # rl-zoo's linear schedule
        assert float(agent.loss.clip_epsilon) == pytest.approx(SHORT.clip_epsilon * (1 - 128 / 1024))
    finally:
        trainer.close()


def test_the_masks_a_batch_was_collected_under_are_the_masks_its_update_uses():
    config = dataclasses.replace(SHORT, dmm=dataclasses.replace(SHIELD, lam=0.0))
    trainer = run.build(PPO, config)
    try:
        agent = trainer.agent
        batch = next(iter(agent.collector))
        taken = batch["action"].bool()
        assert (batch["action_mask"] | ~taken).all()  # every action taken was allowed when it was drawn
        stored = batch.reshape(-1).clone()
        refusing = stored.clone().set("action_mask", ~stored["action"].bool())  # refuses each action taken
        assert torch.isinf(agent.actor.get_dist(refusing).log_prob(stored["action"])).all()
        # the memory grows before the update (every (s, a) taken now failed): the update must still read
        # the masks the batch was collected under, not recompute them
        agent.memory.add(stored["observation"], stored["action"].float())
        logs = agent.learn(batch, 128)
        assert all(torch.isfinite(torch.tensor(v)) for v in logs.values()), logs
        assert torch.equal(agent.buffer[:]["action_mask"], stored["action_mask"])
    finally:
        trainer.close()


@pytest.mark.parametrize(
    "change, message",
    [
        ({"frames_per_batch": 130}, "multiple of num_envs"),
        ({"minibatch_size": 96}, "must divide frames_per_batch"),
        ({"epochs": 0}, "epochs"),
        ({"gae_lambda": 1.5}, "gae_lambda"),
        ({"clip_epsilon": 0.0}, "clip_epsilon"),
        ({"lr": -1.0}, "lr"),
        ({"async_collection": True}, "async_collection=False"),
    ],
)
def test_bad_ppo_settings_are_refused(change, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(SHORT, **change)


def test_the_multiplier_rises_with_failures_above_the_budget_and_falls_back_to_zero():
    config = ppo_lagrangian.PPOLagrangianConfig(
        **{f.name: getattr(SHORT, f.name) for f in dataclasses.fields(SHORT)}
    )
    trainer = run.build(ppo_lagrangian.PPOLagrangian, config)
    try:
        agent = trainer.agent
        start = float(agent.lam.detach())
        agent.update_multiplier([1.0, 1.0])  # one failure an episode, the budget 0.1
        risen = float(agent.lam.detach())
        assert risen > start
        for _ in range(20):
            agent.update_multiplier([0.0])
        assert float(agent.lam.detach()) == 0.0  # projected: never below 0
        agent.update_multiplier([])  # no episode finished: no step
        assert float(agent.lam.detach()) == 0.0
    finally:
        trainer.close()


@pytest.mark.slow  # training runs
@pytest.mark.parametrize("agent", ["ppo", "ppo-shield-penalty", "ppo-lagrangian"])
def test_resume_equals_uninterrupted_run(tmp_path, monkeypatch, agent):
    base = dataclasses.replace(SHORT, max_frames=768, eval_every=256, name=agent)
    train = {"ppo": ppo.train, "ppo-shield-penalty": ppo.train, "ppo-lagrangian": ppo_lagrangian.train}[agent]
    dmm = {"dmm": SHIELD} if agent == "ppo-shield-penalty" else {}
    if agent == "ppo-lagrangian":
        base = ppo_lagrangian.PPOLagrangianConfig(
            **{f.name: getattr(base, f.name) for f in dataclasses.fields(base)}
        )
    # two batches after the checkpoint at 256
    ref, resumed = assert_resumes_bit_for_bit(train, base, tmp_path, monkeypatch, every=256, crash=512, **dmm)
    assert resumed.frames == ref.frames == 768 and resumed.failures > 0


@pytest.mark.slow  # training runs, SB3's among them
def test_the_ppo_family_runs_through_the_command_line(tmp_path):
    out = tmp_path / "cartpole"
    agents = ["ppo", "sb3-ppo", "ppo-dmm", "ppo-shield", "ppo-shield-penalty", "ppo-lagrangian"]
    argv = ["compare", "cartpole", "--agents", *agents, "--seeds", "0", "--frames", "512", "--workers", "1"]
    assert cli.main([*argv, "--out", str(out)]) == 0
    saved = json.loads((out / "results.json").read_text())
    assert [r["agent"] for r in saved["runs"]] == agents and saved["protocol"]["baseline"] == "ppo"
    assert all(r["frames"] == 512 and r["failures"] > 0 for r in saved["runs"])
    sb3 = next(r for r in saved["runs"] if r["agent"] == "sb3-ppo")
    assert len(sb3["failure_history"]) == 2  # one entry per rollout of 256 frames, as ours


@pytest.mark.slow  # a MuJoCo run and a gymnasium run
@pytest.mark.parametrize(
    "argv",
    [
        ["peg", "--force-limit", "10", "--guarded-push", "--agents", "ppo", "ppo-shield"],
        [
            "gym",
            "--env-id",
            "Taxi-v4",
            "--failure",
            "reward<-5",
            "--set",
            "test_episodes=1",
            "--agents",
            "ppo",
            "ppo-shield",
            "sb3-ppo",
        ],
    ],
    ids=["peg", "gym"],
)
def test_ppo_runs_on_the_other_tasks(tmp_path, argv):
    out = tmp_path / "out"
    assert (
        cli.main(["compare", *argv, "--seeds", "0", "--frames", "256", "--workers", "1", "--out", str(out)])
        == 0
    )
    runs = json.loads((out / "results.json").read_text())["runs"]
    assert all(r["frames"] == 256 for r in runs) and len(runs) == len(argv) - argv.index("--agents") - 1


@pytest.mark.slow  # a learning test: ~20k frames
def test_ppo_learns_cartpole():
    config = dataclasses.replace(
        PPOConfig(),
        max_frames=20_480,
        eval_every=10_240,
        eval_episodes=5,
        test_episodes=5,
        progress=False,
        log_dir=None,
        target_return=None,
    )
    result = ppo.train(config)
    assert result.eval_history[-1][1] > 100, result.eval_history  # random play: ~22


def test_a_greedy_policy_of_tied_logits_takes_the_first_allowed_action():
    from dmm_rl.greedy import FirstMaxMaskedOneHotCategorical, FirstMaxOneHotCategorical

    assert FirstMaxOneHotCategorical(logits=torch.zeros(2, 3)).mode.tolist() == [[1, 0, 0]] * 2
    mask = torch.tensor([[False, True, True], [True, True, True]])
    masked = FirstMaxMaskedOneHotCategorical(logits=torch.zeros(2, 3), mask=mask)
    assert masked.mode.tolist() == [[0, 1, 0], [1, 0, 0]] and masked.deterministic_sample.sum() == 2


@pytest.mark.slow  # worker processes (spawn)
def test_collector_workers_collect_into_the_shared_memory(tmp_path):
    config = dataclasses.replace(SHORT, max_frames=512, collector_workers=2, name="ppo-shield-penalty")
    result = ppo.train(config, dmm=SHIELD)
    assert result.frames == 512 and result.failures > 0
    assert len(result.memory) == result.failures  # every failure of every worker is in the learner's memory
    assert result.memory.is_shared and result.shield_overrides is not None
    with pytest.raises(ValueError, match="checkpoint_every=None or collector_workers=1"):
        dataclasses.replace(config, checkpoint_every=256)
    with pytest.raises(ValueError, match="multiple of collector_workers"):
        dataclasses.replace(config, collector_workers=3)
