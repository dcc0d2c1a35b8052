"""Record a small LeRobotDataset from a LeRobot gym env, so its features match what lerobot-eval feeds.

Random-action rollouts of `pusht` (observation.image at --image-size, state 2, action 2),
`aloha` (observation.images.top 480x640, state 14, action 14) or `cr_libero` (libero_object task
0: observation.images.image and image2 at --image-size, state 8, action 7; needs the `libero`
extra), converted as lerobot-eval converts them (LeRobot's `preprocess_observation`, then the
env's processors) and labelled with the instruction the env sends. The data only has to have the
env's schema: it is for checking the train -> checkpoint -> lerobot-eval path, not for learning
the task.

    MUJOCO_GL=egl python -m examples.make_env_dataset --env pusht --root outputs/pusht_dataset
"""

import argparse
import shutil
from pathlib import Path

import numpy as np
from lerobot.datasets import LeRobotDataset
from lerobot.envs.factory import make_env, make_env_config
from lerobot.envs.utils import preprocess_observation

import lerobot_policy_cr  # noqa: F401  registers cr_libero

# pusht names no task; CR trains with this one and keeps it as its `default_task` for lerobot-eval.
TASKS = {"pusht": "push the T-shaped block onto the target", "aloha": "insertion"}
ENVS = ("aloha", "cr_libero", "pusht")


class EnvRecorder:
    """Frames of a 1-env LeRobot vector env as lerobot-eval sees them, into a new LeRobotDataset."""

    def __init__(self, env_config, env, root: Path, repo_id: str):
        self.env_preprocessor, _ = env_config.get_env_processors()
        self.env = env
        observation, _ = env.reset(seed=0)
        features = {key: self.feature(value) for key, value in self.converted(observation).items()}
        action_dim = env.action_space.shape[-1]
        names = [f"action_{i}" for i in range(action_dim)]
        features["action"] = {"dtype": "float32", "shape": (action_dim,), "names": names}
        self.dataset = LeRobotDataset.create(
            repo_id, fps=env_config.fps, features=features, root=root, use_videos=False
        )

    def converted(self, observation) -> dict:
        """LeRobot's `preprocess_observation`, then the env's processors (the pipeline also
        returns the transition's other, empty, fields)."""
        out = self.env_preprocessor(preprocess_observation(observation))
        return {key: value for key, value in out.items() if key.startswith("observation.")}

    @staticmethod
    def feature(value) -> dict:
        if value.ndim == 4:  # (1, C, H, W) image
            return {"dtype": "image", "shape": (*value.shape[2:], 3), "names": ["height", "width", "channel"]}
        names = [f"state_{i}" for i in range(value.shape[1])]
        return {"dtype": "float32", "shape": (value.shape[1],), "names": names}

    def frame(self, observation, action, task: str) -> dict:
        arrays = {
            key: value[0].permute(1, 2, 0).mul(255).round().byte().numpy()
            if value.ndim == 4
            else value[0].numpy()
            for key, value in self.converted(observation).items()
        }
        return {**arrays, "action": np.asarray(action, dtype=np.float32).reshape(-1), "task": task}


def make_dataset(
    env_type: str, root: str | Path, episodes: int = 2, steps: int = 10, image_size: int = 96, seed: int = 0
):
    root = Path(root)
    if root.exists():
        shutil.rmtree(root)
    size = dict(observation_height=image_size, observation_width=image_size) if env_type != "aloha" else {}
    libero = dict(task="libero_object", task_ids=[0]) if env_type == "cr_libero" else {}
    env_config = make_env_config(env_type, **size, **libero)
    env = next(iter(next(iter(make_env(env_config, n_envs=1).values())).values()))
    recorder = EnvRecorder(env_config, env, root, f"local/{env_type}_random")
    task = TASKS.get(env_type) or env.call("task_description")[0]
    for episode in range(episodes):
        observation, _ = env.reset(seed=seed + episode)
        for _ in range(steps):
            action = env.action_space.sample()
            recorder.dataset.add_frame(recorder.frame(observation, action, task))
            observation, *_ = env.step(action)
        recorder.dataset.save_episode()
    env.close()
    recorder.dataset.finalize()
    return recorder.dataset


if __name__ == "__main__":
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--env", choices=ENVS, default="pusht")
    parser.add_argument("--root", required=True)
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--image-size", type=int, default=96, help="pusht, cr_libero; aloha renders 480x640")
    args = parser.parse_args()
    dataset = make_dataset(args.env, args.root, args.episodes, args.steps, args.image_size)
    print(f"wrote {dataset.meta.total_episodes} episodes, {dataset.meta.total_frames} frames to {args.root}")
