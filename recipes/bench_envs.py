"""Env steps per second of dmm_rl's environments, native (batched TorchRL) and through TorchRL's GymEnv.

    python recipes/bench_envs.py                  # all cases, one thread; table + results/bench/envs.json
    python recipes/bench_envs.py --cases shower peg --min-time 0.2

Each mode times one way of stepping an env, counting env steps (calls x sub-envs):

- ``_step``: ``env._step(td)`` on a fixed tensordict: the dynamics and the output TensorDict alone, no TorchRL
  bookkeeping, no resets.
- ``step``: ``env.step(td)``: adds TorchRL's checks, done completion and the ``"next"`` nesting; no resets.
- ``step_and_maybe_reset``: the collector's loop (``step``, ``step_mdp``, reset of the done sub-envs), with a
  fixed random action per sub-env set before each call.
- ``rollout``: ``env.rollout(100, break_when_any_done=False)`` with random actions drawn from the action spec
  each step, including auto-resets and stacking the trajectory.

A new env is one more :class:`BenchCase` in :data:`CASES`: a name, a ``batch size -> EnvBase`` factory and the
batch sizes to time (a gymnasium id wrapped in ``GymEnv`` is unbatched: batch size 1).
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
import torchrl
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, GymEnv

import dmm_rl  # noqa: F401  (registers the gymnasium ids)
from dmm_rl import atomic
from dmm_rl.envs.peg_insertion import PegInsertionEnv
from dmm_rl.envs.shower import ShowerEnv

MODES = ("_step", "step", "step_and_maybe_reset", "rollout")


@dataclass(frozen=True)
class BenchCase:
    """One env to time: ``make_env(batch_size)`` builds it for each of ``batch_sizes``."""

    name: str
    make_env: Callable[[int], EnvBase]
    batch_sizes: tuple[int, ...]
    modes: tuple[str, ...] = MODES


CASES: list[BenchCase] = [
    BenchCase("shower", lambda b: ShowerEnv(batch_size=[b]), (1, 64, 4096)),
    # the same without the per-step check of the action's values (validate_actions=False)
    BenchCase(
        "shower-novalidate",
        lambda b: ShowerEnv(batch_size=[b], validate_actions=False),
        (1, 4096),
        modes=("_step", "step"),
    ),
    BenchCase("shower-gym", lambda b: GymEnv("dmm_rl/Shower-v0"), (1,)),  # ShowerGymEnv through GymEnv
    # Peg insertion: one unbatched MuJoCo env, one env step = one agent action (a whole wrist motion, tens of
    # physics substeps). Only the modes that reset: stepping a fixed tensordict reaches the episode's end
    # (insertion or 30 actions), after which the env refuses to step.
    BenchCase("peg", lambda b: PegInsertionEnv(), (1,), modes=("step_and_maybe_reset", "rollout")),
]


def _time_calls(fn: Callable[[], object], min_time: float) -> tuple[int, float]:
    """Calls ``fn`` in doubling chunks until ``min_time`` seconds have passed; returns (calls, seconds)."""
    calls, chunk, start = 0, 1, time.perf_counter()
    while True:
        for _ in range(chunk):
            fn()
        calls += chunk
        elapsed = time.perf_counter() - start
        if elapsed >= min_time:
            return calls, elapsed
        chunk *= 2


def _make_loop(env: EnvBase, mode: str, rollout_steps: int) -> tuple[Callable[[], object], int]:
    """Returns a zero-argument callable for ``mode`` and the number of steps of one call per sub-env."""
    td = env.reset()
    action = env.full_action_spec.rand()
    td.update(action)
    if mode == "_step":
        return lambda: env._step(td), 1
    if mode == "step":
        return lambda: env.step(td), 1
    if mode == "step_and_maybe_reset":
        state = {"td": td}

        def loop() -> TensorDictBase:
            state["td"].update(action)
            _, state["td"] = env.step_and_maybe_reset(state["td"])
            return state["td"]

        return loop, 1
    if mode == "rollout":
        return lambda: env.rollout(rollout_steps, break_when_any_done=False), rollout_steps
    raise ValueError(f"unknown mode {mode!r}; choose from {MODES}")


def bench_case(case: BenchCase, *, min_time: float, repeats: int, rollout_steps: int) -> list[dict]:
    """Times every (batch size, mode) of ``case``; env steps/s is the median over ``repeats``."""
    rows = []
    for batch_size in case.batch_sizes:
        env = case.make_env(batch_size)
        env.set_seed(0)
        n_envs = max(1, env.batch_size.numel())
        for mode in case.modes:
            fn, steps_per_call = _make_loop(env, mode, rollout_steps)
            _time_calls(fn, min_time / 4)  # warm-up
            rates, per_call = [], []
            for _ in range(repeats):
                calls, seconds = _time_calls(fn, min_time)
                rates.append(calls * steps_per_call * n_envs / seconds)
                per_call.append(seconds / calls)
            rows.append(
                {
                    "env": case.name,
                    "batch_size": n_envs,
                    "mode": mode,
                    "env_steps_per_s": statistics.median(rates),
                    "us_per_call": 1e6 * statistics.median(per_call),
                    "steps_per_call": steps_per_call,
                    "repeats": repeats,
                }
            )
        env.close()
    return rows


def _print_table(rows: Sequence[dict]) -> None:
    header = f"{'env':<22}{'batch':>7}  {'mode':<22}{'env steps/s':>14}{'us/call':>12}"
    print(header)
    print("-" * len(header))
    for r in rows:
        print(
            f"{r['env']:<22}{r['batch_size']:>7}  {r['mode']:<22}{r['env_steps_per_s']:>14.3g}"
            f"{r['us_per_call']:>12.1f}"
        )


def main(argv: Sequence[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", nargs="*", help="case names to run (default: all)")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1: one core)")
    parser.add_argument("--min-time", type=float, default=0.3, help="seconds per measurement (default 0.3)")
    parser.add_argument("--repeats", type=int, default=3, help="measurements per entry; the median is kept")
    parser.add_argument("--rollout-steps", type=int, default=100, help="steps per rollout call (default 100)")
    parser.add_argument("--out", type=Path, default=Path("results/bench/envs.json"))
    args = parser.parse_args(argv)

    torch.set_num_threads(args.threads)
    cases = [c for c in CASES if not args.cases or c.name in args.cases]
    if not cases:
        parser.error(f"no case matches {args.cases}; cases: {[c.name for c in CASES]}")
    rows = []
    for case in cases:
        rows += bench_case(
            case, min_time=args.min_time, repeats=args.repeats, rollout_steps=args.rollout_steps
        )
    _print_table(rows)
    payload = {
        "meta": {
            "torch": torch.__version__,
            "torchrl": torchrl.__version__,
            "threads": torch.get_num_threads(),
            "device": "cpu",
            "machine": platform.machine(),
            "processor": platform.processor(),
            "min_time_s": args.min_time,
            "rollout_steps": args.rollout_steps,
            "command": "python recipes/bench_envs.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        },
        "results": rows,
    }
    atomic.write_json(args.out, payload)
    print(f"wrote {args.out}")
    return payload


if __name__ == "__main__":
    main()
