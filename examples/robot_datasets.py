"""Write small local LeRobotDatasets in the layouts of the paper's robots, HSR and TX-G2.

The Hub datasets cannot be reached here, so these copy their schema (keys, dims, names, fps,
video) with synthetic motion, for checking that stock lerobot-train reads them correctly:

- hsr: Toyota HSR, 10 fps, cameras `observation.image.head` / `observation.image.hand` (AV1
  video; note `image`, not `images`), 32-D sparse `observation.state` (8 joints at fixed
  indices, `zero_k` padding) and 32-D `action` (joint diffs, relative gripper, head diffs,
  omnidirectional base), optionally `action.absolute` / `action.relative` and extra keys.
- tx_g2: AgiBot G2-like bimanual robot, 30 fps, three cameras (head, left hand, right hand),
  20-D state/action (two 7-DoF arms, two grippers, head yaw/pitch, waist pitch/lift) with
  dict-style `names` {"axes": [...]}; the object is on the left or the right, and that arm moves.

Task strings are the paper's task families and canonical subtasks (appendix).

    python -m examples.robot_datasets hsr --root outputs/hsr_dataset --image-size 48 64
"""

import argparse
import shutil
from pathlib import Path

import numpy as np
from lerobot.datasets import LeRobotDataset

HSR_JOINTS = [
    "arm_lift",
    "arm_flex",
    "arm_roll",
    "wrist_flex",
    "wrist_roll",
    "hand_motor",
    "head_pan",
    "head_tilt",
]
HSR_ACTIONS = [
    *(f"{j}_diff" for j in HSR_JOINTS[:5]), "gripper_relative", "head_pan_diff", "head_tilt_diff",
    "base_x", "base_y", "base_t_relative",
]  # fmt: skip
HSR_TASKS = [
    "pick up the coffee bottle on the right, and place it into the box labeled 1",
    "pick up the right-hand bottle from the shelves, place it next to any mug on the table, pick up the "
    "left-hand bottle from the shelves, and place it next to a mug that does not already have a bottle",
    "pick up the box labeled 2, and place it beside the box labeled 1",
    "pick up the mug that is not at a rectangle corner, and place it at the missing rectangle corner",
]
TX_G2_AXES = [
    *(f"left_arm_joint_{i}" for i in range(7)), *(f"right_arm_joint_{i}" for i in range(7)),
    "left_gripper", "right_gripper", "head_yaw", "head_pitch", "waist_pitch", "waist_lift",
]  # fmt: skip
TX_G2_TASKS = [
    "pick up the yellow bowl from the desk, stack the yellow bowl on the grey bowl",
    "pick up the green socks from the desk, place the green socks into the basket",
    "pick up the light-blue spoon from the grey bowl, place the spoon in the yellow bowl",
    "pick up the yellow dish from the desk, place the yellow dish in the wooden dish rack",
]


def _padded(names: list[str], size: int = 32) -> list[str]:
    return names + [f"zero_{k}" for k in range(len(names), size)]


def _camera(shape, video: bool) -> dict:
    return {
        "dtype": "video" if video else "image",
        "shape": (*shape, 3),
        "names": ["height", "width", "channel"],
    }


def hsr_features(image_size=(480, 640), with_extra_keys: bool = False) -> dict:
    vector = lambda names: {"dtype": "float32", "shape": (len(names),), "names": names}  # noqa: E731
    features = {
        "observation.image.head": _camera(image_size, video=True),
        "observation.image.hand": _camera(image_size, video=True),
        "observation.state": vector(_padded(HSR_JOINTS)),
        "action": vector(_padded(HSR_ACTIONS)),
    }
    if with_extra_keys:
        features |= {
            "action.absolute": vector(_padded(HSR_ACTIONS)),
            "action.relative": vector(_padded(HSR_ACTIONS)),
            "observation.wrist_wrench": vector(["fx", "fy", "fz", "tx", "ty", "tz"]),
            "observation.end_effector_pose": vector(["x", "y", "z", "qx", "qy", "qz", "qw"]),
        }
    return features


def tx_g2_features(image_size=(480, 640)) -> dict:
    vector = {"dtype": "float32", "shape": (len(TX_G2_AXES),), "names": {"axes": TX_G2_AXES}}
    cameras = ("head", "hand_left", "hand_right")
    return {**{f"observation.images.{c}": _camera(image_size, video=False) for c in cameras},
            "observation.state": dict(vector), "action": dict(vector)}  # fmt: skip


def _frames(features: dict, rng: np.random.Generator) -> dict:
    return {
        k: rng.integers(0, 255, f["shape"], dtype=np.uint8)
        for k, f in features.items()
        if f["dtype"] in ("image", "video")
    }


def make_hsr(
    root, episodes=2, steps=12, image_size=(480, 640), with_extra_keys=False, seed=0
) -> LeRobotDataset:
    features = hsr_features(image_size, with_extra_keys)
    dataset = _create("local/hsr_synthetic", 10, features, root, robot_type="hsr")
    rng = np.random.default_rng(seed)
    for episode in range(episodes):
        joints = rng.uniform(-1, 1, len(HSR_JOINTS))
        for _ in range(steps):
            action = np.zeros(32, dtype=np.float32)
            action[: len(HSR_ACTIONS)] = rng.normal(0, 0.05, len(HSR_ACTIONS))
            state = np.zeros(32, dtype=np.float32)
            state[: len(HSR_JOINTS)] = joints
            frame = {**_frames(features, rng), "observation.state": state, "action": action}
            if with_extra_keys:
                frame |= {
                    "action.absolute": state.copy(),
                    "action.relative": action.copy(),
                    "observation.wrist_wrench": rng.normal(size=6).astype(np.float32),
                    "observation.end_effector_pose": rng.normal(size=7).astype(np.float32),
                }
            dataset.add_frame({**frame, "task": HSR_TASKS[episode % len(HSR_TASKS)]})
            joints[:5] += action[:5]
            joints[6:8] += action[6:8]
        dataset.save_episode()
    dataset.finalize()
    return dataset


def make_tx_g2(root, episodes=2, steps=24, image_size=(480, 640), seed=0) -> LeRobotDataset:
    features = tx_g2_features(image_size)
    dataset = _create("local/tx_g2_synthetic", 30, features, root, robot_type="tx_g2")
    rng = np.random.default_rng(seed)
    for episode in range(episodes):
        side = ("left", "right")[episode % 2]  # the object's side: that arm moves
        state = rng.uniform(-0.5, 0.5, len(TX_G2_AXES)).astype(np.float32)
        arm = slice(0, 7) if side == "left" else slice(7, 14)
        for _ in range(steps):
            action = state.copy()
            action[arm] += rng.normal(0, 0.05, 7).astype(np.float32)
            action[14 if side == "left" else 15] = rng.uniform(0, 1)  # that arm's gripper
            task = f"{TX_G2_TASKS[episode % len(TX_G2_TASKS)]} (object on the {side})"
            dataset.add_frame(
                {**_frames(features, rng), "observation.state": state.copy(), "action": action, "task": task}
            )
            state = action
        dataset.save_episode()
    dataset.finalize()
    return dataset


def _create(repo_id, fps, features, root, robot_type) -> LeRobotDataset:
    root = Path(root)
    if root.exists():
        shutil.rmtree(root)
    use_videos = any(f["dtype"] == "video" for f in features.values())
    return LeRobotDataset.create(
        repo_id, fps=fps, features=features, root=root, robot_type=robot_type, use_videos=use_videos
    )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("layout", choices=["hsr", "tx_g2"])
    parser.add_argument("--root", required=True)
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--steps", type=int, default=None, help="frames per episode (hsr 12, tx_g2 24)")
    parser.add_argument("--image-size", type=int, nargs=2, default=(480, 640), metavar=("H", "W"))
    parser.add_argument(
        "--with-extra-keys", action="store_true", help="hsr: action.absolute/.relative, wrench, pose"
    )
    args = parser.parse_args()
    size = tuple(args.image_size)
    if args.layout == "hsr":
        dataset = make_hsr(args.root, args.episodes, args.steps or 12, size, args.with_extra_keys)
    else:
        dataset = make_tx_g2(args.root, args.episodes, args.steps or 24, size)
    print(f"wrote {dataset.meta.total_episodes} episodes, {dataset.meta.total_frames} frames to {args.root}")
