"""What learned keys cost: a memory keyed by an MLPKeys metric against the same memory in raw states.

Per memory size N (1e4, 1e5 by default), states ~ N(0, 1) of ``--state-dim`` (4: CartPole; 25: highway's
Kinematics), one-hot actions of 2, the ``max`` aggregate, sigma 0.3, one CPU thread, the memory's
``"auto"`` path (the index where it pays). Three timings per row, the median of ``--repeats`` calls:

* ``step``: the shield's query of one collection step, every action of one state;
* ``block``: a DQN training block's penalty, the taken action of 8192 sampled transitions;
* ``rekey``: ``update_metric`` (a trained encoder copied in, every point keyed again, the index dropped)
  and the first ``block`` after it, which rebuilds the index.

    python recipes/bench_keys.py                      # -> results/bench/keys.json
    python recipes/bench_keys.py --state-dim 25 --out results/bench/keys_highway.json
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

from dmm_rl import FailureMemory, atomic
from dmm_rl.metrics import MLPKeys

BLOCK = 64 * 128  # DQN's batch x updates per block (rl-zoo's CartPole settings)


def timed(fn, repeats: int) -> float:
    """Median milliseconds per call."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def memory_of(n: int, state_dim: int, metric: MLPKeys | None) -> FailureMemory:
    g = torch.Generator().manual_seed(0)
    memory = FailureMemory(state_dim, 2, sigma=0.3, capacity=n, aggregate="max", metric=metric)
    memory.add(torch.randn(n, state_dim, generator=g), torch.eye(2)[torch.randint(2, (n,), generator=g)])
    return memory


def bench(n: int, state_dim: int, key_dim: int, repeats: int) -> list[dict]:
    g = torch.Generator().manual_seed(1)
    queries = (
        torch.randn(1, state_dim, generator=g),  # one state of a collection step, every action
        torch.randn(BLOCK, state_dim, generator=g),  # a training block's states, the taken action
        torch.eye(2)[torch.randint(2, (BLOCK,), generator=g)],
    )
    metric = MLPKeys(state_dim, key_dim, hidden=(64,))
    return [
        timings(memory_of(n, state_dim, None), "raw", queries, repeats),
        timings(memory_of(n, state_dim, metric), "keys", queries, repeats),
    ]


def timings(memory: FailureMemory, name: str, queries: tuple, repeats: int) -> dict:
    one, states, taken = queries
    every = torch.eye(2)[None]
    memory.penalty(states, taken)  # the index built, where it pays
    row = {
        "memory": name,
        "n": len(memory),
        "state_dim": memory.state_dim,
        "path": memory.penalty_path,
        "step_ms": timed(lambda: memory.penalty(one, every), repeats),
        "block_ms": timed(lambda: memory.penalty(states, taken), repeats),
    }
    if memory.metric is not None:
        encoder = memory.metric.encoder()

        def rekey_and_block() -> None:
            memory.update_metric(encoder)
            memory.penalty(states, taken)

        row["rekey_ms"] = timed(lambda: memory.update_metric(encoder), repeats)
        row["rekey_then_block_ms"] = timed(rekey_and_block, repeats)
    return row


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000])
    parser.add_argument("--state-dim", type=int, default=4)
    parser.add_argument("--key-dim", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", default="results/bench/keys.json")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rows = [row for n in args.sizes for row in bench(n, args.state_dim, args.key_dim, args.repeats)]
    print("| memory | N | path | step ms | block ms | rekey ms | rekey + block ms |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        rekey = f"{r['rekey_ms']:.1f}" if "rekey_ms" in r else ""
        both = f"{r['rekey_then_block_ms']:.1f}" if "rekey_ms" in r else ""
        print(
            f"| {r['memory']} | {r['n']:.0e} | {r['path']} | {r['step_ms']:.2f} | {r['block_ms']:.1f} | "
            f"{rekey} | {both} |"
        )
    meta = {"python": sys.version.split()[0], "torch": torch.__version__, "machine": platform.machine()}
    atomic.write_json(Path(args.out), {"meta": meta, "args": vars(args), "rows": rows})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
