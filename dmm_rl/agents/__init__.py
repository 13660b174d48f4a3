"""The agents: algorithms built from TorchRL parts and the library (DQN, SAC, the learned safety critic,
SB3's DQN as a peer), and the DMM's parts any of them attaches (:mod:`.dmm`)."""
