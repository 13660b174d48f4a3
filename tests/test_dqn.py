"""The DQN pipeline: both agents run end to end, deterministically, with finite losses."""

import dataclasses
import math

import pytest
import torch

from dmm_rl.agents.dqn import DMMConfig, DQNConfig, train
from dmm_rl.comparison.evidence import Protocol
from dmm_rl.comparison.report import load_results, summary_rows, write_outputs
from dmm_rl.comparison.runner import run_comparison

SHORT = DQNConfig(
    max_frames=2048,
    learning_starts=512,
    updates_per_batch=16,
    eval_every=1024,
    eval_episodes=2,
    test_episodes=2,
    progress=False,
    log_dir=None,
    hidden=(64, 64),
)
DMM = DMMConfig(sigma=0.3, lam=0.5, aggregate="max", state_scale=(2.4, 3.0, 0.21, 3.0))


@pytest.mark.slow
@pytest.mark.parametrize("dmm", [None, DMM, dataclasses.replace(DMM, penalty_at="collect")], ids=str)
def test_short_run_end_to_end(dmm, tmp_path):
    result = train(dataclasses.replace(SHORT, dmm=dmm, log_dir=str(tmp_path)))
    assert result.frames == 2048
    assert result.losses and all(math.isfinite(v) for v in result.losses)
    assert len(result.eval_history) == 2 and len(result.test_returns) == 2
    assert (
        result.failures == len(result.train_episodes) > 0
    )  # CartPole never truncates in 2k random-ish steps
    if dmm is not None:
        assert len(result.memory) == result.failures
    scalars = tmp_path / f"{result.agent}_seed0" / "scalars"
    for name in ("train/episode_return", "train/loss", "eval/return"):
        assert (scalars / f"{name}.csv").read_text().count("\n") >= 2, name


@pytest.mark.slow
def test_same_seed_same_run():
    a = train(dataclasses.replace(SHORT, max_frames=1024, dmm=DMM, seed=3))
    b = train(dataclasses.replace(SHORT, max_frames=1024, dmm=DMM, seed=3))
    c = train(dataclasses.replace(SHORT, max_frames=1024, dmm=DMM, seed=4))
    assert a.train_episodes == b.train_episodes and a.losses == b.losses
    assert a.train_episodes != c.train_episodes


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"max_frames": 0}, "max_frames must be a positive int"),
        ({"eps_end": 0.5, "eps_init": 0.1}, "eps_end <= eps_init"),
        ({"gamma": 1.5}, "0 < gamma <= 1"),
    ],
)
def test_bad_config(kwargs, message):
    with pytest.raises(ValueError, match=message):
        DQNConfig(**kwargs)
    with pytest.raises(ValueError, match="penalty_at"):
        DMMConfig(penalty_at="later")


@pytest.mark.slow
def test_comparison_in_worker_processes_writes_outputs(tmp_path):
    base = dataclasses.replace(SHORT, max_frames=1024, eval_every=512)
    results = run_comparison(base, {"dqn": None, "dmm": DMM}, seeds=[0], workers=2)
    assert [(r.agent, r.seed) for r in results] == [("dqn", 0), ("dmm", 0)]
    protocol = Protocol(threshold=475, budget=1024, task="cartpole")
    rows = summary_rows(results, protocol)
    assert [r["agent"] for r in rows] == ["dqn", "dmm"] and rows[0]["solved"] == 0
    paths = write_outputs(results, tmp_path, "test", protocol)
    assert all(p.stat().st_size > 0 for p in paths.values())
    assert "| dqn |" in paths["summary"].read_text()
    loaded, title, saved = load_results(paths["json"])  # python -m dmm_rl.compare rebuilds the same tables
    assert title == "test" and saved == protocol and summary_rows(loaded, saved) == rows


@pytest.mark.slow
def test_dqn_solves_cartpole():
    """The tuned baseline (SB3 rl-zoo settings) reaches the greedy target within 50k frames."""
    result = train(DQNConfig(seed=0, max_frames=50_000, progress=False, log_dir=None))
    assert result.frames_to_solve is not None, result.eval_history


@pytest.mark.slow
def test_warm_started_memory(tmp_path):
    from dmm_rl import FailureMemory

    prior = FailureMemory(4, 2, sigma=1.0)
    prior.add(torch.zeros(25, 4), torch.eye(2)[[0] * 25])
    prior.save(tmp_path / "prior.pt")
    dmm = dataclasses.replace(DMM, initial_memory=str(tmp_path / "prior.pt"))
    result = train(dataclasses.replace(SHORT, max_frames=1024, dmm=dmm))
    assert len(result.memory) == 25 + result.failures
    assert float(result.memory.sigma) == pytest.approx(DMM.sigma)  # the run's kernel, not the file's
    wrong = FailureMemory(3, 2)
    wrong.save(tmp_path / "wrong.pt")
    with pytest.raises(ValueError, match=r"wrong\.pt.*state_dim=3"):
        train(
            dataclasses.replace(
                SHORT, dmm=dataclasses.replace(DMM, initial_memory=str(tmp_path / "wrong.pt"))
            )
        )


def test_target_network_is_copied_every_target_update_every_steps():
    from dmm_rl.agents.dqn import make_trainer

    trainer = make_trainer(dataclasses.replace(SHORT, target_update_every=3))
    try:
        online = trainer.agent.loss.value_network_params
        target = trainer.agent.loss.target_value_network_params
        copies = []
        for _ in range(7):
            online.apply(lambda p: p.data.add_(1.0))  # make the online net differ from the target
            trainer.agent.target_updater.step()
            copies.append(
                bool(
                    torch.equal(
                        online["module", "0", "module", "0", "weight"].data,
                        target["module", "0", "module", "0", "weight"].data,
                    )
                )
            )
    finally:
        trainer.close()
    assert copies == [False, False, True, False, False, True, False]


def test_each_training_episodes_failures_are_counted_across_batches_and_envs():
    from dmm_rl.agents.dqn import make_trainer

    trainer = make_trainer(dataclasses.replace(SHORT, log_dir=None))
    try:
        t = torch.tensor
        # one env: an episode ends with 2 failures, the next carries 1 over into the next batch
        assert trainer._episode_failures(t([1, 0, 1, 1]).bool(), t([0, 0, 1, 0]).bool()) == [2]
        assert trainer._episode_failures(t([0, 1]).bool(), t([1, 1]).bool()) == [1, 1]
        # two envs side by side (a batched env's [envs, time] batch): each env's own count, env by env
        trainer.episode_failures = []
        failed, done = t([[1, 1, 0], [0, 0, 1]]).bool(), t([[0, 1, 0], [1, 0, 0]]).bool()
        assert trainer._episode_failures(failed, done) == [2, 0]
        assert trainer.episode_failures == [0, 1]
    finally:
        trainer.close()
