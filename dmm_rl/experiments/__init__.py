"""The paper's three experiments as runnable comparisons, each a task that registers itself.

A task module defines its agents (DQN, the DQN-DMM variants, peers), its training settings, its envs, what
counts as solved and as a failure, and a ``main(argv)`` that runs agents x seeds and writes the report;
it ends with ``register(Task(...))``. ``dmm-rl compare TASK ...`` and the scripts in ``recipes/`` call these.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass

# The tasks shipped here, imported on first use (the peg task loads MuJoCo).
BUILTIN = {
    "cartpole": "dmm_rl.experiments.cartpole",
    "shower": "dmm_rl.experiments.shower",
    "peg": "dmm_rl.experiments.peg_insertion",
    "pendulum": "dmm_rl.experiments.pendulum",
    "double-pendulum": "dmm_rl.experiments.pendulum",
    "gym": "dmm_rl.experiments.gym",
    "highway": "dmm_rl.experiments.highway",
}


@dataclass(frozen=True)
class Task:
    """A registered comparison: its name, its solve threshold (to judge saved runs again; None: it has none,
    or it depends on the env, as for ``gym``) and its command."""

    name: str
    target: float | None
    main: Callable[[Sequence[str] | None], None]


TASKS: dict[str, Task] = {}


def register(task: Task) -> Task:
    """Makes ``task`` known to ``dmm-rl compare`` and ``python -m dmm_rl.compare --task``."""
    TASKS[task.name] = task
    return task


def names() -> list[str]:
    """Every task's name, the built-in ones first."""
    return list(dict.fromkeys([*BUILTIN, *TASKS]))


def load(name: str) -> Task:
    """The task called ``name`` (importing a built-in one on first use)."""
    if name not in TASKS and name in BUILTIN:
        importlib.import_module(BUILTIN[name])
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; the tasks are {names()}.")
    return TASKS[name]
