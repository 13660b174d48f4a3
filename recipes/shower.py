"""Shower: DQN vs the DQN-DMM variants over seeds (the paper's Section III.B).

A thin caller of :mod:`dmm_rl.experiments.shower` (the same as ``dmm-rl compare shower ...``);
``--help`` lists the options.
"""

import sys

from dmm_rl.cli import main

if __name__ == "__main__":
    sys.exit(main(["compare", "shower", *sys.argv[1:]]))
