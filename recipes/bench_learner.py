"""Where the learner's time goes: each part of a compiled run's learning timed, asynchronous and sequential,
and the compiled update alone, trusting its warm cache and checking every guard.

    python recipes/bench_learner.py                 # 30k frames per run, 2 rounds, 4 turns of 500 updates
    python recipes/bench_learner.py --frames 50000 --rounds 3

CartPole, SB3 rl-zoo's settings (as ``bench_train.py``), fused Adam and the compiled step (``--fast``). Each
run is timed by wrapping the parts of its loop: the learner's block (``DQN.learn``), its updates
(``GradientStep``), the replay buffer's ``sample`` and ``extend``, the exploration schedule's step and, in the
asynchronous run, the wait for the collection worker's next batch; the medians are over the blocks that learn.
The two runs take turns going first (round 0 asynchronous first, round 1 sequential first, ...): the first run
in a process measured slower updates than the later ones. Then the compiled update alone
(``bench_overhead.py``'s), trusting its warm cache and checking every guard, in turns of 500 updates. Prints
the tables and writes results/bench/learner.json.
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


def median_of(values: list) -> float | None:
    """The median of the values that were measured (a sequential run has no wait for a worker)."""
    measured = [v for v in values if v is not None]
    return round(statistics.median(measured), 3) if measured else None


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
    parser.add_argument("--rounds", type=int, default=2, help="rounds of the two runs, order alternating")
    parser.add_argument("--turns", type=int, default=4)
    parser.add_argument("--out", default="results/bench/learner.json")
    args = parser.parse_args()
    torch.set_num_threads(1)

    base = dataclasses.replace(timed(DQNConfig(), args.frames), fused_adam=True, compile=True)
    contenders = [
        ("async +fused +compile", dataclasses.replace(base, async_collection=True)),
        ("+fused +compile (sequential)", base),
    ]
    runs = []
    for round_ in range(args.rounds):
        order = contenders if round_ % 2 == 0 else contenders[::-1]
        for place, (name, config) in enumerate(order):
            runs.append({"run": name, "round": round_, "place in process": place, **run_parts(config)})
    print(format_table(runs))
    medians = [
        {
            "run": name,
            **{
                key: median_of([r[key] for r in runs if r["run"] == name])
                for key in runs[0]
                if key not in ("run", "round", "place in process")
            },
        }
        for name, _ in contenders
    ]
    print(format_table(medians))
    alone = update_alone(args.turns, 500)
    print(format_table([{"compiled update alone": k, "ms per update": v} for k, v in alone.items()]))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_json(
        out,
        {
            "frames": args.frames,
            "rounds": args.rounds,
            "runs": runs,
            "medians": medians,
            "update_alone": alone,
        },
    )
    print("wrote", out)


if __name__ == "__main__":
    main()
