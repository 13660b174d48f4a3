"""Behaviour is pinned: a CartPole run of ``dqn`` and of the bounded ``dmm`` (seed 0, 6,000 frames, no stop)
gives, bit for bit, the evaluation returns, training episodes, test returns and losses of the fixture
``tests/fixtures/pinned_cartpole.json``.

Why it holds on any x86-64 machine: the runs go through ``tests/pinned_cartpole.py`` in a fresh interpreter
with :data:`PORTABLE_FLOATS` set, so MKL and torch take one code path whatever the CPU (an AVX2 and an
AVX-512 machine otherwise round differently: the natively run records differ in the first evaluation). The
fixture was written so (``MKL_CBWR=COMPATIBLE ATEN_CPU_CAPABILITY=default ONEDNN_MAX_CPU_ISA=SSE41 python
tests/pinned_cartpole.py dqn dmm --write``) at commit b0dfb64, whose behaviour is 63c8c11's (the pin before
the architecture's redesign) but for the tie rule of a00eb25: under these floats the dqn run meets one exact
tie of Q-values in its last blocks, which 63c8c11 stored as a two-hot action and which is now the first
maximum (``dmm_rl.greedy``); natively the two commits give the same bits on this machine.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from pinned_cartpole import FIXTURE, PORTABLE_FLOATS

PINNED = json.loads(FIXTURE.read_text())


@pytest.mark.slow  # two 6,000-frame training runs
@pytest.mark.parametrize("agent", sorted(PINNED))
def test_run_is_bit_for_bit_the_recorded_one(agent):
    script = Path(__file__).with_name("pinned_cartpole.py")
    env = {**os.environ, **PORTABLE_FLOATS, "TORCHRL_LOGGING_LEVEL": "WARNING"}
    done = subprocess.run(
        [sys.executable, str(script), agent], capture_output=True, text=True, env=env, timeout=900
    )
    assert done.returncode == 0, done.stderr[-3000:]
    got = json.loads(done.stdout.strip().splitlines()[-1])[agent]
    want = PINNED[agent]
    for key in ("frames", "eval_history", "train_episodes", "test_returns", "losses", "failures", "memory"):
        assert got[key] == want[key], key
