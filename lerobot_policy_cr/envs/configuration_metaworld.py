"""`--env.type=cr_metaworld`: LeRobot's Meta-World env made fit for CR's evaluation on a CPU.

The same observation keys and action space as LeRobot's `metaworld` env (`observation.image`,
`observation.state` (4), action (4) in [-1, 1]), plus what its wrapper lacks: the observation size
is honoured, the 4096² shadow map is switched off (~186 ms -> ~25 ms per step at 64 px), the
episode limit is a field, and one LIBERO-PRO-style perturbation family is chosen by a field:

- `none`: the training distribution (what `benchmarks/record_metaworld.py` records);
- `position`: object/goal start positions drawn outside the training range (see
  `metaworld_env.draw_outside`): every randomised coordinate outside at once, however small
  `position_margin`, so success falls off a cliff rather than grading;
- `position_widened`: the graded position family. Start positions are drawn uniformly from the
  training range widened by `strength` × its width on each side (`metaworld_env.draw_widened`):
  strength 0 is the training distribution (the same episodes as `none`), and a larger strength
  puts more starts further outside;
- `object`: every object geom recoloured (colour drawn per episode);
- `semantic`: a paraphrase of the instruction (`metaworld_env.PARAPHRASES`), which is what the
  policy is sent (unlike LIBERO-PRO's harness, which sends the original: its issues #14/#27);
- `task`: the held-out variant of each trained task (`metaworld_env.HELD_OUT_VARIANTS`), with the
  variant's own instruction.

Every draw comes from an RNG seeded by the episode's seed (`lerobot-eval --seed`), so a
perturbed evaluation is reproducible. This module imports no Meta-World: the env is built in
`create_envs`.
"""

from dataclasses import dataclass, field

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig, _make_vec_env_cls
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_STATE

PERTURBATIONS = ("none", "position", "position_widened", "object", "semantic", "task")
GRADED = ("position_widened",)  # the perturbations `strength` applies to


@EnvConfig.register_subclass("cr_metaworld")
@dataclass
class CRMetaworldEnvConfig(EnvConfig):
    task: str = "window-open-v3,drawer-open-v3,button-press-v3"  # comma-separated Meta-World tasks
    fps: int = 80
    perturbation: str = "none"
    episode_length: int = 150
    observation_height: int = 64
    observation_width: int = 64
    # Fraction of each randomised coordinate's training range added on both sides; `position`
    # draws start positions in that band, outside the training range.
    position_margin: float = 0.5
    # How far a graded perturbation (`GRADED`) moves from the training distribution (0: not at all).
    strength: float = 0.0
    camera_name: str = "corner2"
    features: dict[str, PolicyFeature] = field(
        default_factory=lambda: {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(4,))}
    )
    features_map: dict[str, str] = field(
        default_factory=lambda: {ACTION: ACTION, "agent_pos": OBS_STATE, "pixels/top": OBS_IMAGE}
    )

    def __post_init__(self):
        if self.perturbation not in PERTURBATIONS:
            raise ValueError(
                f"env.perturbation={self.perturbation!r} is not one of {PERTURBATIONS}: choose one"
            )
        if self.episode_length < 1:
            raise ValueError(f"env.episode_length must be >= 1, got {self.episode_length}")
        if self.position_margin <= 0:
            raise ValueError(f"env.position_margin must be > 0, got {self.position_margin}")
        if self.strength < 0:
            raise ValueError(f"env.strength must be >= 0, got {self.strength}")
        if self.strength and self.perturbation not in GRADED:
            raise ValueError(
                f"env.strength={self.strength} applies to the graded perturbations {GRADED}, not to "
                f"env.perturbation={self.perturbation!r}: drop it or choose a graded perturbation"
            )
        self.features["agent_pos"] = PolicyFeature(type=FeatureType.STATE, shape=(4,))
        self.features["pixels/top"] = PolicyFeature(
            type=FeatureType.VISUAL, shape=(self.observation_height, self.observation_width, 3)
        )

    @property
    def tasks(self) -> list[str]:
        return [name.strip() for name in self.task.split(",") if name.strip()]

    @property
    def gym_kwargs(self) -> dict:
        return {
            "perturbation": self.perturbation,
            "episode_length": self.episode_length,
            "observation_height": self.observation_height,
            "observation_width": self.observation_width,
            "position_margin": self.position_margin,
            "strength": self.strength,
            "camera_name": self.camera_name,
        }

    def create_envs(self, n_envs: int, use_async_envs: bool = False):
        """{task: {0: VectorEnv of n_envs}}: one suite per trained task, named by it."""
        from .metaworld_env import CRMetaworldEnv

        if not self.tasks:
            raise ValueError("env.task is empty: pass comma-separated Meta-World tasks, e.g. reach-v3")
        env_cls = _make_vec_env_cls(use_async_envs, n_envs)
        return {
            name: {0: env_cls([lambda name=name: CRMetaworldEnv(name, **self.gym_kwargs)] * n_envs)}
            for name in self.tasks
        }
