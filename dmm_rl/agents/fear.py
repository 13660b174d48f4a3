"""Intrinsic Fear (Lipton et al., "Combating Reinforcement Learning's Sisyphean Curse with Intrinsic Fear",
2018): the published learned-danger peer of the failure memory, on DQN.

A fear model ``F(s)`` (an MLP classifier) learns the probability that a state lies within the fear radius
``k_r`` steps of a failure: the failing step's state and the ``radius - 1`` before it are its danger
examples, the states farther from every failure its safe ones (:class:`~dmm_rl.agents.outcomes.OutcomeLabels`,
labelled as they stream past). Each training block, ``steps`` minibatches balanced between the danger and the
safe buffer train it (binary cross-entropy, Adam), or ``steps_per_frame`` per frame the block collected
(1.0: the paper's one fear-model minibatch per env step). The Q-learning target subtracts ``lam * F(s')``:
a :class:`~dmm_rl.transforms.FearPenalty` (the library's) in the replay buffer shapes each sampled reward
at sample time, ``r - lam_t * F(s_{t+1})``, with ``lam_t`` phased in linearly over the first ``phase_in``
frames (the paper's fear phase-in), so that an untrained model shapes nothing. It is the parametric
counterpart of the nonparametric memory: one model of danger over states, generalising where the kernel
does not reach, forgetting where the kernel does not.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.modules import MLP

from dmm_rl import validation
from dmm_rl.agents import registry
from dmm_rl.agents.dmm import failure_marking_env
from dmm_rl.agents.dqn import DQN, DQNConfig, as_variant
from dmm_rl.agents.lagrangian import FLAG_KEY
from dmm_rl.agents.outcomes import OutcomeLabels
from dmm_rl.transforms.fear import FearPenalty


@dataclass(frozen=True)
class FearConfig:
    """The fear model's settings (chosen, stated; the paper tunes them per game): the fear radius ``radius``
    (a failing step's state and the ``radius - 1`` before it are dangerous), the fear factor ``lam``
    reached after ``phase_in`` frames, the classifier (``hidden``, ``lr``, ``steps`` minibatches of
    ``batch_size`` per training block, or with ``steps_per_frame`` that many per frame of the block, rounded:
    1.0 is the paper's one minibatch per env step) and the size of each of its two buffers."""

    radius: int = 5
    lam: float = 0.5
    phase_in: int = 10_000
    hidden: tuple[int, ...] = (64, 64)
    lr: float = 1e-3
    batch_size: int = 64
    steps: int = 8
    buffer_size: int = 50_000
    steps_per_frame: float | None = None  # None: ``steps`` per block

    def __post_init__(self) -> None:
        owner = "FearConfig"
        for name in ("radius", "batch_size", "steps", "buffer_size"):
            validation.integer(getattr(self, name), name, owner)
        validation.integer(self.phase_in, "phase_in", owner, minimum=0)
        validation.number(self.lam, "lam", owner, ge=0)
        validation.number(self.lr, "lr", owner, gt=0)
        if self.steps_per_frame is not None:
            validation.number(self.steps_per_frame, "steps_per_frame", owner, gt=0)

    def block_steps(self, frames: int) -> int:
        """The fear model's minibatches in a training block of ``frames`` collected frames: ``steps``, or
        ``steps_per_frame * frames`` rounded (at least one)."""
        if self.steps_per_frame is None:
            return self.steps
        return max(1, round(self.steps_per_frame * frames))


@dataclass
class FearDQNConfig(DQNConfig):
    """A DQN run with Intrinsic Fear (:class:`FearConfig`)."""

    fear: FearConfig = field(default_factory=FearConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.async_collection:
            raise ValueError(
                "FearDQNConfig: the fear model labels the states it collects in the learner's process: "
                "async_collection=False."
            )


class FearDQN(DQN):
    """DQN with Intrinsic Fear: :class:`~dmm_rl.agents.dqn.DQN`'s pieces, its training env marking the
    run's failures in the data (no memory), the fear model with its danger and safe buffers, and the
    :class:`FearPenalty` in the replay buffer."""

    def __init__(self, config: FearDQNConfig, base_env: EnvBase) -> None:
        super().__init__(config, base_env)
        f = self.config.fear
        state_dim = self.env.observation_spec["observation"].shape[-1]
        self.fear_model = MLP(
            in_features=state_dim, out_features=1, num_cells=list(f.hidden), activation_class=torch.nn.ReLU
        )
        self.fear_optim = torch.optim.Adam(self.fear_model.parameters(), lr=f.lr)
        self.penalty = FearPenalty(self.fear_model)
        self.buffer.append_transform(self.penalty)
        self.labels = OutcomeLabels(f.radius, f.buffer_size, f.batch_size, flag_key=FLAG_KEY)

    def make_env(self) -> EnvBase:
        """The env return tracked, and the run's failures marked in the data (no memory)."""
        return failure_marking_env(self.base_env, self.config.failure, FLAG_KEY)

    def collected(self, data: TensorDictBase) -> None:
        """DQN's exploration schedule, and each state of the batch labelled as it passes: danger within
        ``radius`` steps of a failure (its own and the ``radius - 1`` before), safe once farther."""
        super().collected(data)
        self.labels.observe(data)

    def train_fear(self, steps: int | None = None) -> float | None:
        """``steps`` minibatches (default the config's ``steps``), half danger, half safe; the mean loss
        (None until both hold a half)."""
        f = self.config.fear
        steps = f.steps if steps is None else steps
        if not self.labels.ready:
            return None
        total = 0.0
        for _ in range(steps):
            states, labels = self.labels.sample()
            loss = torch.nn.functional.binary_cross_entropy_with_logits(
                self.fear_model(states).squeeze(-1), labels
            )
            self.fear_optim.zero_grad(set_to_none=True)
            loss.backward()
            self.fear_optim.step()
            total += float(loss.detach())
        return total / steps

    def learn(self, data: TensorDictBase, frames: int) -> dict[str, float]:
        """The fear model's steps (:meth:`FearConfig.block_steps` of the block's frames), the fear factor of
        ``frames``, then DQN's block on the shaped rewards."""
        f = self.config.fear
        fear_loss = self.train_fear(f.block_steps(data.numel()))
        self.penalty.lam.fill_(f.lam * min(1.0, frames / f.phase_in) if f.phase_in else f.lam)
        logs = super().learn(data, frames)
        logs["fear/lambda"] = float(self.penalty.lam)
        if fear_loss is not None:
            logs["fear/loss"] = fear_loss
        logs["fear/danger_states"], logs["fear/safe_states"] = len(self.labels.danger), len(self.labels.safe)
        return logs

    def extra_state(self) -> dict:
        """DQN's, and the fear model, its optimizer, its buffers, the states not labelled yet."""
        return {
            **super().extra_state(),
            "fear": {
                "model": self.fear_model.state_dict(),
                "optim": self.fear_optim.state_dict(),
                "lam": self.penalty.lam.clone(),
                **self.labels.state_dict(),  # "danger", "safe", "pending"
            },
        }

    def load_extra_state(self, state: dict) -> None:
        super().load_extra_state(state)
        fear = state["fear"]
        self.fear_model.load_state_dict(fear["model"])
        self.fear_optim.load_state_dict(fear["optim"])
        self.penalty.lam.copy_(fear["lam"])
        self.labels.load_state_dict(fear)


def configure(config: DQNConfig, *, fear: FearConfig | None = None) -> FearDQNConfig:
    """A :class:`FearDQN`'s whole config: ``config``'s settings (a task's base config; its ``dmm`` is
    dropped) and ``fear``'s (default :class:`FearConfig`); a :class:`FearDQNConfig` keeps its own ``fear``
    unless one is given."""
    if not isinstance(config, FearDQNConfig):
        return as_variant(config, FearDQNConfig, fear=fear or FearConfig())
    return config if fear is None else dataclasses.replace(config, fear=fear)


# train(config, make_env=None, make_eval_env=None, resume=None, *, fear=None)
train = registry.trainer(configure)
registry.register(FearDQNConfig, FearDQN)
