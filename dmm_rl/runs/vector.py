"""Several copies of a task's env stepped as one batched env, where the task's factory can give one.

An algorithm that steps ``n`` envs together (PPO) asks :func:`batched_envs` for them. A factory with a
``batched(n)`` method gives its own batched env (:class:`GymFactory`: gymnasium's synchronous vector env
in one TorchRL ``GymWrapper``, batch ``[n]``, one TensorDict a step for all the envs); any other factory's
envs go into TorchRL's ``SerialEnv`` (an env per copy, stepped one after the other). The two give the same
data bit for bit: :class:`VectorGymEnv` seeds its envs as ``SerialEnv.set_seed`` seeds its own, and its
vector env does not reset by itself (gymnasium's ``AutoresetMode.DISABLED``), so that the step at a
termination or truncation returns the final observation as ``("next", "observation")`` and the collector
resets the envs that ended, as it resets a ``SerialEnv``'s.

Examples:
    >>> env = GymFactory("CartPole-v1").batched(4)
    >>> _ = env.set_seed(0)
    >>> env.rollout(3, break_when_any_done=False).batch_size
    torch.Size([4, 3])
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium
import torch
from torchrl.envs import DoubleToFloat, EnvBase, GymEnv, GymWrapper, SerialEnv, TransformedEnv


class VectorGymEnv(GymWrapper):
    """TorchRL's ``GymWrapper`` over gymnasium's synchronous vector env of ``env_id`` (``num_envs`` copies,
    batch ``[num_envs]``), seeded as a ``SerialEnv`` of as many ``GymEnv(env_id)`` is.

    Args:
        env_id: a registered gymnasium id.
        num_envs: how many copies.

    The vector env's autoreset is off (``AutoresetMode.DISABLED``): the step that ends an episode returns
    its final observation, and TorchRL's partial reset (``"_reset"``, the vector env's ``reset_mask``)
    starts the next one, as a ``SerialEnv`` does.
    """

    def __init__(self, env_id: str, num_envs: int, **kwargs) -> None:
        vector = gymnasium.make_vec(
            env_id,
            num_envs=num_envs,
            vectorization_mode="sync",
            vector_kwargs={"autoreset_mode": gymnasium.vector.AutoresetMode.DISABLED},
        )
        super().__init__(vector, **kwargs)
        self.env_id, self.vector = env_id, vector
        self.seeds: list[int | None] = []

    def set_seed(self, seed: int | None = None, static_seed: bool = False) -> int | None:
        """Seeds copy ``i`` with the ``i``-th seed of TorchRL's chain from ``seed`` (what ``SerialEnv``
        gives its ``i``-th env: ``EnvBase.set_seed`` returns the next seed of the chain) and resets them all
        with those seeds; returns the seed after the last, as ``SerialEnv`` does."""
        self.seeds = []
        for _ in range(self.batch_size[0]):
            seed = super().set_seed(seed, static_seed)  # _set_seed records each copy's seed
        self.reset(seed=list(self.seeds))
        for env, copy_seed in zip(self.vector.envs, self.seeds, strict=True):
            # unused by TorchRL (the policy acts), but the vector env drew entropy-seeded generators for
            # the first copy's spaces: seeded, a checkpoint's envs are the same in every run
            env.action_space.seed(copy_seed)
            env.observation_space.seed(copy_seed)
        return seed

    def _set_seed(self, seed: int | None) -> None:
        self.seeds.append(seed)

    def env_state(self) -> list:
        """The copies' gymnasium envs (their episodes in progress and ``np_random``), for a checkpoint
        (:func:`dmm_rl.runs.checkpoint.env_state` pickles them). The vector env keeps nothing else between
        steps once the envs that ended are reset, as the collector resets them after each step."""
        return list(self.vector.envs)

    def load_env_state(self, state: list) -> None:
        """Puts :meth:`env_state`'s envs (unpickled copies) in place of the copies."""
        if not all(isinstance(env, gymnasium.Env) for env in state):  # e.g. a SerialEnv's saved states
            raise ValueError(f"{self.env_id}: not the state of a VectorGymEnv's envs (gymnasium envs).")
        if len(state) != len(self.vector.envs):
            copies = len(self.vector.envs)
            raise ValueError(f"{self.env_id}: a state of {len(state)} envs for {copies} copies.")
        self.vector.envs[:] = state


def float32_observations(env: EnvBase) -> EnvBase:
    """``env``, its float64 observations (MuJoCo's) as float32 for the networks."""
    if any(spec.dtype == torch.float64 for spec in env.observation_spec.values(True, True)):
        return TransformedEnv(env, DoubleToFloat())
    return env


class GymFactory:
    """The factory of a gymnasium id's TorchRL env (the run's default): one ``GymEnv(env_id)`` when called
    (float32 observations), and :meth:`batched` for ``n`` copies in one :class:`VectorGymEnv`. Pickles (a
    collector worker builds its envs with it)."""

    def __init__(self, env_id: str) -> None:
        self.env_id = env_id

    def __call__(self) -> EnvBase:
        return float32_observations(GymEnv(self.env_id))

    def batched(self, n: int) -> EnvBase:
        """``n`` copies of the env in one batched env (batch ``[n]``)."""
        return float32_observations(VectorGymEnv(self.env_id, n))

    def __repr__(self) -> str:
        return f"GymFactory({self.env_id!r})"


def batched_envs(make_env: Callable[[], EnvBase], n: int) -> EnvBase:
    """``n`` copies of ``make_env()`` stepped together: the factory's own batched env where it has a
    ``batched(n)`` method, else a ``SerialEnv`` of them; one ``make_env()`` for ``n == 1``."""
    if n == 1:
        return make_env()
    batched = getattr(make_env, "batched", None)
    return batched(n) if batched is not None else SerialEnv(n, make_env)


def single_env_factory(env: EnvBase) -> Callable[[], EnvBase] | None:
    """The factory of one copy of a batched env built by :func:`batched_envs`: a ``SerialEnv``'s, or a
    :class:`VectorGymEnv`'s (under its transforms) as a :class:`GymFactory`; None for anything else."""
    if isinstance(env, SerialEnv):
        return env.create_env_fn[0]
    while isinstance(env, TransformedEnv):
        env = env.base_env
    return GymFactory(env.env_id) if isinstance(env, VectorGymEnv) else None
