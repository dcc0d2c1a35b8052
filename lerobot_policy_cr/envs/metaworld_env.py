"""The gym env behind `--env.type=cr_metaworld` (fields and perturbations: configuration_metaworld.py).

`CRMetaworldEnv` is LeRobot's `MetaworldEnv` (same observations, success signal, `task_description`,
scripted `expert_policy`) with its Meta-World env built at the requested size and without shadows,
its episode limit set, and each reset drawing the scene from an RNG seeded by the reset's seed.
"""

import types

import metaworld
import mujoco
import numpy as np
from lerobot.envs.metaworld import TASK_DESCRIPTIONS, MetaworldEnv

# Paraphrases with words the training instructions do not use (the `semantic` perturbation).
PARAPHRASES = {
    "reach-v3": "move the gripper tip to the target spot",
    "push-v3": "shove the small puck until it sits on the goal",
    "button-press-v3": "push the red button in",
    "button-press-wall-v3": "go around the barrier and push the button in",
    "drawer-open-v3": "pull the drawer out",
    "drawer-close-v3": "slide the drawer shut",
    "door-open-v3": "swing the door open",
    "door-close-v3": "swing the door shut",
    "window-open-v3": "slide the window sideways until it is open",
    "window-close-v3": "slide the window sideways until it is shut",
    "reach-wall-v3": "go around the barrier and move the gripper tip to the target spot",
    "push-wall-v3": "go around the barrier and shove the puck onto the goal",
}

# Trained task -> the held-out variant played under the `task` perturbation.
HELD_OUT_VARIANTS = {
    "reach-v3": "reach-wall-v3",
    "push-v3": "push-wall-v3",
    "button-press-v3": "button-press-wall-v3",
    "drawer-open-v3": "drawer-close-v3",
    "drawer-close-v3": "drawer-open-v3",
    "door-open-v3": "door-close-v3",
    "door-close-v3": "door-open-v3",
    "window-open-v3": "window-close-v3",
    "window-close-v3": "window-open-v3",
}

# Root bodies of the scene that are not manipulated objects (the robot, its mocap, the table).
SCENE_ROOTS = {"world", "base", "mocap", "tablelink", "RetainingWall"}


def draw_outside(rng: np.random.Generator, low: np.ndarray, high: np.ndarray, margin: float) -> np.ndarray:
    """A point whose every randomised coordinate lies outside [low, high] by at most margin·(high-low).

    Coordinates with low == high (not randomised in training) keep their value.
    """
    width = high - low
    side = rng.random(low.shape) < 0.5
    offset = rng.uniform(0.0, margin * width)
    point = np.where(side, low - offset, high + offset)
    return np.where(width > 0, point, low)


def draw_widened(rng: np.random.Generator, low: np.ndarray, high: np.ndarray, strength: float) -> np.ndarray:
    """A point drawn uniformly from [low, high] widened by strength·(high-low) on each side.

    strength = 0 is the training distribution, draw for draw (`rng.uniform(low, high)`).
    Coordinates with low == high (not randomised in training) keep their value.
    """
    width = high - low
    return rng.uniform(low - strength * width, high + strength * width)


class CRMetaworldEnv(MetaworldEnv):
    def __init__(
        self,
        task: str,
        perturbation: str = "none",
        episode_length: int = 150,
        observation_height: int = 64,
        observation_width: int = 64,
        position_margin: float = 0.5,
        strength: float = 0.0,
        camera_name: str = "corner2",
    ):
        task = task.replace("metaworld-", "")
        for table, kind in ((PARAPHRASES, "semantic"), (HELD_OUT_VARIANTS, "task")):
            if perturbation == kind and task not in table:
                raise ValueError(
                    f"env.perturbation={kind!r} has no entry for task {task!r}; "
                    f"tasks with one: {sorted(table)}"
                )
        played = HELD_OUT_VARIANTS[task] if perturbation == "task" else task
        if played not in TASK_DESCRIPTIONS:
            raise ValueError(
                f"env.task: unknown Meta-World task {played!r}; known: {sorted(TASK_DESCRIPTIONS)}"
            )
        super().__init__(
            task=played,
            camera_name=camera_name,
            obs_type="pixels_agent_pos",
            observation_width=observation_width,
            observation_height=observation_height,
        )
        self.trained_task = task
        self.perturbation = perturbation
        self.position_margin = position_margin
        self.strength = strength
        self._max_episode_steps = episode_length
        if perturbation == "semantic":
            self.task_description = PARAPHRASES[task]
        self._rng = np.random.default_rng()
        self._last_frame = None
        self.raw_observation = None  # the 39-D Meta-World observation the scripted expert acts on

    def _ensure_env(self) -> None:
        if self._env is not None:
            return
        benchmark = metaworld.MT1(self._env_name, seed=42)
        env = benchmark.train_classes[self._env_name](
            render_mode="rgb_array",
            camera_name=self.camera_name,
            width=self.observation_width,
            height=self.observation_height,
        )
        env.set_task(benchmark.train_tasks[0])
        if self.camera_name == "corner2":
            env.model.cam_pos[2] = [0.75, 0.075, 0.7]  # LeRobot's view of the table
        env.model.vis.quality.shadowsize = 0
        env.model.vis.quality.offsamples = 0
        # Meta-World draws start positions in `_get_state_rand_vec`, called again inside many
        # tasks' reset until their constraints hold (so a frozen vector can loop forever): ours
        # draws from the episode's RNG, in or outside the training range.
        env._get_state_rand_vec = types.MethodType(lambda _: self._draw_start(), env)
        self._env = env
        model = env.model
        root_names = [
            mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, model.body_rootid[model.geom_bodyid[g]])
            for g in range(model.ngeom)
        ]
        self.object_geoms = np.array([g for g, name in enumerate(root_names) if name not in SCENE_ROOTS])
        self.object_roots = [root_names[g] for g in self.object_geoms]

    def _draw_start(self) -> np.ndarray:
        space = self._env._random_reset_space
        if self.perturbation == "position":
            start = draw_outside(self._rng, space.low, space.high, self.position_margin)
        elif self.perturbation == "position_widened":
            start = draw_widened(self._rng, space.low, space.high, self.strength)
        else:
            start = self._rng.uniform(space.low, space.high)
        self._env._last_rand_vec = start
        return start

    def _recolour_objects(self) -> None:
        """Give each object (root body) one colour drawn from the episode's RNG; materials dropped."""
        model = self._env.model
        colours = {root: self._rng.uniform(0.0, 1.0, 3) for root in dict.fromkeys(self.object_roots)}
        for geom, root in zip(self.object_geoms, self.object_roots, strict=True):
            model.geom_matid[geom] = -1
            model.geom_rgba[geom, :3] = colours[root]

    def reset(self, seed: int | None = None, **kwargs):
        self._ensure_env()
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        if self.perturbation == "object":
            self._recolour_objects()
        return super().reset(seed=seed, **kwargs)

    def _format_raw_obs(self, raw_obs: np.ndarray):
        self.raw_observation = raw_obs
        observation = super()._format_raw_obs(raw_obs)
        self._last_frame = observation["pixels"]
        return observation

    def render(self) -> np.ndarray:
        """The frame of the last observation (lerobot-eval's videos), not a second render per step."""
        if self._last_frame is None:
            return super().render()
        return self._last_frame.copy()
