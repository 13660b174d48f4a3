"""The pinned CartPole runs of ``tests/test_pinned_runs.py``, as a script: ``python tests/pinned_cartpole.py
dqn dmm`` prints their records as JSON; ``--write`` stores them as the fixture (``FIXTURE``).

Run it under :data:`PORTABLE_FLOATS` (the test does): with them set, the floating-point work follows the
same code path on every x86-64 CPU, so the records are the same on an AVX2 and an AVX-512 machine.
"""

import json
import os
import sys
from pathlib import Path

FIXTURE = Path(__file__).parent / "fixtures" / "pinned_cartpole.json"
# Set before torch loads. MKL_CBWR=COMPATIBLE: MKL's conditional numerical reproducibility mode, the same
# matrix products on any x86-64 CPU (Intel or AMD, with or without AVX-512), instead of the code path
# picked for the CPU at hand; ATEN_CPU_CAPABILITY=default: torch's own kernels (reductions, exp, Adam's
# element-wise steps) without the AVX2/AVX-512 variants, whose vector widths sum in other orders;
# ONEDNN_MAX_CPU_ISA: oneDNN's kernels, if any op reaches them, capped alike. One thread (the runs' own
# setting): no parallel reduction order either.
PORTABLE_FLOATS = {"MKL_CBWR": "COMPATIBLE", "ATEN_CPU_CAPABILITY": "default", "ONEDNN_MAX_CPU_ISA": "SSE41"}
BOUNDED = {"sigma": 0.3, "lam": 0.5, "aggregate": "max", "state_scale": (2.4, 3.0, 0.21, 3.0)}


def record(agent: str) -> dict:
    """The run of ``agent`` ("dqn" or the bounded "dmm"): CartPole seed 0, 6,000 frames, no stop."""
    from dmm_rl.agents.dqn import DMMConfig, DQNConfig, train

    config = DQNConfig(
        env_id="CartPole-v1",
        seed=0,
        max_frames=6000,
        target_return=None,
        log_dir=None,
        progress=False,
        name=agent,
        dmm=DMMConfig(**BOUNDED) if agent == "dmm" else None,
    )
    r = train(config)
    return {
        "frames": r.frames,
        "eval_history": [list(p) for p in r.eval_history],
        "train_episodes": [list(p) for p in r.train_episodes],
        "test_returns": r.test_returns,
        "losses": r.losses,
        "failures": r.failures,
        "memory": None if r.memory is None else len(r.memory),
    }


if __name__ == "__main__":
    unset = sorted(k for k, v in PORTABLE_FLOATS.items() if os.environ.get(k) != v)
    if unset:
        sys.exit(f"set {' '.join(f'{k}={PORTABLE_FLOATS[k]}' for k in unset)} first (before torch loads)")
    agents = [a for a in sys.argv[1:] if a != "--write"]
    records = {agent: record(agent) for agent in agents}
    if "--write" in sys.argv:
        FIXTURE.write_text(json.dumps(records, indent=1) + "\n")
    print(json.dumps(records))
