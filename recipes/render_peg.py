"""Renders the peg-insertion scene to a PNG (needs an offscreen OpenGL: MUJOCO_GL=egl or osmesa).

MUJOCO_GL=egl python recipes/render_peg.py --out recipes/results/peg_insertion/scene.png
"""

from __future__ import annotations

import argparse
import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from dmm_rl import atomic  # noqa: E402
from dmm_rl.envs.peg_insertion import PegInsertionGymEnv  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", default="results/peg_insertion/scene.png")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    env = PegInsertionGymEnv(render_mode="rgb_array")
    env.reset(seed=args.seed)
    frames = [env.render()]
    for action in (2, 1):  # go to the square hole, rotate right: one whole motion each
        env.step(action)
        frames.append(env.render())
    fig, axes = plt.subplots(1, len(frames), figsize=(5 * len(frames), 4))
    for ax, frame, title in zip(axes, frames, ("start", "after 'square hole'", "after 'rotate right'")):
        ax.imshow(frame)
        ax.set(title=title, xticks=[], yticks=[])
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    with atomic.atomic_open(args.out) as f:
        f.write(buf.getvalue())
    print("wrote", args.out)


if __name__ == "__main__":
    main()
