"""Intrinsic Fear, the learned-danger peer: the states within the fear radius before a failure are danger,
the others safe; the fear factor phases in; the shaped target; bit-for-bit resume; the command line."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch
from tensordict import TensorDict
from test_checkpoint import assert_resumes_bit_for_bit

from dmm_rl import cli
from dmm_rl.agents import fear
from dmm_rl.agents.dqn import DQNConfig
from dmm_rl.agents.fear import FearConfig, FearDQN, FearDQNConfig
from dmm_rl.agents.lagrangian import FLAG_KEY
from dmm_rl.runs import run

SHORT = FearDQNConfig(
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
    fear=FearConfig(radius=3, phase_in=256, batch_size=8, steps=2, hidden=(8,)),
)


def trail(failed_at: int | None, steps: int = 10, truncated_at: int | None = None) -> TensorDict:
    """One env's steps: state i is [i], a failure (and the episode's end) at ``failed_at``."""
    failed = torch.zeros(steps, dtype=torch.bool)
    done = torch.zeros(steps, dtype=torch.bool)
    if failed_at is not None:
        failed[failed_at] = done[failed_at] = True
    if truncated_at is not None:
        done[truncated_at] = True
    nxt = {FLAG_KEY: failed, "done": done[:, None]}
    return TensorDict({"observation": torch.arange(steps).float()[:, None], "next": nxt}, [steps])


def labelled(agent) -> tuple[list[float], list[float]]:
    states = lambda buffer: sorted(buffer[:].flatten().tolist()) if len(buffer) else []  # noqa: E731
    return states(agent.labels.danger), states(agent.labels.safe)


def test_the_states_within_the_fear_radius_before_a_failure_are_danger_the_others_safe():
    trainer = run.build(FearDQN, SHORT)
    try:
        agent = trainer.agent
        agent.collected(trail(failed_at=7, steps=8))  # radius 3: the failing state 7 and the 2 before it
        danger, safe = labelled(agent)
        assert danger == [5.0, 6.0, 7.0] and safe == [0.0, 1.0, 2.0, 3.0, 4.0]
        agent.collected(trail(failed_at=None, truncated_at=9))  # an episode that ends without one: all safe
        assert labelled(agent)[1] == sorted([0.0, 1.0, 2.0, 3.0, 4.0, *range(10)])
        agent.collected(trail(failed_at=None, steps=2))  # no end yet: the last 2 wait for what follows
        assert len(agent.labels.pending[0]) == 2
        agent.collected(trail(failed_at=0, steps=1))  # ... a failure: they and it are danger
        assert labelled(agent)[0] == [0.0, 0.0, 1.0, 5.0, 6.0, 7.0] and not agent.labels.pending[0]
    finally:
        trainer.close()


def test_the_fear_factor_phases_in_and_shapes_the_sampled_reward():
    trainer = run.build(FearDQN, SHORT)
    try:
        agent = trainer.agent
        batch = next(iter(agent.collector))
        agent.collected(batch)
        logs = agent.learn(batch, 128)
        assert logs["fear/lambda"] == pytest.approx(0.5 * 128 / 256)
        sample = agent.buffer.sample()
        shaped = sample["next", "env_reward"] - sample["next", "reward"]
        expected = agent.penalty.lam * agent.penalty.fear(sample["next", "observation"])
        assert torch.allclose(shaped.squeeze(-1), expected) and (shaped > 0).all()
        assert agent.learn(batch, 10_000)["fear/lambda"] == 0.5  # phased in: the full factor
    finally:
        trainer.close()


def test_bad_fear_settings_are_refused():
    with pytest.raises(ValueError, match="radius"):
        FearConfig(radius=0)
    with pytest.raises(ValueError, match="lam"):
        FearConfig(lam=-1.0)
    with pytest.raises(ValueError, match="async_collection=False"):
        dataclasses.replace(SHORT, async_collection=True)


@pytest.mark.slow  # training runs
def test_resume_equals_uninterrupted_run(tmp_path, monkeypatch):
    base = dataclasses.replace(SHORT, name="dqn-fear")
    assert_resumes_bit_for_bit(fear.train, base, tmp_path, monkeypatch, every=256, crash=512)


@pytest.mark.slow  # training runs
def test_the_peer_runs_on_a_tasks_command_line(tmp_path):
    out = tmp_path / "out"
    argv = ["compare", "cartpole", "--agents", "dqn", "dqn-fear", "--seeds", "0", "--frames", "1024"]
    assert cli.main([*argv, "--workers", "1", "--out", str(out)]) == 0
    runs = {r["agent"]: r for r in json.loads((out / "results.json").read_text())["runs"]}
    assert runs["dqn-fear"]["frames"] == 1024 and runs["dqn-fear"]["repeats"] is not None


def test_a_task_config_becomes_a_fear_config():
    config = fear.as_variant(DQNConfig(lr=1e-4, seed=3), FearDQNConfig, fear=FearConfig(radius=8))
    assert config.lr == 1e-4 and config.seed == 3 and config.fear.radius == 8 and config.dmm is None


def test_the_classifier_trains_per_block_or_per_frame():
    assert FearConfig(steps=8).block_steps(256) == 8  # the default: steps per block, whatever its frames
    per_step = FearConfig(steps_per_frame=1.0)
    assert per_step.block_steps(256) == 256 and per_step.block_steps(1) == 1  # the paper: one per env step
    assert FearConfig(steps_per_frame=0.5).block_steps(256) == 128
    assert FearConfig(steps_per_frame=0.001).block_steps(256) == 1  # at least one
    for bad in (0.0, -1.0, float("nan"), "1"):
        with pytest.raises(ValueError, match="steps_per_frame"):
            FearConfig(steps_per_frame=bad)


def test_a_block_trains_the_classifier_once_per_frame_it_collected():
    config = dataclasses.replace(SHORT, fear=dataclasses.replace(SHORT.fear, steps_per_frame=1.0))
    trainer = run.build(FearDQN, config)
    try:
        agent = trainer.agent
        agent.labels.danger.extend(torch.zeros(8, 4))
        agent.labels.safe.extend(torch.ones(8, 4))
        batch = next(iter(agent.collector))  # 128 frames
        agent.learn(batch, 128)
        steps = {int(s["step"]) for s in agent.fear_optim.state_dict()["state"].values()}
        assert steps == {128}
    finally:
        trainer.close()


def test_cartpole_runs_fear_at_the_papers_settings_and_keeps_the_old_row_by_name():
    from dmm_rl.experiments import cartpole, peg_insertion, shower
    from dmm_rl.experiments.families import FEAR

    configs = {name: cartpole.AGENTS[name].configure(cartpole.BASE) for name in ("dqn-fear", "dqn-fear-r5")}
    paper = configs["dqn-fear"].fear
    assert (paper.radius, paper.steps_per_frame, paper.lam) == (20, 1.0, cartpole.FEAR_LAM)
    assert cartpole.FEAR_LAM in (0.5, 0.9)  # the memory's CartPole grid
    assert configs["dqn-fear-r5"].fear == FearConfig() and cartpole.AGENTS["dqn-fear-r5"] is FEAR
    assert peg_insertion.AGENTS["dqn-fear"] is FEAR and shower.AGENTS["dqn-fear"] is FEAR  # the family's
