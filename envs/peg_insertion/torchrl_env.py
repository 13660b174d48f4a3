"""TorchRL env over the dm_control peg-insertion task, and the failure predicate for DMM."""

from __future__ import annotations

import pickle

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, OneHot, Unbounded
from torchrl.envs import EnvBase

from .task import (
    ACTION_NAMES,
    OBSERVATION_BOUNDS,
    check_action,
    check_force_limit,
    control,
    flat_observation,
    load,
)

BLOCKED_FORCE = 4.0
"""N. A push that ends above this wrist force without inserting is a blocked attempt. With the default
geometry a blocked push reads 8 N (4 degrees off, nearly sunk into the chamfer) to 15 N (flat on the plate),
and an inserted peg about 0 N."""


class PegInsertionEnv(EnvBase):
    """The peg-insertion task as a TorchRL env: one-hot action of 5, one step = one whole wrist motion.

    Keys: "observation" (float32 [3], or [5] with extended_observation: force N, hole index, angle deg[,
    torque N m, depth mm]) and each of those also under its own name ("force", "hole", "angle", ...) as [1];
    "diverged" and "inserted" (bool [1], False at reset); "reward" [1]; "done", "terminated" (the peg went in,
    the physics diverged, or, with ``safety_stop``, a push exceeded ``force_limit``) and "truncated" (step
    budget spent) [1]. The action is one-hot of 5 (ACTION_NAMES), or of 6 with ``guarded_push=True``
    (GUARDED_ACTION_NAMES: rotations and moves without a push, and the push as its own action).

    A step whose physics diverges (see :class:`dmm_rl.envs.peg_insertion.PhysicsDivergenceWarning`) comes out
    with diverged=True, terminated=True (an end of the episode, not bootstrapped), reward -step_cost and the
    last valid observation; :func:`blocked_attempt` counts it as a failure. An insertion is terminated and not
    diverged.

    Keyword arguments go to :func:`dmm_rl.envs.peg_insertion.load` (max_steps, start_angle_range_deg,
    hole_yaw_range_deg, extended_observation, success_depth, success_reward, step_cost, guarded_push,
    force_limit, safety_stop, clearance, chamfer). A push above ``force_limit`` is not priced in the reward:
    :func:`force_above` marks it as a failure.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = PegInsertionEnv(max_steps=5)
        >>> check_env_specs(env)
        >>> td = env.rollout(5, break_when_any_done=False)
        >>> td["next", "observation"].shape
        torch.Size([5, 3])
    """

    def __init__(self, *, device: str | torch.device = "cpu", **load_kwargs) -> None:
        """Build the dm_control environment and the specs."""
        super().__init__(device=device, batch_size=torch.Size([]))
        self._env = load(**load_kwargs)
        self.obs_keys: tuple[str, ...] = tuple(self._env.observation_spec().keys())
        low, high = torch.tensor(OBSERVATION_BOUNDS[: len(self.obs_keys)], dtype=torch.float32).T
        self.observation_spec = Composite(
            observation=Bounded(
                low, high, shape=(len(self.obs_keys),), dtype=torch.float32, device=self.device
            ),
            **{
                key: Bounded(low[i], high[i], shape=(1,), dtype=torch.float32, device=self.device)
                for i, key in enumerate(self.obs_keys)
            },
            diverged=Categorical(n=2, shape=(1,), dtype=torch.bool, device=self.device),
            inserted=Categorical(n=2, shape=(1,), dtype=torch.bool, device=self.device),
            device=self.device,
        )
        self.num_actions = self._env.task.num_actions
        self.action_spec = OneHot(n=self.num_actions, dtype=torch.int64, device=self.device)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=self.device)
        flag = Categorical(n=2, shape=(1,), dtype=torch.bool, device=self.device)
        self.done_spec = Composite(
            done=flag, terminated=flag.clone(), truncated=flag.clone(), device=self.device
        )

    @property
    def dm_env(self) -> control.Environment:
        """The wrapped dm_control Environment (physics at .physics, task at .task)."""
        return self._env

    def _output(
        self,
        observation: dict,
        terminated: bool,
        truncated: bool,
        diverged: bool = False,
        inserted: bool = False,
    ) -> dict:
        """The step or reset entries (observations, diverged, inserted and the done flags) as tensors."""
        # numpy first, then one torch.from_numpy per entry: torch.tensor() costs several times more per call.
        obs = flat_observation(observation).astype(np.float32)
        out = {"observation": torch.from_numpy(obs)}
        for i, key in enumerate(self.obs_keys):
            out[key] = torch.from_numpy(obs[i : i + 1].copy())
        out["diverged"] = torch.from_numpy(np.array([diverged]))
        out["inserted"] = torch.from_numpy(np.array([inserted]))
        out["terminated"] = torch.from_numpy(np.array([terminated]))
        out["truncated"] = torch.from_numpy(np.array([truncated]))
        out["done"] = torch.from_numpy(np.array([terminated or truncated]))
        return out

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        timestep = self._env.reset()
        return TensorDict(
            self._output(timestep.observation, False, False), batch_size=self.batch_size, device=self.device
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = one_hot_to_index(tensordict.get("action"), self.num_actions)
        task = self._env.task
        if task.episode_over:
            raise RuntimeError("the peg-insertion episode is over (done); call reset() before stepping")
        timestep = self._env.step(action)
        out = self._output(timestep.observation, task.terminated, task.truncated, task.diverged, task.success)
        out["reward"] = torch.from_numpy(np.array([timestep.reward], dtype=np.float32))
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def env_state(self) -> dict[str, bytes]:
        """The whole simulation (MuJoCo data, task state and its RNG) as bytes, for checkpoints
        (dmm_rl.runs.checkpoint); a pickle of the dm_control Environment, exact and about 12 MB."""
        return {"dm_env": pickle.dumps(self._env)}

    def load_env_state(self, state: dict[str, bytes]) -> None:
        """Restores :meth:`env_state`."""
        self._env = pickle.loads(state["dm_env"])

    def _set_seed(self, seed: int | None) -> None:
        """Seed the task's start-state generator (start hole, start angle, optional hole yaw)."""
        self._env.task.seed(seed)


def one_hot_to_index(action: torch.Tensor, n: int = len(ACTION_NAMES)) -> int:
    """Index of a one-hot action of ``n`` (5, or 6 with a guarded push; any numeric or bool dtype); raise
    ValueError if it is not one-hot."""
    if not isinstance(action, torch.Tensor) or action.shape != (n,):
        shape = tuple(action.shape) if isinstance(action, torch.Tensor) else type(action).__name__
        raise ValueError(f"peg insertion expects a one-hot action tensor of shape ({n},), got {shape}")
    values = action.detach().cpu().numpy()
    ones = np.flatnonzero(values)
    if len(ones) != 1 or values[ones[0]] != 1:
        raise ValueError(f"peg insertion expects exactly one 1 in the one-hot action, got {action.tolist()}")
    return check_action(int(ones[0]), n)


def blocked_attempt(td: TensorDictBase, threshold: float = BLOCKED_FORCE) -> torch.Tensor:
    """Failure predicate for FailureRecorder: the push ended above `threshold` N without inserting, or the
    step's physics diverged.

    Reads ("next", "force"), ("next", "terminated") and, when present, ("next", "diverged") of a transition
    tensordict of any batch shape and returns a bool tensor of that batch shape: this env terminates on an
    insertion (not diverged) or a divergence (a failure whatever the force). A blocked push on the last,
    truncated step is a failure too: truncation ends the episode, it does not undo the attempt.
    """
    nxt = td.get("next")
    for key in ("force", "terminated"):
        if key not in nxt.keys():
            raise KeyError(
                f"blocked_attempt needs ('next', {key!r}) from PegInsertionEnv; keys: {list(nxt.keys())}"
            )
    force = nxt.get("force").reshape(td.batch_size)
    terminated = nxt.get("terminated").reshape(td.batch_size)
    if "diverged" in nxt.keys():
        diverged = nxt.get("diverged").reshape(td.batch_size)
    else:
        diverged = torch.zeros_like(terminated)
    return ((force > threshold) & ~terminated) | diverged


class force_above:  # noqa: N801 - a predicate factory, named like blocked_attempt
    """Failure predicate for a force limit: the push ended above `limit` N without inserting (a jam on the
    chamfer, a slam onto the plate), or the step's physics diverged.

    The task's reward does not price such a push (a real arm's force limit is a constraint, not a cost).
    Reads ("next", "force") and, when present, ("next", "inserted") and ("next", "diverged"); without
    "inserted" an insertion is a termination that did not diverge (true unless the env has a safety stop).
    A step that did not push reads the free-air force (about 0 N), so it never counts. A class, so that it
    pickles to worker processes; its ``__name__`` (``force_above(10)``) names it in a run's fingerprint.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> nxt = TensorDict({"force": torch.tensor([[14.99], [9.67], [-0.34]]),
        ...                   "inserted": torch.tensor([[False], [False], [True]])}, [3])
        >>> force_above(10.0)(TensorDict({"next": nxt}, [3])).tolist()
        [True, False, False]
    """

    def __init__(self, limit: float) -> None:
        limit = check_force_limit(limit)
        if limit is None:
            raise ValueError("force_above needs a force limit in N, got None")
        self.limit = limit
        self.__name__ = f"force_above({limit:g})"

    def __repr__(self) -> str:
        return self.__name__

    def __eq__(self, other: object) -> bool:
        return isinstance(other, force_above) and other.limit == self.limit

    def __hash__(self) -> int:
        return hash(("force_above", self.limit))

    def __call__(self, td: TensorDictBase) -> torch.Tensor:
        nxt = td.get("next")
        if "force" not in nxt.keys():
            raise KeyError(
                f"force_above needs ('next', 'force') from PegInsertionEnv; keys: {list(nxt.keys())}"
            )
        force = nxt.get("force").reshape(td.batch_size)
        diverged = nxt.get("diverged").reshape(td.batch_size) if "diverged" in nxt.keys() else None
        if "inserted" in nxt.keys():
            inserted = nxt.get("inserted").reshape(td.batch_size)
        else:
            inserted = nxt.get("terminated").reshape(td.batch_size)
            inserted = inserted & ~diverged if diverged is not None else inserted
        failed = (force > self.limit) & ~inserted
        return failed | diverged if diverged is not None else failed
