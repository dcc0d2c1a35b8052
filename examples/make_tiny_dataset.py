"""Write a small local LeRobotDataset for the tiny CR: a 2-D reaching toy, rendered as images.

A dot starts at a random position and moves towards one of two goals; the task string says
which ("move the dot to the left goal" / "... right goal"), so the policy must read both the
image and the instruction. Observation: `observation.images.top` (H x W RGB, the dot and both
goals drawn), `observation.state` (dot x, y); action: the next (dx, dy) step.

    python -m examples.make_tiny_dataset --root outputs/cr_tiny_dataset
"""

import argparse
import shutil
from pathlib import Path

import numpy as np
from lerobot.datasets import LeRobotDataset

REPO_ID = "local/cr_tiny_reach"
GOALS = {"left": np.array([-0.6, 0.0]), "right": np.array([0.6, 0.0])}


def render(position: np.ndarray, size: int) -> np.ndarray:
    image = np.zeros((size, size, 3), dtype=np.uint8)
    for (x, y), channel in ((GOALS["left"], 1), (GOALS["right"], 2), (position, 0)):
        col, row = int((x + 1) / 2 * (size - 1)), int((1 - (y + 1) / 2) * (size - 1))
        image[max(row - 1, 0) : row + 2, max(col - 1, 0) : col + 2, channel] = 255
    return image


def make_dataset(
    root: str | Path, episodes: int = 6, steps: int = 40, image_size: int = 32, seed: int = 0
) -> LeRobotDataset:
    root = Path(root)
    if root.exists():
        shutil.rmtree(root)
    features = {
        "observation.images.top": {
            "dtype": "image",
            "shape": (image_size, image_size, 3),
            "names": ["height", "width", "channel"],
        },
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["dx", "dy"]},
    }
    dataset = LeRobotDataset.create(REPO_ID, fps=10, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(seed)
    for episode in range(episodes):
        side = ("left", "right")[episode % 2]
        position = rng.uniform(-0.8, 0.8, size=2)
        for _ in range(steps):
            action = np.clip(GOALS[side] - position, -0.1, 0.1) + rng.normal(0, 0.005, size=2)
            dataset.add_frame(
                {
                    "observation.images.top": render(position, image_size),
                    "observation.state": position.astype(np.float32),
                    "action": action.astype(np.float32),
                    "task": f"move the dot to the {side} goal",
                }
            )
            position = np.clip(position + action, -1, 1)
        dataset.save_episode()
    dataset.finalize()
    return dataset


if __name__ == "__main__":
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--root", default="outputs/cr_tiny_dataset")
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--image-size", type=int, default=32)
    args = parser.parse_args()
    dataset = make_dataset(args.root, args.episodes, args.steps, args.image_size)
    print(f"wrote {dataset.meta.total_episodes} episodes, {dataset.meta.total_frames} frames to {args.root}")
