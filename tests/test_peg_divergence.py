"""Environment faults in the peg task: a physics divergence ends the episode as a failure; training goes on.

Divergences are injected through the public physics before a step: NaN or huge joint velocities (MuJoCo
flags them: dm_control's PhysicsError) or NaN hole poses (MuJoCo's checks miss them: the env's own finite
check catches them).
"""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import torch
from tensordict import TensorDict, TensorDictBase

import dmm_rl  # noqa: F401  (registers the gymnasium ids)
from dmm_rl.agents.dqn import DMMConfig, DQNConfig, TrainResult, train
from dmm_rl.envs.peg_insertion import (
    ACTION_NAMES,
    PegInsertionEnv,
    PhysicsDivergenceWarning,
    blocked_attempt,
)

pytestmark = pytest.mark.slow  # MuJoCo

SQUARE, CIRCLE = 0, 1


def one_hot(index: int) -> torch.Tensor:
    return torch.nn.functional.one_hot(torch.tensor(index), len(ACTION_NAMES))


def corrupt_qvel_nan(physics) -> None:
    physics.data.qvel[:] = np.nan


def corrupt_qvel_huge(physics) -> None:
    physics.data.qvel[:] = 1e12  # beyond MuJoCo's mjMAXVAL (1e10)


def corrupt_hole_pose(physics) -> None:
    physics.data.mocap_pos[:] = np.nan  # the hole inserts are mocap bodies


CORRUPTIONS = [
    pytest.param(corrupt_qvel_nan, "BADQVEL", id="qvel-nan"),
    pytest.param(corrupt_qvel_huge, "BADQVEL", id="qvel-huge"),
    pytest.param(corrupt_hole_pose, "non-finite xpos", id="hole-pose-nan"),
]


@pytest.mark.parametrize(("corrupt", "what"), CORRUPTIONS)
def test_injected_divergence_ends_the_episode_as_a_failure(corrupt, what):
    """Terminated (not truncated, not a success), diverged, -step_cost, the last valid observation, a warning
    naming the step and what diverged, a failure for blocked_attempt; the next reset is clean."""
    env = PegInsertionEnv(max_steps=10, extended_observation=True)
    env.set_seed(0)
    td = env.reset()
    assert not td["diverged"].item()
    env.dm_env.task.place(env.dm_env.physics, CIRCLE, 10.0)
    before = env.step(td.set("action", one_hot(3)))  # a normal, blocked push
    assert not before["next", "diverged"].item() and not before["next", "done"].item()
    last_valid = before["next", "observation"].clone()

    corrupt(env.dm_env.physics)
    with pytest.warns(PhysicsDivergenceWarning, match=rf"step 2 .*rotate_left.*{what}") as record:
        out = env.step(before["next"].clone().set("action", one_hot(0)))
    assert len(record) == 1
    nxt = out["next"]
    assert nxt["diverged"].item() and nxt["terminated"].item() and nxt["done"].item()
    assert not nxt["truncated"].item()
    assert nxt["reward"].item() == pytest.approx(-env.dm_env.task.step_cost)
    assert torch.isfinite(nxt["observation"]).all()
    torch.testing.assert_close(nxt["observation"], last_valid, rtol=0, atol=0)  # hole and angle too
    assert not env.dm_env.task.success and what in env.dm_env.task.divergence
    assert blocked_attempt(out.unsqueeze(0)).tolist() == [True]
    with pytest.raises(RuntimeError, match="reset"):
        env.step(nxt.clone().set("action", one_hot(0)))

    # the next episode is clean: finite state, no MuJoCo warnings, and the physics behaves as usual
    td = env.reset()
    physics, task = env.dm_env.physics, env.dm_env.task
    assert not td["diverged"].item() and torch.isfinite(td["observation"]).all()
    assert physics.nonfinite_state() == [] and physics.warning_count() == 0
    task.place(physics, SQUARE, 0.0)
    inserted = env.step(td.set("action", one_hot(2)))
    assert inserted["next", "terminated"].item() and not inserted["next", "diverged"].item()
    assert task.success and blocked_attempt(inserted.unsqueeze(0)).tolist() == [False]
    assert inserted["next", "reward"].item() == pytest.approx(task.success_reward - task.step_cost)
    td = env.reset()
    task.place(physics, SQUARE, 8.0)  # and a blocked push reads its force as before
    blocked = env.step(td.set("action", one_hot(2)))["next"]
    assert not blocked["done"].item() and 4.0 < blocked["force"].item() < 40.0


def test_divergence_on_the_last_step_is_terminated_not_truncated():
    env = PegInsertionEnv(max_steps=1)
    td = env.reset()
    corrupt_qvel_nan(env.dm_env.physics)
    with pytest.warns(PhysicsDivergenceWarning, match="step 1 "):
        nxt = env.step(td.set("action", one_hot(2)))["next"]
    flags = [nxt[k].item() for k in ("done", "terminated", "truncated", "diverged")]
    assert flags == [True, True, False, True]


def test_gymnasium_env_reports_a_divergence():
    env = gymnasium.make("dmm_rl/PegInsertion-v0", max_steps=5)
    obs, info = env.reset(seed=0)
    assert info["diverged"] is False
    obs, *_ = env.step(3)
    corrupt_qvel_nan(env.unwrapped.dm_env.physics)
    with pytest.warns(PhysicsDivergenceWarning, match="step 2 .*BADQVEL"):
        after, reward, terminated, truncated, info = env.step(0)
    assert terminated and not truncated and info["diverged"] and not info["success"]
    assert reward == pytest.approx(-0.01)
    assert np.isfinite(after).all() and np.array_equal(after, obs)
    obs, info = env.reset(seed=1)
    assert np.isfinite(obs).all() and not info["diverged"]
    _, _, terminated, _, info = env.step(0)
    assert not info["diverged"] and np.isfinite(info["force"])


class DivergingPeg(PegInsertionEnv):
    """PegInsertionEnv whose physics is corrupted (NaN joint velocities) before the steps in `diverge_at`
    (counted from 1 over the env's life); keeps each corrupted step's (state, action) and counts the
    transitions blocked_attempt marks as failures."""

    def __init__(self, diverge_at: tuple[int, ...], **kwargs) -> None:
        super().__init__(**kwargs)
        self.diverge_at = diverge_at
        self.steps_taken = 0
        self.diverged_pairs: list[tuple[torch.Tensor, torch.Tensor]] = []
        self.failures = 0

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.steps_taken += 1
        if self.steps_taken in self.diverge_at:
            corrupt_qvel_nan(self.dm_env.physics)
            pair = (tensordict["observation"].clone(), tensordict["action"].clone())
            self.diverged_pairs.append(pair)
        out = super()._step(tensordict)
        self.failures += int(blocked_attempt(TensorDict({"next": out}).unsqueeze(0)).item())
        return out


@pytest.mark.parametrize("dmm", [False, True], ids=["dqn", "dmm"])
def test_training_run_completes_through_divergences(dmm):
    """A short DQN / DQN-DMM run on the peg env with two injected divergences finishes and returns its
    result; the divergences are terminated failures, and DMM's memory holds their (state, action)."""
    made: list[DivergingPeg] = []

    def make_env() -> DivergingPeg:
        made.append(DivergingPeg(diverge_at=(40, 150), max_steps=30))
        return made[-1]

    config = DQNConfig(
        seed=0,
        max_frames=200,
        hidden=(16,),
        batch_size=16,
        learning_starts=64,
        frames_per_batch=16,
        updates_per_batch=2,
        eval_every=10_000,
        eval_episodes=1,
        test_episodes=2,
        target_return=None,
        dmm=DMMConfig(sigma=0.5, lam=0.5, predicate=blocked_attempt) if dmm else None,
        log_dir=None,
        progress=False,
    )
    with pytest.warns(PhysicsDivergenceWarning) as record:
        result = train(config, make_env, lambda: PegInsertionEnv(max_steps=30))
    assert isinstance(result, TrainResult) and result.frames == 208 and len(result.test_returns) == 2
    (env,) = made
    assert len(env.diverged_pairs) == 2
    assert len([w for w in record if issubclass(w.category, PhysicsDivergenceWarning)]) == 2
    assert result.failures >= 2  # terminated, not truncated: the divergences and any insertions
    if dmm:
        memory = result.memory
        assert len(memory) == env.failures  # every blocked push and both divergences
        stored = torch.cat([memory.states[: len(memory)], memory.actions[: len(memory)]], dim=1)
        for state, action in env.diverged_pairs:
            row = torch.cat([state, action.to(stored.dtype)])
            assert (stored == row).all(dim=1).any()
