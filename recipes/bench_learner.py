"""Where the learner's time goes: each part of a compiled run's learning timed, asynchronous and sequential,
and the compiled update alone, trusting its warm cache and checking every guard.

    python recipes/bench_learner.py                 # 30k frames per run, 4 turns of 500 updates
    python recipes/bench_learner.py --frames 50000

CartPole, SB3 rl-zoo's settings (as ``bench_train.py``), fused Adam and the compiled step (``--fast``). Each
run is timed by wrapping the parts of its loop: the learner's block (``DQN.learn``), its updates
(``GradientStep``), the replay buffer's ``sample`` and ``extend``, the exploration schedule's step and, in the
asynchronous run, the wait for the collection worker's next batch; the medians are over the blocks that
learn. Then the compiled update alone (``bench_overhead.py``'s), trusting its warm cache and checking every
guard, in turns of 500 updates. Prints the tables and writes results/bench/learner.json.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import functools
import statistics
import time
from pathlib import Path

import torch
from bench_overhead import collector_frame, dqnloss_update, warmed
from bench_train import timed

from dmm_rl import atomic
from dmm_rl.agents.dqn import DQNConfig, make_trainer
from dmm_rl.compare import format_table
from dmm_rl.runs import async_collection, update


def timing(times: list[float], fn):
    """``fn``, appending the seconds of each call to ``times``."""

    @functools.wraps(fn)
    def timed_fn(*args, **kwargs):
        start = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            times.append(time.perf_counter() - start)

    return timed_fn


def run_parts(config: DQNConfig) -> dict:
    """One run of ``config`` with its learner's parts timed: env steps/s and each part's median ms."""
    times: dict[str, list[float]] = collections.defaultdict(list)
    patched = [
        (update.GradientStep, "__call__"),
        (async_collection.AsyncCollection, "_receive"),
    ]
    saved = [(cls, name, getattr(cls, name)) for cls, name in patched]
    update.GradientStep.__call__ = timing(times["update"], update.GradientStep.__call__)
    wait = timing(times["wait for the worker"], async_collection.AsyncCollection._receive)
    async_collection.AsyncCollection._receive = wait
    try:
        trainer = make_trainer(config)
        agent = trainer.agent
        agent.learn = timing(times["block (learn)"], agent.learn)
        agent.collected = timing(times["exploration step"], agent.collected)
        agent.buffer.sample = timing(times["sample"], agent.buffer.sample)
        agent.buffer.extend = timing(times["extend"], agent.buffer.extend)
        try:
            result = trainer.run()
        finally:
            trainer.close()
    finally:
        for cls, name, fn in saved:
            setattr(cls, name, fn)
    blocks = len(times["sample"])  # the blocks that learn
    row = {"env_steps_per_s": round(result.env_steps_per_s)}
    for part, values in times.items():
        last = values[-blocks * config.updates_per_batch :] if part == "update" else values[-blocks:]
        row[f"{part} ms"] = round(1000 * statistics.median(last), 3) if last else None
    return row


def update_alone(turns: int, calls: int) -> dict:
    """The compiled update (fused Adam), trusting its warm cache and checking every guard, in interleaved
    turns of ``calls``: the median ms per update of each."""
    trainer = make_trainer(timed(DQNConfig(), 10**6))
    try:
        fill = collector_frame(trainer.agent)
        for _ in range(10):
            fill()
        contenders = {
            "trusting its warm cache": warmed(dqnloss_update(trainer.agent, fused=True, compiled=True), 10),
            "every guard checked": warmed(
                dqnloss_update(trainer.agent, fused=True, compiled=True, every_guard=True), 10
            ),
        }
        ms: dict[str, list[float]] = {name: [] for name in contenders}
        for _ in range(turns):
            for name, fn in contenders.items():
                start = time.perf_counter()
                for _ in range(calls):
                    fn()
                ms[name].append(1000 * (time.perf_counter() - start) / calls)
    finally:
        trainer.close()
    return {name: round(statistics.median(v), 3) for name, v in ms.items()}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--frames", type=int, default=30_000)
    parser.add_argument("--turns", type=int, default=4)
    parser.add_argument("--out", default="results/bench/learner.json")
    args = parser.parse_args()
    torch.set_num_threads(1)

    base = dataclasses.replace(timed(DQNConfig(), args.frames), fused_adam=True, compile=True)
    runs = [
        {"run": "async +fused +compile", **run_parts(dataclasses.replace(base, async_collection=True))},
        {"run": "+fused +compile (sequential)", **run_parts(base)},
    ]
    print(format_table(runs))
    alone = update_alone(args.turns, 500)
    print(format_table([{"compiled update alone": k, "ms per update": v} for k, v in alone.items()]))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_json(out, {"frames": args.frames, "runs": runs, "update_alone": alone})
    print("wrote", out)


if __name__ == "__main__":
    main()
