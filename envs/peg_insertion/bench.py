"""Agent steps per second of the peg-insertion envs under a random policy (for recipes/bench_envs.py)."""

from __future__ import annotations

import time

import numpy as np
import torch


def agent_steps_per_second(
    steps: int = 2000, kind: str = "torchrl", seed: int = 0, cpu_time: bool = False
) -> float:
    """Agent steps/s of a uniform random policy on one thread, resets included.

    kind: "torchrl" (PegInsertionEnv.step / reset, as a collector drives it; the one-hot actions are drawn
    beforehand, as for the others, so the spec's sampler is not timed), "gym" or
    "dm_control" (the bare task). Each agent step runs a whole motion, ~70 physics substeps of 2 ms.
    cpu_time: divide by the process's CPU time instead of wall time (a fairer number on a shared machine).
    """
    from .gym_env import PegInsertionGymEnv
    from .task import load
    from .torchrl_env import PegInsertionEnv

    torch.set_num_threads(1)
    clock = time.process_time if cpu_time else time.perf_counter
    rng = np.random.default_rng(seed)
    actions = rng.integers(0, 5, size=steps)
    if kind == "torchrl":
        env = PegInsertionEnv()
        env.set_seed(seed)
        one_hot = torch.eye(5, dtype=torch.int64)[torch.from_numpy(actions)]
        td = env.reset()
        start = clock()
        for a in one_hot:
            td["action"] = a
            td = env.step(td)["next"]
            if td["done"].item():
                td = env.reset()
        return steps / (clock() - start)
    if kind == "gym":
        env = PegInsertionGymEnv()
        env.reset(seed=seed)
        start = clock()
        for a in actions:
            _, _, terminated, truncated, _ = env.step(int(a))
            if terminated or truncated:
                env.reset()
        return steps / (clock() - start)
    if kind == "dm_control":
        env = load(random=seed)
        env.reset()
        start = clock()
        for a in actions:
            if env.step(int(a)).last():
                env.reset()
        return steps / (clock() - start)
    raise ValueError(f"kind must be 'torchrl', 'gym' or 'dm_control', got {kind!r}")
