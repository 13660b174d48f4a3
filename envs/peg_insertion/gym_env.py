"""Gymnasium env over the dm_control peg-insertion task (id "dmm_rl/PegInsertion-v0")."""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np

from .task import OBSERVATION_BOUNDS, check_action, control, flat_observation, load


class PegInsertionGymEnv(gymnasium.Env):
    """Discrete(5) actions in the paper's order (Discrete(6) with guarded_push=True: GUARDED_ACTION_NAMES);
    a flat float32 observation: force N, hole index, angle deg (plus torque N m and depth mm with
    extended_observation=True).

    `terminated` means the peg went in (info "success"), the physics diverged (info "diverged": a failure,
    with reward -step_cost and the last valid observation; see
    :class:`dmm_rl.envs.peg_insertion.PhysicsDivergenceWarning`), or, with safety_stop, a push exceeded
    force_limit;
    `truncated` means the task's step budget (max_steps) ran out, so no TimeLimit wrapper is needed. info
    carries "success", "diverged", "violation" (a push above force_limit without inserting), "force",
    "depth" (m) and "steps". Keyword arguments go to :func:`dmm_rl.envs.peg_insertion.load`.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, render_mode: str | None = None, **load_kwargs: Any) -> None:
        """Build the dm_control environment; `render_mode="rgb_array"` needs MUJOCO_GL (egl or osmesa)."""
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self._env = load(**load_kwargs)
        low, high = np.array(OBSERVATION_BOUNDS[: len(self._env.observation_spec())], dtype=np.float32).T
        self.observation_space = gymnasium.spaces.Box(low, high, dtype=np.float32)
        self.action_space = gymnasium.spaces.Discrete(self._env.task.num_actions)

    @property
    def dm_env(self) -> control.Environment:
        """The wrapped dm_control Environment (physics at .physics, task at .task)."""
        return self._env

    def _info(self) -> dict[str, Any]:
        task = self._env.task
        return {
            "success": task.success,
            "diverged": task.diverged,
            "violation": task.violation,
            "force": task.force,
            "depth": task.depth,
            "steps": task.steps,
        }

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode; a seed reseeds the task's start-state generator."""
        super().reset(seed=seed)
        if seed is not None:
            self._env.task.seed(seed)
        timestep = self._env.reset()
        return flat_observation(timestep.observation).astype(np.float32), self._info()

    def step(
        self, action: int | np.integer | np.ndarray
    ) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Run one whole motion (lift, move or rotate, push) and return the settled observation."""
        action = check_action(action, self._env.task.num_actions)
        task = self._env.task
        if task.episode_over:
            raise RuntimeError("the peg-insertion episode is over (terminated or truncated); call reset()")
        timestep = self._env.step(action)
        obs = flat_observation(timestep.observation).astype(np.float32)
        return obs, float(timestep.reward), task.terminated, task.truncated, self._info()

    def render(self) -> np.ndarray | None:
        """An RGB image of the scene from the "fixed" camera (render_mode="rgb_array")."""
        if self.render_mode != "rgb_array":
            return None
        return self._env.physics.render(height=480, width=640, camera_id="fixed")
