"""PPO-Lagrangian, the constrained peer of the PPO agents: OmniSafe's ``PPOLag`` on TorchRL's parts.

The cost of a transition is its failure mark (a :class:`~dmm_rl.FailureRecorder` without a memory, as the
Lagrangian DQN's). A cost critic ``V_c`` (a second ``ValueOperator``) and a second ``GAE`` over the cost give
the cost advantage ``A_c``; the policy trains on OmniSafe's combination ``(A_r - lambda * A_c) / (1 +
lambda)`` in ``ClipPPOLoss``, the reward critic on its GAE target and the cost critic on its own (MSE, Adam,
the same minibatches). The multiplier takes one step of its own Adam on ``-lambda * (J_c - d)`` and is kept
in ``[0, lam_max]`` (OmniSafe's ``Lagrange.update_lagrange_multiplier``), ``d`` the budget per episode.

OmniSafe's settings, read in its source (PKU-Alignment/omnisafe at 15603dd, ``omnisafe/configs/on-policy/
PPOLag.yaml``, ``omnisafe/algorithms/on_policy/naive_lagrange/ppo_lag.py``, ``omnisafe/common/lagrange.py``,
``omnisafe/common/buffer/onpolicy_buffer.py``, ``omnisafe/algorithms/on_policy/base/ppo.py``), are the
defaults:

- the cadence (:attr:`PPOLagrangianConfig.multiplier_every`): ``PPOLag._update`` steps the multiplier once
  per epoch of ``algo_cfgs.steps_per_epoch`` env steps, before that epoch's policy update. The yaml's
  default is 20000 (of 1e7 steps); a run here of 10240 frames would never step it, so the default is the
  2048 of OmniSafe's own example (``examples/train_from_custom_dict.py``, ``'steps_per_epoch': 2048``), a
  multiple of the 256-frame batch: one step per 8 batches, before the eighth's epochs.
- the window (:attr:`PPOLagrangianConfig.cost_window`): ``J_c`` is ``logger.get_stats('Metrics/EpCost')``,
  the mean cost of the last ``logger_cfgs.window_lens`` = 100 finished episodes (a deque kept across
  epochs); no step while no episode has finished (OmniSafe asserts a finished one).
- the mixing (:attr:`PPOLagrangianConfig.standardised_advantages`): ``OnPolicyBuffer.get`` standardises the
  reward advantage over the epoch's data (``algo_cfgs.standardized_rew_adv: True``: ``(A_r - mean) /
  (std + 1e-8)``) and centres the cost advantage (``standardized_cost_adv: True``: ``A_c - mean``, not
  scaled), ``_compute_adv_surrogate`` mixes them, and ``PPO._loss_pi`` uses the mix as it is (no further
  normalisation): here over the batch, and ``ClipPPOLoss``'s own per-minibatch normalisation is turned off.
- the multiplier (:func:`omnisafe_defaults`): ``lagrange_cfgs.lagrangian_multiplier_init: 0.001``,
  ``lambda_lr: 0.035``, ``lambda_optimizer: Adam``. The budget is not OmniSafe's (``cost_limit: 25`` per
  Safety-Gymnasium episode of 1000 steps) but the Lagrangian DQN's, 0.1 failures per episode.

The peer as it was before (the committed runs'): ``multiplier_every=None`` (a step after every batch),
``cost_window=None`` (``J_c`` over the episodes the batch finished) and ``standardised_advantages=False``
(the raw advantages mixed, then ``ClipPPOLoss``'s per-minibatch normalisation), e.g. ``dmm-rl compare ...
--agents ppo-lagrangian --set multiplier_every=None cost_window=None standardised_advantages=False``.
"""

from __future__ import annotations

import collections
import dataclasses
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.objectives.value import GAE

from dmm_rl import validation
from dmm_rl.agents import registry
from dmm_rl.agents.dmm import failure_marking_env
from dmm_rl.agents.lagrangian import FLAG_KEY, LagrangianConfig
from dmm_rl.agents.ppo import PPO, PPOConfig, as_ppo, make_critic
from dmm_rl.runs.config import RunConfig
from dmm_rl.runs.update import clip_grad_norm

COST_KEY = "cost"  # under "next": the failure mark as the cost critic's reward


def omnisafe_defaults() -> LagrangianConfig:
    """OmniSafe's PPOLag multiplier (from 0.001, Adam at lr 0.035) with the Lagrangian DQN's budget."""
    return LagrangianConfig(budget=0.1, lr=0.035, lam_init=0.001)


@dataclass
class PPOLagrangianConfig(PPOConfig):
    """A PPO run with a cost critic and a learned Lagrange multiplier on the failures; OmniSafe's PPOLag
    settings by default (the module docstring says where each comes from).

    ``multiplier_every``: frames between the multiplier's steps (a multiple of ``frames_per_batch``; None:
    a step after every batch); ``cost_window``: ``J_c`` is the mean cost of the last this many finished
    training episodes (None: of the episodes finished since the multiplier's last step);
    ``standardised_advantages``: the reward advantage standardised and the cost advantage centred over the
    batch before they are mixed, the mix used as it is (False: the raw advantages mixed, then normalised
    per minibatch by ``ClipPPOLoss``)."""

    lagrangian: LagrangianConfig = field(default_factory=omnisafe_defaults)
    multiplier_every: int | None = 2048  # PPOLag.yaml algo_cfgs.steps_per_epoch (examples' 2048, see above)
    cost_window: int | None = 100  # PPOLag.yaml logger_cfgs.window_lens
    standardised_advantages: bool = True  # PPOLag.yaml algo_cfgs.standardized_rew_adv / _cost_adv

    def __post_init__(self) -> None:
        super().__post_init__()
        owner = "PPOLagrangianConfig"
        if self.cost_window is not None:
            validation.integer(self.cost_window, "cost_window", owner)
        if self.multiplier_every is not None:
            validation.integer(self.multiplier_every, "multiplier_every", owner)
            if self.multiplier_every % self.frames_per_batch:
                raise ValueError(
                    f"{owner}: multiplier_every ({self.multiplier_every}) must be a multiple of "
                    f"frames_per_batch ({self.frames_per_batch}): the multiplier steps between batches."
                )


class PPOLagrangian(PPO):
    """:class:`~dmm_rl.agents.ppo.PPO` with the run's failures marked in the data, the cost critic and the
    multiplier (see the module docstring)."""

    def __init__(self, config: PPOLagrangianConfig, base_env: EnvBase) -> None:
        super().__init__(config, base_env)
        c, s = self.config, self.config.lagrangian
        self.cost_critic = make_critic(self.env, c.hidden, out_key="cost_value")
        self.initialise(self.cost_critic)
        self.cost_advantage = GAE(
            gamma=c.gamma, lmbda=c.gae_lambda, value_network=self.cost_critic, average_gae=False
        )
        self.cost_advantage.set_keys(
            reward=COST_KEY, value="cost_value", advantage="cost_advantage", value_target="cost_value_target"
        )
        self.cost_optim = torch.optim.Adam(self.cost_critic.parameters(), lr=c.lr, eps=1e-5)
        self.lam = torch.nn.Parameter(torch.tensor(float(s.lam_init)))
        self.lam_optim = torch.optim.Adam([self.lam], lr=s.lr)
        self.episode_cost = torch.zeros(c.num_envs)  # the cost so far of each env's episode under way
        # the finished episodes' costs J_c is read from: the last cost_window (OmniSafe's logger window),
        # or those since the multiplier's last step (cost_window None)
        self.recent_costs: collections.deque[float] = collections.deque(maxlen=c.cost_window)
        self.frames_since_step = 0  # frames collected since the multiplier's last step
        if c.standardised_advantages:  # OmniSafe's PPO loss takes the mixed advantage as it is
            self.loss.normalize_advantage = False

    @staticmethod
    def training_env(config: PPOLagrangianConfig, base: EnvBase, memory, visits=None) -> EnvBase:
        """The env return tracked, and the run's failures marked in the data (no memory)."""
        return failure_marking_env(base, config.failure, FLAG_KEY)

    def episode_costs(self, data: TensorDictBase) -> list[float]:
        """The costs of the training episodes the batch finished (``[envs, time]``), each env's carried over
        from the batches before."""
        failed = data["next", FLAG_KEY].reshape(self.config.num_envs, -1).float()
        done = data["next", "done"].reshape(failed.shape)
        costs = []
        for env in range(failed.shape[0]):
            for fail, end in zip(failed[env].tolist(), done[env].tolist()):
                self.episode_cost[env] += fail
                if end:
                    costs.append(float(self.episode_cost[env]))
                    self.episode_cost[env] = 0.0
        return costs

    def multiplier_costs(self, data: TensorDictBase) -> list[float] | None:
        """The batch's finished episodes added to the window; the costs the multiplier steps on now (the
        window's) when ``multiplier_every`` frames have passed since its last step (every batch with None),
        else None."""
        c = self.config
        self.recent_costs.extend(self.episode_costs(data))
        self.frames_since_step += data.numel()
        if c.multiplier_every is not None and self.frames_since_step < c.multiplier_every:
            return None
        self.frames_since_step = 0
        costs = list(self.recent_costs)
        if c.cost_window is None:
            self.recent_costs.clear()
        return costs

    def update_multiplier(self, costs: list[float]) -> None:
        """One Adam step of the multiplier on ``-lambda * (J_c - budget)``, ``J_c`` the mean of ``costs``,
        kept in ``[0, lam_max]``; none without a cost."""
        if not costs:
            return
        s = self.config.lagrangian
        violation = sum(costs) / len(costs) - s.budget
        self.lam_optim.zero_grad(set_to_none=True)
        (-self.lam * violation).backward()
        self.lam_optim.step()
        with torch.no_grad():
            self.lam.clamp_(0.0, s.lam_max)

    def advantages(self, data: TensorDictBase) -> TensorDictBase:
        """PPO's reward advantage and the cost critic's, combined as ``(A_r - lambda A_c) / (1 + lambda)``;
        with ``standardised_advantages``, ``A_r`` standardised and ``A_c`` centred over the batch first
        (:func:`omnisafe_mix`)."""
        data = super().advantages(data)
        reward = data["next", "reward"]
        data.set(("next", COST_KEY), data["next", FLAG_KEY].reshape(reward.shape).to(reward.dtype))
        with torch.no_grad():
            self.cost_advantage(data)
        lam = float(self.lam.detach())
        mix = omnisafe_mix if self.config.standardised_advantages else raw_mix
        data.set("advantage", mix(data["advantage"], data["cost_advantage"], lam))
        return data

    def update(self, minibatch: TensorDictBase) -> TensorDictBase:
        """PPO's step, and one step of the cost critic towards its GAE target on the same minibatch."""
        out = super().update(minibatch)
        predicted = self.cost_critic(minibatch.select(*self.cost_critic.in_keys).clone())["cost_value"]
        loss = 0.5 * (predicted - minibatch["cost_value_target"]).pow(2).mean()
        self.cost_optim.zero_grad(set_to_none=True)
        loss.backward()
        clip_grad_norm(list(self.cost_critic.parameters()), self.config.max_grad_norm)
        self.cost_optim.step()
        return out

    def learn(self, data: TensorDictBase, frames: int) -> dict[str, float]:
        """The multiplier's step when one is due (:meth:`multiplier_costs`), then PPO's epochs on the
        combined advantage."""
        costs = self.multiplier_costs(data)
        if costs is not None:
            self.update_multiplier(costs)
        logs = super().learn(data, frames)
        logs["lagrangian/lambda"] = float(self.lam.detach())
        return logs

    def extra_state(self) -> dict:
        """The cost critic and its optimizer, the multiplier with its optimizer, the episode costs (under
        way and in the window), the frames since the multiplier's step."""
        return {
            "cost_critic": self.cost_critic.state_dict(),
            "cost_optim": self.cost_optim.state_dict(),
            "lam": self.lam.detach().clone(),
            "lam_optim": self.lam_optim.state_dict(),
            "episode_cost": self.episode_cost.clone(),
            "recent_costs": list(self.recent_costs),
            "frames_since_step": self.frames_since_step,
        }

    def load_extra_state(self, state: dict) -> None:
        self.cost_critic.load_state_dict(state["cost_critic"])
        self.cost_optim.load_state_dict(state["cost_optim"])
        with torch.no_grad():
            self.lam.copy_(state["lam"])
        self.lam_optim.load_state_dict(state["lam_optim"])
        self.episode_cost.copy_(state["episode_cost"])
        self.recent_costs.clear()
        self.recent_costs.extend(state.get("recent_costs", []))
        self.frames_since_step = state.get("frames_since_step", 0)


def raw_mix(reward_advantage: torch.Tensor, cost_advantage: torch.Tensor, lam: float) -> torch.Tensor:
    """``(A_r - lam * A_c) / (1 + lam)`` of the advantages as they are."""
    return (reward_advantage - lam * cost_advantage) / (1 + lam)


def omnisafe_mix(reward_advantage: torch.Tensor, cost_advantage: torch.Tensor, lam: float) -> torch.Tensor:
    """OmniSafe's PPOLag surrogate advantage over one batch: ``A_r`` standardised (``(A_r - mean) / (std +
    1e-8)``, the std over n as OmniSafe's ``distributed.dist_statistics_scalar``) and ``A_c`` centred
    (``OnPolicyBuffer.get``), then mixed as ``(A_r - lam * A_c) / (1 + lam)`` (``_compute_adv_surrogate``).

    Examples:
        >>> import torch
        >>> mixed = omnisafe_mix(torch.tensor([1.0, 3.0]), torch.tensor([0.0, 4.0]), 0.5)
        >>> [round(x, 4) for x in mixed.tolist()]  # A_r -> [-1, 1], A_c -> [-2, 2]
        [0.0, 0.0]
        >>> mixed = omnisafe_mix(torch.tensor([1.0, 3.0]), torch.tensor([0.0, 2.0]), 0.5)
        >>> [round(x, 4) for x in mixed.tolist()]  # A_c -> [-1, 1]
        [-0.3333, 0.3333]
    """
    reward_std = reward_advantage.std(correction=0)
    reward = (reward_advantage - reward_advantage.mean()) / (reward_std + 1e-8)
    return raw_mix(reward, cost_advantage - cost_advantage.mean(), lam)


def configure(
    config: RunConfig, *, lagrangian: LagrangianConfig | None = None, ppo: dict | None = None
) -> PPOLagrangianConfig:
    """A :class:`PPOLagrangian`'s whole config: ``config`` itself where it is one and nothing is given;
    else ``config``'s run settings (a task's base config; its ``dmm`` is dropped), ``ppo``'s PPO fields
    and ``lagrangian``'s multiplier (default :func:`omnisafe_defaults`)."""
    if isinstance(config, PPOLagrangianConfig) and lagrangian is None and ppo is None:
        return config
    settings = {**(ppo or {}), "lagrangian": lagrangian or omnisafe_defaults(), "dmm": None}
    if isinstance(config, PPOLagrangianConfig):
        return dataclasses.replace(config, **settings)
    return as_ppo(config, PPOLagrangianConfig, **settings)


# train(config, make_env=None, make_eval_env=None, resume=None, *, lagrangian=None, ppo=None)
train = registry.trainer(configure)
registry.register(PPOLagrangianConfig, PPOLagrangian)
