"""The force-limit peg's machine log as transitions: the episodes its failure log was cut from, every step.

    python recipes/peg_transition_log.py --out dmm_rl/experiments/data/peg_machine_transitions.csv

The warm start's failure log (``dmm_rl/experiments/data/peg_machine_log.csv``, imported as ``FORCE_DONOR``)
holds the 201 violations of one ``dmm`` run on seed 100 (6000 frames, the force limit 10 N, the guarded
push, no stop) and nothing else. Recovery RL pretrains its safety critic by TD on logged transitions, safe
ones included; this reruns that donor run (the same config as ``dmm-rl compare peg --force-limit 10
--guarded-push --agents dmm --seeds 100 --frames 6000 --no-stop`` builds) and writes its replay buffer, every
training step in the order collected, as a machine's CSV log in the sensors' units (force N, hole, angle
degrees, the action index; next state the same), with the step's violation mark (the run's failure
predicate) and whether the step ended the episode (terminated, truncated). It compares the violating
rows with the failure log's, row for row, and says how many agree before the first that does not (178 of
201 under today's libraries: the rerun parts from the donor run at frame 2090).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import types
from pathlib import Path

import numpy as np

from dmm_rl.agents import registry
from dmm_rl.comparison.runner import agent_config
from dmm_rl.envs.peg_insertion import PegInsertionEnv, force_above
from dmm_rl.experiments import peg_insertion as peg
from dmm_rl.experiments.recipe import base_config, task_kernel
from dmm_rl.runs.run import build

SENSOR_UNITS = (15.0, 2.0, 44.0)  # the observation times these: force N, hole, angle deg (as the log's)
COLUMNS = ["force_N", "hole", "angle_deg", "action", "violation", "terminated", "truncated"]
NEXT = ["next_force_N", "next_hole", "next_angle_deg"]


def donor_run(seed: int, frames: int):
    """The donor run's trainer, run: ``dmm`` on the force-limit task as the comparison builds it."""
    options = {"guarded_push": True, "force_limit": peg.FORCE_LIMIT, "safety_stop": False}
    args = types.SimpleNamespace(
        frames=frames,
        no_stop=True,
        out="/tmp",
        logger="csv",
        checkpoint_every=None,
        async_collection=False,
        fast=False,
    )
    base = dataclasses.replace(base_config(peg.BASE, args, peg.TARGET), failure=force_above(peg.FORCE_LIMIT))
    base = dataclasses.replace(base, repeat_kernel=task_kernel(peg.FORCE_AGENTS), log_dir=None)
    config = dataclasses.replace(agent_config(base, peg.FORCE_AGENTS["dmm"]), name="dmm", seed=seed)
    config = dataclasses.replace(config, progress=False)
    make_env, make_eval_env = (
        functools.partial(peg.make_env, c, **options) for c in (PegInsertionEnv, peg.FixedStartPeg)
    )
    trainer = build(registry.agent_class(config), config, make_env, make_eval_env)
    result = trainer.run()
    return trainer, result


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", required=True)
    parser.add_argument("--seed", type=int, default=100)
    parser.add_argument("--frames", type=int, default=6000)
    parser.add_argument("--failure-log", default=peg.FORCE_LOG, help="the failure log to check against")
    args = parser.parse_args()
    trainer, result = donor_run(args.seed, args.frames)
    try:
        storage = trainer.agent.buffer.storage
        data = storage[: len(storage)]
    finally:
        trainer.close()
    scale = np.array(SENSOR_UNITS)
    states = data["observation"].double().numpy() * scale
    nxt = data["next"]
    next_states = nxt["observation"].double().numpy() * scale
    actions = data["action"].argmax(-1).numpy()
    flags = {k: nxt[k].reshape(-1).numpy().astype(int) for k in ("terminated", "truncated")}
    violation = force_above(peg.FORCE_LIMIT)(data).reshape(-1).numpy()
    rows = [
        [*(f"{v:.9g}" for v in s), str(a), str(int(f)), str(t), str(u), *(f"{v:.9g}" for v in n)]
        for s, a, f, t, u, n in zip(
            states, actions, violation, flags["terminated"], flags["truncated"], next_states
        )
    ]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow([*COLUMNS, *NEXT])
        writer.writerows(rows)
    with open(args.failure_log, newline="") as f:
        logged = [(tuple(float(v) for v in r[:3]), int(r[3])) for r in list(csv.reader(f))[1:]]
    ours = [(tuple(float(v) for v in r[:3]), int(r[3])) for r, f in zip(rows, violation) if f]
    same = 0  # the violations that are the log's, row for row, before the first that is not
    while same < min(len(ours), len(logged)) and ours[same][1] == logged[same][1]:
        if not np.allclose(ours[same][0], logged[same][0], rtol=0, atol=1e-5):
            break
        same += 1
    print(
        f"{out}: {len(rows)} transitions, {int(violation.sum())} violations, "
        f"{int(flags['terminated'].sum())} terminated, {int(flags['truncated'].sum())} truncated; "
        f"the first {same} violations are {args.failure_log}'s, row for row (of its {len(logged)})"
    )


if __name__ == "__main__":
    main()
