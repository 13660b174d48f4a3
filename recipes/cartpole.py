"""CartPole-v1: DQN, the DQN-DMM variants and SB3's DQN over seeds (the paper's Section III.A).

A thin caller of :mod:`dmm_rl.experiments.cartpole` (the same as ``dmm-rl compare cartpole ...``);
``--help`` lists the options.
"""

import sys

from dmm_rl.cli import main

if __name__ == "__main__":
    sys.exit(main(["compare", "cartpole", *sys.argv[1:]]))
