"""The shield's per-step cost: a CartPole env step with and without a shield, by points in memory.

Each step of a shielded env computes ``P(s', a)`` of every action of the next state (the mask), on the
memory's own path (dense below the index's crossover, the tiled index above it). Measured on one thread:
the median over ``--rounds`` of the mean time of ``--steps`` random-action steps of
``TransformedEnv(GymEnv("CartPole-v1"), Compose(FailureRecorder(m), <shield>))`` against the same env
without the shield, with N points spread over CartPole's state space (4-D, scaled as the recipes scale it;
2 one-hot actions). Three shields, one column each:

- ``kernel``: :class:`~dmm_rl.FailureShield` on N failures (the rule on ``P(s, a)``);
- ``rate``: :class:`~dmm_rl.transforms.RateShield` on N failures and N visits (two kernel sums a step; a run
  of 1e5 frames ends with 1e5 visits);
- ``white``: the kernel shield behind :class:`~dmm_rl.transforms.RunningStateScale` (a new scale every 1000
  steps, which drops the index and the cached partials: their rebuild is in the mean).

    python recipes/bench_shield.py            # N = 0, 1e3, 1e4, 1e5 -> results/bench/shield.json
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from pathlib import Path

import torch
from torchrl.envs import Compose, GymEnv, TransformedEnv

from dmm_rl import FailureMemory, FailureRecorder, FailureShield, atomic
from dmm_rl.transforms import RateShield, RunningStateScale

SCALE = (2.4, 3.0, 0.21, 3.0)


def memory_of(n: int, aggregate: str = "max", seed: int = 0) -> FailureMemory:
    """N points spread over CartPole's states (about the failure bounds), one-hot actions of 2."""
    g = torch.Generator().manual_seed(seed)
    memory = FailureMemory(4, 2, sigma=0.3, aggregate=aggregate, state_scale=SCALE, capacity=max(n, 1))
    states = torch.randn(n, 4, generator=g) * torch.tensor(SCALE) / 2
    memory.add(states, torch.eye(2)[torch.randint(2, (n,), generator=g)])
    return memory


def step_ms(env: TransformedEnv, steps: int, rounds: int) -> float:
    """Median over ``rounds`` of the mean ms per random-action step (auto-reset at the episodes' ends)."""
    env.set_seed(0)
    td = env.reset()
    times = []
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(steps):
            _, td = env.step_and_maybe_reset(env.rand_action(td))
        times.append((time.perf_counter() - start) / steps * 1000)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[0, 1_000, 10_000, 100_000])
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--out", type=Path, default=Path("results/bench/shield.json"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = []
    print(f"{'points':>7} {'path':>8} {'plain ms/step':>13} {'kernel ms':>9} {'rate ms':>8} {'white ms':>8}")
    for n in args.sizes:
        memory = memory_of(n)
        failures, visits = memory_of(n, "sum"), memory_of(n, "sum", seed=1)
        whitened = memory_of(n)
        envs = {
            "plain": TransformedEnv(GymEnv("CartPole-v1"), FailureRecorder(memory)),
            "kernel": TransformedEnv(
                GymEnv("CartPole-v1"), Compose(FailureRecorder(memory), FailureShield(memory, learn=False))
            ),
            "rate": TransformedEnv(
                GymEnv("CartPole-v1"),
                Compose(FailureRecorder(failures), RateShield(failures, visits, learn=False)),
            ),
            "white": TransformedEnv(
                GymEnv("CartPole-v1"),
                Compose(
                    RunningStateScale(whitened),
                    FailureRecorder(whitened),
                    FailureShield(whitened, learn=False),
                ),
            ),
        }
        times = {name: step_ms(env, args.steps, args.rounds) for name, env in envs.items()}
        row = {"points": n, "path": memory.penalty_path, "plain_ms": times["plain"]}
        row.update({f"{name}_ms": times[name] - times["plain"] for name in ("kernel", "rate", "white")})
        rows.append(row)
        print(
            f"{n:>7} {row['path']:>8} {row['plain_ms']:>13.3f} {row['kernel_ms']:>9.3f} "
            f"{row['rate_ms']:>8.3f} {row['white_ms']:>8.3f}",
            flush=True,
        )
    meta = {
        "command": "python recipes/bench_shield.py",
        "setting": "CartPole-v1, random actions, state scale (2.4, 3, 0.21, 3), sigma 0.3, max, 1 thread",
        "learn": "False (no weakening, no visits added: the mask alone; the memories do not grow)",
        "columns": "ms per step the shield adds over the plain env: kernel, rate (N failures + N visits, "
        "sum), white (kernel behind RunningStateScale, every 1000 steps)",
        "torch": torch.__version__,
        "machine": platform.processor() or platform.machine(),
    }
    atomic.write_json(args.out, {"meta": meta, "rows": rows})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
