"""highway-env's ``highway-fast-v0``: DQN, SB3's DQN and the DQN-DMM agents, a failure = a collision.

    pip install "dmm_rl[highway]"
    dmm-rl compare highway --agents dqn sb3 dmm --num-seeds 10 --frames 20000

A benchmark this repo did not write (Leurent's highway-env, Farama ecosystem), built on the generic
gymnasium path (:mod:`dmm_rl.experiments.gym`): its default config and reward (the collision penalty stays in
it, a priced failure as CartPole's fall), the 5 x 5 Kinematics observation flattened, 5 meta-actions, and a
failure = ``info["crashed"]`` (the episode ends there). The settings are highway-env's own documented DQN
example (its README and ``scripts/sb3_highway_dqn.py``): MLP 256-256, lr 5e-4, buffer 15000, learning starts
200, batch 32, gamma 0.8, one gradient step per env step, the target copied every 50 steps, 20k steps, and
SB3's default exploration for it (epsilon 1 -> 0.05 over the first 10%, 2000 steps); SB3's DQN with the same
settings is the peer row. A greedy evaluation of 5 episodes every 2000 steps, and a final greedy test of 20
episodes: its crash rate and return. There is no solve threshold: the measures are the collisions in
training, the mean training episode return, the greedy evaluation AUC and the final test.

The DMM: the bounded penalty (max), lam 0.5, which is trap-free here (every step that does not crash earns
at least 2/3 of the normalised reward, so no shaped reward of a non-crashing step turns negative), and sigma
0.2 in the raw Kinematics units (on 3000 random steps a crash state's nearest other crash state lies at a
median 0.14, two random states at 1.07: the kernel covers similar scenes, not the road).
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
from collections.abc import Sequence

from dmm_rl.agents import dqn
from dmm_rl.experiments import Task, register
from dmm_rl.experiments.gym import Failure, GymSource, dqn_agents, torchrl_env
from dmm_rl.experiments.recipe import base_config, compare, parse_options, task_parser
from dmm_rl.runs.config import DMMConfig, ShieldConfig

SOURCE = GymSource(env_id="highway-fast-v0", imports=("highway_env",), info_keys=("crashed",))
FAILURE = Failure("info", "crashed")
BASE = dqn.DQNConfig(
    env_id="highway-fast-v0",
    hidden=(256, 256),
    lr=5e-4,
    buffer_size=15_000,
    learning_starts=200,
    batch_size=32,
    gamma=0.8,
    frames_per_batch=1,
    updates_per_batch=1,
    target_update_every=50,
    eps_init=1.0,
    eps_end=0.05,
    eps_decay_frames=2000,
    eval_every=2000,
    eval_episodes=5,
    test_episodes=20,
    target_return=None,
    failure=FAILURE.predicate(),
)
DMM = DMMConfig(sigma=0.2, lam=0.5, aggregate="max")
# highway-env's own PPO example (scripts/sb3_highway_ppo.py): 6 envs x 128 steps, minibatch 64, 10 epochs,
# lr 5e-4 and clip 0.2 constant, gamma 0.8, MLPs 256-256; SB3's defaults otherwise (GAE lambda 0.95)
PPO = {
    "num_envs": 6,
    "frames_per_batch": 768,
    "minibatch_size": 64,
    "epochs": 10,
    "lr": 5e-4,
    "gamma": 0.8,
    "gae_lambda": 0.95,
    "anneal": False,
    "hidden": (256, 256),
}
AGENTS = dqn_agents(SOURCE, FAILURE, DMM, PPO)
# the shield and the penalty over the 3 decisions that led into a crash (weights 0.7^j back): a step of
# highway-fast-v0 is one meta-action of a second, and a lane change into a car is decided a step or two
# before the contact
KSTEP = dataclasses.replace(DMM, steps_before=3, decay=0.7, shield=ShieldConfig())
AGENTS["dmm-kstep-shield"] = dataclasses.replace(KSTEP, lam=0.0)
AGENTS["dmm-kstep-shield-penalty"] = KSTEP
# the same over 5 decisions, Intrinsic Fear's radius (dqn-fear): is the gap to it the radius?
AGENTS["dmm-kstep5-shield-penalty"] = dataclasses.replace(KSTEP, steps_before=5)
# the metric whitened by the observations' running std (RunningStateScale), sigma in those units
AGENTS["dmm-kstep-shield-penalty-white"] = dataclasses.replace(KSTEP, sigma=0.3, running_scale=True)
# failures against visits (RateShield), on the 3 decisions that led into a crash
AGENTS["dmm-kstep-rate-shield"] = dataclasses.replace(
    KSTEP, lam=0.0, aggregate="sum", shield=ShieldConfig(rule="rate")
)


def main(argv: Sequence[str] | None = None) -> None:
    parser = task_parser(__doc__, AGENTS, frames=20_000, out="results/highway", task="highway")
    args = parse_options(parser, argv)
    if importlib.util.find_spec("highway_env") is None:
        parser.error('the highway task needs highway-env: pip install "dmm_rl[highway]"')
    make_env = functools.partial(torchrl_env, SOURCE)
    base = base_config(BASE, args, None)
    compare("highway", "highway-fast-v0 (highway-env)", base, AGENTS, args, None, make_env, make_env)


register(Task("highway", None, main))

if __name__ == "__main__":
    main()
