"""The agent families every task offers, made from the task's own settings: its DMM kernel, its Lagrangian
budget, its PPO settings. A task's table is these rows and its own (cartpole's k-step and warm agents, the
peg's safety critic): one table per task, no row copied between tasks.
"""

from __future__ import annotations

import dataclasses
import functools

from dmm_rl.agents import fear, lagrangian, ppo_lagrangian
from dmm_rl.agents import ppo as ppo_agent
from dmm_rl.agents.lagrangian import LagrangianConfig
from dmm_rl.agents.sb3_peer import train_sb3_ppo
from dmm_rl.comparison.runner import Agent, Peer, peer
from dmm_rl.runs.config import DMMConfig, KeysConfig, ShieldConfig


def dqn_agents(
    dmm: DMMConfig, lagrangian_config: LagrangianConfig, shield: ShieldConfig | None = None
) -> dict[str, Agent]:
    """The DQN family on a task whose DMM is ``dmm``: ``dqn``; ``dmm``; the shaping forms ``dmm-contrast``
    (only the choice among actions penalised) and ``dmm-potential`` (potential-based); ``dmm-explore``
    (failure-aware exploration, beta 5, no shaping); the memory as a shield (``shield``, default
    :class:`ShieldConfig`'s) alone, ``dmm-shield``, and with the penalty, ``dmm-shield-penalty``, which
    also comes with the memory's keys learned from the outcomes (:func:`keyed`): a danger classifier's
    features, ``dmm-shield-penalty-keys``, outcome-contrastive keys, ``dmm-shield-penalty-supcon``, and the
    task's own metric refined by NCA, ``dmm-shield-penalty-nca``, on state-action outcomes
    ``dmm-shield-penalty-nca-pairs``; the
    constrained peer ``dqn-lagrangian`` (``lagrangian_config``: the task's cost budget) and the
    learned-danger peer ``dqn-fear`` (Intrinsic Fear, :mod:`dmm_rl.agents.fear`'s defaults)."""
    shield = shield or ShieldConfig()
    return {
        "dqn": None,
        "dmm": dmm,
        "dmm-contrast": dataclasses.replace(dmm, shaping="contrastive"),
        "dmm-potential": dataclasses.replace(dmm, shaping="potential"),
        "dmm-explore": dataclasses.replace(dmm, lam=0.0, explore_beta=5.0),
        "dmm-shield": dataclasses.replace(dmm, lam=0.0, shield=shield),
        "dmm-shield-penalty": dataclasses.replace(dmm, shield=shield),
        "dmm-shield-penalty-keys": keyed(dmm, shield, KeysConfig(design="classifier")),
        "dmm-shield-penalty-supcon": keyed(dmm, shield, KeysConfig(design="contrastive")),
        "dmm-shield-penalty-nca": keyed(dmm, shield, KeysConfig(design="nca", init_scale=dmm.state_scale)),
        "dmm-shield-penalty-nca-pairs": keyed(
            dmm, shield, KeysConfig(design="nca", init_scale=dmm.state_scale, pairs=True)
        ),
        "dqn-lagrangian": peer(lagrangian, lagrangian=lagrangian_config),
        "dqn-fear": FEAR,
    }


FEAR = peer(fear)  # Intrinsic Fear at its module's defaults
# the kernel's width between unit keys (distances in [0, 2]): chosen, not tuned; a failure's kernel is 0.5
# at 0.35 (about 20 degrees apart) and 0.01 at 0.9
KEY_SIGMA = 0.3


def keyed(dmm: DMMConfig, shield: ShieldConfig, keys: KeysConfig) -> DMMConfig:
    """The task's DMM with the shield and the penalty, its memory keyed by ``keys`` (learned from the
    outcomes of the agent's states) in place of the task's state scale: unit keys at :data:`KEY_SIGMA`,
    ``"nca"``'s linear keys (started at the task's scale) at the task's own sigma."""
    sigma = dmm.sigma if keys.design == "nca" else KEY_SIGMA
    return dataclasses.replace(
        dmm, shield=shield, keys=keys, sigma=sigma, state_scale=None, running_scale=False
    )


PPO_NAMES = ("ppo", "ppo-dmm", "ppo-shield", "ppo-shield-penalty", "ppo-lagrangian")  # what ppo_agents makes


def ppo_agents(
    dmm: DMMConfig,
    ppo: dict | None = None,
    shield: ShieldConfig | None = None,
    lagrangian: LagrangianConfig | None = None,
    sb3: dict | None = None,
) -> dict[str, Agent]:
    """The PPO family on a task (:mod:`dmm_rl.agents.ppo`), with ``ppo``'s PPO fields (default rl-zoo's
    CartPole PPO): ``ppo``; ``ppo-dmm``, the task's DMM ``dmm`` (its penalty at collection, before GAE);
    ``ppo-shield`` and ``ppo-shield-penalty``, the memory as a shield (``shield``, default
    :class:`ShieldConfig`'s) honoured by the policy's masked distribution, alone and with the penalty;
    ``ppo-lagrangian``, the constrained peer (``lagrangian``, default OmniSafe's PPOLag multiplier); and,
    with ``sb3`` (the keyword arguments of :func:`~dmm_rl.agents.sb3_peer.train_sb3_ppo`: ``{}`` for a
    gymnasium id, a gymnasium env and the failure for a user's env), ``sb3-ppo``, SB3's PPO with the same
    settings."""
    shield = shield or ShieldConfig()
    agents: dict[str, Agent] = {
        "ppo": peer(ppo_agent, ppo=ppo),
        "ppo-dmm": peer(ppo_agent, ppo=ppo, dmm=dmm),
        "ppo-shield": peer(ppo_agent, ppo=ppo, dmm=dataclasses.replace(dmm, lam=0.0, shield=shield)),
        "ppo-shield-penalty": peer(ppo_agent, ppo=ppo, dmm=dataclasses.replace(dmm, shield=shield)),
        "ppo-lagrangian": peer(ppo_lagrangian, ppo=ppo, lagrangian=lagrangian),
    }
    if sb3 is not None:  # SB3's PPO on the same PPOConfig
        configure = functools.partial(ppo_agent.configure, ppo=ppo)
        agents["sb3-ppo"] = Peer(functools.partial(train_sb3_ppo, **sb3), configure)
    return agents
