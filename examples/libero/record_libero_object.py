"""Record a LeRobotDataset of a scripted pick-and-place expert on LIBERO-Object (`cr_libero`).

The expert acts from privileged state, the object and basket positions the simulation holds
(`<object>_1_pos`, `basket_1_pos`, `robot0_eef_pos` of LIBERO's raw observation): above the
object named in the instruction, down, close, up, over the basket, open; each phase's target is
fixed when the phase starts and reached by proportional control of the end effector (LIBERO's
OSC delta actions, gripper -1 open / +1 close). Only successful episodes are kept. Frames hold
what `lerobot-eval --env.type=cr_libero` feeds the policy (`make_env_dataset.EnvRecorder`): both
cameras at the env's size, the 8-D state, the 7-D action and the instruction the env sends.

Measured (2 episodes per task, 64 px): 8/20 successful, 40 %: tasks 0, 5, 6, 8 2/2, the other
six 0/2, every failure a missed grasp after all phases (e.g. task 1, cream cheese: the fingers
close on nothing, the box lies flat and its yaw is not matched). Below the 50 % the issue set
for recording a training set; aligning the gripper's yaw with the object's quaternion and a
per-object grasp height are the next steps.

    MUJOCO_GL=egl python -m examples.libero.record_libero_object --root outputs/libero/dataset --episodes 3
"""

import argparse
import shutil
from pathlib import Path

import numpy as np
from lerobot.envs.factory import make_env, make_env_config

from examples.make_env_dataset import EnvRecorder

SUITE = "libero_object"
GAIN = 12.0  # action per metre of position error (OSC deltas are clipped to [-1, 1])
REACHED = 0.02  # metres
PHASE_STEPS = 80  # a phase that has not reached its target by then gives way to the next
GRIPPER_STEPS = 15


class PickPlaceExpert:
    """Phases (target as a function of the raw observation at the phase's start, gripper)."""

    def __init__(self, instruction: str, raw: dict):
        objects = [
            k.removesuffix("_1_pos") for k in raw if k.endswith("_1_pos") and not k.startswith("basket")
        ]
        named = [name for name in objects if name in instruction.replace(" ", "_")]
        if not named:
            raise ValueError(f"no object of the scene {objects} is named in {instruction!r}")
        target = max(named, key=len)  # "cream_cheese", not "cheese"
        self.phases = [
            (lambda r: r[f"{target}_1_pos"] + [0, 0, 0.10], -1.0),
            (lambda r: r[f"{target}_1_pos"], -1.0),
            (None, 1.0),
            (lambda r: r["robot0_eef_pos"] + [0, 0, 0.18], 1.0),
            (lambda r: r["basket_1_pos"] + [0, 0, 0.20], 1.0),
            (None, -1.0),
        ]
        self.phase, self.steps, self.target = 0, 0, None

    def act(self, raw: dict) -> np.ndarray:
        make_target, gripper = self.phases[min(self.phase, len(self.phases) - 1)]
        action = np.zeros(7, dtype=np.float32)
        action[6] = gripper
        self.steps += 1
        if make_target is None:
            if self.steps > GRIPPER_STEPS:
                self.next_phase()
            return action
        if self.target is None:
            self.target = make_target(raw)
        error = self.target - raw["robot0_eef_pos"]
        action[:3] = np.clip(GAIN * error, -1.0, 1.0)
        if np.linalg.norm(error) < REACHED or self.steps > PHASE_STEPS:
            self.next_phase()
        return action

    def next_phase(self):
        self.phase, self.steps, self.target = self.phase + 1, 0, None


def expert_episode(recorder: EnvRecorder, seed: int) -> tuple[list[dict], bool]:
    """The expert's frames from the env's next initial state, and whether it succeeded."""
    env = recorder.env
    observation, _ = env.reset(seed=seed)
    sim = env.envs[0]  # LeRobot's LiberoEnv; its `_env` is LIBERO's OffScreenRenderEnv
    instruction = sim.task_description
    raw = sim._env.env._get_observations()
    expert = PickPlaceExpert(instruction, raw)
    frames = []
    for _ in range(sim._max_episode_steps):
        action = expert.act(raw)
        frames.append(recorder.frame(observation, action, instruction))
        observation, _, terminated, truncated, info = env.step(action[None])
        raw = sim._env.env._get_observations()
        if info["is_success"][0]:
            return frames, True
        if terminated[0] or truncated[0]:
            break
    return frames, False


def record(
    root, episodes: int, task_ids=range(10), image_size: int = 64, repo_id="local/libero_object_expert"
):
    """`episodes` successful episodes per task; returns the dataset and the expert's success rates."""
    root = Path(root)
    if root.exists():
        shutil.rmtree(root)
    recorder, success = None, {}
    for task_id in task_ids:
        config = make_env_config(
            "cr_libero",
            task=SUITE,
            task_ids=[task_id],
            observation_height=image_size,
            observation_width=image_size,
        )
        env = make_env(config, n_envs=1)[SUITE][task_id]
        if recorder is None:
            recorder = EnvRecorder(config, env, root, repo_id)
        recorder.env = env
        kept = tried = 0
        while kept < episodes and tried < 3 * episodes:
            frames, succeeded = expert_episode(recorder, seed=tried)
            tried += 1
            if succeeded:
                for frame in frames:
                    recorder.dataset.add_frame(frame)
                recorder.dataset.save_episode()
                kept += 1
        success[task_id] = kept / tried
        print(f"task {task_id}: {kept}/{tried} successful", flush=True)
        env.close()
    recorder.dataset.finalize()
    return recorder.dataset, success


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", required=True)
    parser.add_argument("--episodes", type=int, default=3, help="successful episodes per task")
    parser.add_argument("--task-ids", type=int, nargs="+", default=list(range(10)))
    parser.add_argument("--image-size", type=int, default=64)
    args = parser.parse_args()
    dataset, success = record(args.root, args.episodes, args.task_ids, args.image_size)
    print(f"{dataset.num_episodes} episodes, {dataset.num_frames} frames in {args.root}")
    print(f"expert success: {np.mean(list(success.values())):.0%} ({success})")


if __name__ == "__main__":
    main()
