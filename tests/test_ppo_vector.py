"""PPO's envs stepped as one batched env (dmm_rl.runs.vector): where a factory gives one, the same data as a
SerialEnv of its envs bit for bit (seeds, the final observation at a termination or truncation, the resets
after), checkpointed and restored, and the DMM transforms called once a step for the whole batch."""

from __future__ import annotations

import dataclasses
import pickle

import pytest
import torch
from torchrl.envs import GymEnv, SerialEnv, TransformedEnv

from dmm_rl.agents import ppo
from dmm_rl.agents.ppo import PPO, PPOConfig
from dmm_rl.memory import FailureMemory
from dmm_rl.penalty import FailurePenalty
from dmm_rl.runs import checkpoint, run
from dmm_rl.runs.config import DMMConfig, ShieldConfig
from dmm_rl.runs.vector import GymFactory, VectorGymEnv, batched_envs, single_env_factory

SCALE = (2.4, 3.0, 0.21, 3.0)
SHIELD = DMMConfig(sigma=0.3, lam=0.5, aggregate="max", state_scale=SCALE, shield=ShieldConfig(probe=0.2))
SHORT = PPOConfig(
    max_frames=256,
    num_envs=4,
    frames_per_batch=128,
    minibatch_size=64,
    epochs=2,
    eval_every=256,
    eval_episodes=2,
    test_episodes=2,
    hidden=(16, 16),
    target_return=None,
    progress=False,
    log_dir=None,
)


def plain_factory():  # a factory with no batched env of its own
    return GymEnv("CartPole-v1")


def rollouts(env_id: str, n: int, steps: int, seed: int = 3):
    """A random-action rollout of ``n`` copies of ``env_id`` in a SerialEnv and in the batched env, from the
    same seeds and torch draws."""
    out = []
    for env in (SerialEnv(n, GymFactory(env_id)), GymFactory(env_id).batched(n)):
        env.set_seed(seed)
        torch.manual_seed(0)
        out.append(env.rollout(steps, break_when_any_done=False))
        env.close()
    return out


def test_a_gym_factory_gives_one_batched_env_and_other_factories_a_serial_env():
    env = batched_envs(GymFactory("CartPole-v1"), 4)
    assert isinstance(env, VectorGymEnv) and env.batch_size == torch.Size([4])
    assert single_env_factory(env).env_id == "CartPole-v1"
    serial = batched_envs(plain_factory, 4)
    assert isinstance(serial, SerialEnv) and single_env_factory(serial) is plain_factory
    assert not isinstance(batched_envs(GymFactory("CartPole-v1"), 1), VectorGymEnv)  # one env: no batch
    # float64 observations (MuJoCo's) arrive as float32 in the batched env too
    pytest.importorskip("mujoco")
    double = GymFactory("InvertedPendulum-v5").batched(2)
    assert isinstance(double, TransformedEnv) and isinstance(single_env_factory(double), GymFactory)
    assert double.observation_spec["observation"].dtype == torch.float32


def test_the_batched_env_gives_a_serial_envs_data_bit_for_bit_through_terminations():
    serial, batched = rollouts("CartPole-v1", 4, 200)
    assert serial["next", "terminated"].sum() > 10  # random actions: many falls, each followed by a reset
    assert set(serial.keys(True, True)) == set(batched.keys(True, True))
    for key in serial.keys(True, True):
        assert torch.equal(serial[key], batched[key]), key
    # at a fall, "next" holds the final observation (out of CartPole's bounds), not the next episode's first
    done = batched["next", "terminated"].squeeze(-1)
    final = batched["next", "observation"][done]
    assert ((final[:, 0].abs() > 2.4) | (final[:, 2].abs() > 0.2095)).all()
    following = batched["observation"][:, 1:][done[:, :-1]]  # the step after a fall starts from a reset
    assert (following.abs() <= 0.05).all()


def test_the_batched_env_gives_a_serial_envs_data_bit_for_bit_through_truncations():
    serial, batched = rollouts("MountainCar-v0", 2, 210)  # random actions: every episode truncated at 200
    truncated = batched["next", "truncated"].squeeze(-1)
    assert truncated[:, 199].all() and truncated.sum() == 2 and not batched["next", "terminated"].any()
    for key in serial.keys(True, True):
        assert torch.equal(serial[key], batched[key]), key
    # the truncating step's "next" observation is where the car got to (GAE bootstraps from it), and the
    # next step starts from a reset (position in [-0.6, -0.4], velocity 0)
    assert not torch.equal(batched["next", "observation"][:, 199], batched["observation"][:, 200])
    assert (batched["observation"][:, 200, 1] == 0).all()


def test_copy_i_gets_the_ith_seed_of_torchrls_chain_as_in_a_serial_env():
    env = VectorGymEnv("CartPole-v1", 3)
    last = env.set_seed(7)
    serial = SerialEnv(3, plain_factory)
    assert last == serial.set_seed(7)
    assert env.seeds[0] == 7 and len(set(env.seeds)) == 3
    assert torch.equal(env.reset()["observation"], serial.reset()["observation"])  # the seeded episodes


def random_steps(env, carrier, steps: int):
    """``steps`` random steps from ``carrier``, the envs that end reset as a collector resets them."""
    data = []
    for _ in range(steps):
        step, carrier = env.step_and_maybe_reset(env.rand_action(carrier))
        data.append(step)
    return torch.stack(data, -1), carrier


def test_a_restored_state_continues_the_episodes_in_progress_in_a_fresh_env():
    env = VectorGymEnv("CartPole-v1", 3)
    env.set_seed(0)
    torch.manual_seed(1)
    _, carrier = random_steps(env, env.reset(), 30)  # episodes in progress, some after a reset
    blob = checkpoint.env_state(env)
    torch.manual_seed(2)
    first, _ = random_steps(env, carrier.clone(), 60)
    fresh = VectorGymEnv("CartPole-v1", 3)  # a resumed run's env: built and seeded afresh, then restored
    fresh.set_seed(123)
    checkpoint.load_env_state(fresh, blob)
    torch.manual_seed(2)
    again, _ = random_steps(fresh, carrier.clone(), 60)
    assert first["next", "done"].any()
    for key in first.keys(True, True):
        assert torch.equal(first[key], again[key]), key
    with pytest.raises(ValueError, match="a state of 2 envs for 3 copies"):
        fresh.load_env_state(pickle.loads(blob)[:2])
    serial = SerialEnv(3, plain_factory)  # a SerialEnv's saved envs are refused, not put in its place
    serial.set_seed(0)
    with pytest.raises(ValueError, match="not the state of a VectorGymEnv"):
        fresh.load_env_state(pickle.loads(checkpoint.env_state(serial)))


@pytest.mark.slow  # two short training runs
def test_ppo_trains_the_same_on_the_batched_env_as_on_a_serial_env():
    config = dataclasses.replace(SHORT, name="ppo-shield")
    batched = ppo.train(config, dmm=SHIELD)
    serial = ppo.train(config, make_env=plain_factory, dmm=SHIELD)
    for name in ("losses", "train_episodes", "eval_history", "test_returns", "failures", "shield_overrides"):
        assert getattr(batched, name) == getattr(serial, name), name
    for p, q in zip(batched.actor.parameters(), serial.actor.parameters(), strict=True):
        assert torch.equal(p, q)


def test_the_dmm_transforms_read_and_write_the_memory_once_a_step_for_the_whole_batch(monkeypatch):
    reads, writes = [], []
    of, add = FailurePenalty.of, FailureMemory.add

    def read(self, states, *args, **kwargs):
        reads.append(states.shape[0])
        return of(self, states, *args, **kwargs)

    def write(self, states, *args, **kwargs):
        writes.append(states.shape[0])
        return add(self, states, *args, **kwargs)

    monkeypatch.setattr(FailurePenalty, "of", read)
    monkeypatch.setattr(FailureMemory, "add", write)
    calls = {}
    for n in (2, 8):
        config = dataclasses.replace(SHORT, num_envs=n, frames_per_batch=8 * n, minibatch_size=8 * n)
        trainer = run.build(PPO, dataclasses.replace(config, dmm=SHIELD))
        assert isinstance(trainer.agent.base_env, VectorGymEnv)
        reads.clear(), writes.clear()
        torch.manual_seed(0)
        with torch.no_grad():
            data = trainer.agent.env.rollout(100, trainer.agent.actor, break_when_any_done=False)
        calls[n] = (list(reads), list(writes), int(data["next", "terminated"].sum()))
        trainer.close()
    for n, (read_sizes, write_sizes, falls) in calls.items():
        assert set(read_sizes) == {n}  # each read of the memory is the whole batch's states
        assert sum(write_sizes) == falls > len(write_sizes) / 2  # a step's falls written together
        # the mask and the penalty each read once a step, the mask once more at a step with resets: a number
        # of reads that does not grow with the envs
        assert len(read_sizes) <= 3 * 100 + 1
