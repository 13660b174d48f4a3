"""Environments of dmm_rl; importing this package registers their gymnasium ids.

The entry points are strings, so registering costs nothing until an env is made.
"""

import gymnasium

_GYM_IDS = {
    "dmm_rl/Shower-v0": "envs.shower:ShowerGymEnv",
    "dmm_rl/PegInsertion-v0": "envs.peg_insertion:PegInsertionGymEnv",
}

for _env_id, _entry_point in _GYM_IDS.items():
    if _env_id not in gymnasium.registry:
        gymnasium.register(id=_env_id, entry_point=_entry_point)
