"""How near is near, on your env: the distances the DMM's kernel sees on a random rollout, to choose sigma or
the state scale before the runs (as highway-env's and MiniGrid's were chosen).

    python recipes/kernel_scale.py --env-factory dmm_rl.envs.lava:lava_gap --failure info:lava --steps 30000
    python recipes/kernel_scale.py --env-id highway-fast-v0 --import highway_env --failure info:crashed

Builds the env as ``dmm-rl compare gym`` does (the same observation rule and state scale: ``--state-scale``),
takes uniformly random actions, and prints the median and the 10% / 90% quantiles, in the memory's units (the
state divided by its scale; actions one-hot), of: a failing pair's distance to its nearest other failing
pair; to its nearest pair of the same action that did not fail; and two random pairs' distance. A kernel of
width ``sigma`` reaches about ``1.18 sigma`` at ``P > 0.5``: a sigma below the failure-to-safe distance and
above the failure-to-failure one tells the two apart. Writes the numbers as JSON (``--out``).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from dmm_rl import atomic
from dmm_rl.experiments.gym import Failure, GymSource, add_env_options, inspect_env, torchrl_env
from dmm_rl.transforms import failure_mask


def nearest(a: torch.Tensor, b: torch.Tensor, exclude_self: bool = False) -> torch.Tensor:
    """Each row of ``a``'s distance to its nearest row of ``b`` (in chunks)."""
    out = []
    for start in range(0, len(a), 512):
        d = torch.cdist(a[start : start + 512], b)
        if exclude_self:
            rows = torch.arange(start, min(start + 512, len(a)))
            d[rows - start, rows] = float("inf")
        out.append(d.min(1).values)
    return torch.cat(out)


def quantiles(x: torch.Tensor) -> dict:
    q = np.quantile(x.numpy(), [0.1, 0.5, 0.9])
    return {"p10": float(q[0]), "median": float(q[1]), "p90": float(q[2]), "n": len(x)}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_env_options(parser)
    parser.add_argument("--steps", type=int, default=20_000, help="random steps (default 20000)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="results/kernel_scale.json")
    args = parser.parse_args()
    failure = Failure.parse(args.failure)
    source = GymSource.from_options(args, failure)
    facts = inspect_env(source, failure, args.state_scale)
    torch.manual_seed(args.seed)
    env = torchrl_env(source)
    env.set_seed(args.seed)
    data = env.rollout(args.steps, break_when_any_done=False)
    states = data["observation"].reshape(len(data), -1)
    if facts.state_scale is not None:
        states = states / torch.tensor(facts.state_scale)
    pairs = torch.cat([states, data["action"].reshape(len(data), -1).float()], -1)
    failed = failure_mask(failure.predicate(), data).reshape(-1)
    fails, safe = pairs[failed], pairs[~failed]
    if len(fails) < 2:
        parser.error(f"{len(fails)} failures in {args.steps} random steps: take more steps")
    picks = torch.randint(len(pairs), (2, min(2000, len(pairs))))
    sample = fails[torch.randperm(len(fails))[:2000]]
    same_action = []
    for row in sample:  # the nearest safe pair of the same action (the pair a kernel must tell apart)
        action = row[states.shape[1] :]
        rows = safe[(safe[:, states.shape[1] :] == action).all(-1)]
        if len(rows):
            same_action.append(torch.cdist(row[None], rows).min())
    report = {
        "env": source.name,
        "observation": facts.observation,
        "state_scale": facts.scale_source,
        "steps": args.steps,
        "failures": int(failed.sum()),
        "failure_to_nearest_failure": quantiles(nearest(fails, fails, exclude_self=True)),
        "failure_to_nearest_safe_same_action": quantiles(torch.stack(same_action)),
        "random_pairs": quantiles((pairs[picks[0]] - pairs[picks[1]]).norm(dim=-1)),
    }
    for name in ("failure_to_nearest_failure", "failure_to_nearest_safe_same_action", "random_pairs"):
        q = report[name]
        print(f"{name:>38}: median {q['median']:.3f}  (10%: {q['p10']:.3f}, 90%: {q['p90']:.3f}; n={q['n']})")
    print(f"{report['failures']} failures in {args.steps} random steps; {facts.observation}")
    print(f"state scale: {facts.scale_source}")
    atomic.write_json(args.out, report)
    print("wrote", args.out)


if __name__ == "__main__":
    main()
