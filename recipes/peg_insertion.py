"""Peg insertion: DQN vs the DQN-DMM variants over seeds (the paper's Section III.C).

A thin caller of :mod:`dmm_rl.experiments.peg_insertion` (the same as ``dmm-rl compare peg ...``);
``--help`` lists the options.
"""

import sys

from dmm_rl.cli import main

if __name__ == "__main__":
    sys.exit(main(["compare", "peg", *sys.argv[1:]]))
