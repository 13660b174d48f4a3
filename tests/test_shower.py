"""Tests of envs/shower.py: the shower rules, the batched TorchRL env, the gymnasium env, their agreement."""

import doctest

import gymnasium
import gymnasium.utils.env_checker
import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

import dmm_rl  # noqa: F401  (registers the gymnasium ids)
import dmm_rl.envs.shower as shower_module
from dmm_rl.envs.shower import (
    ShowerEnv,
    ShowerGymEnv,
    ShowerParams,
    shower_start,
    shower_step,
    shower_step_failed,
    temperature_outside,
)

LOWER, HOLD, RAISE = 0, 1, 2


def one_hot(indices, n=3):
    return torch.nn.functional.one_hot(torch.as_tensor(indices), n)


def step(env, td, indices):
    """Steps ``env`` with action indices (one per sub-env); returns the "next" tensordict."""
    td = td.clone()
    td["action"] = one_hot(indices).reshape(env.action_spec.shape)
    return env.step(td)["next"]


def temps(td):
    return td["observation"].reshape(-1).tolist()


# --- specs --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("batch_size", [[1], [4096]])
def test_check_env_specs(batch_size):
    check_env_specs(ShowerEnv(batch_size=batch_size), seed=0)


@pytest.mark.parametrize(
    "kwargs", [{"categorical_action_encoding": True}, {"terminate_outside": (31, 45), "noise": 1}]
)
def test_check_env_specs_variants(kwargs):
    check_env_specs(ShowerEnv(batch_size=[2, 3], **kwargs), seed=0)
    check_env_specs(ShowerEnv(**kwargs), seed=0)  # unbatched


def test_specs_are_the_documented_ones():
    env = ShowerEnv(batch_size=[5])
    obs = env.observation_spec["observation"]
    assert obs.shape == (5, 1) and obs.dtype == torch.float32
    assert (float(obs.space.low.min()), float(obs.space.high.max())) == (-25.0, 101.0)
    assert env.action_spec.shape == (5, 3) and env.action_spec.dtype == torch.int64
    assert env.reward_spec.shape == (5, 1) and env.reward_spec.dtype == torch.float32
    assert set(env.done_keys) == {"done", "terminated", "truncated"}


def test_docstring_examples():
    result = doctest.testmod(shower_module, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0


# --- the rules, step by step --------------------------------------------------------------------------------


def test_start_temperature_is_38_plus_uniform_integer_in_minus3_3():
    env = ShowerEnv(batch_size=[20_000])
    env.set_seed(0)
    start = env.reset()["observation"]
    values, counts = start.unique(return_counts=True)
    assert values.tolist() == [35.0, 36.0, 37.0, 38.0, 39.0, 40.0, 41.0]
    assert counts.min() > 0.8 * 20_000 / 7  # roughly uniform
    g = torch.Generator().manual_seed(0)
    custom = shower_start(ShowerParams(start_temperature=20.0, start_offset=0), (100, 1), generator=g)
    assert (custom == 20.0).all()


def test_actions_lower_hold_raise_change_by_minus1_0_plus1():
    env = ShowerEnv(batch_size=[3])
    td = env.reset(temperature=38.0)
    assert temps(step(env, td, [LOWER, HOLD, RAISE])) == [37.0, 38.0, 39.0]
    env = ShowerEnv(batch_size=[2], step_sizes=(-2.0, 0.5))
    td = env.reset(temperature=38.0)
    assert env.action_spec.shape == (2, 2)
    td["action"] = one_hot([0, 1], n=2)
    assert temps(env.step(td)["next"]) == [36.0, 38.5]


def test_reward_is_plus1_inside_37_39_inclusive_else_minus1():
    env = ShowerEnv(batch_size=[7])
    td = env.reset(temperature=torch.arange(35.0, 42.0).unsqueeze(-1))
    out = step(env, td, [HOLD] * 7)
    assert temps(out) == [35.0, 36.0, 37.0, 38.0, 39.0, 40.0, 41.0]
    assert out["reward"].reshape(-1).tolist() == [-1.0, -1.0, 1.0, 1.0, 1.0, -1.0, -1.0]
    # just outside the edges, with non-integer temperatures
    p = ShowerParams()
    t = torch.tensor([36.999, 37.0, 39.0, 39.001])
    reward = shower_step(p, t, torch.zeros(4, dtype=torch.int64), torch.full((4,), HOLD)).reward
    assert reward.tolist() == [-1.0, 1.0, 1.0, -1.0]


def test_episode_truncates_at_exactly_60_actions():
    env = ShowerEnv(batch_size=[2])
    td = env.reset()
    for t in range(1, 61):
        out = step(env, td, [HOLD, RAISE])
        assert out["truncated"].all() == (t == 60) and out["done"].all() == (t == 60)
        assert not out["truncated"].any() if t < 60 else True
        assert not out["terminated"].any()
        td = out
    assert not env.reset()["done"].any()


def test_partial_reset_resets_only_the_done_sub_envs():
    env = ShowerEnv(batch_size=[4])
    td = env.reset(temperature=torch.tensor([[30.0], [31.0], [32.0], [33.0]]))
    for _ in range(10):
        td = step(env, td, [RAISE] * 4)
    assert temps(td) == [40.0, 41.0, 42.0, 43.0]
    reset_mask = torch.tensor([[True], [False], [True], [False]])
    td["_reset"] = reset_mask
    td = env.reset(td, temperature=38.0)
    assert temps(td) == [38.0, 41.0, 38.0, 43.0]
    # the reset sub-envs start a new 60-action episode, the others have 50 actions left
    truncated_at = torch.zeros(4, dtype=torch.int64)
    for t in range(1, 61):
        td = step(env, td, [HOLD] * 4)
        first = td["truncated"].reshape(-1) & (truncated_at == 0)
        truncated_at[first] = t
    assert truncated_at.tolist() == [60, 50, 60, 50]


def test_auto_reset_in_rollout_starts_new_episodes():
    env = ShowerEnv(batch_size=[8])
    env.set_seed(1)
    data = env.rollout(130, break_when_any_done=False)
    truncated = data["next", "truncated"].squeeze(-1)
    assert truncated[:, 59].all() and truncated[:, 119].all() and truncated.sum() == 16
    # the observation after an auto-reset is a fresh start, elsewhere it is the previous next observation
    obs, next_obs = data["observation"].squeeze(-1), data["next", "observation"].squeeze(-1)
    assert torch.equal(obs[:, 1:60], next_obs[:, :59]) and torch.equal(obs[:, 61:120], next_obs[:, 60:119])
    assert ((obs[:, 60] >= 35) & (obs[:, 60] <= 41)).all()


def test_terminate_outside_ends_the_episode_as_a_termination():
    env = ShowerEnv(batch_size=[2], terminate_outside=(31, 45))
    td = env.reset(temperature=41.0)
    for t in range(1, 6):  # 42, 43, 44, 45, 46
        td = step(env, td, [RAISE, HOLD])
        assert td["terminated"].reshape(-1).tolist() == [t == 5, False]
    assert td["done"].reshape(-1).tolist() == [True, False]
    assert not td["truncated"].any()
    with pytest.raises(ValueError, match="must contain every start temperature"):
        ShowerEnv(terminate_outside=(36, 45))


def test_rollout_stops_stepping_terminated_sub_envs_when_waiting_for_all():
    env = ShowerEnv(batch_size=[2], terminate_outside=(31, 45))
    td = env.reset(temperature=torch.tensor([[44.0], [41.0]]))
    data = env.rollout(
        10,
        actions=[one_hot([RAISE, RAISE])] * 10,
        tensordict=td,
        auto_reset=False,
        break_when_any_done=False,
        break_when_all_done=True,
    )
    assert data.shape == (2, 5)
    assert data["next", "observation"][0].reshape(-1).tolist() == [45.0, 46.0, 46.0, 46.0, 46.0]
    assert data["next", "observation"][1].reshape(-1).tolist() == [42.0, 43.0, 44.0, 45.0, 46.0]


def test_noise_is_a_uniform_integer_in_minus1_1():
    env = ShowerEnv(batch_size=[5000], noise=1)
    td = env.reset(temperature=38.0)
    out = step(env, td, [HOLD] * 5000)
    assert out["observation"].unique().tolist() == [37.0, 38.0, 39.0]


def test_failure_predicates():
    env = ShowerEnv(batch_size=[3])
    td = env.reset(temperature=torch.tensor([[36.0], [38.0], [45.0]]))
    td["action"] = one_hot([HOLD, HOLD, RAISE])
    transition = env.step(td)
    assert shower_step_failed(transition).reshape(-1).tolist() == [True, False, True]
    assert temperature_outside(31, 45)(transition).reshape(-1).tolist() == [False, False, True]
    assert shower_step_failed(transition).shape == (3, 1)
    # after DMMReward the shaped reward can be negative on a good step: the env's own reward decides
    transition["next", "env_reward"] = transition["next", "reward"].clone()
    transition["next", "reward"] = transition["next", "reward"] - 5.0
    assert shower_step_failed(transition).reshape(-1).tolist() == [True, False, True]


# --- seeding ------------------------------------------------------------------------------------------------


def rollout_with_seed(seed, batch_size=64):
    env = ShowerEnv(batch_size=[batch_size], noise=1)
    env.set_seed(seed)
    actions = [one_hot(torch.arange(batch_size) % 3)] * 70
    return env.rollout(70, actions=actions, break_when_any_done=False)


def test_same_seed_gives_the_same_trajectories():
    a, b, c = rollout_with_seed(0), rollout_with_seed(0), rollout_with_seed(1)
    assert torch.equal(a["next", "observation"], b["next", "observation"])
    assert torch.equal(a["observation"], b["observation"])  # including the auto-reset at step 60
    assert not torch.equal(a["observation"], c["observation"])


def test_gym_env_seeding():
    env = ShowerGymEnv(noise=1)
    first = [env.reset(seed=5)[0]] + [env.step(HOLD)[0] for _ in range(20)]
    again = [env.reset(seed=5)[0]] + [env.step(HOLD)[0] for _ in range(20)]
    assert np.array_equal(np.stack(first), np.stack(again))


# --- gymnasium ----------------------------------------------------------------------------------------------


def test_gymnasium_env_checker_passes():
    env = gymnasium.make("dmm_rl/Shower-v0")
    assert isinstance(env.unwrapped, ShowerGymEnv)
    gymnasium.utils.env_checker.check_env(env.unwrapped)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (1,) and obs.dtype == np.float32 and obs in env.observation_space


@pytest.mark.parametrize("kwargs", [{}, {"terminate_outside": (31.0, 45.0)}])
def test_gym_env_agrees_with_native_env_step_for_step(kwargs):
    rng = np.random.default_rng(0)
    native = ShowerEnv(**kwargs)  # unbatched, so the shapes are the gym env's plus TorchRL's trailing [1]
    gym_env = ShowerGymEnv(**kwargs)
    for start in (35.0, 38.0, 41.0):
        obs, _ = gym_env.reset(seed=0, options={"temperature": start})
        td = native.reset(temperature=start)
        assert obs.tolist() == td["observation"].tolist()
        for _ in range(60):
            # biased up so that the terminate_outside variant terminates within the episode
            action = int(rng.choice(3, p=[0.2, 0.2, 0.6]))
            obs, reward, terminated, truncated, _ = gym_env.step(action)
            td["action"] = one_hot(action)
            nxt = native.step(td)["next"]
            assert obs.tolist() == nxt["observation"].tolist()
            assert reward == nxt["reward"].item()
            assert (terminated, truncated) == (nxt["terminated"].item(), nxt["truncated"].item())
            if terminated or truncated:
                break
            td = nxt
        assert terminated or truncated


def test_torchrl_gym_env_wraps_the_gymnasium_id():
    from torchrl.envs import GymEnv

    env = GymEnv("dmm_rl/Shower-v0")
    data = env.rollout(100, break_when_any_done=True)
    assert data.shape == (60,) and data["next", "truncated"][-1].item()


# --- bad input ----------------------------------------------------------------------------------------------


def test_wrong_action_shape_raises():
    env = ShowerEnv(batch_size=[4])
    td = env.reset()
    for shape in ((4, 2), (4,), (4, 1, 3)):
        td["action"] = torch.zeros(shape, dtype=torch.int64)
        with pytest.raises(ValueError, match=r"one-hot action of shape \[4, 3\]"):
            env.step(td)
    categorical = ShowerEnv(batch_size=[4], categorical_action_encoding=True)
    td = categorical.reset()
    td["action"] = torch.zeros(4, 1, dtype=torch.int64)
    with pytest.raises(ValueError, match=r"action index of shape \[4\]"):
        categorical.step(td)


@pytest.mark.parametrize(
    "action",
    [
        torch.tensor([[0, 0, 0], [0, 1, 0]]),  # no action
        torch.tensor([[1, 1, 0], [0, 1, 0]]),  # two actions
        torch.tensor([[2, -1, 0], [0, 1, 0]]),  # sums to 1, not one-hot
        torch.tensor([[0.5, 0.5, 0.0], [0.0, 1.0, 0.0]]),  # float, sums to 1, not one-hot
        torch.tensor([[False, False, False], [False, True, False]]),
    ],
)
def test_invalid_one_hot_raises(action):
    env = ShowerEnv(batch_size=[2])
    td = env.reset()
    td["action"] = action
    with pytest.raises(ValueError, match="one-hot actions"):
        env.step(td)


def test_valid_one_hot_of_any_dtype_is_accepted():
    env = ShowerEnv(batch_size=[3])
    for dtype in (torch.bool, torch.uint8, torch.int64, torch.float32):
        td = env.reset(temperature=38.0)
        td["action"] = one_hot([LOWER, HOLD, RAISE]).to(dtype)
        assert temps(env.step(td)["next"]) == [37.0, 38.0, 39.0]


@pytest.mark.parametrize("index", [3, -1])
def test_out_of_range_action_index_raises(index):
    env = ShowerEnv(batch_size=[2], categorical_action_encoding=True)
    td = env.reset()
    td["action"] = torch.tensor([1, index])
    with pytest.raises(ValueError, match=r"must be in \[0, 3\)"):
        env.step(td)
    td["action"] = torch.tensor([1.0, 2.0])
    with pytest.raises(ValueError, match="integer action indices"):
        env.step(td)
    gym_env = ShowerGymEnv()
    gym_env.reset(seed=0)
    with pytest.raises(ValueError, match=r"must be in \[0, 3\)"):
        gym_env.step(index)
    for bad in (1.0, np.array([0, 1]), "1"):
        with pytest.raises(ValueError, match="action index"):
            gym_env.step(bad)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"band": (39, 37)}, "band must be finite with low <= high"),
        ({"band": 37}, "band must be a pair"),
        ({"episode_len": 0}, "episode_len must be an integer >= 1"),
        ({"start_offset": -1}, "start_offset must be an integer >= 0"),
        ({"noise": 0.5}, "noise must be an integer >= 0"),
        ({"step_sizes": ()}, "step_sizes must be a non-empty"),
        ({"terminate_outside": (36, 45)}, "must contain every start temperature"),
    ],
)
def test_bad_constructor_arguments_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ShowerEnv(**kwargs)
    with pytest.raises(ValueError, match=message):
        ShowerGymEnv(**kwargs)


def test_bad_reset_temperature_raises():
    env = ShowerEnv(batch_size=[4])
    with pytest.raises(ValueError, match=r"must broadcast to \[4, 1\]"):
        env.reset(temperature=torch.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        env.reset(temperature=float("nan"))
    with pytest.raises(ValueError, match="one finite number"):
        ShowerGymEnv().reset(options={"temperature": [1.0, 2.0]})


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_runs_on_cuda():
    env = ShowerEnv(batch_size=[256], device="cuda", noise=1)
    check_env_specs(env, seed=0)
    data = env.rollout(70, break_when_any_done=False)
    assert data.device.type == "cuda" and data["next", "truncated"].sum() == 256
    cpu = ShowerEnv(batch_size=[256]).to("cuda")
    assert cpu.rollout(3)["observation"].device.type == "cuda"


def test_env_state_round_trip_continues_identically():
    env = ShowerEnv(batch_size=[8], noise=1)
    env.set_seed(0)
    td = env.reset()
    for _ in range(5):
        td = env.step(td.set("action", env.action_spec.rand()))["next"].clone()
    saved = env.env_state()
    actions = [env.action_spec.rand() for _ in range(10)]

    def continue_from(e, start):
        out, t = [], start.clone()
        for a in actions:
            t = e.step(t.set("action", a))["next"].clone()
            out.append(t["observation"])
        return torch.stack(out)

    first = continue_from(env, td)
    other = ShowerEnv(batch_size=[8], noise=1)
    other.load_env_state(saved)
    torch.testing.assert_close(continue_from(other, td), first, rtol=0, atol=0)
