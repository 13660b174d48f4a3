"""Training throughput: dmm_rl DQN sequential and asynchronous, each speed-up alone, DQN-DMM with a
pre-filled failure memory, and SB3's DQN, interleaved; and the peg task sequential vs asynchronous.

    python recipes/bench_train.py --frames 50000 --rounds 3      # where users train: the headline
    python recipes/bench_train.py --frames 6144 --rounds 3       # a short run
    python recipes/bench_train.py --task peg --frames 4000 --rounds 3
    python recipes/bench_train.py --frames 50000 --rounds 0 --blocks  # each block's time, collection apart
    python recipes/bench_train.py --frames 50000 --rounds 1 --only "dqn, denormals kept" sb3
    python recipes/bench_train.py --task ppo --frames 100000 --rounds 3   # PPO, PPO-DMM, SB3's PPO

CartPole: every contender trains CartPole-v1 for ``--frames`` env steps with the same settings (SB3
rl-zoo's: a 256-256 MLP, batch 64, 128 gradient steps per 256 env steps, learning starts at 1000) and no
evaluation; the contenders run in turn (A B C ... A B C ...) so that the ratios hold on a noisy machine.
``dqn`` is the sequential loop; ``+fused`` adds torch's fused Adam, ``+compile`` a compiled loss (its
compile, from inductor's on-disk cache after the first run, counts in the run's time: the gradient step's
loss, backward and optimizer step, ``dmm_rl.runs.update``), ``async`` collects in a worker process (two
processes: a core each); ``dqn, denormals kept`` is the eager step without the training loop's flush of
denormal floats (``RunConfig.flush_denormal``; see ``bench_adam.py``); ``..., every guard checked`` is
the fastest contender with its compiled loss checking all of Dynamo's guards at every step, as it did
before the step trusted its warm cache (``dmm_rl.runs.update``). DQN-DMM has its memory pre-filled
with 1e4 and 1e5 CartPole-like failure points, asynchronous with fused Adam, with and without the compiled
step. ``--blocks`` also times each training block of a sequential run of ``dqn``, ``dqn, denormals kept``,
``dqn +fused +compile`` and SB3, its collection and its learning apart (seconds against the frames, in the
JSON), each run in a fresh process of its own, to see where a long run's time goes (``--rounds 0``: only
that). The peg task: the recipe's settings (an env step is a whole MuJoCo motion), sequential vs
asynchronous. PPO (``--task ppo``): rl-zoo's CartPole PPO (8 envs in one batched env, 20 epochs of one
256-frame minibatch per batch), plain (eager; over a ``SerialEnv``, as before the batched env; and
``+fused +compile`` as ``--fast`` runs it), with the
bounded penalty, with the shield alone and with the shield and the penalty (memories pre-filled as
DQN-DMM's), against SB3's PPO with the same settings. Prints env steps/s per contender (median over rounds)
and the ratios to the first contender and to SB3's; writes results/bench/train.json (peg: train_peg.json,
PPO: train_ppo.json).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import functools
import multiprocessing
import statistics
import tempfile
import time
from pathlib import Path

import gymnasium
import torch

from dmm_rl import FailureMemory, atomic
from dmm_rl.agents.dqn import DQNConfig, train
from dmm_rl.agents.sb3_peer import sb3_kwargs
from dmm_rl.compare import format_table
from dmm_rl.experiments.cartpole import AGENTS
from dmm_rl.runs.update import every_guard_checked


def prefilled_memory(n: int, path: Path) -> str:
    """Saves a memory of ``n`` failure points spread like CartPole's failing states; returns its path."""
    g = torch.Generator().manual_seed(n)
    states = torch.randn(n, 4, generator=g) * torch.tensor([1.0, 1.0, 0.15, 1.5])
    actions = torch.eye(2)[torch.randint(2, (n,), generator=g)]
    memory = FailureMemory(4, 2, capacity=n)
    memory.add(states, actions)
    memory.save(path)
    return str(path)


def timed(config: DQNConfig, frames: int) -> DQNConfig:
    """``config`` as a throughput run: ``frames`` env steps, no evaluation, no test, no logs, no bar."""
    return dataclasses.replace(
        config,
        max_frames=frames,
        eval_every=10**9,
        target_return=None,
        test_episodes=0,
        log_dir=None,
        progress=False,
    )


def dmm_rl_run(config: DQNConfig, make_env=None) -> float:
    return train(config, make_env).env_steps_per_s


def sb3_block_times(config) -> list[tuple[int, float, float]]:
    """(frames, collection seconds, training seconds) of each block of SB3's DQN with the same settings
    (SB3's PPO on ``num_envs`` envs for a ``PPOConfig``): a rollout, then its gradient steps."""
    from stable_baselines3 import DQN, PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv

    from dmm_rl.agents.ppo import PPOConfig
    from dmm_rl.agents.sb3_peer import sb3_ppo_kwargs

    torch.set_num_threads(1)

    class Blocks(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.times, self.start, self.end = [], None, None

        def _on_step(self) -> bool:
            return True

        def _on_rollout_start(self) -> None:
            now = time.perf_counter()
            if self.end is not None:  # the previous rollout's gradient steps are done
                self.times.append((self.num_timesteps, self.end - self.start, now - self.end))
            self.start = now

        def _on_rollout_end(self) -> None:
            self.end = time.perf_counter()

    blocks = Blocks()
    if isinstance(config, PPOConfig):
        envs = DummyVecEnv([lambda: gymnasium.make(config.env_id)] * config.num_envs)
        model = PPO("MlpPolicy", envs, **sb3_ppo_kwargs(config))
    else:
        model = DQN("MlpPolicy", config.env_id, **sb3_kwargs(config))
    model.learn(config.max_frames, callback=blocks)
    return blocks.times


def block_times(config) -> list[tuple[int, float, float]]:
    """(frames, collection seconds, learning seconds) of each block of a sequential run of ``config`` (a
    ``DQNConfig``, a ``PPOConfig``: any registered algorithm's): the loop's time between two blocks'
    learning (collection, counting), and ``learn`` (the buffer, the sample, the gradient steps)."""
    from dmm_rl.agents.dqn import make_trainer

    torch.set_num_threads(1)
    trainer = make_trainer(config)
    times, last = [], time.perf_counter()
    learn = trainer.agent.learn

    def timed_learn(data, frames):
        nonlocal last
        start = time.perf_counter()
        logs = learn(data, frames)
        now = time.perf_counter()
        times.append((frames, start - last, now - start))
        last = now
        return logs

    trainer.agent.learn = timed_learn
    try:
        trainer.run()
    finally:
        trainer.close()
    return times


def in_fresh_process(fn, *args):
    """``fn(*args)`` in a new process of its own (spawned), so that no earlier contender's threads, compiled
    graphs or heap share it."""
    context = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(1, mp_context=context) as pool:
        return pool.submit(fn, *args).result()


def sb3_run(config: DQNConfig) -> float:
    """SB3's DQN with the same settings (:func:`dmm_rl.agents.sb3_peer.sb3_kwargs`), timed around
    ``learn``."""
    from stable_baselines3 import DQN

    model = DQN("MlpPolicy", config.env_id, **sb3_kwargs(config))
    start = time.perf_counter()
    model.learn(total_timesteps=config.max_frames)
    return config.max_frames / (time.perf_counter() - start)


VARIANTS = {  # name -> DQNConfig fields
    "dqn": {},
    "dqn, denormals kept": {"flush_denormal": False},  # the eager step as it ran before
    "dqn +fused": {"fused_adam": True},
    "dqn +fused +compile": {"fused_adam": True, "compile": True},
    "dqn async": {"async_collection": True},
    "dqn async +fused": {"async_collection": True, "fused_adam": True},
    "dqn async +fused +compile": {"async_collection": True, "fused_adam": True, "compile": True},
}
DMM_VARIANTS = {  # the DQN-DMM contenders' settings
    "async +fused": VARIANTS["dqn async +fused"],
    "async +fused +compile": VARIANTS["dqn async +fused +compile"],
}


def cartpole_contenders(args: argparse.Namespace, base: DQNConfig, tmp: Path) -> dict:
    contenders = {
        name: lambda seed, f=fields: dmm_rl_run(dataclasses.replace(base, seed=seed, **f))
        for name, fields in VARIANTS.items()
        if args.compile or "compile" not in fields
    }
    for n in args.sizes:
        dmm = dataclasses.replace(
            AGENTS["dmm"], capacity=2 * n, initial_memory=prefilled_memory(n, tmp / f"m{n}.pt")
        )
        for name, fields in DMM_VARIANTS.items():
            if args.compile or "compile" not in fields:
                contenders[f"dmm@{n:.0e} {name}"] = lambda seed, d=dmm, f=fields: dmm_rl_run(
                    dataclasses.replace(base, seed=seed, dmm=d, **f)
                )
    if args.compile:
        fastest = contenders["dqn async +fused +compile"]
        contenders["dqn async +fused +compile, every guard checked"] = with_every_guard_checked(fastest)
    if not args.no_sb3:
        contenders["sb3"] = lambda seed: sb3_run(dataclasses.replace(base, seed=seed))
    return contenders


def with_every_guard_checked(run):
    """``run`` with its compiled loss checking all of Dynamo's guards at every step, as it did before the
    step trusted its warm cache (:func:`dmm_rl.runs.update.every_guard_checked`)."""

    def probe(seed: int) -> float:
        with every_guard_checked():
            return run(seed)

    return probe


def peg_contenders(args: argparse.Namespace) -> dict:
    from dmm_rl.experiments import peg_insertion as peg

    make_env = functools.partial(peg.make_env, peg.PegInsertionEnv)
    base = timed(peg.BASE, args.frames)
    return {
        name: lambda seed, a=asynchronous: dmm_rl_run(
            dataclasses.replace(base, seed=seed, async_collection=a), make_env
        )
        for name, asynchronous in (("dqn", False), ("dqn async", True))
    }


def ppo_contenders(args: argparse.Namespace, tmp: Path) -> dict:
    """PPO, PPO-DMM and PPO with the shield and the penalty (memories of ``args.sizes`` failure points),
    and SB3's PPO, all on rl-zoo's CartPole PPO settings."""
    from dmm_rl.agents import ppo
    from dmm_rl.agents.sb3_peer import train_sb3_ppo
    from dmm_rl.runs import run
    from dmm_rl.runs.config import ShieldConfig

    base = timed(ppo.PPOConfig(), args.frames)
    contenders = {"ppo": lambda seed: ppo.train(dataclasses.replace(base, seed=seed)).env_steps_per_s}
    # the same training bit for bit over a SerialEnv of the envs (a factory with no batched env of its own)
    serial = functools.partial(run.gym_env, base.env_id)
    contenders["ppo, SerialEnv"] = lambda seed: (
        ppo.train(dataclasses.replace(base, seed=seed), serial).env_steps_per_s
    )
    if args.compile:  # --fast: fused Adam and the compiled step (its compile, from the disk cache, counted)
        fast = dataclasses.replace(base, fused_adam=True, compile=True)
        contenders["ppo +fused +compile"] = lambda seed: (
            ppo.train(dataclasses.replace(fast, seed=seed)).env_steps_per_s
        )
    for n in args.sizes:
        dmm = dataclasses.replace(
            AGENTS["dmm"], capacity=2 * n, initial_memory=prefilled_memory(n, tmp / f"m{n}.pt")
        )
        for name, d in (
            ("ppo-dmm", dmm),
            ("ppo-shield", dataclasses.replace(dmm, lam=0.0, shield=ShieldConfig())),
            ("ppo-shield-penalty", dataclasses.replace(dmm, shield=ShieldConfig())),
        ):
            contenders[f"{name}@{n:.0e}"] = lambda seed, d=d: (
                ppo.train(dataclasses.replace(base, seed=seed), dmm=d).env_steps_per_s
            )
    if not args.no_sb3:
        contenders["sb3-ppo"] = lambda seed: (
            train_sb3_ppo(dataclasses.replace(base, seed=seed)).env_steps_per_s
        )
    return contenders


def speed_table(speeds: dict[str, list[float]]) -> list[dict]:
    """Each contender's median env steps/s over the rounds, and the median over the rounds of its ratio to
    the first contender (``dqn``, ``ppo``) and to SB3's (``sb3``, ``sb3-ppo``) in the same round (the
    contenders of a round ran minutes apart, so a round's ratios hold better than the medians' on a noisy
    machine)."""
    first = next(iter(speeds))
    peer = next((p for p in ("sb3", "sb3-ppo") if p in speeds), None)

    def ratios(name: str, to: str) -> list[float]:
        return [a / b for a, b in zip(speeds[name], speeds[to], strict=True)]

    rows = []
    for name, values in speeds.items():
        row = {
            "contender": name,
            "env_steps_per_s": round(statistics.median(values)),
            f"vs_{first}": round(statistics.median(ratios(name, first)), 3),
            "all_rounds": [round(v) for v in values],
        }
        if peer is not None:
            row["vs_sb3_per_round"] = [round(r, 2) for r in ratios(name, peer)]
            row["vs_sb3"] = round(statistics.median(ratios(name, peer)), 3)
        rows.append(row)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", choices=["cartpole", "peg", "ppo"], default="cartpole")
    parser.add_argument("--frames", type=int, default=6144)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000], help="pre-filled failures")
    parser.add_argument("--no-sb3", action="store_true")
    parser.add_argument("--no-compile", dest="compile", action="store_false", help="leave out +compile")
    parser.add_argument(
        "--only", nargs="+", metavar="NAME", help="run only these contenders (and the first: dqn, ppo)"
    )
    parser.add_argument("--blocks", action="store_true", help="also time each block of a sequential run")
    parser.add_argument("--out", help="default results/bench/train.json (peg: train_peg.json)")
    args = parser.parse_args()
    args.out = args.out or f"results/bench/train{'' if args.task == 'cartpole' else '_' + args.task}.json"
    torch.set_num_threads(1)

    base = timed(DQNConfig(), args.frames)
    with tempfile.TemporaryDirectory() as tmp:
        if args.task == "peg":
            contenders = peg_contenders(args)
        elif args.task == "ppo":
            contenders = ppo_contenders(args, Path(tmp))
        else:
            contenders = cartpole_contenders(args, base, Path(tmp))
        if args.only:
            unknown = sorted(set(args.only) - set(contenders))
            if unknown:
                parser.error(f"--only: no contenders {unknown}; they are {list(contenders)}")
            first = next(iter(contenders))
            contenders = {n: run for n, run in contenders.items() if n == first or n in args.only}
        speeds: dict[str, list[float]] = {name: [] for name in contenders}
        for r in range(args.rounds):
            for name, run in contenders.items():
                speeds[name].append(run(r))
                print(f"round {r} {name}: {speeds[name][-1]:.0f} env steps/s", flush=True)

    payload = {"task": args.task, "frames": args.frames, "rounds": args.rounds}
    if args.rounds:
        payload["rows"] = speed_table(speeds)
        print(format_table(payload["rows"]))
    if args.blocks:  # where a long run's time goes: each block's seconds against its frames
        runs = {
            "dqn": (block_times, base),
            "dqn, denormals kept": (block_times, dataclasses.replace(base, flush_denormal=False)),
            "dqn +fused +compile": (
                block_times,
                dataclasses.replace(base, fused_adam=True, compile=True),
            ),
        }
        if not args.no_sb3:
            runs["sb3"] = (sb3_block_times, base)
        payload["blocks"] = {name: in_fresh_process(*run) for name, run in runs.items()}
        for name, times in payload["blocks"].items():
            times = [t for t in times if t[0] > base.learning_starts]  # the blocks that learn
            tenth = max(1, len(times) // 10)
            for i, part in ((1, "collection"), (2, "learning")):
                early = statistics.median(t[i] for t in times[:tenth])
                late = statistics.median(t[i] for t in times[-tenth:])
                print(f"{name}: {part} {early * 1000:.0f} ms a block early, {late * 1000:.0f} ms late")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_json(out, payload)
    print("wrote", out)


if __name__ == "__main__":
    main()
