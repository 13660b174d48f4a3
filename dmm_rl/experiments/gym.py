"""Any gymnasium environment as a comparison: your own env on the command line, with every task's outputs.

    dmm-rl compare gym --env-id LunarLander-v3 --agents dqn dmm sb3 --num-seeds 5 --frames 100000
    dmm-rl compare gym --env-id highway-fast-v0 --import highway_env --failure info:crashed
    dmm-rl compare gym --env-factory my_project.envs:make_arm --failure "cost>0" --target 200

The env is a registered gymnasium id (``--env-id``; ``--import MODULE`` first imports a plugin package that
registers it), a dm_control suite task (``--env-id dmc:DOMAIN/TASK``: TorchRL's ``DMControlEnv``) or a
factory ``module:function`` returning a gymnasium or a TorchRL env (``--env-factory``). What a failure is
(``--failure``): ``terminated`` (terminated and not truncated, the default; a random rollout before the runs
names the terminations that look like goals), ``info:KEY`` (the step's ``info[KEY]`` is true, e.g.
highway-env's ``info:crashed``), ``reward<X`` (a reward below X: the cliff of ``CliffWalking-v1`` with
``--max-episode-steps 200``, an illegal move of ``Taxi-v4``) or ``cost>X`` (a ``cost`` above X: the entry
TorchRL's Safety-Gymnasium wrapper writes, read from the info when the env keeps it there). Solved = a greedy
evaluation mean at ``--target`` (default: the env spec's ``reward_threshold``; none: no solve measures).
Observations follow one rule (:mod:`dmm_rl.experiments.observations`: dicts concatenated, Discrete one-hot,
images scaled to [0, 1] and flattened or sent to a ConvNet, Tuple and Text refused), stated in the run's
title with the DMM's state scale (``--state-scale``, default ``auto``: half the range of each bounded value).
A run that raises leaves its traceback in ``<out>/errors/``; the others go on.

A discrete action space gets the DQN agents (``dqn``, ``sb3``, ``dmm``: the bounded penalty, max, sigma 0.3,
lam 0.5, which is trap-free only where every step's reward exceeds lam; ``dmm-explore``: failure-aware
exploration), a continuous one the SAC agents (``sac``, ``sac-dmm``). The defaults are the
:class:`~dmm_rl.agents.dqn.DQNConfig` / :class:`~dmm_rl.agents.sac.SACConfig` ones (SB3 rl-zoo's CartPole DQN;
SAC's usual); ``--set NAME=VALUE`` changes any of their fields (``--set lr=5e-4 gamma=0.8 hidden=(256,256)``).
Bad input (an unknown or deprecated id, with the close matches or its successor; a plugin that does not
import; an info key the env never writes, on a short random rollout; a threshold that is not a number; an
observation the agents cannot take) is refused before any run starts.
"""

from __future__ import annotations

import ast
import contextlib
import dataclasses
import difflib
import functools
import importlib
import math
import re
import sys
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import gymnasium
import numpy as np
import torch
from torchrl.data import Composite, OneHot, Unbounded
from torchrl.envs import (
    Compose,
    DoubleToFloat,
    EnvBase,
    GymWrapper,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.gym_like import BaseInfoDictReader

from dmm_rl.agents import dqn, fear, lagrangian, sac
from dmm_rl.agents.lagrangian import LagrangianConfig
from dmm_rl.agents.sb3_peer import train_sb3
from dmm_rl.comparison.runner import Agent, Peer
from dmm_rl.experiments import Task, register
from dmm_rl.experiments.observations import ObservationPlan, choose_entries
from dmm_rl.experiments.recipe import (
    PPO_NAMES,
    base_config,
    compare,
    parse_options,
    positive_int,
    ppo_agents,
    task_parser,
)
from dmm_rl.runs.config import DMMConfig, RunConfig, ShieldConfig
from dmm_rl.transforms.predicates import (
    Predicate,
    cost_above,
    flagged,
    reward_below,
    terminated_not_truncated,
)

CHECK_STEPS = 500  # random steps of the rollout that checks the failure rule before any run
CHECK_SECONDS = 10.0  # ... or fewer, for a slow env (highway-env's steps run at tens a second)


@contextlib.contextmanager
def quiet_glfw() -> Iterator[None]:
    """dm_control probes GLFW for rendering when it loads; without a display GLFW warns, though nothing here
    renders (a user's ``MUJOCO_GL`` still picks a renderer)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", module="glfw")
        yield


@dataclass(frozen=True)
class Failure:
    """What a failure is, as the command line says it: ``terminated``, ``info:KEY``, ``reward<X``, ``cost>X``;
    a :meth:`predicate` for the TorchRL agents and :meth:`of_step` for gymnasium steps (the SB3 peer)."""

    kind: str = "terminated"  # "terminated", "info", "reward" or "cost"
    key: str | None = None  # the info key ("info"), "cost" for "cost"
    threshold: float | None = None

    @classmethod
    def parse(cls, text: str) -> Failure:
        """The failure of ``text``, or a ValueError saying the four forms."""
        text = text.strip()
        if text == "terminated":
            return cls()
        if text.startswith("info:") and len(text) > len("info:"):
            return cls("info", text[len("info:") :])
        found = re.fullmatch(r"(reward)\s*<\s*(\S+)|(cost)\s*>\s*(\S+)", text)
        if found:
            kind, number = (found[1], found[2]) if found[1] else (found[3], found[4])
            try:
                threshold = float(number)
            except ValueError:
                threshold = math.nan
            if not math.isfinite(threshold):
                raise ValueError(f"--failure {text!r}: the threshold {number!r} is not a finite number.")
            return cls(kind, "cost" if kind == "cost" else None, threshold)
        raise ValueError(
            f"--failure {text!r}: say 'terminated', 'info:KEY' (info[KEY] true), 'reward<X' or 'cost>X'."
        )

    def __str__(self) -> str:
        if self.kind == "info":
            return f"info:{self.key}"
        if self.kind in ("reward", "cost"):
            return f"{self.kind}{'<' if self.kind == 'reward' else '>'}{self.threshold:g}"
        return "terminated"

    @property
    def info_key(self) -> str | None:
        """The info entry the TorchRL env must read into its data (None: it reads none)."""
        return self.key

    def predicate(self) -> Predicate:
        """The failure of a transition tensordict (:mod:`dmm_rl.transforms.predicates`)."""
        if self.kind == "info":
            return flagged(("next", self.key))
        if self.kind == "reward":
            return reward_below(self.threshold)
        if self.kind == "cost":
            return cost_above(self.threshold)
        return terminated_not_truncated

    def of_step(self, terminated: bool, truncated: bool, reward: float, info: dict) -> bool:
        """The failure of one gymnasium step (what the SB3 peer counts)."""
        if self.kind == "info":
            return bool(info.get(self.key, False))
        if self.kind == "reward":
            return reward < self.threshold
        if self.kind == "cost":
            return float(info.get("cost", 0.0)) > self.threshold
        return bool(terminated and not truncated)


@dataclass(frozen=True)
class GymSource:
    """Where a user's env comes from (picklable, so that worker processes build the same one): a gymnasium
    id, a dm_control suite task (``dmc:DOMAIN/TASK``) or a ``module:function`` factory, the plugin modules to
    import first, the observation entries the agents see (one key or several; None: all), and the info
    entries to read into the data."""

    env_id: str | None = None
    factory: str | None = None
    imports: tuple[str, ...] = ()
    observation_key: str | tuple[str, ...] | None = None
    info_keys: tuple[str, ...] = ()
    max_episode_steps: int | None = None  # a time limit for an env registered without one

    @classmethod
    def from_options(cls, args, failure: Failure) -> GymSource:
        """The source the options of :func:`add_env_options` name; the failure's info entry is read."""
        return cls(
            env_id=args.env_id,
            factory=args.env_factory,
            imports=tuple(args.imports),
            observation_key=args.observation_key,
            info_keys=(failure.info_key,) if failure.info_key else (),
            max_episode_steps=args.max_episode_steps,
        )

    @property
    def name(self) -> str:
        return self.env_id or self.factory or "?"

    @property
    def observation_keys(self) -> tuple[str, ...] | None:
        """The chosen observation entries, in their order (None: all)."""
        if not self.observation_key:
            return None
        keys = self.observation_key
        return (keys,) if isinstance(keys, str) else tuple(keys)

    @property
    def dm_control(self) -> tuple[str, str] | None:
        """(domain, task) of a ``dmc:DOMAIN/TASK`` id, else None."""
        if self.env_id is None or not self.env_id.startswith(DMC_PREFIX):
            return None
        domain, _, task = self.env_id[len(DMC_PREFIX) :].partition("/")
        return domain, task


DMC_PREFIX = "dmc:"


def _function(path: str) -> Callable:
    module, _, name = path.partition(":")
    if not module or not name:
        raise ValueError(f"--env-factory {path!r}: give it as module:function.")
    try:
        function = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as err:
        raise ValueError(f"--env-factory {path!r}: {type(err).__name__}: {err}") from None
    if not callable(function):
        raise ValueError(f"--env-factory {path!r}: {name} is not callable.")
    return function


def gymnasium_env(source: GymSource) -> gymnasium.Env | EnvBase:
    """The user's env as made (a gymnasium env, or whatever the factory returns; TorchRL's ``DMControlEnv``
    for a ``dmc:`` id), plugins imported first; a gymnasium env's ``Dict`` observation narrowed to the chosen
    entries (what SB3 sees too)."""
    for module in source.imports:
        try:
            importlib.import_module(module)
        except ImportError as err:
            raise ValueError(
                f"--import {module}: it does not import ({type(err).__name__}: {err})."
            ) from None
    if source.dm_control is not None:
        return dm_control_env(*source.dm_control, source.env_id)
    if source.factory is not None:
        env = _function(source.factory)()
        if source.max_episode_steps is not None and isinstance(env, gymnasium.Env):
            env = gymnasium.wrappers.TimeLimit(env, source.max_episode_steps)
    else:
        env = _registered_env(source)
    if isinstance(env, gymnasium.Env):
        try:
            return choose_entries(env, source.observation_keys)
        except ValueError:
            env.close()
            raise
    return env


def _registered_env(source: GymSource) -> gymnasium.Env:
    limit = {} if source.max_episode_steps is None else {"max_episode_steps": source.max_episode_steps}
    try:
        return gymnasium.make(source.env_id, **limit)
    except gymnasium.error.DeprecatedEnv as err:
        newer = re.search(r"`([^`]+)` instead", str(err))
        use = f": use {newer[1]}" if newer else f" ({err})"
        raise ValueError(f"--env-id {source.env_id}: out of date, gymnasium deprecated it{use}.") from None
    except gymnasium.error.Error as err:
        close = difflib.get_close_matches(source.env_id, list(gymnasium.registry), n=5, cutoff=0.5)
        hint = f"; close matches: {', '.join(close)}" if close else ""
        plugin = "" if source.imports else " (a plugin's id needs --import PACKAGE)"
        raise ValueError(f"--env-id {source.env_id}: not a registered gymnasium id{plugin}{hint}.") from err


def dm_control_env(domain: str, task: str, name: str | None = None) -> EnvBase:
    """TorchRL's ``DMControlEnv(domain, task)`` of dm_control's suite (nothing renders, so GLFW's warning
    about a missing display is not shown), or a ValueError naming the close matches."""
    with quiet_glfw():
        from dm_control import suite
        from torchrl.envs import DMControlEnv

    tasks = [f"{d}/{t}" for d, t in suite.ALL_TASKS]
    if f"{domain}/{task}" not in tasks:
        close = difflib.get_close_matches(f"{domain}/{task}", tasks, n=5, cutoff=0.5)
        hint = f"close matches: {', '.join(close)}" if close else f"the domains: {sorted(suite._DOMAINS)}"
        raise ValueError(f"--env-id {name or domain + '/' + task}: not a dm_control suite task; {hint}.")
    with quiet_glfw():
        return DMControlEnv(domain, task)


class InfoEntries(BaseInfoDictReader):
    """Reads info entries into the data as tensors of their specs (a missing entry reads as the spec's zero).
    TorchRL's ``default_info_dict_reader`` wants numpy values, as vectorised envs give; a plain gymnasium
    env's info holds Python bools and floats (highway-env's ``crashed``)."""

    def __init__(self, keys: Sequence[str]) -> None:
        specs = {k: Unbounded((), dtype=torch.float32 if k == "cost" else torch.bool) for k in keys}
        self._spec = Composite(specs, shape=[])

    def __call__(self, info_dict: dict, tensordict):
        for key, spec in self._spec.items():
            value = info_dict.get(key)
            tensordict.set(key, spec.zero() if value is None else torch.as_tensor(value, dtype=spec.dtype))
        return tensordict

    @property
    def info_spec(self) -> Composite:
        return self._spec


def _wrapped_env(source: GymSource) -> EnvBase:
    """The user's env as a TorchRL env, with the info entries ``source.info_keys`` in its data."""
    env = gymnasium_env(source)
    if isinstance(env, gymnasium.Env):
        env = GymWrapper(env)
        if source.info_keys:
            env.set_info_dict_reader(InfoEntries(source.info_keys))
    if not isinstance(env, EnvBase):
        raise ValueError(
            f"{source.name}: the factory returned {type(env).__name__}, not a gymnasium or TorchRL env."
        )
    return env


def _with_observation(env: EnvBase, source: GymSource, plan: ObservationPlan) -> TransformedEnv:
    """``env`` with ``plan``'s transforms, float64 actions and rewards as float32 (dm_control's), and a
    TorchRL env's time limit."""
    transforms = plan.transforms()
    doubles = {
        "in_keys": ["reward"] if env.reward_spec.dtype == torch.float64 else [],
        "in_keys_inv": ["action"] if env.action_spec.dtype == torch.float64 else [],
    }
    if doubles["in_keys"] or doubles["in_keys_inv"]:
        transforms.append(DoubleToFloat(**doubles))
    if source.max_episode_steps is not None and not isinstance(env, GymWrapper):
        transforms.append(StepCounter(source.max_episode_steps))
    return TransformedEnv(env, Compose(*transforms), auto_unwrap=True)


def torchrl_env(source: GymSource) -> EnvBase:
    """The user's env as the agents see it: a TorchRL env with a flat float32 ``"observation"`` (and a
    large image's ``"pixels"``) by the rule of :mod:`dmm_rl.experiments.observations`, the info entries
    ``source.info_keys`` in its data, and its own keys."""
    env = _wrapped_env(source)
    try:
        plan = ObservationPlan.of(env, source.observation_keys, source.info_keys)
    except ValueError:
        env.close()
        raise
    return _with_observation(env, source, plan)


@dataclass(frozen=True)
class EnvFacts:
    """What the comparison needs to know of the env, read once before any run starts."""

    discrete: bool
    gymnasium: bool  # a gymnasium env (SB3 can run it), not a TorchRL one
    state_scale: tuple[float, ...] | None
    scale_source: str
    reward_threshold: float | None
    observation: str = ""  # the observation rule as it applies (for the title)
    pixels: bool = False  # a large image goes to a ConvNet
    notes: tuple[str, ...] = ()  # what the user should know before the runs (e.g. goals counted as failures)


def inspect_env(source: GymSource, failure: Failure, state_scale: Sequence[str]) -> EnvFacts:
    """Builds the env once and checks it: its action space, its observation (entries, bounds), and the
    failure rule on a random rollout of up to :data:`CHECK_STEPS` steps: the failure's info entry is
    written, and a termination that looks like a goal reached is named when ``terminated`` counts it."""
    raw = gymnasium_env(source)
    env = None
    try:
        base = _wrapped_env(source)
        plan = ObservationPlan.of(base, source.observation_keys, source.info_keys)
        env = _with_observation(base, source, plan)
        action_spec = env.action_spec
        discrete = action_spec.domain == "discrete"
        if discrete and (type(action_spec) is not OneHot):  # MultiOneHot subclasses OneHot
            raise ValueError(
                f"{source.name}: discrete actions of {type(action_spec).__name__} (shape "
                f"{tuple(action_spec.shape)}) are not supported: the agents take one Discrete action space."
            )
        notes = check_failure(raw, env, failure)
        scale, how = _state_scale(plan, state_scale)
        threshold = getattr(getattr(raw, "spec", None), "reward_threshold", None)
    finally:
        if env is not None:
            env.close()
        if isinstance(raw, gymnasium.Env):
            raw.close()
    return EnvFacts(
        discrete,
        isinstance(raw, gymnasium.Env),
        scale,
        how,
        threshold,
        plan.describe(),
        plan.pixels is not None,
        tuple(notes),
    )


@dataclass(frozen=True)
class Rollout:
    """What a short random rollout saw: the info keys, and each step's reward and end."""

    steps: int
    info_keys: frozenset[str]
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray


def random_rollout(raw, env: EnvBase, stop_at_key: str | None = None) -> Rollout:
    """Up to :data:`CHECK_STEPS` random steps (or :data:`CHECK_SECONDS`, for a slow env) on the gymnasium
    env ``raw`` (its info dicts), else on the TorchRL ``env``; stops once ``stop_at_key`` is seen."""
    if not isinstance(raw, gymnasium.Env):
        data = env.rollout(CHECK_STEPS // 2, break_when_any_done=False)["next"]
        return Rollout(
            data.numel(),
            frozenset(data.keys()),
            data["reward"].reshape(-1).numpy(),
            data["terminated"].reshape(-1).numpy(),
            data["truncated"].reshape(-1).numpy(),
        )
    seen: set[str] = set()
    rewards, terminated, truncated = [], [], []
    _, info = raw.reset(seed=0)
    seen |= set(info)
    start = time.perf_counter()
    while len(rewards) < CHECK_STEPS and time.perf_counter() - start < CHECK_SECONDS:
        _, reward, term, trunc, info = raw.step(raw.action_space.sample())
        seen |= set(info)
        rewards.append(float(reward))
        terminated.append(bool(term))
        truncated.append(bool(trunc))
        if stop_at_key is not None and stop_at_key in seen:
            break
        if term or trunc:
            _, info = raw.reset()
            seen |= set(info)
    return Rollout(
        len(rewards), frozenset(seen), np.array(rewards), np.array(terminated), np.array(truncated)
    )


def check_failure(raw, env: EnvBase, failure: Failure) -> list[str]:
    """The failure rule against a random rollout: a ValueError for an info entry the env never writes;
    for ``terminated``, a note (one line) where terminations end with a reward at least every other step's
    (goals reached, it seems, which ``terminated`` would count as failures)."""
    if failure.info_key is None and failure.kind != "terminated":
        return []
    rollout = random_rollout(raw, env, stop_at_key=failure.info_key)
    key = failure.info_key
    if key is not None:
        if key not in rollout.info_keys:
            where = "info" if isinstance(raw, gymnasium.Env) else "data"
            raise ValueError(
                f"--failure {failure}: the env never wrote {where}[{key!r}] in {rollout.steps} random steps "
                f"(its {where} keys: {sorted(rollout.info_keys)})."
            )
        return []
    note = goal_note(rollout)
    return [note] if note else []


def goal_note(rollout: Rollout) -> str | None:
    """One line when some terminations look like goals: their reward exceeds every other step's, or equals
    it where that is negative (an episode that ends stops a cost, as MountainCar's goal does)."""
    ends = rollout.terminated & ~rollout.truncated
    others = ~ends
    if not ends.any() or not others.any():
        return None
    best_other = rollout.rewards[others].max()
    end_rewards = rollout.rewards[ends]
    goals = (end_rewards > best_other) | ((end_rewards == best_other) & (best_other < 0))
    if not goals.any():
        return None
    return (
        f"note: {int(goals.sum())} of the {int(ends.sum())} terminations in {rollout.steps} random steps "
        f"ended with a reward of {end_rewards[goals].max():g}, at least any other step's ({best_other:g}): "
        "goals reached, it seems, and --failure terminated counts each as a failure; if so, say what a "
        "failure is with --failure 'reward<X', info:KEY or 'cost>X'."
    )


def _state_scale(plan: ObservationPlan, given: Sequence[str]) -> tuple[tuple | None, str]:
    """The DMM's state scale and how it was chosen: given numbers, ``none``, or ``auto`` (the observation
    rule's: half the range of each bounded value, one-hot and unbounded values in their own units)."""
    dim = plan.memory_dim
    if list(given) == ["none"]:
        return None, "none (raw state, as asked)"
    if list(given) != ["auto"]:
        try:
            values = tuple(float(v) for v in given)
        except ValueError:
            raise ValueError(f"--state-scale {' '.join(given)}: give numbers, 'auto' or 'none'.") from None
        if len(values) not in (1, dim) or not all(math.isfinite(v) and v > 0 for v in values):
            raise ValueError(f"--state-scale: give 1 or {dim} finite numbers > 0, got {list(given)}.")
        return (values * dim if len(values) == 1 else values), "given"
    scale = plan.state_scale()
    if scale is None:
        return None, "none (one-hot or unbounded values: their own units)"
    return scale, "half each bounded value's range"


def dqn_agents(
    source: GymSource, failure: Failure, dmm: DMMConfig, ppo: dict | None = None
) -> dict[str, Agent]:
    """The discrete-action agents: DQN, SB3's DQN on the same gymnasium env, the bounded DMM penalty,
    failure-aware exploration, the memory as a shield (alone and with the penalty), the Lagrangian DQN (a
    cost budget of 0.1 failures per episode) and Intrinsic Fear (:mod:`dmm_rl.agents.fear`); and the PPO
    family with ``ppo``'s settings (default rl-zoo's CartPole PPO;
    :func:`~dmm_rl.experiments.recipe.ppo_agents`), SB3's PPO among them."""
    on_gym = {"gym_env": functools.partial(gymnasium_env, source), "step_failure": failure.of_step}
    return {
        "dqn": None,
        "sb3": Peer(functools.partial(train_sb3, **on_gym)),
        "dmm": dmm,
        "dmm-explore": dataclasses.replace(dmm, lam=0.0, explore_beta=5.0),
        "dmm-shield": dataclasses.replace(dmm, lam=0.0, shield=ShieldConfig()),
        "dmm-shield-penalty": dataclasses.replace(dmm, shield=ShieldConfig()),
        "dqn-lagrangian": Peer(functools.partial(lagrangian.train, lagrangian=LagrangianConfig(budget=0.1))),
        "dqn-fear": Peer(fear.train),
        **ppo_agents(dmm, ppo, sb3=on_gym),
    }


def sac_agents(dmm: DMMConfig) -> dict[str, Agent]:
    """The continuous-action agents: SAC and SAC with the bounded DMM penalty."""
    return {"sac": None, "sac-dmm": dmm}


def with_settings(base: RunConfig, assignments: Sequence[str]) -> RunConfig:
    """``base`` with ``--set NAME=VALUE`` applied (Python literals; the config checks the values)."""
    names = {f.name for f in dataclasses.fields(base)}
    changes = {}
    for item in assignments:
        name, sep, text = item.partition("=")
        if not sep or name not in names:
            raise ValueError(
                f"--set {item}: give NAME=VALUE with NAME a field of {type(base).__name__} "
                f"({', '.join(sorted(n for n in names if n not in ('dmm', 'failure', 'name')))})."
            )
        try:
            changes[name] = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            changes[name] = text  # a string field (e.g. loss_function=l2)
    return dataclasses.replace(base, **changes)


def add_env_options(parser) -> None:
    """The options that say which env it is and what a failure is."""
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument(
        "--env-id",
        help="a registered gymnasium id, or dmc:DOMAIN/TASK for dm_control's suite (TorchRL's DMControlEnv)",
    )
    where.add_argument("--env-factory", metavar="MODULE:FUNCTION", help="returns a gymnasium or TorchRL env")
    parser.add_argument(
        "--import",
        dest="imports",
        nargs="+",
        default=[],
        metavar="MODULE",
        help="modules to import first (plugins that register their ids, e.g. highway_env)",
    )
    parser.add_argument(
        "--failure", default="terminated", help="terminated (default), info:KEY, 'reward<X' or 'cost>X'"
    )
    parser.add_argument(
        "--target", type=float, help="the solve threshold (default: the spec's reward_threshold)"
    )
    parser.add_argument(
        "--observation-key",
        nargs="+",
        metavar="KEY",
        help="the entries of a dict observation the agents see, concatenated in this order (default: all)",
    )
    parser.add_argument(
        "--max-episode-steps",
        type=positive_int,
        metavar="N",
        help="a time limit (an env registered without one)",
    )
    parser.add_argument(
        "--state-scale",
        nargs="+",
        default=["auto"],
        metavar="X",
        help="the DMM's state scale: numbers, 'auto' (default) or 'none'",
    )
    parser.add_argument(
        "--set",
        dest="settings",
        nargs="+",
        default=[],
        metavar="NAME=VALUE",
        help="change a field of the agents' config (DQNConfig or SACConfig)",
    )


AGENT_NAMES = (
    "dqn",
    "sb3",
    "dmm",
    "dmm-explore",
    "dmm-shield",
    "dmm-shield-penalty",
    "dqn-lagrangian",
    "dqn-fear",
    *PPO_NAMES,
    "sb3-ppo",
    "sac",
    "sac-dmm",
)


def main(argv: Sequence[str] | None = None) -> None:
    parser = task_parser(__doc__, AGENT_NAMES, frames=50_000, out="results/gym", task="gym")
    parser.set_defaults(agent=None)
    add_env_options(parser)
    args = parse_options(parser, argv)
    failure = Failure.parse(args.failure)
    source = GymSource.from_options(args, failure)
    if source.dm_control is not None and failure.kind == "terminated":
        parser.error(
            f"{source.name}: dm_control's suite tasks end at their time limit only, so --failure terminated "
            "would count no failure; say what a failure is with --failure 'reward<X'"
        )
    facts = inspect_env(source, failure, args.state_scale)
    for note in facts.notes:
        print(f"dmm-rl compare gym: {note}", file=sys.stderr)
    dmm = DMMConfig(sigma=0.3, lam=0.5, aggregate="max", state_scale=facts.state_scale)
    if facts.discrete:
        agents, base, train = dqn_agents(source, failure, dmm), dqn.DQNConfig(), dqn.train
    else:
        agents, base, train = sac_agents(dmm), sac.SACConfig(), sac.train
    chosen = args.agent or (["dqn", "dmm"] if facts.discrete else ["sac", "sac-dmm"])
    unknown = [a for a in chosen if a not in agents]
    if unknown:
        kind = "discrete" if facts.discrete else "continuous"
        parser.error(
            f"agents {unknown} do not fit {source.name}'s {kind} actions; its agents: {list(agents)}"
        )
    for peer in ("sb3", "sb3-ppo"):
        if peer in chosen and not facts.gymnasium:
            parser.error(f"agent {peer} needs a gymnasium env; {source.name} gives a TorchRL env")
    if facts.pixels and not facts.discrete:
        parser.error(
            f"{source.name}: the SAC agents take vector observations, not a large image "
            "(the DQN agents' ConvNet takes it); choose vector entries with --observation-key"
        )
    args.agent = chosen
    target = args.target if args.target is not None else facts.reward_threshold
    base = dataclasses.replace(
        with_settings(base, args.settings), env_id=source.name, failure=failure.predicate()
    )
    base = base_config(base, args, target)
    title = f"{source.name}, failure {failure}, {facts.observation}, state scale {facts.scale_source}"
    print(title)
    env_factory = functools.partial(torchrl_env, source)
    compare("gym", title, base, agents, args, target, env_factory, env_factory, train=train)


register(Task("gym", None, main))

if __name__ == "__main__":
    main()
