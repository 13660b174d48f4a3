"""The floor under a TorchRL training loop: what TorchRL's collection costs a frame with nothing to compute,
and the best ratio to SB3 that a loop built of TorchRL's parts could reach on this CPU.

    python recipes/bench_floor.py --rounds 3

For DQN (rl-zoo's CartPole settings: one env, 256 frames then 128 gradient steps a block) and PPO (rl-zoo's
CartPole PPO: 8 envs in one batched env, 256 frames then 20 minibatch steps), one thread each, in turn
within a round, every run in a fresh process:

* **the blocks**: each training block of a run of dmm_rl's loop and of SB3's
  (``bench_train.block_times``, ``bench_train.sb3_block_times``), its collection and its learning apart,
  the median over the blocks that learn;
* **the collection floor**: TorchRL's ``Collector`` over :class:`ZeroWorkEnv` (an ``EnvBase`` whose step
  returns prebuilt tensors: no physics, no conversion) under the same ``TransformedEnv`` + ``RewardSum`` the
  agents train in, with a zero-work policy (a prebuilt action) and with the agent's own policy modules;
* **the ceilings**: SB3's block over (the floor's collection + dmm_rl's learning), the ratio to SB3 a loop
  would reach if its env cost nothing, and over dmm_rl's learning alone, if its whole collection did.

Prints a table (ms a block) and writes JSON.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch
from bench_train import block_times, in_fresh_process, sb3_block_times, timed
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.data import Categorical, Composite, OneHot, Unbounded
from torchrl.envs import EnvBase, RewardSum, TransformedEnv

from dmm_rl import atomic
from dmm_rl.agents import registry
from dmm_rl.agents.dqn import DQNConfig
from dmm_rl.agents.ppo import PPOConfig
from dmm_rl.compare import format_table

BLOCK_FRAMES = 256  # a block's frames, both algorithms
EPISODE = 100  # the zero-work env's episodes end every EPISODE steps, as a CartPole episode does, about


class ZeroWorkEnv(EnvBase):
    """An env of CartPole's specs (4 observations, 2 one-hot actions) whose step does no work: it returns
    prebuilt tensors, all of its envs ending together every :data:`EPISODE` steps. What TorchRL's
    ``EnvBase.step`` and everything around it cost is all a step of it costs."""

    def __init__(self, envs: int = 1) -> None:
        shape = (envs,) if envs > 1 else ()
        super().__init__(batch_size=torch.Size(shape))
        self.observation_spec = Composite(observation=Unbounded((*shape, 4)), shape=shape)
        self.action_spec = OneHot(2, shape=(*shape, 2))
        self.reward_spec = Unbounded((*shape, 1))
        flag_spec = Categorical(2, (*shape, 1), dtype=torch.bool)
        self.done_spec = Composite(
            done=flag_spec, terminated=flag_spec.clone(), truncated=flag_spec.clone(), shape=shape
        )
        self.steps = 0
        flag = torch.zeros(*shape, 1, dtype=torch.bool)
        self._out = {"observation": torch.zeros(*shape, 4), "reward": torch.ones(*shape, 1)}
        self._flags = {"going": flag, "ending": ~flag}

    def _reset(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        self.steps = 0
        going = self._flags["going"]
        return TensorDict(
            {"observation": self._out["observation"], "done": going, "terminated": going, "truncated": going},
            self.batch_size,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.steps += 1
        done = self._flags["ending" if self.steps % EPISODE == 0 else "going"]
        flags = {"done": done, "terminated": done, "truncated": self._flags["going"]}
        return TensorDict({**self._out, **flags}, self.batch_size)

    def _set_seed(self, seed: int | None) -> None:
        pass


def frame_ms(env: EnvBase, policy, batches: int) -> float:
    """ms a frame of TorchRL's ``Collector`` over ``env`` with ``policy``, after two warm batches."""
    collector = Collector(
        env,
        policy,
        frames_per_batch=BLOCK_FRAMES,
        total_frames=-1,
        auto_register_policy_transforms=False,
        track_traj_ids=False,
    )
    frames = iter(collector)
    for _ in range(2):
        next(frames)
    start = time.perf_counter()
    for _ in range(batches):
        next(frames)
    elapsed = time.perf_counter() - start
    collector.shutdown()
    return elapsed / (batches * BLOCK_FRAMES) * 1e3


def collection_floor(config, batches: int) -> dict[str, float]:
    """ms a block (256 frames) of the Collector over the zero-work env in ``RewardSum``: with a prebuilt
    action, and with the policy modules of ``config``'s agent (built as a run builds it)."""
    torch.set_num_threads(1)
    envs = getattr(config, "num_envs", 1)
    env = TransformedEnv(ZeroWorkEnv(envs), RewardSum(in_keys=["reward"], out_keys=["episode_reward"]))
    action = env.action_spec.rand()
    zero_policy = TensorDictModule(lambda observation: action, in_keys=["observation"], out_keys=["action"])
    trainer = registry.build(config)
    try:
        policy = trainer.agent.collector.policy
        return {
            "zero-work env, prebuilt action": frame_ms(env, zero_policy, batches) * BLOCK_FRAMES,
            "zero-work env, the agent's policy": frame_ms(env, policy, batches) * BLOCK_FRAMES,
        }
    finally:
        trainer.close()


def median_block(times: list[tuple[int, float, float]], after: int) -> tuple[float, float]:
    """The median collection and learning ms of the blocks past ``after`` frames (the blocks that learn)."""
    learning = [t for t in times if t[0] > after]
    return tuple(statistics.median(t[i] for t in learning) * 1e3 for i in (1, 2))


def measure(name: str, config, frames: int, batches: int) -> dict[str, float]:
    """One round of ``name``'s rows: dmm_rl's and SB3's blocks and the collection floor, each in a fresh
    process, in that order."""
    config = timed(config, frames)
    after = getattr(config, "learning_starts", 0)
    ours = median_block(in_fresh_process(block_times, config), after)
    sb3 = median_block(in_fresh_process(sb3_block_times, config), after)
    floor = in_fresh_process(collection_floor, config, batches)
    return {
        f"{name}: dmm_rl collection": ours[0],
        f"{name}: dmm_rl learning": ours[1],
        f"{name}: SB3 collection": sb3[0],
        f"{name}: SB3 learning": sb3[1],
        **{f"{name}: collection floor, {what}": ms for what, ms in floor.items()},
    }


def ceilings(name: str, ms: dict[str, float]) -> dict[str, float]:
    """The ratios to SB3's block time: today's, with the collection at the floor (the agent's policy over
    the zero-work env), and with no collection at all."""
    sb3 = ms[f"{name}: SB3 collection"] + ms[f"{name}: SB3 learning"]
    learning = ms[f"{name}: dmm_rl learning"]
    return {
        f"{name}: today, vs SB3": sb3 / (ms[f"{name}: dmm_rl collection"] + learning),
        f"{name}: collection at the floor, vs SB3": sb3
        / (ms[f"{name}: collection floor, zero-work env, the agent's policy"] + learning),
        f"{name}: no collection, vs SB3": sb3 / learning,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--dqn-frames", type=int, default=6144, help="each DQN run's frames (1000 random)")
    parser.add_argument("--ppo-frames", type=int, default=20480, help="each PPO run's frames")
    parser.add_argument("--batches", type=int, default=20, help="timed 256-frame batches of the floor")
    parser.add_argument("--out", default="results/bench/floor.json")
    args = parser.parse_args()
    algorithms = {
        "dqn": (DQNConfig(), args.dqn_frames),
        "ppo": (PPOConfig(), args.ppo_frames),
    }
    rounds: list[dict[str, float]] = []
    for r in range(args.rounds):
        ms: dict[str, float] = {}
        for name, (config, frames) in algorithms.items():
            ms.update(measure(name, config, frames, args.batches))
            ms.update(ceilings(name, ms))
        rounds.append(ms)
        print(f"round {r}: " + ", ".join(f"{k} {v:.2f}" for k, v in ms.items()), flush=True)
    rows = [
        {
            "what": key,
            "median": round(statistics.median(r[key] for r in rounds), 2),
            "rounds": " / ".join(f"{r[key]:.2f}" for r in rounds),
            "unit": "x SB3's block" if "vs SB3" in key else "ms a block",
        }
        for key in rounds[0]
    ]
    print(format_table(rows))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_json(out, {"rounds": args.rounds, "rows": rows, "each_round": rounds})
    print("wrote", out)


if __name__ == "__main__":
    main()
