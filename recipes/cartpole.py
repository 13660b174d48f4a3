"""CartPole-v1: DQN vs DQN-DMM over seeds (the paper's Section III.A, Fig. 5).

    python recipes/cartpole.py --agent dqn dmm --seeds 0 1 2 --frames 50000 [--checkpoint-every 5000]

Prints a table (frames to solve, final 10-episode greedy test mean and max) and writes runs.csv,
summary.md, results.json and curves.png under results/cartpole/. With ``--checkpoint-every N`` each run
saves a checkpoint every N frames in results/cartpole/checkpoints/<agent>_seed<seed>; a killed comparison
goes on, to the same result, when the same command is run again with
``--resume results/cartpole/checkpoints``.
"""

from __future__ import annotations

from dmm_rl.compare import (
    checkpoint_options,
    recipe_parser,
    report,
    run_comparison,
)
from dmm_rl.dqn import DMMConfig, DQNConfig

# The state divided by CartPole's failure bounds (x: 2.4, theta: 0.21 rad) and typical velocities, so that
# sigma is in units of "distance to failure" and no dimension dominates the distance.
CARTPOLE_SCALE = (2.4, 3.0, 0.21, 3.0)

AGENTS: dict[str, DMMConfig | None] = {
    "dqn": None,
    # bounded: P = the nearest failure's kernel, in [0, 1]; lam < 1 (the reward per step) keeps every shaped
    # reward > 0
    "dmm": DMMConfig(sigma=0.3, lam=0.5, aggregate="max", state_scale=CARTPOLE_SCALE),
    # the paper's eq. 1-2 as written: unnormalised sum over failures, raw state (falls into the trap)
    "dmm-paper": DMMConfig(sigma=0.5, lam=1.0, aggregate="sum", state_scale=None),
}


def main() -> None:
    args = recipe_parser(__doc__, AGENTS, frames=30_000, out="results/cartpole").parse_args()
    base = DQNConfig(
        env_id="CartPole-v1",
        max_frames=args.frames,
        log_dir=f"{args.out}/logs",
        checkpoint_every=args.checkpoint_every,
    )
    agents = {a: AGENTS[a] for a in args.agent}
    results = run_comparison(
        base, agents, args.seeds, workers=args.workers, **checkpoint_options(args, args.out)
    )
    report(results, args.out, f"CartPole-v1, {args.frames} frames, seeds {args.seeds}")


if __name__ == "__main__":
    main()
