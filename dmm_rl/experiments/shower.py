"""Shower: DQN vs DQN-DMM over seeds (the paper's Section III.B, Figs. 6-7).

    dmm-rl compare shower --agents dqn dmm --num-seeds 10 --frames 15000 [--no-stop] [--raw-obs]
    python recipes/shower.py ...   (the same)

Solved = the greedy return is at its maximum from every start. The greedy evaluation runs one episode from
each start temperature 35..41 (a sub-env each; no noise, so one rollout is exact); the maximum is the mean
over the starts of each start's optimal return, computed by dynamic programming over the env's own rules
(:func:`optimal_return`: 58, 60, 60, 60, 60, 60, 58, as from 35 or 41 the first step cannot reach the band).
A run stops at its first greedy evaluation at that maximum (``target_return``), as the paper's loop stops at
its threshold; the greedy policy is deterministic, so the stopped policy keeps that return. ``--no-stop``
trains every frame; the evidence reads both the first solve and the frames from which every later greedy
evaluation stays at the maximum.
The Q-network sees (T - 38) / 3 (the starts span [-1, 1]); ``--raw-obs`` feeds T in degrees, the paper's
state. Prints the tables; writes runs.csv, summary.md, results.json, curves.png, evidence.md and
evidence.png (IQM and 95% CIs over seeds: :mod:`dmm_rl.comparison.evidence`) under ``--out``. A failure is a
step that ends outside the band (reward -1).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import statistics
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.envs import ObservationNorm, TransformedEnv

from dmm_rl.agents.dqn import DMMConfig, DQNConfig
from dmm_rl.agents.lagrangian import LagrangianConfig
from dmm_rl.comparison.runner import Agent
from dmm_rl.envs.shower import ShowerEnv, ShowerParams, shower_step, shower_step_failed
from dmm_rl.experiments import Task, register
from dmm_rl.experiments.families import dqn_agents
from dmm_rl.experiments.recipe import PPO_NAMES, base_config, compare, parse_options, ppo_agents, task_parser

PARAMS = ShowerParams()  # the env's defaults: 60 actions, band 37..39, no noise, no termination
STARTS = [PARAMS.start_temperature + d for d in range(-PARAMS.start_offset, PARAMS.start_offset + 1)]


def optimal_return(params: ShowerParams, start: float) -> float:
    """The best return of an episode from ``start``: forward dynamic programming over the reachable
    temperatures, one step at a time, with :func:`shower_step` (deterministic rules only)."""
    assert params.noise == 0, "with noise the optimum is an expectation, not computed here"
    temps, best, final = torch.tensor([float(start)]), torch.zeros(1), -math.inf
    for t in range(params.episode_len):
        n = len(temps) * params.num_actions  # every (temperature, action) pair of this step
        actions = torch.arange(params.num_actions).repeat(len(temps))
        out = shower_step(params, temps.repeat_interleave(params.num_actions), torch.full((n,), t), actions)
        total, done = best.repeat_interleave(params.num_actions) + out.reward, out.terminated | out.truncated
        final = max(final, float(total[done].max())) if done.any() else final
        temps, slot = torch.unique(out.temperature[~done], return_inverse=True)  # keep the best per state
        best = torch.full((len(temps),), -math.inf).scatter_reduce(0, slot, total[~done], "amax")
    return final


# the greedy eval mean at its maximum (returns are even integers: a shortfall is >= 2/7, far above 1e-6)
TARGET = statistics.fmean(optimal_return(PARAMS, s) for s in STARTS) - 1e-6


class EveryStartShower(ShowerEnv):
    """The evaluation env: one sub-env per start temperature, so one greedy rollout scores every start."""

    def __init__(self) -> None:
        super().__init__(batch_size=[len(STARTS)])

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        return super()._reset(tensordict, temperature=torch.tensor(STARTS).unsqueeze(-1), **kwargs)


def make_env(env_class: type[ShowerEnv], loc: float, scale: float) -> TransformedEnv:
    """A shower whose observation is (T - loc) / scale."""
    norm = ObservationNorm(loc=loc, scale=scale, in_keys=["observation"], standard_normal=True)
    return TransformedEnv(env_class(), norm)


# The same settings for both agents, sized for a 60-step task with a 1-D state: a small net; gamma 0.9
# (a horizon of ~10 steps: the band is at most 3 steps from any start); SB3's 1 gradient step per 4 env
# steps; 200 random steps (3 episodes) before learning, epsilon to 0.02 over 2000 steps; a greedy evaluation
# every 50 steps, one rollout (it is deterministic).
BASE = DQNConfig(
    hidden=(64, 64),
    lr=1e-3,
    batch_size=64,
    buffer_size=50_000,
    learning_starts=200,
    gamma=0.9,
    frames_per_batch=20,
    updates_per_batch=5,
    target_update_every=100,
    eps_init=1.0,
    eps_end=0.02,
    eps_decay_frames=2000,
    eval_every=50,
    eval_episodes=1,
    test_episodes=1,
    target_return=TARGET,
    failure=shower_step_failed,  # a step that ends outside 37..39 C (reward -1)
)

# the failures are the run's (a step outside 37..39), on the default 60-step env. sigma is in degrees (main
# sets state_scale to map the observation back to degrees): 0.5 gives a neighbouring temperature exp(-2) =
# 0.14 of a failure's penalty and another action at the same temperature exp(-4) = 0.02, so the penalty stays
# on the failing pairs. "max" keeps P in [0, 1] however often a pair fails, and lam 0.5 (half the reward's
# scale) makes a failed step cost at most 1.5 instead of 1.
DMM = DMMConfig(sigma=0.5, lam=0.5, aggregate="max")
AGENTS: dict[str, Agent] = {
    # the DQN family on the same failures and kernel (dmm_rl.experiments.families; gamma is the learner's);
    # the constrained-RL peer towards 1 step outside the band per 60-step episode
    **dqn_agents(DMM, LagrangianConfig(budget=1.0)),
    # the paper's unnormalised sum (lam 1)
    "dmm-paper": dataclasses.replace(DMM, aggregate="sum", lam=1.0),
}


def in_degrees(agent, scale: float):
    """A DMM row whose distances are in degrees for an observation scaled by ``scale``: its state scale,
    or the start of an ``"nca"`` metric (learned unit keys have no scale to undo); any other row as it is."""
    if not isinstance(agent, DMMConfig):
        return agent
    if agent.keys is None:
        return dataclasses.replace(agent, state_scale=(1 / scale,))
    if agent.keys.design == "nca":
        return dataclasses.replace(agent, keys=dataclasses.replace(agent.keys, init_scale=(1 / scale,)))
    return agent


def main(argv: Sequence[str] | None = None) -> None:
    parser = task_parser(__doc__, [*AGENTS, *PPO_NAMES], frames=15_000, out="results/shower", task="shower")
    parser.add_argument("--raw-obs", action="store_true", help="feed the temperature in degrees")
    args = parse_options(parser, argv)
    loc, scale = (0.0, 1.0) if args.raw_obs else (PARAMS.start_temperature, float(PARAMS.start_offset))
    # DMM's distances in degrees whatever the observation: its state_scale undoes the observation's scale
    agents = {name: in_degrees(a, scale) for name, a in AGENTS.items()}
    agents.update(ppo_agents(agents["dmm"]))  # the PPO family on the same kernel (rl-zoo's CartPole PPO)
    train_env, eval_env = (functools.partial(make_env, c, loc, scale) for c in (ShowerEnv, EveryStartShower))
    title = f"Shower, obs {'T' if args.raw_obs else '(T-38)/3'}"
    compare("shower", title, base_config(BASE, args, TARGET), agents, args, TARGET, train_env, eval_env)


register(Task("shower", TARGET, main))

if __name__ == "__main__":
    main()
