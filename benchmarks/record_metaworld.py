"""Record a LeRobotDataset of Meta-World's scripted experts in the `cr_metaworld` env.

Each episode runs the task's expert (`metaworld.policies`, acting on the raw 39-D observation)
from a seeded start until success or the episode limit; only successful episodes are kept.
Frames hold what `lerobot-eval --env.type=cr_metaworld` later feeds the policy: the camera image
at the env's size, the 4-D state, the 4-D action in [-1, 1] and the env's instruction. Training
data is unperturbed; `--perturbation position_widened --strength s` records the experts under a
graded shift (their starts drawn as lerobot-eval draws them there).

Normalisation: train on this data with MEAN_STD state and MIN_MAX action (the main job's flags).
LeRobot's stored q01/q99 are averages of per-episode quantiles, not global ones: the gripper
action of these experts is ±1 and nearly constant within an episode, so its q01/q99 come out
around 0.2 and QUANTILES maps most gripper values far outside [-1, 1] (training sat at loss ~78).
The min/max over the dataset are exact for a bounded action space.

    MUJOCO_GL=egl python -m benchmarks.record_metaworld --root outputs/metaworld/dataset \\
        --tasks window-open-v3,drawer-open-v3,button-press-v3 --episodes 15
"""

import argparse
import fcntl
import shutil
from pathlib import Path

import numpy as np
from lerobot.datasets import LeRobotDataset
from tqdm import tqdm

from benchmarks.metaworld import TASKS
from lerobot_policy_cr.envs.metaworld_env import CRMetaworldEnv

STATE_NAMES = ["hand_x", "hand_y", "hand_z", "gripper_opening"]
ACTION_NAMES = ["delta_x", "delta_y", "delta_z", "gripper"]


def features(image_size: int) -> dict:
    return {
        "observation.image": {
            "dtype": "image",
            "shape": (image_size, image_size, 3),
            "names": ["height", "width", "channel"],
        },
        "observation.state": {"dtype": "float32", "shape": (4,), "names": STATE_NAMES},
        "action": {"dtype": "float32", "shape": (4,), "names": ACTION_NAMES},
    }


def expert_episode(env: CRMetaworldEnv, seed: int, max_steps: int) -> list[dict] | None:
    """The expert's frames from the start drawn by `seed`, or None if it did not succeed."""
    observation, _ = env.reset(seed=seed)
    frames = []
    for _ in range(max_steps):
        action = np.clip(env.expert_policy.get_action(env.raw_observation), -1.0, 1.0).astype(np.float32)
        frames.append(
            {
                "observation.image": observation["pixels"].copy(),
                "observation.state": observation["agent_pos"].astype(np.float32),
                "action": action,
                "task": env.task_description,
            }
        )
        observation, _, terminated, _, info = env.step(action)
        if info["is_success"]:
            return frames
        if terminated:
            return None
    return None


def record(
    root: str | Path,
    tasks: list[str],
    episodes: int,
    image_size: int = 64,
    max_steps: int = 150,
    seed: int = 0,
    repo_id: str = "local/metaworld_experts",
    perturbation: str = "none",
    strength: float = 0.0,
) -> tuple[LeRobotDataset, dict[str, float]]:
    """Record `episodes` successful expert episodes per task; return the dataset and expert success rates.

    Seeds run from `seed` upwards per task (1000 apart between tasks), so a rerun records the same data.
    """
    root = Path(root)
    if root.exists():
        shutil.rmtree(root)
    dataset = LeRobotDataset.create(
        repo_id, fps=80, features=features(image_size), root=root, use_videos=False
    )
    success_rate = {}
    for task_index, task in enumerate(tasks):
        env = CRMetaworldEnv(
            task,
            perturbation=perturbation,
            episode_length=max_steps,
            observation_height=image_size,
            observation_width=image_size,
            strength=strength,
        )
        kept, tried = 0, 0
        with tqdm(total=episodes, desc=f"expert {task}") as progress:
            while kept < episodes:
                if tried >= 3 * episodes:
                    raise RuntimeError(f"the {task} expert succeeded only {kept}/{tried} times")
                frames = expert_episode(env, seed + 1000 * task_index + tried, max_steps)
                tried += 1
                if frames is None:
                    continue
                for frame in frames:
                    dataset.add_frame(frame)
                dataset.save_episode()
                kept += 1
                progress.update()
        env.close()
        success_rate[task] = kept / tried
    dataset.finalize()
    return dataset, success_rate


def record_once(root: str | Path, tasks: list[str], episodes: int, **options) -> None:
    """`record` to `root` unless a finished recording is there. Processes that share an output
    folder (a grid run as several) take turns on `<root>.lock`, so one records and the others wait
    for it; the recording is written to `<root>.partial` and moved to `root` once finalized, so a
    run killed half-way leaves nothing that reads as done."""
    root = Path(root)
    root.parent.mkdir(parents=True, exist_ok=True)
    with open(root.with_name(root.name + ".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if (root / "meta" / "info.json").exists():
            return
        partial = root.with_name(root.name + ".partial")
        record(partial, tasks, episodes, **options)
        shutil.rmtree(root, ignore_errors=True)  # what an unfinished recording of older code left
        partial.rename(root)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", required=True)
    parser.add_argument("--tasks", default=TASKS)
    parser.add_argument("--episodes", type=int, default=15, help="successful episodes per task")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--max-steps", type=int, default=150)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--perturbation", default="none", help="an env.perturbation (default: none)")
    parser.add_argument("--strength", type=float, default=0.0, help="of a graded perturbation")
    args = parser.parse_args()
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    dataset, success_rate = record(
        args.root,
        tasks,
        args.episodes,
        args.image_size,
        args.max_steps,
        args.seed,
        perturbation=args.perturbation,
        strength=args.strength,
    )
    print(f"{dataset.num_episodes} episodes, {dataset.num_frames} frames in {args.root}")
    for task, rate in success_rate.items():
        print(f"  expert success {task}: {rate:.0%}")


if __name__ == "__main__":
    main()
