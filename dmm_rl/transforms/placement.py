"""Where a transform sits: in an env (it has a parent env), in a replay buffer, or nowhere (called by hand).

TorchRL's own ``Transform.container`` raises for a transform appended to a replay buffer (its Compose has no
container), so the buffer case is read from the container link itself, here only.
"""

from __future__ import annotations

from torchrl.envs.transforms import Transform


def in_replay_buffer(transform: Transform) -> bool:
    """Whether ``transform`` was appended to a replay buffer (a container, and no parent env)."""
    return transform.__dict__.get("_container") is not None and transform.parent is None
