"""dmm_rl.envs: the environments of dmm_rl (this folder installs as ``dmm_rl.envs``, so that a project's own
``envs`` package never shadows it); importing it registers their gymnasium ids.

The entry points are strings, so registering costs nothing until an env is made:
``gymnasium.make("dmm_rl/Shower-v0")`` after ``import dmm_rl``, or
``gymnasium.make("dmm_rl.envs:dmm_rl/Shower-v0")`` with no import.
"""

import gymnasium

_GYM_IDS = {
    "dmm_rl/Shower-v0": "dmm_rl.envs.shower:ShowerGymEnv",
    "dmm_rl/PegInsertion-v0": "dmm_rl.envs.peg_insertion:PegInsertionGymEnv",
}

for _env_id, _entry_point in _GYM_IDS.items():
    if _env_id not in gymnasium.registry:
        gymnasium.register(id=_env_id, entry_point=_entry_point)
