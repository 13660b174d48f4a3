"""A learned safety critic as the peer of the failure memory (Recovery RL's Q_risk, Thananjeyan et al. 2021).

``Q_risk(s, a)`` is the discounted probability of a failure (a constraint violation) from ``(s, a)`` on:
``Q_risk(s, a) = c + (1 - c) * gamma_risk * min_a' Q_risk(s', a')``, with ``c`` the transition's failure
mark (the run's failure predicate, marked by a :class:`~dmm_rl.FailureRecorder` without a memory). It is
learned by TD from the same replay buffer as the DQN, with TorchRL's ``DQNLoss`` over a second Q-network that
holds ``-Q_risk`` (the "reward" is ``-c``, and a failing transition ends the risk's bootstrap), and its own
``HardUpdate`` target. Recovery RL takes the next action from its safe policy; the minimum over ``a'``
(what ``DQNLoss`` computes on ``-Q_risk``) is the risk of the safest continuation, which the filtered
greedy policy takes whenever an action below ``eps`` exists.

A warm start, before the first frame: with a log of transitions (``initial_transitions``: a machine's CSV
log of every step, safe ones included, :func:`dmm_rl.failure_log.load_transitions`) the critic is
pretrained by TD on it, as Recovery RL pretrains ``Q_risk`` on its offline transitions (Thananjeyan et al.
2021; their code, abalakrishna123/recovery-rl: ``Experiment.pretrain_critic_recovery`` pushes the offline
transitions, violating and safe, into the critic's memory and takes ``critic_safe_pretraining_steps`` =
10000 (``arg_utils.py``) minibatch steps of ``QRiskWrapper.update_parameters``, the same TD update as
online): here ``td_steps`` = 10000 steps of the online critic's own ``DQNLoss`` step (the same risk view,
discount, ``HardUpdate`` target and Adam) on minibatches of the DQN's ``batch_size`` drawn uniformly from
the log. Online the critic then learns from the run's replay buffer alone (Recovery RL keeps the offline
transitions in its critic's replay; not done here). Without transitions, a failure log alone
(``initial_log``: a FailureMemory file, e.g. from ``dmm-rl import-failures``) is fitted as before: the
logged ``(s, a)`` at risk 1, the other actions of the logged states at 0 (the log is all that is known to
have failed there; the kernel memory reads the same data the same way). ``initial_log`` is also the warm
start's failure log by which repeats are counted.

The critic acts on both the greedy and the exploratory action: :class:`RiskFilter` keeps the greedy action
among the actions with ``Q_risk <= eps`` (the least risky one when none is), and :class:`SafeEGreedy` draws
exploratory actions uniformly among the same ones. :class:`SafeDQN` is :class:`~dmm_rl.agents.dqn.DQN` with
these pieces; :func:`train` runs it through :func:`dmm_rl.runs.run.train` (the same Trainer, measures and
checkpoints), and as a :class:`~dmm_rl.comparison.runner.Peer` it plugs into any comparison:
``peer(safety, safety=SafetyCriticConfig(...))``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torchrl.data import OneHot
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import MLP, EGreedyModule
from torchrl.objectives import DQNLoss, HardUpdate

from dmm_rl import validation
from dmm_rl.agents import registry
from dmm_rl.agents.dmm import failure_marking_env
from dmm_rl.agents.dqn import DQN, DQNConfig, as_variant, random_frames
from dmm_rl.agents.encoders import PIXELS
from dmm_rl.exploration import EGreedy
from dmm_rl.failure_log import load_failures, load_transitions
from dmm_rl.greedy import FirstMaxQValueActor, first_max
from dmm_rl.runs.update import GradientStep, make_adam

FLAG_KEY = "failure"  # the recorder's mark, under "next"
SAFE_KEY = "safe_actions"  # the actions the filter allows, for the explorer


@dataclass(frozen=True)
class SafetyCriticConfig:
    """The safety critic's settings (its learner is the DQN's: the same batch size and updates per batch).

    ``eps``: the largest ``Q_risk`` an action may have to be chosen; ``gamma_risk``: the risk's discount
    (Recovery RL: about 0.8); ``initial_log``: the warm start's failure log (a FailureMemory file, or any
    file :func:`dmm_rl.failure_log.load_failures` reads with its defaults), fitted first by
    ``pretrain_steps`` full-batch Adam steps when no transitions are given; ``initial_transitions``: a CSV
    log of transitions (:func:`dmm_rl.failure_log.load_transitions`, its states divided by
    ``transitions_divisor``) the critic is pretrained on by ``td_steps`` TD steps (Recovery RL's
    ``critic_safe_pretraining_steps``).
    """

    eps: float = 0.2
    gamma_risk: float = 0.8
    hidden: tuple[int, ...] = (64, 64)
    lr: float = 1e-3
    target_update_every: int = 100
    initial_log: str | None = None
    pretrain_steps: int = 500
    initial_transitions: str | None = None
    transitions_divisor: tuple[float, ...] | None = None
    td_steps: int = 10_000  # recovery-rl arg_utils.py: --critic_safe_pretraining_steps 10000

    def __post_init__(self) -> None:
        validation.number(self.eps, "eps", "SafetyCriticConfig", ge=0, le=1)
        validation.number(self.gamma_risk, "gamma_risk", "SafetyCriticConfig", gt=0, le=1)
        validation.number(self.lr, "lr", "SafetyCriticConfig", gt=0)
        validation.integer(self.target_update_every, "target_update_every", "SafetyCriticConfig")
        validation.integer(self.pretrain_steps, "pretrain_steps", "SafetyCriticConfig", minimum=0)
        validation.integer(self.td_steps, "td_steps", "SafetyCriticConfig", minimum=0)


@dataclass
class SafeDQNConfig(DQNConfig):
    """A DQN run with a safety critic (:class:`SafetyCriticConfig`)."""

    safety: SafetyCriticConfig = field(default_factory=SafetyCriticConfig)


def risk_of(net: torch.nn.Module, states: torch.Tensor) -> torch.Tensor:
    """``Q_risk`` of every action ``[B, n_actions]``: the critic's network holds ``-Q_risk``."""
    return -net(states)


class RiskFilter(TensorDictModuleBase):
    """Keeps the greedy action among the actions whose ``Q_risk`` is at most ``eps`` (the least risky
    action of a state when none is): it reads the Q-values a ``QValueActor`` wrote, writes the filtered
    greedy one-hot action and the allowed actions (``safe_key``, for :class:`SafeEGreedy`).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> net = torch.nn.Linear(1, 3)
        >>> _ = torch.nn.init.zeros_(net.weight); _ = net.bias.data.copy_(torch.tensor([-0.9, 0.0, -0.5]))
        >>> values = torch.tensor([[5.0, 1.0, 2.0]])
        >>> td = TensorDict({"observation": torch.zeros(1, 1), "action_value": values}, [1])
        >>> RiskFilter(net, eps=0.2)(td)["action"].tolist()  # action 0 (risk 0.9) and 2 (0.5) are refused
        [[0, 1, 0]]
    """

    def __init__(
        self,
        risk_net: torch.nn.Module,
        eps: float,
        *,
        observation_key: NestedKey = "observation",
        action_value_key: NestedKey = "action_value",
        action_key: NestedKey = "action",
        safe_key: NestedKey = SAFE_KEY,
    ) -> None:
        super().__init__()
        self.risk_net = risk_net
        self.eps = validation.number(eps, "eps", "RiskFilter", ge=0)
        self.observation_key, self.action_value_key = observation_key, action_value_key
        self.action_key, self.safe_key = action_key, safe_key
        self.in_keys = [observation_key, action_value_key]
        self.out_keys = [action_key, safe_key]

    @torch.no_grad()
    def safe_actions(self, states: torch.Tensor) -> torch.Tensor:
        """The allowed actions ``[B, n_actions]`` (bool): ``Q_risk <= eps``, or the least risky if none."""
        risk = risk_of(self.risk_net, states)
        safe = risk <= self.eps
        return torch.where(safe.any(-1, keepdim=True), safe, risk == risk.amin(-1, keepdim=True))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        values = tensordict.get(self.action_value_key)
        safe = self.safe_actions(tensordict.get(self.observation_key))
        chosen = first_max(values.masked_fill(~safe, float("-inf")))
        action = tensordict.get(self.action_key, None)
        dtype = torch.long if action is None else action.dtype
        tensordict.set(self.action_key, torch.nn.functional.one_hot(chosen, values.shape[-1]).to(dtype))
        tensordict.set(self.safe_key, safe)
        return tensordict


class SafeEGreedy(EGreedy):
    """TorchRL's ``EGreedyModule`` (:class:`~dmm_rl.exploration.EGreedy`) whose exploratory actions are
    drawn uniformly among the actions that :class:`RiskFilter` allows (``safe_key``); it also draws the
    first ``random_frames`` frames so (a collector's ``init_random_frames`` would draw them uniformly among
    all actions)."""

    def __init__(
        self,
        spec: OneHot,
        eps_init: float = 1.0,
        eps_end: float = 0.1,
        annealing_num_steps: int = 1000,
        *,
        random_frames: int = 0,
        action_key: NestedKey = "action",
        safe_key: NestedKey = SAFE_KEY,
    ) -> None:
        random_frames = validation.integer(random_frames, "random_frames", "SafeEGreedy", minimum=0)
        super().__init__(spec, eps_init, eps_end, annealing_num_steps, action_key=action_key)
        self.safe_key = safe_key
        self.register_buffer("random_frames_left", torch.tensor(random_frames, dtype=torch.long))

    def step(self, frames: int = 1) -> None:
        """Advances the epsilon schedule and the all-random start by ``frames`` env steps."""
        self.random_frames_left.sub_(frames).clamp_(min=0)
        super().step(frames)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if exploration_type() not in (ExplorationType.RANDOM, None):
            return tensordict
        action = tensordict.get(self.action_key)
        eps = 1.0 if int(self.random_frames_left) > 0 else self.eps
        explore = torch.rand(action.shape[:-1], device=action.device) < eps
        if explore.any():
            safe = tensordict.get(self.safe_key)[explore].reshape(int(explore.sum()), -1)
            drawn = torch.multinomial(safe.to(torch.float32), 1).squeeze(-1)
            action = action.clone()
            action[explore] = torch.nn.functional.one_hot(drawn, action.shape[-1]).to(action.dtype)
            tensordict.set(self.action_key, action)
        return tensordict


def pretrain(net: torch.nn.Module, log: str, action_dim: int, steps: int, lr: float, seed: int) -> int:
    """Fits ``Q_risk`` of ``net`` to a failure log: each logged state's logged actions at 1, its other
    actions at 0 (MSE, Adam, full batch); returns the number of logged states."""
    memory = load_failures(log)
    n = len(memory)
    if n == 0:
        return 0
    if memory.action_dim != action_dim:
        raise ValueError(f"{log}: holds actions of dim {memory.action_dim}, the env has {action_dim}.")
    states, index = torch.unique(memory.states[:n].float(), dim=0, return_inverse=True)
    targets = torch.zeros(len(states), action_dim)
    targets.index_put_((index, first_max(memory.actions[:n])), torch.ones(n), accumulate=False)
    net(states[:1])  # a lazy MLP takes its input size here, before the optimizer sees its parameters
    optim = torch.optim.Adam(net.parameters(), lr=lr)
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        for _ in range(steps):
            loss = torch.nn.functional.mse_loss(risk_of(net, states), targets)
            optim.zero_grad(set_to_none=True)
            loss.backward()
            optim.step()
    return len(states)


class SafeDQN(DQN):
    """DQN whose greedy and exploratory actions stay among those a learned safety critic allows.

    :class:`~dmm_rl.agents.dqn.DQN`'s pieces, two of them changed through its hooks: the training env, whose
    ``FailureRecorder(None)`` marks the run's failures in the data (:meth:`make_env`), and the policy,
    the filtered greedy action and safe exploration (:meth:`make_policy`); and the critic: a second
    ``QValueActor`` over an ``MLP`` holding ``-Q_risk``, its own ``DQNLoss`` (discount ``gamma_risk``),
    ``HardUpdate`` and ``Adam``, trained on the same samples' failure marks. ``actor`` (what the Trainer
    evaluates) is the Q-network followed by the :class:`RiskFilter`.
    """

    def __init__(self, config: SafeDQNConfig, base_env: EnvBase) -> None:
        super().__init__(config, base_env)
        c, s = self.config, self.config.safety
        # the critic: DQNLoss on -Q_risk, so that its max over the next actions is the least risk
        self.risk_actor = FirstMaxQValueActor(
            self.risk_net, in_keys=["observation"], spec=self.env.action_spec
        )
        self.risk_loss = DQNLoss(self.risk_actor, loss_function=c.loss_function, delay_value=True)
        self.risk_loss.make_value_estimator(gamma=s.gamma_risk)
        self.risk_updater = HardUpdate(self.risk_loss, value_network_update_interval=s.target_update_every)
        self.risk_optim = make_adam(self.risk_loss.parameters(), s.lr, c.fused_adam)
        self.risk_step = GradientStep(
            self.risk_loss, self.risk_optim, ("loss",), self.risk_updater, c.grad_clip, compile=c.compile
        )
        self.pretrained_transitions = (
            self.pretrain_td(s.initial_transitions) if s.initial_transitions is not None else 0
        )

    @property
    def warm_log(self) -> str | None:
        """The log the critic is fitted to first (``initial_log``), if any."""
        return self.config.safety.initial_log

    def make_env(self) -> EnvBase:
        """The env return tracked, and the run's failures marked in the data (no memory)."""
        return failure_marking_env(self.base_env, self.config.failure, FLAG_KEY)

    def make_policy(self, q_actor: FirstMaxQValueActor) -> tuple[TensorDictModuleBase, EGreedyModule]:
        """The Q-network's argmax filtered by the critic (fitted first to ``initial_log`` if set), and
        exploration among the actions the filter allows."""
        c, s = self.config, self.config.safety
        if PIXELS in self.env.observation_spec.keys():
            raise ValueError(
                "SafeDQN: the safety critic reads the flat 'observation', not a large image's 'pixels'."
            )
        action_dim = self.env.action_spec.shape[-1]
        self.risk_net = MLP(out_features=action_dim, num_cells=list(s.hidden), activation_class=torch.nn.ReLU)
        self.pretrained_states = (
            pretrain(self.risk_net, s.initial_log, action_dim, s.pretrain_steps, s.lr, c.seed)
            if s.initial_log is not None and s.initial_transitions is None
            else 0
        )
        self.filter = RiskFilter(self.risk_net, s.eps)
        explore = SafeEGreedy(
            self.env.action_spec, c.eps_init, c.eps_end, c.eps_decay_frames, random_frames=random_frames(c)
        )
        return TensorDictSequential(q_actor, self.filter), explore

    @staticmethod
    def risk_batch(batch: TensorDictBase) -> TensorDict:
        """The critic's view of a batch of transitions: reward ``-c``, and a failing transition terminal
        (its risk is 1, not bootstrapped); the DQN's own keys are not touched."""
        nxt = batch.get("next")
        failed = nxt.get(FLAG_KEY).reshape(nxt.get("terminated").shape)
        terminated = nxt.get("terminated") | failed
        return TensorDict(
            {
                "observation": batch.get("observation"),
                "action": batch.get("action"),
                "next": {
                    "observation": nxt.get("observation"),
                    "reward": -failed.to(nxt.get("reward").dtype),
                    "terminated": terminated,
                    "done": nxt.get("done") | failed,
                    "truncated": nxt.get("truncated"),
                },
            },
            batch.batch_size,
        )

    def pretrain_td(self, path: str) -> int:
        """The critic's TD pretraining on a log of transitions (see the module docstring): ``td_steps`` of
        its own step on minibatches of ``batch_size`` drawn uniformly (with replacement, seeded by the
        run's seed, apart from torch's global generator) from the log's risk view, on the run's
        ``num_threads`` (many threads on a tiny net are slower by far); returns the number of logged
        transitions."""
        c, s = self.config, self.config.safety
        data = load_transitions(
            path, discrete_actions=self.env.action_spec.shape[-1], state_divisor=s.transitions_divisor
        )
        dim = self.env.observation_spec["observation"].shape[-1]
        if data["observation"].shape[-1] != dim:
            raise ValueError(
                f"{path}: holds states of dim {data['observation'].shape[-1]}, the env has {dim}."
            )
        risk = self.risk_batch(data)
        draw = torch.Generator().manual_seed(c.seed)
        threads = torch.get_num_threads()
        torch.set_num_threads(c.num_threads)  # the run's threads, as its Trainer sets them (built after)
        try:
            for _ in range(s.td_steps):
                self.risk_step(risk[torch.randint(len(risk), (c.batch_size,), generator=draw)])
        finally:
            torch.set_num_threads(threads)
        return len(data)

    def learn(self, data: TensorDictBase, frames: int) -> dict[str, float]:
        """DQN's step (:meth:`DQN.learn`), then one block of the critic's TD steps on a fresh sample."""
        logs = super().learn(data, frames)
        c = self.config
        if frames >= c.learning_starts:
            block_loss = 0.0
            for batch in self.buffer.sample().split(c.batch_size):
                block_loss += self.risk_step(self.risk_batch(batch))["loss"].detach()
            logs["safety/loss"] = float(block_loss) / c.updates_per_batch
        return logs

    def extra_state(self) -> dict:
        """DQN's, and the critic's networks, optimizer and target counter."""
        return {
            **super().extra_state(),
            "risk_loss": self.risk_loss.state_dict(),
            "risk_optim": self.risk_optim.state_dict(),
            "risk_updater": {"counter": self.risk_updater.counter},
        }

    def load_extra_state(self, state: dict) -> None:
        super().load_extra_state(state)
        self.risk_loss.load_state_dict(state["risk_loss"])
        self.risk_optim.load_state_dict(state["risk_optim"])
        self.risk_updater.counter = state["risk_updater"]["counter"]


def configure(config: DQNConfig, *, safety: SafetyCriticConfig | None = None) -> SafeDQNConfig:
    """A :class:`SafeDQN`'s whole config: ``config`` itself where it is one and no ``safety`` is given; else
    ``config``'s settings (a :class:`~dmm_rl.agents.dqn.DQNConfig`, e.g. a task's base config; its ``dmm``
    is dropped) and ``safety``'s (default :class:`SafetyCriticConfig`'s)."""
    if isinstance(config, SafeDQNConfig) and safety is None:
        return config
    return as_variant(config, SafeDQNConfig, safety=safety or SafetyCriticConfig())


# train(config, make_env=None, make_eval_env=None, resume=None, *, safety=None)
train = registry.trainer(configure)
registry.register(SafeDQNConfig, SafeDQN)
