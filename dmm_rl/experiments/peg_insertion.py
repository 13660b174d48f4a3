"""Peg insertion: DQN vs DQN-DMM over seeds (the paper's Section III.C, Figs. 9-10).

    dmm-rl compare peg --agents dqn dmm --num-seeds 5 --frames 20000 [--no-stop]
    python recipes/peg_insertion.py ...   (the same)

The MuJoCo task of envs/peg_insertion (30 actions at most; +1 on insertion, -0.01 a step, so a training
episode's score is 1 - 0.01 * steps on success, in [0.70, 0.99], and -0.3 otherwise; the best policy, go to
the square hole and rotate toward 0 degrees, averages 0.95: 5 steps; a physics divergence ends an episode
early as a failure, scoring -0.01 a step). A training episode is a success when
its score is > 0. Every push that does not insert is a blocked attempt (force > BLOCKED_FORCE; over a
3000-step random run, every one was): the run's failure predicate, ``blocked_attempt``, counts them (and
physics divergences), and DQN-DMM records the same ones. The episode tables read them from the scores
instead (an episode's score gives its steps: blocked = steps - successes).

Solved = the greedy policy inserts the peg from every start of the training distribution: the 3 holes x the
21 even start angles in [-20, 20] degrees, one episode each (:class:`FixedStartPeg`, whose return is 1 on
insertion, 0 otherwise; the task is deterministic, so one rollout per start is exact). ``frames_to_solve``
is the first greedy evaluation at a success rate of 1; by default the run stops there (``target_return``),
as the paper's loop stops at its threshold; ``--no-stop`` trains every frame. Besides the standard tables
it prints, per run and per agent, the success rate and the mean score of the first 175 training episodes
(the paper's Fig. 9) and of the last 175; writes runs.csv, summary.md (with the episode tables),
results.json, curves.png (per env step), episodes.png (score and success rate per training episode, the
paper's Figs. 9-10), evidence.md and evidence.png (IQM and 95% CIs over seeds: :mod:`dmm_rl.evidence`)
under ``--out``.
"""

from __future__ import annotations

import dataclasses
import functools
import statistics
from collections.abc import Sequence
from typing import Any

import matplotlib
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import ObservationNorm, TransformedEnv

from dmm_rl import atomic, stats
from dmm_rl.dqn import DMMConfig, DQNConfig
from dmm_rl.experiments import Task, register
from dmm_rl.experiments.recipe import base_config, compare, run_title, task_parser
from dmm_rl.report import format_table, moving_average
from dmm_rl.runner import Agent
from dmm_rl.training import TrainResult
from envs.peg_insertion import OBSERVATION_SCALE, PegInsertionEnv, blocked_attempt

TASK = {"max_steps": 30, "success_reward": 1.0, "step_cost": 0.01, "start_angle_range_deg": 20.0}
STARTS = [(hole, float(angle)) for hole in range(3) for angle in range(-20, 21, 2)]  # (hole index, degrees)
TARGET = 1.0 - 1e-6  # the greedy success rate over STARTS at 1: every start inserts
PAPER_EPISODES = 175  # the paper's DQN-DMM scored ~60 within 175 episodes (Fig. 9)
SCALE = OBSERVATION_SCALE[:3]  # force (N), hole, angle (deg): the Q-net and DMM see the state divided by it


class FixedStartPeg(PegInsertionEnv):
    """The greedy evaluation env: each reset starts from the next of STARTS; return 1 on insertion, else 0."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**{**kwargs, "success_reward": 1.0, "step_cost": 0.0})
        self.next_start = 0

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        super()._reset(tensordict, **kwargs)
        hole, angle = STARTS[self.next_start % len(STARTS)]
        self.next_start += 1
        task, physics = self.dm_env.task, self.dm_env.physics
        task.place(physics, hole, angle)
        obs = self._output(task.get_observation(physics), False, False)
        return TensorDict(obs, batch_size=self.batch_size, device=self.device)


def make_env(env_class: type[PegInsertionEnv]) -> TransformedEnv:
    """The task with its observation divided by SCALE (force, hole and angle all within about [-1, 1])."""
    scale = torch.tensor(SCALE)
    norm = ObservationNorm(loc=torch.zeros(3), scale=scale, in_keys=["observation"], standard_normal=True)
    return TransformedEnv(env_class(**TASK), norm)


# The same settings for both agents, sized for episodes of <= 30 steps (~5 when solved) at ~400-500 agent
# steps/s with a 3-D state: a small net; gamma 0.95 (a horizon of ~20 steps, beyond the longest best path of
# 10); 1 gradient step per 2 env steps (an env step, a whole motion, costs more than an update); 500 random
# steps (~25 episodes) before learning, epsilon to 0.05 over 2000 steps (~100 episodes); a greedy evaluation
# of every start every 1000 steps.
BASE = DQNConfig(
    hidden=(64, 64),
    lr=1e-3,
    batch_size=64,
    buffer_size=100_000,
    learning_starts=500,
    gamma=0.95,
    frames_per_batch=16,
    updates_per_batch=8,
    target_update_every=100,
    eps_init=1.0,
    eps_end=0.05,
    eps_decay_frames=2000,
    eval_every=1000,
    eval_episodes=len(STARTS),
    test_episodes=len(STARTS),
    target_return=TARGET,
    failure=blocked_attempt,  # a push that does not insert (force above BLOCKED_FORCE) or a divergence
)

AGENTS: dict[str, Agent] = {
    "dqn": None,
    # the failures are the run's (blocked pushes and physics divergences), in the scaled state (state_scale
    # None: the observation is already divided by SCALE). With "max" a blocked transition's own (s, a) is in
    # the memory, so it gets the full penalty lam whatever sigma: a blocked push costs 0.51 instead of 0.01.
    # sigma only sets how much an insertion is penalised for lying near blocked pushes: the nearest with the
    # same action is one 2-degree step away (2/44 in the scaled angle); sigma = half a step (1/44) gives it
    # exp(-2) = 0.14. lam 0.5 < the success reward keeps the inserting step's shaped reward > 0.4.
    "dmm": DMMConfig(sigma=1 / 44, lam=0.5, aggregate="max"),
}
# the variants, on the same failures and kernel: action-contrastive and potential-based shaping (gamma is
# the learner's), and failure-aware exploration without shaping
AGENTS["dmm-contrast"] = dataclasses.replace(AGENTS["dmm"], shaping="contrastive")
AGENTS["dmm-potential"] = dataclasses.replace(AGENTS["dmm"], shaping="potential")
AGENTS["dmm-explore"] = dataclasses.replace(AGENTS["dmm"], lam=0.0, explore_beta=5.0)


def episode_failures(score: float) -> int:
    """The blocked pushes of a training episode, from its score: its steps less its one insertion."""
    success = score > 0
    steps = round((TASK["success_reward"] * success - score) / TASK["step_cost"])
    return int(steps - success)


def episode_row(r: TrainResult) -> dict:
    """Success rate and mean score of the first and the last PAPER_EPISODES training episodes; blocked
    pushes in all finished episodes (an episode's score gives its steps); episodes until solved."""
    scores = np.array([ret for _, ret in r.train_episodes])
    success = scores > 0
    blocked = np.array([episode_failures(score) for score in scores], dtype=int)
    first, last = slice(0, PAPER_EPISODES), slice(-PAPER_EPISODES, None)
    solve, solved = stats.steps_to_solve(r.eval_history, TARGET, r.frames)
    solved_at = sum(f <= solve for f, _ in r.train_episodes) if solved else None
    return {
        "agent": r.agent,
        "seed": r.seed,
        "episodes": len(scores),
        "episodes_to_solve": solved_at,
        "success_first175": round(float(success[first].mean()), 3),
        "score_first175": round(float(scores[first].mean()), 3),
        "success_last175": round(float(success[last].mean()), 3),
        "score_last175": round(float(scores[last].mean()), 3),
        "blocked": int(blocked.sum()),
        "blocked_first175": int(blocked[first].sum()),
    }


def mean_rows(rows: list[dict]) -> list[dict]:
    """Per agent: each numeric column of episode_row as "mean +- sd" over the seeds."""
    out = []
    for agent in dict.fromkeys(r["agent"] for r in rows):
        runs = [r for r in rows if r["agent"] == agent]
        row = {"agent": agent, "runs": len(runs)}
        for key in [k for k in runs[0] if k not in ("agent", "seed")]:
            values = [r[key] for r in runs if r[key] is not None]  # unsolved runs have no episodes_to_solve
            digits = 0 if all(isinstance(v, int) for v in values) else 3
            sd = f" +- {statistics.stdev(values):.{digits}f}" if len(values) > 1 else ""
            count = f" ({len(values)} runs)" if len(values) < len(runs) else ""
            row[key] = f"{statistics.fmean(values):.{digits}f}{sd}{count}" if values else None
        out.append(row)
    return out


def plot_episodes(results: list[TrainResult], path: str, title: str, window: int = 10) -> None:
    """Score and success per training episode (a trailing mean over `window` episodes; mean and +-1 sd over
    seeds), in the style of the paper's Figs. 9-10."""
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 4))
    for agent, color in zip(dict.fromkeys(r.agent for r in results), ("C0", "C1", "C2", "C3")):
        runs = [np.array([ret for _, ret in r.train_episodes]) for r in results if r.agent == agent]
        n = max(len(s) for s in runs)
        for ax, transform in ((axes[0], lambda s: s), (axes[1], lambda s: (s > 0).astype(float))):
            smooth = [moving_average(transform(s), window) for s in runs]
            curves = np.stack([np.pad(c, (0, n - len(c)), constant_values=np.nan) for c in smooth])
            mean, sd = np.nanmean(curves, 0), np.nanstd(curves, 0)
            ax.plot(np.arange(1, n + 1), mean, color=color, label=f"{agent} ({len(runs)} seeds)")
            ax.fill_between(np.arange(1, n + 1), mean - sd, mean + sd, color=color, alpha=0.2)
    for ax, name in zip(axes, ("score", "success rate")):
        ax.axvline(PAPER_EPISODES, color="grey", ls=":", lw=1)
        ax.set(title=f"training {name} per episode ({window}-ep. mean)", xlabel="episode", ylabel=name)
        ax.set_xscale("log")  # the first few hundred episodes (the paper's Fig. 9) and the long run (Fig. 10)
    axes[0].legend()
    fig.suptitle(title)
    fig.tight_layout()
    atomic.save_figure(fig, path)


def main(argv: Sequence[str] | None = None) -> None:
    parser = task_parser(__doc__, AGENTS, frames=20_000, out="results/peg_insertion")
    args = parser.parse_args(argv)
    train_env, eval_env = (functools.partial(make_env, c) for c in (PegInsertionEnv, FixedStartPeg))
    base = base_config(BASE, args, TARGET)
    results, paths = compare("peg", "Peg insertion", base, AGENTS, args, TARGET, train_env, eval_env)
    rows = [episode_row(r) for r in results]
    episode_tables = "\n\n".join(format_table(t) for t in (mean_rows(rows), rows))
    print("\n" + episode_tables)
    summary = paths["summary"].read_text() + "\n" + episode_tables + "\n"  # below the standard tables
    atomic.write_text(paths["summary"], summary)
    plot_episodes(results, f"{args.out}/episodes.png", run_title("Peg insertion", args))
    print("wrote", f"{args.out}/episodes.png")


register(Task("peg", TARGET, main))

if __name__ == "__main__":
    main()
