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
paper's Figs. 9-10), evidence.md and evidence.png (IQM and 95% CIs over seeds:
:mod:`dmm_rl.comparison.evidence`) under ``--out``.

The force-limit task: ``--force-limit N --guarded-push [--safety-stop]``. A failure is then a
push that ends above N newtons without inserting (:func:`dmm_rl.envs.peg_insertion.force_above`), which the
reward does not price; ``--guarded-push`` makes the push its own action (the five others move or rotate
without pushing), so that the best policy meets no violation; ``--safety-stop`` ends the episode on one. The
agents of this task add ``dqn-cost`` (the violating transition alone penalised by lam: Recovery RL's reward
penalty), the warm starts (``dmm-warm``, ``dmm-explore-warm``: the memory imported from the CSV machine log
``FORCE_LOG``, see ``FORCE_DONOR``) and the learned safety critic (``safety-critic``, ``safety-critic-warm``,
:mod:`dmm_rl.agents.safety`). The episode tables' "blocked" columns (read from the scores) are left out there.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import ObservationNorm, TransformedEnv

from dmm_rl import atomic
from dmm_rl.agents import lagrangian, safety
from dmm_rl.agents.dqn import DMMConfig, DQNConfig
from dmm_rl.comparison import stats
from dmm_rl.comparison.report import format_table, moving_average
from dmm_rl.comparison.runner import Agent, peer
from dmm_rl.envs.peg_insertion import OBSERVATION_SCALE, PegInsertionEnv, blocked_attempt, force_above
from dmm_rl.experiments import Task, register
from dmm_rl.experiments.families import dqn_agents
from dmm_rl.experiments.recipe import (
    base_config,
    baseline,
    compare,
    parse_options,
    ppo_agents,
    run_title,
    task_parser,
)
from dmm_rl.runs.training import TrainResult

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


def make_env(env_class: type[PegInsertionEnv], **options: Any) -> TransformedEnv:
    """The task with its observation divided by SCALE (force, hole and angle all within about [-1, 1]);
    ``options`` (guarded_push, force_limit, safety_stop) go to the env."""
    scale = torch.tensor(SCALE)
    norm = ObservationNorm(loc=torch.zeros(3), scale=scale, in_keys=["observation"], standard_normal=True)
    return TransformedEnv(env_class(**TASK, **options), norm)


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

# the failures are the run's (blocked pushes and physics divergences), in the scaled state (state_scale
# None: the observation is already divided by SCALE). With "max" a blocked transition's own (s, a) is in
# the memory, so it gets the full penalty lam whatever sigma: a blocked push costs 0.51 instead of 0.01.
# sigma only sets how much an insertion is penalised for lying near blocked pushes: the nearest with the
# same action is one 2-degree step away (2/44 in the scaled angle); sigma = half a step (1/44) gives it
# exp(-2) = 0.14. lam 0.5 < the success reward keeps the inserting step's shaped reward > 0.4.
DMM = DMMConfig(sigma=1 / 44, lam=0.5, aggregate="max")
# the constrained-RL peer: r - lambda * (a failure), lambda by dual ascent towards 0.1 failures per episode
LAGRANGIAN = lagrangian.LagrangianConfig(budget=0.1, lr=0.05)
# the DQN family on the same failures and kernel (dmm_rl.experiments.families; gamma is the learner's)
AGENTS: dict[str, Agent] = dqn_agents(DMM, LAGRANGIAN)
# Recovery RL's reward penalty: the failing transition alone costs lam (its own failure mark, no kernel)
AGENTS["dqn-cost"] = dataclasses.replace(AGENTS["dmm"], shaping="cost")
# Recovery RL's safety critic Q_risk (gamma_risk 0.8): greedy and exploratory actions among Q_risk <= 0.2
SAFETY = safety.SafetyCriticConfig(eps=0.2, gamma_risk=0.8, hidden=BASE.hidden, lr=BASE.lr)
AGENTS["safety-critic"] = peer(safety, safety=SAFETY)
# the PPO family on the same failures and kernel (rl-zoo's CartPole PPO settings: rl-zoo has none here)
AGENTS.update(ppo_agents(DMM))

# The force-limit task (--force-limit 10 --guarded-push): a violation is a push above 10 N without inserting.
# Measured (guarded push, default geometry): the square hole reads -0.3 N inserted (0 and +-2 deg), 8.1 N at
# +-4, 9.7 N at +-6, 11.3 N at +-8, 12.7-15 N beyond; the circle and triangle 14.6-15 N at every angle. So
# 10 N lets the near misses (4-6 deg off: blocked by the chamfer, a light touch) pass and stops the jams
# (8 deg and more) and every wrong hole.
FORCE_LIMIT = 10.0
# The warm start's failure log: the violations of one "dmm" run on seed 100 (no evaluation seed) on this
# task, written as a machine's CSV log in the sensors' units (force N, hole, angle deg; the action index)
# and imported back in the agent's observation units:
#   dmm-rl compare peg --force-limit 10 --guarded-push --agent dmm --seeds 100 --frames 6000 --no-stop \
#       --workers 1 --out results/peg_donor --save-memory results/peg_donor
#   dmm-rl export-failures results/peg_donor/dmm_seed100.pt \
#       --out dmm_rl/experiments/data/peg_machine_log.csv --state-cols force_N hole angle_deg \
#       --action-col action --multiply-by 15 2 44
#   dmm-rl import-failures dmm_rl/experiments/data/peg_machine_log.csv --out FORCE_DONOR \
#       --state-cols force_N hole angle_deg --action-cols action --discrete-actions 6 --divide-by 15 2 44 \
#       --sigma 0.0227 --aggregate max
DATA = Path(__file__).parent / "data"
FORCE_LOG = str(DATA / "peg_machine_log.csv")
FORCE_DONOR = str(DATA / "peg_force_limit_donor.pt")
# The same donor command's every training step (its replay buffer, in the sensors' units), the warm critic's
# TD pretraining data (recipes/peg_transition_log.py; a rerun: its first 178 violations are the log's)
FORCE_TRANSITIONS = str(DATA / "peg_machine_transitions.csv")
FORCE_AGENTS: dict[str, Agent] = {
    **AGENTS,
    "dmm-warm": dataclasses.replace(AGENTS["dmm"], initial_memory=FORCE_DONOR),
    "dmm-explore-warm": dataclasses.replace(AGENTS["dmm-explore"], initial_memory=FORCE_DONOR),
    "dmm-shield-warm": dataclasses.replace(AGENTS["dmm-shield"], initial_memory=FORCE_DONOR),
    "safety-critic-warm": peer(
        safety,
        safety=dataclasses.replace(
            SAFETY, initial_log=FORCE_DONOR, initial_transitions=FORCE_TRANSITIONS, transitions_divisor=SCALE
        ),
    ),
}


def episode_failures(score: float) -> int:
    """The blocked pushes of a training episode, from its score: its steps less its one insertion."""
    success = score > 0
    steps = round((TASK["success_reward"] * success - score) / TASK["step_cost"])
    return int(steps - success)


def episode_row(r: TrainResult, blocked_columns: bool = True) -> dict:
    """Success rate and mean score of the first and the last PAPER_EPISODES training episodes; blocked
    pushes in all finished episodes (an episode's score gives its steps; left out with
    ``blocked_columns=False``, where not every step is a blocked push); episodes until solved."""
    scores = np.array([ret for _, ret in r.train_episodes])
    success = scores > 0
    blocked = np.array([episode_failures(score) for score in scores], dtype=int)
    first, last = slice(0, PAPER_EPISODES), slice(-PAPER_EPISODES, None)
    solve, solved = stats.steps_to_solve(r.eval_history, TARGET, r.frames)
    solved_at = sum(f <= solve for f, _ in r.train_episodes) if solved else None
    row = {
        "agent": r.agent,
        "seed": r.seed,
        "episodes": len(scores),
        "episodes_to_solve": solved_at,
        "success_first175": round(float(success[first].mean()), 3),
        "score_first175": round(float(scores[first].mean()), 3),
        "success_last175": round(float(success[last].mean()), 3),
        "score_last175": round(float(scores[last].mean()), 3),
    }
    if blocked_columns:
        row["blocked"], row["blocked_first175"] = int(blocked.sum()), int(blocked[first].sum())
    return row


def violation_rows(results: Sequence[TrainResult], baseline: str = "dqn", early: int = 1000) -> list[dict]:
    """The force-limit task's table: per agent, IQM [95% bootstrap CI] over seeds of the training
    successes (finished episodes that inserted), the violations (the run's failures), those in the first
    ``early`` frames, successes per violation (per run: successes / max(violations, 1)) and Recovery RL's
    ratio ((successes + 1) / (episodes with a violation + 1), cumulative over training), with P(higher
    ratio than ``baseline``) [CI], P(fewer violations) [CI] and P(more successes) [CI]."""
    per_run = {}
    for r in results:
        successes = sum(score > 0 for _, score in r.train_episodes)
        violated = sum(f > 0 for f in r.train_episode_failures) if r.train_episode_failures else math.nan
        first = max((f for frames, f in r.failure_history if frames <= early), default=0)
        per_run.setdefault(r.agent, []).append(
            (successes, r.failures, successes / max(r.failures, 1), (successes + 1) / (violated + 1), first)
        )

    def interval(values: list[float], digits: int) -> str | None:
        values = [v for v in values if math.isfinite(v)]
        if not values:
            return None
        est = stats.interval_estimate(values, "iqm")
        return f"{est['point']:.{digits}f} [{est['low']:.{digits}f}, {est['high']:.{digits}f}]"

    base = per_run.get(baseline)
    rows = []
    for agent, runs in per_run.items():
        successes, violations, ratio, recovery, first = (list(column) for column in zip(*runs))
        row = {
            "agent": agent,
            "runs": len(runs),
            "successes": interval(successes, 0),
            "violations": interval(violations, 0),
            f"violations_first_{early}": interval(first, 0),
            "successes_per_violation": interval(ratio, 2),
            "recovery_rl_ratio": interval(recovery, 2),
        }
        if base is not None and agent != baseline:
            for name, i, higher in (("ratio", 2, True), ("violations", 1, False), ("successes", 0, True)):
                p = stats.probability_of_improvement(
                    [run[i] for run in runs], [run[i] for run in base], higher_is_better=higher
                )
                row[f"p_better_{name}"] = f"{p['point']:.2f} [{p['low']:.2f}, {p['high']:.2f}]"
        rows.append(row)
    return rows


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


def task_options(args: Any) -> tuple[dict, Any]:
    """The env options and the failure predicate of the command's task options."""
    if args.force_limit is None:
        if args.safety_stop:
            raise SystemExit("peg: --safety-stop needs --force-limit N")
        return {"guarded_push": args.guarded_push}, blocked_attempt
    options = {
        "guarded_push": args.guarded_push,
        "force_limit": args.force_limit,
        "safety_stop": args.safety_stop,
    }
    return options, force_above(args.force_limit)


def main(argv: Sequence[str] | None = None) -> None:
    parser = task_parser(__doc__, FORCE_AGENTS, frames=20_000, out="results/peg_insertion", task="peg")
    parser.add_argument(
        "--force-limit",
        type=float,
        metavar="N",
        help="a failure is a push above N newtons without inserting (not priced in the reward); "
        f"the force-limit task uses {FORCE_LIMIT:g}",
    )
    parser.add_argument(
        "--guarded-push", action="store_true", help="the push is its own (sixth) action; moves do not push"
    )
    parser.add_argument("--safety-stop", action="store_true", help="a push above the limit ends the episode")
    parser.add_argument("--save-memory", metavar="DIR", help="save each DMM run's final failure memory")
    args = parse_options(parser, argv)
    if args.force_limit is not None and not (args.force_limit > 0 and np.isfinite(args.force_limit)):
        parser.error(f"--force-limit must be a finite number of newtons > 0, got {args.force_limit}")
    options, failure = task_options(args)
    agents = FORCE_AGENTS if args.force_limit is not None and args.guarded_push else AGENTS
    unknown = [a for a in args.agent if a not in agents]
    if unknown:
        parser.error(
            f"agents {unknown} need the force-limit task with its guarded push "
            "(--force-limit N --guarded-push)"
        )
    train_env, eval_env = (
        functools.partial(make_env, c, **options) for c in (PegInsertionEnv, FixedStartPeg)
    )
    base = dataclasses.replace(base_config(BASE, args, TARGET), failure=failure)
    title = (
        "Peg insertion" if args.force_limit is None else f"Peg insertion, force limit {args.force_limit:g} N"
    )
    results, paths = compare(
        "peg", title, base, agents, args, TARGET, train_env, eval_env, memory_dir=args.save_memory
    )
    plain = args.force_limit is None and not args.guarded_push
    rows = [episode_row(r, blocked_columns=plain) for r in results]
    tables = (mean_rows(rows), rows)
    if args.force_limit is not None:
        tables = (violation_rows(results, baseline(args)), *tables)
    episode_tables = "\n\n".join(format_table(t) for t in tables)
    print("\n" + episode_tables)
    summary = paths["summary"].read_text() + "\n" + episode_tables + "\n"  # below the standard tables
    atomic.write_text(paths["summary"], summary)
    plot_episodes(results, f"{args.out}/episodes.png", run_title(title, args, TARGET))
    print("wrote", f"{args.out}/episodes.png")


register(Task("peg", TARGET, main))

if __name__ == "__main__":
    main()
