"""`CRConfig`: π0.5's configuration plus what Continuous Reasoning adds.

Every π0.5 field keeps its name and meaning (this class subclasses `PI05Config`); the
defaults below that differ from π0.5 are the paper's "Default H16 training configuration".
"""

import dataclasses
from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig
from lerobot.policies.pi05.configuration_pi05 import PI05Config
from lerobot.configs.types import FeatureType
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from .backbone import GEMMA_VARIANTS, SMALL_VARIANTS, TINY_VOCAB_SIZE, vision_config
from .tiny_tokenizer import PACKAGED_TOKENIZER

PALIGEMMA_VOCAB_SIZE = 257152
PALIGEMMA_TOKENIZER = "google/paligemma-3b-pt-224"
# The fields whose value scales one call's time or memory without adding a weight (the chunk's
# attention mask grows with chunk_size², the thoughts and denoising steps run one after another),
# each bounded far above π0.5's and CR's values (50 / 16, 10, 200, 2, 224, 32): a config decoded
# from any file (config.json, a resumed train_config.json) or command line stays within them.
COST_LIMITS = {
    "chunk_size": 1000, "n_action_steps": 1000, "num_inference_steps": 100, "tokenizer_max_length": 2048,
    "num_thought_slots": 64, "image_resolution": 1024, "max_state_dim": 1024, "max_action_dim": 1024,
    "action_chunk_len": 1000, "action_stride": 1000,
}  # fmt: skip
# The fields that choose how a run acts, not what the model is: the command line's, never a
# checkpoint's. CR writes them at their defaults (`checkpoints.save_inference_files`), refuses a
# config.json that sets them, and a config handed to the policy that sets one the command line does
# not name (`check_checkpoint.py`). `pretrained_revision` chooses the commit LeRobot's CLIs load.
RUN_TIME_FIELDS = (
    "compile_model", "compile_mode", "latent_codes_file", "action_margin", "out_of_bound_actions", "rtc_config",
    "pretrained_revision",
)  # fmt: skip
OUT_OF_BOUND_CHOICES = ("refuse", "count")


def run_time_defaults(config_class) -> dict:
    """{field: default} of the `RUN_TIME_FIELDS` a config class has, in their order."""
    defaults = {f.name: f.default for f in dataclasses.fields(config_class)}
    return {name: defaults[name] for name in RUN_TIME_FIELDS if name in defaults}


# One call's sequence lengths, which its time and memory follow whatever the weights (the fields
# above are bounded one by one; these bound them together): the prefix's tokens (each camera's
# image patches, the padded prompt) and the tokens the expert denoises (steps x chunk). About 4x
# π0.5's at full size: 3 cameras x 256 patches + 200 prompt tokens = 968; 10 steps x 50 = 500.
CALL_LIMITS = {"prefix_tokens": 4096, "denoised_tokens": 2000}
CALL_LENGTHS = {
    "prefix_tokens": "prefix tokens (cameras x image patches + tokenizer_max_length)",
    "denoised_tokens": "denoised tokens (num_inference_steps x chunk_size)",
}
MAX_EMPTY_CAMERAS = 16


def call_lengths(config) -> dict[str, int]:
    """{"prefix_tokens", "denoised_tokens"} of one call of a (CR or π0.5) config whose fields are
    within their limits; the cameras are its visual input features and its `empty_cameras`."""
    cameras = {key for key, feature in config.input_features.items() if feature.type is FeatureType.VISUAL}
    cameras |= {f"{OBS_IMAGES}.empty_camera_{i}" for i in range(config.empty_cameras)}  # validate_features' names
    height, width = config.image_resolution
    patch = vision_config(config.paligemma_variant)["patch_size"]
    patches = -(-height // patch) * -(-width // patch)
    return {
        "prefix_tokens": len(cameras) * patches + config.tokenizer_max_length,
        "denoised_tokens": config.num_inference_steps * config.chunk_size,
    }


def cost_refusals(config) -> list[str]:
    """Each field of `COST_LIMITS` that is not an int (or a list of ints) from 1 to its limit, an
    `empty_cameras` outside 0..MAX_EMPTY_CAMERAS, and then each of `CALL_LIMITS` exceeded."""
    refusals = []
    for name, limit in COST_LIMITS.items():
        values = getattr(config, name, None)
        values = list(values) if isinstance(values, list | tuple) else [values]
        if any(type(v) is not int or not 1 <= v <= limit for v in values if v is not None):
            refusals.append(f"{name!r} is not an int from 1 to {limit}, the most a CR call may cost")
    if type(config.empty_cameras) is not int or not 0 <= config.empty_cameras <= MAX_EMPTY_CAMERAS:
        refusals.append(f"'empty_cameras' is not an int from 0 to {MAX_EMPTY_CAMERAS}")
    if refusals or len(config.image_resolution) != 2:
        return refusals or ["'image_resolution' is not (height, width)"]
    for name, length in call_lengths(config).items():
        if length > CALL_LIMITS[name]:
            refusals.append(f"one call has {length} {CALL_LENGTHS[name]}: at most {CALL_LIMITS[name]}, about 4x π0.5's")  # fmt: skip
    return refusals


@PreTrainedConfig.register_subclass("cr")
@dataclass
class CRConfig(PI05Config):
    # Action horizon H and chunk length C (K = H / C chunks), paper table "Default H16".
    chunk_size: int = 16
    n_action_steps: int = 16
    action_chunk_len: int = 4

    # Dataset frames between consecutive actions of a horizon, for a policy queried below the
    # recording rate (a 30 fps dataset run at 10 Hz: 3): H actions then span H * stride / fps s.
    action_stride: int = 1

    # Continuous thoughts: N_tau slots, each coded into a d_z-dimensional Gaussian latent.
    num_thought_slots: int = 2
    latent_dim: int = 128

    # L = L_fm + wae_rec_weight * ||tau - tau_hat||^2 + wae_mmd_weight * MMD + verify_weight * L_verify.
    # The paper leaves the WAE weights open. Both are 1.0: the reconstruction term is a
    # per-element mean (like L_fm), so it sits on L_fm's scale; the MMD term is the unbiased
    # estimator summed over the IMQ scales below, which is O(1e-2) for codes near N(0, I)
    # and O(1) for collapsed or shifted codes, so a weight of 1 only bites when the codes
    # leave the prior (WAE's lambda=10 was for 8-D MNIST codes with summed pixel errors).
    wae_rec_weight: float = 1.0
    wae_mmd_weight: float = 1.0
    # IMQ kernel k(x, y) = C / (C + ||x - y||^2) summed over C = s * 2 * d_z for each s (WAE paper).
    imq_scales: tuple[float, ...] = (0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0)
    # Whether L_wae's gradient reaches the raw thoughts tau (the slot queries and the VLM).
    # False (default): L_wae is evaluated on sg(tau) (stop-gradient),
    #   L_wae = lambda_rec ||sg(tau) - p_psi(q_phi(sg(tau)))||^2 + lambda_mmd MMD(q_phi(sg(tau)), N(0, I)),
    # the same value, but it trains only q_phi and p_psi, as a WAE trains on its data; tau learns
    # from L_fm and L_verify through the committed tau_hat = p_psi(q_phi(tau)) and the codes z.
    # True: L_wae also shapes tau, so the VLM can make its thoughts easy to code instead of useful.
    # False departs from the paper, so it stands on the grids: fine-tuned from a pretrained base at
    # d_z = 4 < D (benchmarks/grid_from_base.py, 6 paired seeds, 120 episodes per cell), True
    # is 10.0 points below False in distribution (95 % CI [-16.1, -3.9]) and 8.7 below under
    # position_widened 0.2 ([-13.0, -4.5]); trained from scratch at d_z > D
    # (benchmarks/grid_from_scratch.py, 3 seeds, both with wae_near_identity_init=false),
    # 33.3 ± 1.7 % (True) against 67.2 ± 7.5 % (False) in distribution (mean ± s.d. over seeds).
    wae_trains_thoughts: bool = False
    # How q_phi and p_psi start (the paper leaves it open). True (default): p_psi(q_phi(tau)) ~
    # P^T P tau, P (d_z, D) semi-orthogonal (`ThoughtInterface.start_near_identity`): the identity
    # when d_z >= D, a rank-d_z projection at pi0.5's D = 2048. False: PyTorch's Linear init, under
    # which tau_hat starts nearly constant (sample-dependent RMS 0.023 against tau's 0.60) and the
    # expert learns to act from the observation prefix before the interface carries anything:
    # it then ignores z. Meta-World grid (benchmarks/grid_from_scratch.py, 3 seeds): a shuffled
    # z raises the held-out error 1.69x (student) / 1.63x (teacher) with True, 1.05x with False;
    # success (mean ± s.d.) 58.9 ± 6.3 % in distribution (False 67.2 ± 7.5, use_thoughts=false 54.4 ± 8.4),
    # 6.7 % under `position` (False 6.1, use_thoughts=false 6.1). From a pretrained base at
    # d_z = 4 < D, where it is a rank-4 projection (benchmarks/grid_from_base.py, 3 paired
    # seeds): False is 2.8 points below True in distribution ([-5.2, -0.4]) and level under
    # position_widened 0.2 (+0.8, [-15.6, +17.3]).
    wae_near_identity_init: bool = True
    verify_weight: float = 0.1
    ema_decay: float = 0.994
    # Active slots grow over [start, end): see `active_thought_slots`.
    thought_curriculum_steps: tuple[int, int] = (0, 2000)
    # What the action expert attends to. True (π0.5's expert): the observation prefix (images,
    # language, state) and the committed thoughts tau_hat. False: the committed thoughts only, so
    # the observation reaches the actions only through the decoded reasoning prefix (paper,
    # "Abstraction alignment and interface dependence": "action generation must consume the
    # decoded reasoning prefix itself rather than a private shortcut"); the thought tokens'
    # cached keys and values still see the prefix, layer by layer. Probe
    # (benchmarks/results/probe_reasoning.md, seed 2, 500 steps): with True the expert ignores z
    # (shuffled/own error 0.988 student, 0.995 teacher), with False it reads it (1.129 student,
    # 1.140 teacher) at a slightly worse own-z error (0.2585 against 0.2399). Meta-World grid
    # (seeds 1-2, variant `thoughts_only_expert`): z read at both seeds (shuffled/own 5.2 and 1.4)
    # but 39.2 % success in distribution against 67.2 % with True, 5.0 % against 6.1 % under
    # `position`: True stays the default.
    expert_reads_prefix: bool = True

    # Ablations (paper, appendix "Ablation definitions"); all on is the full model.
    use_gaussian_latent: bool = True
    use_chunk_causal_mask: bool = True
    use_thoughts: bool = True
    use_self_verification: bool = True

    # The instruction used where the env or robot sends an empty one (pusht sends none).
    default_task: str | None = None
    # Append the latent codes z of every `predict_action_chunk` call to this JSON-lines file
    # (e.g. next to lerobot-eval's outputs) for the diagnostics.
    latent_codes_file: str | None = None

    # The action bound (`action_bound.ActionBound`): a policy loaded from a checkpoint checks every
    # action it computes against [low - m (high - low), high + m (high - low)] of the checkpoint's
    # action statistics (min/max, else q01/q99), m = action_margin. An action outside it, or not
    # finite: "refuse" raises `ActionOutOfBound` (the chunk never leaves the policy: a robot never
    # gets it); "count" lets the chunk through and logs how many were outside (simulated evaluation).
    action_margin: float = 0.1
    out_of_bound_actions: str = "refuse"

    # None: PaliGemma's tokenizer and vocabulary, or the packaged tiny one for the small sizes.
    tokenizer_name: str | None = None
    vocab_size: int | None = None

    def __post_init__(self):
        PreTrainedConfig.__post_init__(self)  # PI05Config's own check rejects the tiny variant.
        if not (type(self.action_margin) in (int, float) and 0 <= self.action_margin <= 100):
            raise ValueError(f"policy.action_margin={self.action_margin!r} must be a number from 0 to 100 (a fraction of the action range)")  # fmt: skip
        if self.out_of_bound_actions not in OUT_OF_BOUND_CHOICES:
            raise ValueError(f"policy.out_of_bound_actions={self.out_of_bound_actions!r}: choose one of {OUT_OF_BOUND_CHOICES}")  # fmt: skip
        for name in ("paligemma_variant", "action_expert_variant"):
            if getattr(self, name) not in GEMMA_VARIANTS:
                raise ValueError(
                    f"policy.{name}={getattr(self, name)!r} is unknown: choose one of {sorted(GEMMA_VARIANTS)}"
                )
        if self.dtype not in ("bfloat16", "float32"):
            raise ValueError(f"policy.dtype={self.dtype!r}: choose 'bfloat16' or 'float32'")
        if self.n_action_steps > self.chunk_size:
            raise ValueError(
                f"policy.n_action_steps={self.n_action_steps} exceeds policy.chunk_size={self.chunk_size}: "
                "a horizon cannot serve more actions than it predicts"
            )
        if self.use_peft:
            raise ValueError(
                "policy.use_peft=true: CR saves and loads its PEFT adapter itself, with the teacher and the "
                "curriculum counter that PEFT's wrapper cannot hold; leave it false, train with --peft.* "
                "and load the checkpoint with --policy.path (or --policy.pretrained_path)"
            )
        if self.action_chunk_len < 1 or self.chunk_size % self.action_chunk_len != 0:
            raise ValueError(
                f"policy.chunk_size={self.chunk_size} (H) is not divisible by policy.action_chunk_len="
                f"{self.action_chunk_len} (C): H = K * C needs a whole number K of chunks"
            )
        if self.action_stride < 1:
            raise ValueError(
                f"policy.action_stride={self.action_stride} must be >= 1 (dataset frames per action)"
            )
        if self.num_thought_slots < 1:
            raise ValueError(
                f"policy.num_thought_slots={self.num_thought_slots}: use >= 1, or policy.use_thoughts=false "
                "for the action-only model"
            )
        if self.latent_dim < 1:
            raise ValueError(f"policy.latent_dim={self.latent_dim} must be >= 1")
        if not 0.0 <= self.ema_decay <= 1.0:
            raise ValueError(f"policy.ema_decay={self.ema_decay} must lie in [0, 1]")
        start, end = self.thought_curriculum_steps
        if not 0 <= start <= end:
            raise ValueError(
                f"policy.thought_curriculum_steps={self.thought_curriculum_steps} must be (start, end) "
                "with 0 <= start <= end"
            )
        if not self.expert_reads_prefix and not (self.use_thoughts and start == 0):
            raise ValueError(
                "policy.expert_reads_prefix=false leaves the action expert only the committed thoughts: "
                "it needs policy.use_thoughts=true and a thought curriculum that starts at step 0 "
                f"(policy.thought_curriculum_steps=[0,{end}]), or set policy.expert_reads_prefix=true"
            )
        if refusals := cost_refusals(self):
            raise ValueError("policy: " + "; ".join(refusals))
        small = self.paligemma_variant in SMALL_VARIANTS
        if self.tokenizer_name is None:
            self.tokenizer_name = PACKAGED_TOKENIZER if small else PALIGEMMA_TOKENIZER
        if self.vocab_size is None:
            self.vocab_size = TINY_VOCAB_SIZE if small else PALIGEMMA_VOCAB_SIZE

    @property
    def num_action_chunks(self) -> int:
        """K = H / C."""
        return self.chunk_size // self.action_chunk_len

    @property
    def wae_enabled(self) -> bool:
        """The Gaussian latent needs thoughts to code: use_thoughts=false removes it too."""
        return self.use_thoughts and self.use_gaussian_latent

    @property
    def verification_enabled(self) -> bool:
        """The teacher consumes the student's thoughts: use_thoughts=false removes it too."""
        return self.use_thoughts and self.use_self_verification

    def active_thought_slots(self, step: int) -> int:
        """Thought curriculum: how many of the N_tau slots are used at training step `step`.

        With (start, end) = `thought_curriculum_steps` and N = `num_thought_slots`:
        0 slots before `start` (action-only warm-up); over [start, end) the window is cut into
        N equal stages and stage j (0-based) uses j + 1 slots; N slots from `end` on.
        The paper's (0, 2000) with N = 2 gives 1 slot for steps 0-999 and 2 from step 1000.
        start == end switches the curriculum off (N slots from `end`).
        """
        if not self.use_thoughts:
            return 0
        start, end = self.thought_curriculum_steps
        if step >= end:
            return self.num_thought_slots
        if step < start:
            return 0
        return min(self.num_thought_slots, 1 + (step - start) * self.num_thought_slots // (end - start))

    @property
    def action_delta_indices(self) -> list[int]:
        return [i * self.action_stride for i in range(self.chunk_size)]

    def set_dataset_feature_metadata(self, features: dict) -> None:
        """Called by LeRobot's make_policy: read the action's joint names from dict-style
        `names` too ({"axes": [...]}, the AgiBot-World layout), for `relative_exclude_joints`."""
        names = features.get(ACTION, {}).get("names")
        if isinstance(names, dict):
            self.action_feature_names = [name for group in names.values() for name in group]

    def validate_features(self) -> None:
        if self.output_features and ACTION not in self.output_features:
            raise ValueError(
                f"CR predicts the dataset's '{ACTION}' feature, which this dataset lacks (action-like keys: "
                f"{sorted(self.output_features)}); `python -m lerobot_policy_cr.check_dataset` shows the layout"
            )
        super().validate_features()
        for key, limit, name in (
            (ACTION, self.max_action_dim, "max_action_dim"),
            (OBS_STATE, self.max_state_dim, "max_state_dim"),
        ):
            features = self.output_features if key == ACTION else self.input_features
            dim = features[key].shape[0]
            if dim > limit:
                raise ValueError(
                    f"'{key}' has {dim} dims but policy.{name}={limit}: pass --policy.{name}={dim} or more"
                )
