"""Peg insertion: a MuJoCo / dm_control stand-in for the DMM paper's robot arm (section III.C).

A square peg on a three-joint wrist must find the square hole (among square, circle, triangle) and an angle at
which it goes in. Each action runs one whole motion (lift, move or rotate, slow push down); the observation
is the wrist's force after the push settles, the hole index and the commanded angle. A step whose physics
diverges ends the episode as a failure, with a `PhysicsDivergenceWarning`.

- `load()`: the dm_control Environment (suite style: `Physics`, `PegInsertion` task, peg_insertion.xml).
- `PegInsertionEnv`: TorchRL env, one-hot action of 5 (6 with `guarded_push`); failure predicates
  `blocked_attempt` (every push that does not insert) and `force_above(limit)` (a push above a force limit,
  which the reward does not price).
- `PegInsertionGymEnv`: gymnasium env (id "dmm_rl/PegInsertion-v0").
- `agent_steps_per_second()`: the benchmark of agent steps/s.
"""

from .bench import agent_steps_per_second
from .gym_env import PegInsertionGymEnv
from .task import (
    ACTION_NAMES,
    GUARDED_ACTION_NAMES,
    HOLE_NAMES,
    OBSERVATION_SCALE,
    PegInsertion,
    Physics,
    PhysicsDivergenceWarning,
    get_model_and_assets,
    load,
)
from .torchrl_env import BLOCKED_FORCE, PegInsertionEnv, blocked_attempt, force_above, one_hot_to_index

__all__ = [
    "ACTION_NAMES",
    "BLOCKED_FORCE",
    "GUARDED_ACTION_NAMES",
    "HOLE_NAMES",
    "OBSERVATION_SCALE",
    "PegInsertion",
    "PegInsertionEnv",
    "PegInsertionGymEnv",
    "Physics",
    "PhysicsDivergenceWarning",
    "agent_steps_per_second",
    "blocked_attempt",
    "force_above",
    "get_model_and_assets",
    "load",
    "one_hot_to_index",
]
