"""Continuous Reasoning (CR) on π0.5: `CRModel` (the network) and `CRPolicy` (the LeRobot policy).

One training step (paper, section "Continuous Reasoning"):
1. the VLM encodes the prefix (images, language with the discretised state) into a KV cache;
2. each thought slot i reads the cache with its learned query, giving the raw thought tau_i;
   its code z_i = q_phi(tau_i) is decoded to tau_hat_i = p_psi(z_i), which is written at slot
   i and committed to the cache, so slot i + 1 attends to slots <= i (`CRModel.think`; the
   prefix and N thoughts take N + 2 VLM passes);
3. the action expert predicts the flow-matching field over the cache with the chunk-causal
   mask (`CRModel.velocity`);
4. the EMA teacher encodes the same prefix with its own weights (or reuses the student's when
   the VLM is frozen, `Teacher.shares_prefix`), decodes the student's codes z with its own
   decoder and predicts the field for the same x_t, t (`teacher.Teacher`).
The losses live in `losses.py`, the thought modules in `thoughts.py`, the teacher in
`teacher.py`, the checkpoint files in `checkpoints.py`.
"""

import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import NamedTuple

import torch
import torch.distributed as dist
from lerobot.policies.common.flow_matching import euler_integrate
from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d
from lerobot.policies.pi05.modeling_pi05 import PI05Policy, PI05Pytorch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS
from lerobot.utils.import_utils import require_package
from torch import Tensor, nn

from .action_bound import POSTPROCESSOR_FILE, ActionBound, BoundCounter
from .adapters import adapter_config, add_adapter, check_same_adapter, default_targets
from .backbone import CRPaliGemmaWithExpert, gemma_config
from .check_checkpoint import checkpoint_type, command_line_arg, handed_config_refusals, peft_refusals, refuse_unsafe, resumes
from .checkpoints import HUB_KWARGS, checkpoint_file, load_policy, save_training_checkpoint
from .compiling import compiled
from .configuration_cr import CRConfig
from .hub import model_card, push_folder, write_hub_folder
from .kv_cache import KVCache, gemma_pass
from .losses import flow_matching_target, global_imq_mmd, masked_velocity_loss, reconstruction_loss
from .teacher import Teacher
from .thoughts import ThoughtInterface


def action_block_starts(horizon: int, chunk_len: int, chunk_causal: bool) -> Tensor:
    """Suffix `att_masks` for `make_att_2d_masks`: 1 where a new attention block starts.

    Chunk-causal (paper, "Flow-matching action prediction"): a block per chunk of C steps,
    so chunk k attends to chunks <= k and bidirectionally inside itself: [1, 0, .., 0, 1, 0, ..].
    Without it (ablation): one block over the whole horizon, as π0.5: [1, 0, 0, ...].
    """
    starts = torch.zeros(horizon, dtype=torch.long)
    starts[:: chunk_len if chunk_causal else horizon] = 1
    return starts


def suffix_block_mask(horizon: int, chunk_len: int, chunk_causal: bool) -> Tensor:
    """(H, H) bool: which action tokens each action token sees, `make_att_2d_masks` of the block
    starts. π0.5's suffix is never padded (`embed_suffix`'s pad mask is all True; `action_is_pad`
    masks the loss), so this is built once per model, outside any compiled graph: inductor
    miscompiles `make_att_2d_masks`'s cumsums on CUDA (huggingface/lerobot#4178)."""
    starts = action_block_starts(horizon, chunk_len, chunk_causal)
    return make_att_2d_masks(torch.ones(1, horizon, dtype=torch.bool), starts[None])[0]


def after_context_mask(context_pad: Tensor, block: Tensor) -> Tensor:
    """(B, m, L + m) bool for m new tokens after a cached context: each sees every valid context
    entry (`context_pad` (B, L)) and the new tokens `block` (m, m) allows. The context never sees
    the new tokens: it is already in the cache. The action expert's suffix uses the chunk-causal
    `suffix_block_mask`; appended thoughts and queries a causal block (each sees the ones before)."""
    batch, count = context_pad.shape[0], block.shape[0]
    to_context = context_pad[:, None, :].expand(-1, count, -1)
    return torch.cat([to_context, block.expand(batch, -1, -1)], dim=2)


def prefix_attention_mask(pad: Tensor) -> Tensor:
    """(B, L, L) bool: the observation prefix, `pad` (B, L), is π0.5's one bidirectional block
    (`embed_prefix`'s att_masks are all 0): every valid token sees every valid token. What
    `make_att_2d_masks` gives for it, without its cumsums (see `suffix_block_mask`)."""
    return pad[:, None, :] & pad[:, :, None]


class Observation(NamedTuple):
    """What π0.5's prefix embeds (`embed_prefix`): one image (B, 3, h, w) and its mask (B,) per
    camera, the prompt's tokens (B, L) and their attention mask (B, L) (`CRPolicy.observation`)."""

    images: list[Tensor]
    image_masks: list[Tensor]
    tokens: Tensor
    token_masks: Tensor


class FlowMatchingSample(NamedTuple):
    """One flow-matching sample of a batch (`CRPolicy.flow_matching_sample`): x_t (B, H,
    max_action_dim) at time t (B,), the target field u_t (B, H, action_dim: the dataset's dims)
    and the valid steps (B, H)."""

    x_t: Tensor
    time: Tensor
    u_t: Tensor
    valid: Tensor

    def error(self, velocity: Tensor) -> Tensor:
        """(B,) `masked_velocity_loss` of a predicted field (B, H, max_action_dim) against u_t
        over the dataset's action dims: L_fm for the student's field, L_verify for the teacher's."""
        return masked_velocity_loss(velocity[..., : self.u_t.shape[-1]], self.u_t, self.valid)


@dataclass
class Context:
    """What the action expert attends to: the VLM's KV cache (`kv_cache.py`) and which of its
    entries are valid.

    `pad` (B, L) grows by one True column per committed thought after the `prefix_length`
    columns of the observation prefix; the next position id of a sample is its number of valid
    entries.
    """

    cache: KVCache
    pad: Tensor
    prefix_length: int

    def thoughts_only(self) -> Tensor:
        """`pad` with the observation prefix's columns masked: the committed thoughts, (B, L)."""
        seen = self.pad.clone()
        seen[:, : self.prefix_length] = False
        return seen

    @property
    def next_position(self) -> Tensor:
        return self.pad.sum(dim=1, keepdim=True)

    def prefix(self) -> "Context":
        """The observation prefix alone, as `encode_prefix` returned it, in a cache of its own (what
        is committed to it later does not reach this context). Without gradients."""
        cache = KVCache(len(self.cache.keys))
        for keys, values, cached_keys, cached_values in zip(
            cache.keys, cache.values, self.cache.keys, self.cache.values, strict=True
        ):
            keys.append(cached_keys[0].detach())
            values.append(cached_values[0].detach())
        return Context(cache=cache, pad=self.pad[:, : self.prefix_length], prefix_length=self.prefix_length)


@dataclass
class Thoughts:
    """tau (B, N, D) raw thoughts, code (B, N, d_z) shared codes z (tau without the Gaussian
    latent), tau_hat (B, N, D) the interface committed to the cache."""

    tau: Tensor
    code: Tensor
    tau_hat: Tensor


class CRModel(PI05Pytorch):
    """π0.5's network with thought slots and a chunk-causal action expert.

    Inherits π0.5's prefix and suffix embedding, noise and time sampling and gradient
    checkpointing switches; builds its backbone with `CRPaliGemmaWithExpert` so any size works.
    """

    def __init__(self, config: CRConfig, rtc_processor=None):
        nn.Module.__init__(self)  # PI05Pytorch.__init__ only knows the π0.5 sizes
        self.config = config
        self.rtc_processor = rtc_processor
        if config.image_resolution[0] != config.image_resolution[1]:
            raise ValueError(
                f"policy.image_resolution={config.image_resolution} must be square for PaliGemma"
            )
        self.paligemma_with_expert = CRPaliGemmaWithExpert(
            config.paligemma_variant,
            config.action_expert_variant,
            vocab_size=config.vocab_size,
            image_size=config.image_resolution[0],
            precision=config.dtype,
            freeze_vision_encoder=config.freeze_vision_encoder,
            train_expert_only=config.train_expert_only,
        )
        width = gemma_config(config.action_expert_variant).width
        self.action_in_proj = nn.Linear(config.max_action_dim, width)
        self.action_out_proj = nn.Linear(width, config.max_action_dim)
        self.time_mlp_in = nn.Linear(width, width)
        self.time_mlp_out = nn.Linear(width, width)
        self.gradient_checkpointing_enabled = False
        self.thoughts = None
        if config.use_thoughts:
            self.thoughts = ThoughtInterface(
                config.num_thought_slots,
                gemma_config(config.paligemma_variant).width,
                config.latent_dim,
                gaussian_latent=config.use_gaussian_latent,
                near_identity=config.wae_near_identity_init,
            )
        self.register_buffer(
            "_suffix_mask",
            suffix_block_mask(config.chunk_size, config.action_chunk_len, config.use_chunk_causal_mask),
            persistent=False,
        )

    def gradient_checkpointing_enable(self):
        """Checkpoint π0.5's embedding and projection functions (the vision tower runs inside
        its image embedding) and every Gemma pass layer by layer with its KV cache
        (`kv_cache.gemma_pass`), student and teacher alike."""
        self.gradient_checkpointing_enabled = True

    @property
    def vlm(self):
        return self.paligemma_with_expert.paligemma.model.language_model

    @property
    def expert(self):
        return self.paligemma_with_expert.gemma_expert.model

    def gemma_pass(
        self,
        gemma,
        embeds: Tensor,
        mask_2d: Tensor,
        position_ids: Tensor,
        cache: KVCache,
        commit: int,
        adarms_cond=None,
    ) -> Tensor:
        """New tokens (B, m, D) through the VLM or the expert over `cache`; the first `commit`
        are committed to it. Checkpointed per layer when enabled and gradients are on."""
        return gemma_pass(
            gemma,
            embeds,
            prepare_attention_masks_4d(mask_2d),
            position_ids,
            cache,
            commit,
            adarms_cond,
            checkpoint=self.gradient_checkpointing_enabled and torch.is_grad_enabled(),
        )

    def encode_prefix(self, observation: Observation) -> Context:
        """Images and language through the VLM once, into a new cache; the prefix is
        bidirectional and never sees thoughts."""
        embs, pad, _ = self.embed_prefix(*observation)
        cache = KVCache(len(self.vlm.layers))
        mask, positions = prefix_attention_mask(pad), torch.cumsum(pad, dim=1) - 1
        self.gemma_pass(self.vlm, embs, mask, positions, cache, commit=pad.shape[1])
        return Context(cache=cache, pad=pad, prefix_length=pad.shape[1])

    def _append(self, context: Context, embeds: Tensor, read_last: bool) -> Tensor:
        """New tokens (B, m, D) after the context at the next positions, each its own attention
        block: token j sees the valid context, the new tokens before it and itself. All are
        committed to the cache, except the last with read_last=True (a slot query, which only
        reads). Returns their final hidden states (B, m, D)."""
        batch, count = embeds.shape[:2]
        causal = torch.ones(count, count, dtype=torch.bool, device=embeds.device).tril()
        mask = after_context_mask(context.pad, causal)
        positions = context.next_position + torch.arange(count, device=embeds.device)
        kept = count - int(read_last)
        hidden = self.gemma_pass(self.vlm, embeds, mask, positions, context.cache, commit=kept)
        context.pad = torch.cat([context.pad, context.pad.new_ones(batch, kept)], dim=1)
        return hidden

    def think(self, observation: Observation, num_slots: int) -> tuple[Context, Thoughts | None]:
        """The prefix and sequential thoughts (paper, "Instantiating continuous reasoning as
        structured thoughts"), in num_slots + 2 VLM passes over the cache (1 without slots).

        For i = 1..N: tau_i = VLM(query_i | prefix, tau_hat_<i), z_i = q_phi(tau_i),
        tau_hat_i = p_psi(z_i), committed to the cache at slot i, so slot i + 1 attends to
        slots <= i only. Pass 0 encodes the prefix, pass 1 reads query 1; pass i + 1 commits
        tau_hat_i and reads query i + 1 with it; the last pass commits tau_hat_N. Query 1 reads in
        a pass of its own: riding with the prefix pass it would keep the prefix's last-layer
        activations for backward, and on a CPU the odd-length prefix pass costs more than the
        extra pass (`benchmarks/README.md`, "Cost over π0.5"). Runs with gradients in training
        (no teacher forcing). Thoughts are None when no slot is active.
        """
        context = self.encode_prefix(observation)
        if not num_slots:
            return context, None
        batch = observation.tokens.shape[0]
        queries = [q.expand(batch, 1, -1) for q in self.thoughts.slot_queries[:num_slots, None]]
        hidden = self._append(context, queries[0], read_last=True)
        taus, codes, tau_hats = [], [], []
        for i in range(num_slots):
            tau = hidden[:, -1:].float()
            code = self.thoughts.encode(tau)
            tau_hat = self.thoughts.decode(code)
            taus.append(tau), codes.append(code), tau_hats.append(tau_hat)
            more = i + 1 < num_slots
            hidden = self._append(
                context, torch.cat([tau_hat, queries[i + 1]], 1) if more else tau_hat, read_last=more
            )
        return context, Thoughts(
            tau=torch.cat(taus, 1), code=torch.cat(codes, 1), tau_hat=torch.cat(tau_hats, 1)
        )

    def commit_codes(self, context: Context, codes: Tensor) -> None:
        """Decode given codes (B, N, d_z) with this model's decoder and commit them, block-causal
        in one pass: how the teacher consumes the student's z (tau_hat^ema = p_psi_bar(z))."""
        self._append(context, self.thoughts.decode(codes), read_last=False)

    def act_from_codes(
        self,
        observation: Observation,
        codes: Tensor,
        x_t: Tensor,
        time: Tensor,
        prefix: Context | None = None,
    ) -> Tensor:
        """v(o, x, x_t, t; p_psi(z)) for given codes z (B, N, d_z): this model's own prefix (or
        `prefix`, the same prefix another pass of these weights computed), the codes decoded and
        committed, then the field (B, H, max_action_dim). Gradients reach only the codes and the
        decode/expert path: the prefix never attends to thoughts."""
        if prefix is None:
            with torch.no_grad():
                prefix = self.encode_prefix(observation)
        context = prefix.prefix()
        self.commit_codes(context, codes)
        return self.velocity(context, x_t, time)

    def velocity(self, context: Context, x_t: Tensor, time: Tensor) -> Tensor:
        """v(o, x, x_t, t; tau_hat): the action expert over the cached context, (B, H, max_action_dim);
        over the committed thoughts only with `expert_reads_prefix=false`."""
        suffix_embs, _, _, adarms_cond = self.embed_suffix(x_t, time)
        seen = context.pad if self.config.expert_reads_prefix else context.thoughts_only()
        mask = after_context_mask(seen, self._suffix_mask)
        horizon = self._suffix_mask.shape[0]
        position_ids = context.next_position + torch.arange(horizon, device=x_t.device)
        suffix_out = self.gemma_pass(
            self.expert, suffix_embs, mask, position_ids, context.cache, commit=0, adarms_cond=adarms_cond
        )
        return self.action_out_proj(suffix_out.float())

    def forward(
        self, observation: Observation, x_t: Tensor, time: Tensor, num_slots: int
    ) -> tuple[Tensor, Thoughts | None, Context]:
        """The student's training pass: prefix, thoughts (with gradients), then v_theta for x_t at
        t; and the context (prefix and committed thoughts) it read."""
        context, thoughts = self.think(observation, num_slots)
        return self.velocity(context, x_t, time), thoughts, context

    @torch.no_grad()
    def sample_actions(
        self, observation: Observation, noise=None, num_steps=None, num_slots=0, **rtc_kwargs
    ) -> tuple[Tensor, Thoughts | None]:
        """Thoughts once per horizon, then `num_steps` Euler steps of all K chunks over the cache.

        Returns the actions (B, H, max_action_dim) from t=1 (noise) to t=0, and the thoughts.
        """
        if noise is None:
            shape = (observation.tokens.shape[0], self.config.chunk_size, self.config.max_action_dim)
            noise = self.sample_noise(shape, observation.tokens.device)
        context, thoughts = self.think(observation, num_slots)
        actions = euler_integrate(
            lambda x_t, time: self.velocity(context, x_t, time),
            noise,
            num_steps or self.config.num_inference_steps,
            rtc_processor=self.rtc_processor,
            rtc_enabled=self._rtc_enabled(),
            **rtc_kwargs,
        )
        return actions, thoughts


class CRPolicy(PI05Policy):
    """The `cr` policy: a student `CRModel` (`model`), its EMA teacher (`teacher`, a
    `teacher.Teacher` built when training starts) and the curriculum's step counter
    (`training_step`, advanced by `update()`).

    Inherits π0.5's image preprocessing, action padding, RTC set-up, `select_action` queue and
    `reset`. Checkpoints hold the student in model.safetensors and the teacher in
    teacher.safetensors (`checkpoints.py`); inference needs only the former.
    """

    config_class = CRConfig
    name = "cr"

    def __init__(self, config: CRConfig, **kwargs):
        if os.environ.get("ACCELERATE_USE_FSDP", "false").lower() == "true":  # set by any FSDP accelerator
            raise ValueError(
                "CR does not train under FSDP (accelerate's FSDP config): its EMA teacher updates a copy "
                "of the trained weights in place after each step, which sharded parameters would have to "
                "mirror shard by shard. Scale out with DDP (accelerate launch --multi_gpu) "
                "and fit small cards with LoRA (--peft.method_type=LORA); see the README, 'LoRA and multi-GPU'."
            )
        PreTrainedPolicy.__init__(self, config)
        config.validate_features()
        self.config = config
        self.init_rtc_processor()
        self.model = CRModel(config, rtc_processor=self.rtc_processor)
        self._student_pass, self._sample_actions = self.model.__call__, self.model.sample_actions
        if config.compile_model:
            self._compile()
        self.register_buffer("training_step", torch.zeros((), dtype=torch.long))
        seed = int(torch.randint(0, 2**62, (), device="cpu"))  # the run's seed (lerobot-train seeds first)
        self.register_buffer("rng_state", torch.Generator().manual_seed(seed).get_state())
        self.teacher: Teacher | None = None  # built by the first training forward: `ensure_teacher`
        # teacher.safetensors the teacher starts from (a resumed run; set by `checkpoints.load_policy`)
        self.teacher_file: str | None = None
        if config.gradient_checkpointing:
            self.model.gradient_checkpointing_enable()
        if not config.use_thoughts:
            logging.info("CR: use_thoughts=false, an action-only chunked π0.5 (no WAE, no teacher).")
        self.latest_latent_codes: Tensor | None = None
        # The checkpoint's action bound (`action_bound.py`): set by `from_pretrained`, dropped when
        # the policy trains (its actions are then no longer the checkpoint's).
        self.action_bound: ActionBound | None = None
        self.bound_counter = BoundCounter()
        self.to(config.device)
        self.reset()

    def _compile(self) -> None:
        """`compile_model=true`, as π0.5 compiles its network (LeRobot's `PI05Pytorch`): the
        student's training pass (prefix, thoughts, action expert) and its sampling (prefix,
        thoughts, every denoising step), each one graph. The compiled functions live on the
        policy, not on `model`, so the teacher (a deep copy of `model`) never runs the student's.
        The teacher's pass (`Teacher.forward`: its network's `act_from_codes`) is compiled the same
        way when the teacher is built.
        The curriculum compiles one graph per number of active slots and pass; the last stage's
        are reused from then on, with `gradient_checkpointing=true` too (`compiled`)."""
        torch.set_float32_matmul_precision("high")
        self._student_pass = compiled(self.model.forward, self.config.compile_mode)
        self._sample_actions = compiled(self.model.sample_actions, self.config.compile_mode)

    # ------------------------------------------------------------------ training
    def get_optim_params(self):
        return self.model.parameters()

    def ensure_teacher(self) -> Teacher:
        """The EMA teacher, built when the policy first computes its losses, so that inference
        (lerobot-eval, the policy server) never holds a second copy of the weights. It starts as
        the student, or as `teacher_file` when resuming."""
        if self.teacher is None:
            compile_mode = self.config.compile_mode if self.config.compile_model else None
            self.teacher = Teacher(self.model, compile_mode)
            if self.teacher_file is not None:
                self.teacher.load_checkpoint(self.teacher_file)
        return self.teacher

    @property
    def active_thought_slots(self) -> int:
        return self.config.active_thought_slots(int(self.training_step))

    @torch.no_grad()
    def update(self) -> None:
        """After each optimizer step: advance the curriculum and the EMA teacher,
        theta_bar <- gamma theta_bar + (1 - gamma) theta (`ema.EMA`)."""
        self.training_step += 1
        if self.teacher is not None:
            self.teacher.update(self.config.ema_decay)

    def _draw_training_noise(self, batch_size: int, num_slots: int, device) -> tuple[Tensor, Tensor, Tensor]:
        """eps (B, H, max_action_dim) ~ N(0, I), t (B,) ~ π0.5's Beta time, prior (B * N, d_z) ~ N(0, I).

        Drawn from the policy's own RNG stream (`rng_state`, saved in checkpoints), so a resumed
        run draws exactly what the uninterrupted run would, whatever else consumed the global
        RNG (LeRobot's dataloader draws from it when it restarts). The stream is shared by all
        ranks and advanced once per step; each rank then draws with its own offset. π0.5's
        samplers draw from the CPU default generator, so they run on a fork of it
        (`fork_rng(devices=[])` restores it after); no device generator is read or reseeded.
        """
        rank = dist.get_rank() if dist.is_available() and dist.is_initialized() else 0
        with torch.random.fork_rng(devices=[]):
            cpu = torch.default_generator
            cpu.set_state(self.rng_state.cpu())
            step_seed = int(torch.randint(0, 2**62, (), generator=cpu))
            self.rng_state.copy_(cpu.get_state())
            cpu.manual_seed(step_seed + rank)
            shape = (batch_size, self.config.chunk_size, self.config.max_action_dim)
            noise = self.model.sample_noise(shape, "cpu")
            time = self.model.sample_time(batch_size, "cpu")
            prior = torch.randn(batch_size * num_slots, self.config.latent_dim)
        return noise.to(device), time.to(device), prior.to(device)

    def observation(self, batch: dict[str, Tensor]) -> Observation:
        """The model's input of a preprocessed batch: π0.5's image preprocessing (resize, pad,
        [-1, 1], a mask per camera) and the tokenised prompt."""
        if OBS_LANGUAGE_TOKENS not in batch:
            raise ValueError(
                f"The batch has no '{OBS_LANGUAGE_TOKENS}': run it through the CR preprocessor "
                "(make_cr_pre_post_processors), which tokenises the task string."
            )
        tokens = batch[OBS_LANGUAGE_TOKENS]
        if int(tokens.max()) >= self.config.vocab_size:
            raise ValueError(
                f"Token id {int(tokens.max())} is outside the model's vocabulary (policy.vocab_size="
                f"{self.config.vocab_size}) of tokenizer {self.config.tokenizer_name!r}: pass "
                "--policy.vocab_size=<the tokenizer's vocabulary size> or a matching --policy.tokenizer_name"
            )
        return Observation(*self._preprocess_images(batch), tokens, batch[OBS_LANGUAGE_ATTENTION_MASK])

    def loss_weights(self) -> dict[str, float]:
        """The weight of each loss term this configuration has (absent terms are ablated)."""
        weights = {"fm": 1.0}
        if self.config.wae_enabled:
            weights |= {"wae_rec": self.config.wae_rec_weight, "mmd": self.config.wae_mmd_weight}
        if self.config.verification_enabled:
            weights["verify"] = self.config.verify_weight
        return weights

    def flow_matching_sample(
        self, batch: dict[str, Tensor], actions: Tensor, noise: Tensor, time: Tensor
    ) -> FlowMatchingSample:
        """x_t and u_t of `flow_matching_target` for the padded actions, ε and t, u_t cut to the
        dataset's action dims, and the valid steps: those the batch does not mark `action_is_pad`."""
        x_t, u_t = flow_matching_target(actions, noise, time)
        u_t = u_t[..., : self.config.output_features[ACTION].shape[0]]
        valid = ~batch["action_is_pad"] if "action_is_pad" in batch else torch.ones_like(u_t[..., 0], dtype=torch.bool)  # fmt: skip
        return FlowMatchingSample(x_t, time, u_t, valid)

    def compute_losses(self, batch: dict[str, Tensor]) -> tuple[dict[str, Tensor], Thoughts | None]:
        """Every term of the objective per sample, (B,) each (MMD, a batch term, is broadcast)."""
        observation = self.observation(batch)
        actions = self.prepare_action(batch)
        num_slots = self.active_thought_slots
        noise, time, prior = self._draw_training_noise(actions.shape[0], num_slots, actions.device)
        sample = self.flow_matching_sample(batch, actions, noise, time)
        velocity, thoughts, context = self._student_pass(observation, sample.x_t, time, num_slots)
        losses = {"fm": sample.error(velocity)}
        zero = torch.zeros_like(losses["fm"])
        if self.config.wae_enabled and thoughts is None:
            losses["wae_rec"] = losses["mmd"] = zero
        elif self.config.wae_enabled:
            tau, code, tau_hat = self._wae_inputs(thoughts)
            losses["wae_rec"] = reconstruction_loss(tau, tau_hat)
            losses["mmd"] = global_imq_mmd(code.flatten(0, 1), prior, self.config.imq_scales).expand_as(zero)
        if self.config.verification_enabled:
            teacher = self.ensure_teacher()
            losses["verify"] = (
                zero
                if thoughts is None
                else self._verify_loss(teacher, observation, thoughts, context, sample)
            )
        return losses, thoughts

    def _wae_inputs(self, thoughts: Thoughts) -> tuple[Tensor, Tensor, Tensor]:
        """(tau, z, tau_hat) for L_wae: the committed thoughts, or with `wae_trains_thoughts=false`
        (the default) the same values recomputed from sg(tau), so that

            L_wae = lambda_rec ||sg(tau) - p_psi(q_phi(sg(tau)))||^2 + lambda_mmd MMD(q_phi(sg(tau)), N(0, I))

        trains only q_phi and p_psi. tau, tau_hat (B, N, D); z (B, N, d_z)."""
        if self.config.wae_trains_thoughts:
            return thoughts.tau, thoughts.code, thoughts.tau_hat
        tau = thoughts.tau.detach()
        code = self.model.thoughts.encode(tau)
        return tau, code, self.model.thoughts.decode(code)

    @staticmethod
    def _verify_loss(
        teacher: Teacher,
        observation: Observation,
        thoughts: Thoughts,
        context: Context,
        sample: FlowMatchingSample,
    ) -> Tensor:
        """L_verify (B,) = ||v_theta_bar(o, x, x_t, t; p_psi_bar(z)) - u_t||^2 over valid steps
        (`masked_velocity_loss`): the teacher acts from the student's codes z = `thoughts.code`
        (paper, "Reusable reasoning through self-verification"); its gradient reaches the student
        only through z. `context`: the student's, whose prefix the teacher reuses when its VLM
        is the student's (`Teacher.shares_prefix`)."""
        return sample.error(teacher(observation, thoughts.code, sample.x_t, sample.time, context))

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """L = L_fm + lambda_rec L_rec + lambda_mmd MMD + lambda_verify L_verify: a scalar, or (B,)
        per sample for reduction="none". The dict holds each term's batch mean for logging."""
        if self.action_bound is not None:
            logging.info("CR: training: the loaded checkpoint's action bound no longer applies to this policy")
            self.action_bound = None
        losses, thoughts = self.compute_losses(batch)
        weights = self.loss_weights()
        per_sample = sum(weights[name] * loss for name, loss in losses.items())
        info = {name: loss.mean().item() for name, loss in losses.items()}
        if self.config.use_thoughts:
            info["active_slots"] = float(0 if thoughts is None else thoughts.code.shape[1])
        if thoughts is not None and self.config.use_gaussian_latent:
            info |= {"z_mean": thoughts.code.mean().item(), "z_std": thoughts.code.std().item()}
        info["loss"] = per_sample.mean().item()
        return (per_sample if reduction == "none" else per_sample.mean()), info

    # ----------------------------------------------------------------- inference
    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """(B, H, action_dim) actions; `noise` (B, H, max_action_dim) may be given, and the RTC
        arguments `inference_delay`, `prev_chunk_left_over`, `execution_horizon`. A policy with an
        `action_bound` checks the chunk first (`config.out_of_bound_actions`: refuse or count)."""
        self.eval()
        observation = self.observation(batch)
        if self.config.compile_model:  # max-autotune on CUDA replays CUDA graphs: a new step each call
            torch.compiler.cudagraph_mark_step_begin()
        actions, thoughts = self._sample_actions(observation, num_slots=self.active_thought_slots, **kwargs)
        codes = None if thoughts is None else thoughts.code
        if self.config.compile_model:  # the next replay overwrites these; the queue and RTC keep them
            actions, codes = actions.clone(), None if codes is None else codes.clone()
        self.latest_latent_codes = codes
        if self.config.latent_codes_file and thoughts is not None:
            self._append_latent_codes()
        actions = actions[:, :, : self.config.output_features[ACTION].shape[0]]
        if self.action_bound is not None:
            self.bound_counter.check(self.action_bound, actions, self.config.out_of_bound_actions)
        return actions

    def reset(self):
        """Clear the action queue (called when an episode starts); counts episodes for the codes file."""
        super().reset()
        self._episode = getattr(self, "_episode", -1) + 1
        self._call_in_episode = 0

    def _append_latent_codes(self) -> None:
        """One JSON line per horizon: {"episode", "call", "codes": (B, N, d_z) nested lists}."""
        record = {
            "episode": self._episode,
            "call": self._call_in_episode,
            "codes": self.latest_latent_codes.cpu().tolist(),
        }
        path = Path(self.config.latent_codes_file)
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("a") as file:
            file.write(json.dumps(record) + "\n")
        self._call_in_episode += 1

    # ------------------------------------------------------------------- PEFT
    def _get_default_peft_targets(self) -> dict:
        return default_targets(self.config.use_thoughts)

    def wrap_with_peft(self, peft_config=None, peft_cli_overrides: dict | None = None) -> "CRPolicy":
        """Inject a PEFT adapter (`--peft.*`) into the network in place and return the policy itself
        (`adapters.py`): the teacher becomes the EMA of what trains, the adapter and the thought
        interface, over the one frozen base. A policy loaded with its adapter (resume) keeps it."""
        require_package("peft", extra="peft")
        if peft_config is None:
            requested = self._build_peft_config(peft_cli_overrides or {})
        else:
            requested = self._apply_peft_cli_overrides(peft_config, peft_cli_overrides or {})
        loaded = adapter_config(self.model)
        if loaded is not None:
            check_same_adapter(loaded, requested)
            logging.info("CR: the adapter was loaded with the checkpoint; training goes on with it.")
            return self
        self._validate_peft_config(requested)
        if refusals := peft_refusals(requested.to_dict()):
            raise ValueError(f"--peft: {refusals[0].removeprefix('adapter_config.json: ')} (a checkpoint's is refused when loaded)")  # fmt: skip
        base = str(self.config.pretrained_path)
        requested.base_model_name_or_path = str(Path(base).resolve()) if os.path.isdir(base) else base
        add_adapter(self.model, requested)
        if self.teacher_file is not None:
            logging.info(
                "CR: the teacher of %s is an EMA of the full model; the adapter's teacher starts as the "
                "student and follows the adapter.",
                base,
            )
            self.teacher_file = None
        self.teacher = None
        return self

    # --------------------------------------------------- checkpoints (checkpoints.py)
    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        """A training checkpoint: the inference files and, once training has begun, the teacher."""
        save_training_checkpoint(self, save_directory, state_dict)

    def push_model_to_hub(self, cfg, peft_model=None, state_dict=None, dataset_meta=None):
        """Upload the inference artefact (no teacher) with a CR model card (`hub.py`)."""
        if peft_model is not None:
            raise ValueError(
                "CR saves its PEFT adapter itself (policy.use_peft stays false): push the policy, not a PeftModel"
            )
        with TemporaryDirectory(ignore_cleanup_errors=True) as tmp:
            folder = write_hub_folder(
                self, Path(tmp) / "upload", cfg, state_dict=state_dict, dataset_meta=dataset_meta
            )
            local = f"{cfg.output_dir}/checkpoints/last" if cfg is not None else "the output directory"
            push_folder(folder, self.config.repo_id, self.config.private, local)

    def generate_model_card(self, dataset_repo_id, model_type, license, tags, cfg=None, dataset_meta=None):
        return model_card(self.config, cfg, dataset_meta, adapter_config(self.model))

    @classmethod
    def from_pretrained(
        cls, pretrained_name_or_path, *, config: CRConfig | None = None, **kwargs
    ) -> "CRPolicy":
        """Load a CR checkpoint, or warm-start from a π0.5 checkpoint (`lerobot/pi05_base` or a
        dir), strictly (`checkpoints.load_policy`). The teacher is read from teacher.safetensors
        when the policy trains (resume), else it starts as the loaded student. A checkpoint that
        is not what CR writes is refused before any of it loads (`check_checkpoint.py`; the
        command line's --config_path, which resumes a run, and --policy.tokenizer_name are read for
        it), and so is a `config` that sets a run-time field the command line does not name (by a
        flag or a --config_path file of the user's own; a resumed run's train_config.json is the
        checkpoint's; in Python, set them on the loaded `policy.config`, the margin by
        `policy.action_bound = ActionBound.of_checkpoint(path, margin)`): lerobot-eval,
        lerobot-rollout and lerobot-train make the policy before they load its processors. A CR
        checkpoint's policy holds the action bound of its postprocessor's statistics."""
        hub_kwargs = {k: kwargs.pop(k) for k in HUB_KWARGS if k in kwargs}
        for unused in ("strict", "proxies", "resume_download"):
            kwargs.pop(unused, None)
        resuming, tokenizer = resumes(pretrained_name_or_path), command_line_arg("policy.tokenizer_name")
        if config is not None and (refusals := handed_config_refusals(config, pretrained_name_or_path)):
            raise ValueError(f"Refusing to load {pretrained_name_or_path} with this config:\n  " + "\n  ".join(refusals))  # fmt: skip
        refuse_unsafe(pretrained_name_or_path, hub_kwargs, resuming, tokenizer)
        if config is None:
            config = CRConfig.from_pretrained(pretrained_name_or_path, **hub_kwargs)
        policy = load_policy(cls, pretrained_name_or_path, config, hub_kwargs, kwargs)
        if checkpoint_type(pretrained_name_or_path, hub_kwargs) == "cr":  # π0.5's: a base to train from
            if checkpoint_file(pretrained_name_or_path, POSTPROCESSOR_FILE, hub_kwargs, required=False):
                policy.action_bound = ActionBound.of_checkpoint(pretrained_name_or_path, config.action_margin, hub_kwargs)  # fmt: skip
            else:
                logging.warning(
                    "CR: %s has no %s, so no action statistics: the policy acts without a bound (its actions "
                    "are normalised; LeRobot's tools, which need the file, stop at it)",
                    pretrained_name_or_path, POSTPROCESSOR_FILE,
                )  # fmt: skip
        policy.to(config.device)
        policy.eval()
        return policy
