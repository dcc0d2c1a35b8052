import pytest
import torch
from torch import Tensor
from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d

from lerobot_policy_cr.modeling_cr import CRPolicy, action_block_starts
from lerobot_policy_cr.thoughts import ThoughtInterface
from tiny import ACTION_DIM, model_inputs, tiny_batch, tiny_config


def make_policy(**overrides) -> CRPolicy:
    torch.manual_seed(0)
    return CRPolicy(tiny_config(**overrides))


def expert_inputs(**overrides):
    """A tiny model, its prefix inputs for the tiny batch, and x_t (2, H, 32), t (2,) for the expert."""
    policy = make_policy(**overrides)
    inputs = model_inputs(policy, tiny_batch(policy.config))
    return policy.model, inputs, torch.randn(2, 16, 32), torch.tensor([0.3, 0.9])


def cache_free_thoughts(model, inputs, num_slots):
    """Reference: slot i recomputed from scratch over [prefix, tau_hat_<i, query_i] in one pass."""
    embs, pad, att = model.embed_prefix(*inputs)
    batch = embs.shape[0]
    taus, tau_hats = [], []
    for i in range(num_slots):
        query = model.thoughts.slot_queries[i].expand(batch, 1, -1)
        sequence = torch.cat([embs, *tau_hats, query], dim=1)
        new = torch.ones(batch, i + 1, dtype=torch.bool)
        seq_pad, seq_att = torch.cat([pad, new], 1), torch.cat([att, new], 1)  # each slot its own block
        (hidden, _), _ = model.paligemma_with_expert.forward(  # π0.5's VLM pass, no cache
            attention_mask=prepare_attention_masks_4d(make_att_2d_masks(seq_pad, seq_att)),
            position_ids=torch.cumsum(seq_pad, 1) - 1,
            inputs_embeds=[sequence, None],
            use_cache=False,
        )
        tau = hidden[:, -1:].float()
        taus.append(tau)
        tau_hats.append(model.thoughts.decode(model.thoughts.encode(tau)))
    return torch.cat(taus, 1), torch.cat(tau_hats, 1)


def test_tiny_size_is_well_under_five_million_parameters():
    policy = make_policy()
    assert sum(p.numel() for p in policy.model.parameters()) < 1_000_000


@pytest.mark.parametrize("grad", [False, True])
def test_sequential_cached_thoughts_equal_a_cache_free_recomputation(grad):
    policy = make_policy(num_thought_slots=3)
    inputs = model_inputs(policy, tiny_batch(policy.config))
    with torch.set_grad_enabled(grad):
        context, thoughts = policy.model.think(inputs, 3)
        tau, tau_hat = cache_free_thoughts(policy.model, inputs, 3)
    assert thoughts.tau.shape == (2, 3, 64) and thoughts.code.shape == (2, 3, 128)
    assert torch.allclose(thoughts.tau, tau, atol=1e-5)
    assert torch.allclose(thoughts.tau_hat, tau_hat, atol=1e-5)
    cached = sum(segment.shape[-2] for segment in context.cache.keys[0])
    assert cached == context.pad.shape[1] == tau.shape[1] + inputs[3].shape[1] + 2 * 4


def test_cached_action_expert_equals_joint_attention_over_prefix_thoughts_and_actions():
    """The expert over the cache computes what π0.5's joint (training) pass computes over the
    whole sequence [prefix, committed thoughts, actions] with the CR mask."""
    model, inputs, x_t, time = expert_inputs()
    with torch.no_grad():
        context, thoughts = model.think(inputs, 2)
        cached = model.velocity(context, x_t, time)
        embs, pad, att = model.embed_prefix(*inputs)
        suffix, suffix_pad, _, cond = model.embed_suffix(x_t, time)
        config = model.config
        suffix_att = action_block_starts(
            config.chunk_size, config.action_chunk_len, config.use_chunk_causal_mask
        )
        suffix_att = suffix_att[None].expand(2, -1)
        ones = torch.ones(2, 2, dtype=torch.bool)
        full_pad = torch.cat([pad, ones, suffix_pad], 1)
        full_att = torch.cat([att.long(), ones.long(), suffix_att.long()], 1)
        (_, out), _ = model.paligemma_with_expert.forward(
            attention_mask=prepare_attention_masks_4d(make_att_2d_masks(full_pad, full_att)),
            position_ids=torch.cumsum(full_pad, 1) - 1,
            inputs_embeds=[torch.cat([embs, thoughts.tau_hat], 1), suffix],
            use_cache=False,
            adarms_cond=[None, cond],
        )
        joint = model.action_out_proj(out.float())
    assert torch.allclose(cached, joint, atol=1e-5)


@pytest.mark.parametrize("reads_prefix", [True, False])
def test_the_expert_reads_the_prefix_only_when_asked(reads_prefix):
    """With expert_reads_prefix=false the field depends on the cache only through the committed
    thoughts: replacing the prefix's cached keys and values changes nothing."""
    model, inputs, x_t, time = expert_inputs(expert_reads_prefix=reads_prefix)
    with torch.no_grad():
        context, _ = model.think(inputs, 2)
        before = model.velocity(context, x_t, time)
        for layer in range(len(context.cache.keys)):  # segment 0 is the prefix's
            context.cache.keys[layer][0] = torch.randn_like(context.cache.keys[layer][0])
            context.cache.values[layer][0] = torch.randn_like(context.cache.values[layer][0])
        after = model.velocity(context, x_t, time)
    assert torch.equal(before, after) != reads_prefix


def test_thought_causality():
    policy = make_policy()
    model = policy.model
    batch = tiny_batch(policy.config)
    inputs = model_inputs(policy, batch)
    x_t, time = torch.randn(2, 16, 32), torch.full((2,), 0.5)

    def run(perturb_second=False, inputs=inputs):
        calls = []
        decode = model.thoughts.decode

        def perturbed(code):
            calls.append(code)
            out = decode(code)
            return out + 3.0 if perturb_second and len(calls) == 2 else out

        model.thoughts.decode = perturbed
        try:
            with torch.no_grad():
                context, thoughts = model.think(inputs, 2)
                return thoughts, model.velocity(context, x_t, time)
        finally:
            del model.thoughts.decode

    base, v_base = run()
    _, v_changed = run(perturb_second=True)
    assert not torch.allclose(v_base, v_changed)  # the action expert consumes tau_hat_2
    other = inputs._replace(images=[inputs.images[0] + 0.5, inputs.images[1]])
    moved, _ = run(inputs=other)
    assert not torch.allclose(base.tau[:, 0], moved.tau[:, 0], atol=1e-4)  # tau_1 reads the image


def test_codes_committed_in_one_pass_are_block_causal():
    """How the teacher commits the student's codes (`commit_codes`, all slots in one pass): slot
    1's cached keys and values, in every layer, do not change with slot 2's code; slot 2's do."""
    model, inputs, _, _ = expert_inputs()
    codes = torch.randn(2, 2, 128)
    later = codes.clone()
    later[:, 1] += 3.0

    def committed(c):
        with torch.no_grad():
            context = model.encode_prefix(inputs)
            model.commit_codes(context, c)
        return context

    ours, theirs = committed(codes), committed(later)
    slot = ours.prefix_length
    for store in ("keys", "values"):
        for a, b in zip(getattr(ours.cache, store), getattr(theirs.cache, store), strict=True):
            a, b = torch.cat(a, dim=-2), torch.cat(b, dim=-2)
            assert a.shape[-2] == slot + 2
            assert torch.equal(a[..., : slot + 1, :], b[..., : slot + 1, :]), store
            assert not torch.allclose(a[..., slot + 1, :], b[..., slot + 1, :]), store


@pytest.mark.parametrize("chunk_causal", [True, False])
def test_chunk_k_actions_ignore_noise_of_later_chunks(chunk_causal):
    policy = make_policy(use_chunk_causal_mask=chunk_causal)
    batch = tiny_batch(policy.config)
    noise = torch.randn(2, 16, 32)
    later = noise.clone()
    later[:, 12:] += 1.0  # the last chunk (C = 4)
    first = policy.predict_action_chunk(batch, noise=noise)
    second = policy.predict_action_chunk(batch, noise=later)
    assert first.shape == (2, 16, ACTION_DIM)
    if chunk_causal:
        assert torch.equal(first[:, :12], second[:, :12])
    else:
        assert not torch.allclose(first[:, :12], second[:, :12])
    assert not torch.allclose(first[:, 12:], second[:, 12:])


def test_verify_loss_reaches_the_student_only_through_z():
    policy = make_policy(num_thought_slots=1)  # with more, z_2 depends on the student's decoded tau_hat_1
    policy.train()
    losses, _ = policy.compute_losses(tiny_batch(policy.config))
    losses["verify"].mean().backward()
    thoughts = policy.model.thoughts
    assert thoughts.slot_queries.grad.abs().sum() > 0
    assert all(p.grad.abs().sum() > 0 for p in thoughts.encoder.parameters())
    assert all(p.grad is None for p in policy.teacher.parameters())
    assert all(
        p.grad is None for p in thoughts.decoder.parameters()
    )  # the teacher decodes with its own psi_bar
    assert policy.model.action_out_proj.weight.grad is None  # the student's expert is not on its path
    optimised = {id(p) for p in policy.get_optim_params()}
    shared = {id(p) for p in policy.model.parameters() if not p.requires_grad}  # the frozen heads
    assert not optimised & ({id(p) for p in policy.teacher.parameters()} - shared)


def test_teacher_exists_only_once_the_policy_trains():
    policy = make_policy()
    assert policy.teacher is None and not any(k.startswith("teacher.") for k in policy.state_dict())
    policy.predict_action_chunk(tiny_batch(policy.config))
    assert policy.teacher is None  # inference never builds it
    policy(tiny_batch(policy.config))
    student, teacher = policy.model.state_dict(), policy.teacher.network.state_dict()
    assert student.keys() == teacher.keys() and all(torch.equal(student[k], teacher[k]) for k in student)
    assert all(not p.requires_grad for p in policy.teacher.parameters())


def test_one_update_moves_the_teacher_by_exactly_one_minus_gamma_times_the_gap():
    policy = make_policy(ema_decay=0.75)
    policy(tiny_batch(policy.config))  # builds the teacher
    with torch.no_grad():
        for p in policy.model.parameters():
            p.add_(torch.randn_like(p))
    student = [p.detach().clone() for p in policy.model.parameters()]
    before = [p.detach().clone() for p in policy.teacher.parameters()]
    policy.update()
    for s, b, a in zip(student, before, policy.teacher.parameters(), strict=True):
        assert torch.allclose(a - b, 0.25 * (s - b), atol=1e-6)
    assert int(policy.training_step) == 1


def test_curriculum_counts_in_the_policy_state():
    policy = make_policy(thought_curriculum_steps=(0, 4), num_thought_slots=2)
    batch = tiny_batch(policy.config)
    seen = []
    for _ in range(5):
        _, info = policy(batch)
        seen.append(info["active_slots"])
        policy.update()
    assert seen == [1.0, 1.0, 2.0, 2.0, 2.0]


def _keys(policy):
    return set(policy.state_dict())


@pytest.mark.parametrize(
    "switch, removed_prefixes, removed_losses",
    [
        (
            "use_gaussian_latent",
            (
                "model.thoughts.encoder.",
                "model.thoughts.decoder.",
                "teacher.network.thoughts.encoder.",
                "teacher.network.thoughts.decoder.",
            ),
            {"wae_rec", "mmd"},
        ),
        ("use_chunk_causal_mask", (), set()),
        ("use_thoughts", ("model.thoughts.", "teacher."), {"wae_rec", "mmd", "verify"}),
        ("use_self_verification", ("teacher.",), {"verify"}),
    ],
)
def test_each_ablation_builds_trains_and_removes_exactly_its_parts(switch, removed_prefixes, removed_losses):
    full, ablated = make_policy(), make_policy(**{switch: False})
    batch = tiny_batch(ablated.config)
    infos = []
    for policy in (full, ablated):
        policy.train()
        optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-3)
        loss, info = policy(batch)
        loss.backward()
        optimizer.step()
        policy.update()
        assert torch.isfinite(loss)
        infos.append(info)
    assert _keys(ablated) == {k for k in _keys(full) if not k.startswith(removed_prefixes)}
    terms = {"fm", "wae_rec", "mmd", "verify"}
    assert set(infos[1]) & terms == (set(infos[0]) & terms) - removed_losses
    if switch == "use_chunk_causal_mask":
        assert ablated.model._suffix_mask.all()  # one block over the horizon
        block = torch.arange(16) // 4  # chunks of C = 4: chunk k sees chunks <= k
        assert torch.equal(full.model._suffix_mask, block[None, :] <= block[:, None])


def test_reduction_none_gives_per_sample_losses_with_the_same_mean():
    policy = make_policy()
    batch = tiny_batch(policy.config, batch_size=3)
    stream = policy.rng_state.clone()  # the policy's own noise stream
    mean, _ = policy(batch)
    policy.rng_state.copy_(stream)
    per_sample, info = policy(batch, reduction="none")
    assert per_sample.shape == (3,)
    assert per_sample.mean().item() == pytest.approx(mean.item(), rel=1e-5)
    assert {"fm", "wae_rec", "mmd", "verify", "active_slots", "z_mean", "z_std", "loss"} <= set(info)
    assert all(isinstance(v, float) for v in info.values())


def test_padded_action_steps_do_not_enter_the_losses():
    policy = make_policy()
    batch = tiny_batch(policy.config)
    batch["action_is_pad"][:, 12:] = True  # the last chunk: earlier chunks never attend to it
    changed = {**batch, "action": batch["action"].clone()}
    changed["action"][:, 12:] = 100.0
    stream = policy.rng_state.clone()
    a, _ = policy.compute_losses(batch)
    policy.rng_state.copy_(stream)
    b, _ = policy.compute_losses(changed)
    for name in ("fm", "verify"):
        assert torch.allclose(a[name], b[name])


def test_a_compiled_policy_starts_a_cuda_graph_step_per_call_and_keeps_copies(monkeypatch):
    """compile_mode=max-autotune on CUDA replays CUDA graphs, and a replay overwrites the last
    one's outputs, while the action queue, RTC's leftover chunk and `latest_latent_codes` outlive
    the call: each call starts a new step, and the policy keeps copies of what the sampler returned."""
    policy = make_policy(compile_model=True)
    returned, steps = [], []

    def sampler(*args, **kwargs):  # the eager sampler in the compiled one's place
        returned.append(policy.model.sample_actions(*args, **kwargs))
        return returned[-1]

    policy._sample_actions = sampler
    monkeypatch.setattr(torch.compiler, "cudagraph_mark_step_begin", lambda: steps.append(len(returned)))
    policy.training_step.fill_(10**6)
    actions = policy.predict_action_chunk(tiny_batch(policy.config, batch_size=1))
    ((raw_actions, raw_thoughts),) = returned
    assert steps == [0]  # before the sampler ran
    for kept, raw in ((actions, raw_actions), (policy.latest_latent_codes, raw_thoughts.code)):
        assert kept.untyped_storage().data_ptr() != raw.untyped_storage().data_ptr()
        assert torch.equal(kept, raw[..., : kept.shape[-1]])


def test_select_action_serves_the_queue_and_thinks_once_per_horizon():
    policy = make_policy(n_action_steps=4)
    batch = tiny_batch(policy.config, batch_size=1)
    calls = []
    think = policy.model.think
    policy.model.think = lambda *a, **k: calls.append(1) or think(*a, **k)
    actions = [policy.select_action(batch) for _ in range(8)]
    assert len(calls) == 2 and actions[0].shape == (1, ACTION_DIM)
    assert policy.latest_latent_codes.shape == (1, 2, 128)
    policy.reset()
    policy.select_action(batch)
    assert len(calls) == 3


@pytest.mark.parametrize(
    "mutate, message",
    [
        (
            lambda b: [b.pop(k) for k in list(b) if k.startswith("observation.images")],
            "image features are missing",
        ),
        (lambda b: b.pop("observation.language.tokens"), "CR preprocessor"),
        (lambda b: b["observation.language.tokens"].fill_(5000), "outside the model's vocabulary"),
    ],
)
def test_bad_batches_are_clear_errors(mutate, message):
    policy = make_policy()
    batch = tiny_batch(policy.config)
    mutate(batch)
    with pytest.raises(ValueError, match=message):
        policy(batch)


def _backward_saving(policy, batch) -> tuple[Tensor, list[tuple[tuple[int, ...], int]]]:
    """One loss and backward; also (shape, bytes) of every tensor autograd saved for backward
    outside checkpointed regions (inside one, torch.utils.checkpoint's own hooks take the
    tensors and drop them)."""
    saved = []

    def pack(tensor):
        saved.append((tuple(tensor.shape), tensor.numel() * tensor.element_size()))
        return tensor

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda tensor: tensor):
        loss, _ = policy(batch)
    loss.backward()
    return loss.detach(), saved


def test_gradient_checkpointing_covers_every_gemma_pass_with_identical_loss_and_gradients():
    """Student (prefix, slot reads and commits, expert) and teacher (commit, expert) passes are
    all checkpointed: no MLP activation (width 128 in gemma_tiny) is kept for backward, and the
    loss and every student gradient equal those of the plain run."""
    plain, checkpointed = make_policy(latent_dim=24), make_policy(latent_dim=24, gradient_checkpointing=True)
    assert checkpointed.model.gradient_checkpointing_enabled
    batch = tiny_batch(plain.config)
    results = []
    for policy in (plain, checkpointed):
        policy.train()
        policy.ensure_teacher()
        loss, saved = _backward_saving(policy, batch)
        grads = {n: p.grad for n, p in policy.model.named_parameters() if p.grad is not None}
        results.append((loss, grads, saved))
    (plain_loss, plain_grads, plain_saved), (loss, grads, saved) = results
    assert torch.allclose(plain_loss, loss, atol=1e-6)
    assert plain_grads.keys() == grads.keys() and len(grads) > 50
    assert all(torch.allclose(plain_grads[n], grads[n], atol=1e-6) for n in grads)
    mlp = 128
    assert any(mlp in shape for shape, _ in plain_saved)
    assert not any(mlp in shape for shape, _ in saved)
    assert sum(n for _, n in saved) < 0.15 * sum(n for _, n in plain_saved)


def test_bfloat16_backbone_trains_and_acts():
    policy = make_policy(dtype="bfloat16")
    assert policy.model.vlm.layers[0].self_attn.q_proj.weight.dtype == torch.bfloat16
    batch = tiny_batch(policy.config)
    loss, _ = policy(batch)
    loss.backward()
    assert torch.isfinite(loss) and policy.model.thoughts.slot_queries.grad.isfinite().all()
    assert policy.predict_action_chunk(batch).isfinite().all()


def test_empty_cameras_are_added_as_masked_images():
    policy = make_policy(empty_cameras=1)
    assert "observation.images.empty_camera_0" in policy.config.image_features
    batch = tiny_batch(policy.config)
    images, img_masks = policy._preprocess_images(batch)
    assert len(images) == 3 and not img_masks[2].any()
    loss, _ = policy(batch)
    assert torch.isfinite(loss)


def test_latent_codes_file_gets_one_line_per_horizon_with_episode_numbers(tmp_path):
    import json

    path = tmp_path / "eval" / "latent_codes.jsonl"
    policy = make_policy(n_action_steps=8, latent_codes_file=str(path))
    batch = tiny_batch(policy.config, batch_size=1)
    for _ in range(16):
        policy.select_action(batch)
    policy.reset()
    policy.select_action(batch)
    records = [json.loads(line) for line in path.read_text().splitlines()]
    assert [(r["episode"], r["call"]) for r in records] == [(0, 0), (0, 1), (1, 0)]
    assert torch.tensor(records[0]["codes"]).shape == (1, 2, 128)
    assert torch.allclose(torch.tensor(records[-1]["codes"]), policy.latest_latent_codes, atol=1e-6)


def test_training_noise_comes_from_the_policys_own_stream():
    policy = make_policy()
    batch = tiny_batch(policy.config)
    stream = policy.rng_state.clone()
    first, _ = policy.compute_losses(batch)
    policy.rng_state.copy_(stream)
    torch.rand(1000)  # e.g. LeRobot's dataloader restarting draws from the global RNG
    again, _ = policy.compute_losses(batch)
    assert all(torch.equal(first[k], again[k]) for k in first)
    assert not torch.equal(policy.rng_state, stream)  # the stream advanced


def test_teacher_commits_all_codes_in_one_pass_as_if_one_by_one():
    policy = make_policy(num_thought_slots=3)
    model = policy.model
    inputs = model_inputs(policy, tiny_batch(policy.config))
    codes, x_t, time = torch.randn(2, 3, 128), torch.randn(2, 16, 32), torch.full((2,), 0.4)
    with torch.no_grad():
        together = model.encode_prefix(inputs)
        model.commit_codes(together, codes)
        one_by_one = model.encode_prefix(inputs)
        for i in range(3):
            model.commit_codes(one_by_one, codes[:, i : i + 1])
        assert torch.equal(together.pad, one_by_one.pad)
        assert torch.allclose(
            model.velocity(together, x_t, time), model.velocity(one_by_one, x_t, time), atol=1e-5
        )


def test_training_noise_never_reseeds_a_device_generator(monkeypatch):
    """torch.manual_seed would reseed every CUDA generator each step; the draw forks the CPU one."""
    policy = make_policy()
    reseeded = []
    monkeypatch.setattr(torch.cuda, "manual_seed_all", lambda seed: reseeded.append(seed))
    before = torch.get_rng_state()
    policy.compute_losses(tiny_batch(policy.config))
    assert reseeded == [] and torch.equal(torch.get_rng_state(), before)


def test_wae_terms_reach_the_thoughts_only_when_asked():
    """L_wae has the same value on sg(tau) (the default) as on tau (`wae_trains_thoughts=true`)
    and the same gradient on q_phi and p_psi; on sg(tau) none of it reaches tau (the slot queries
    and the VLM), on tau it does."""
    stopped = make_policy(num_thought_slots=1, wae_trains_thoughts=False)
    literal = make_policy(num_thought_slots=1, wae_trains_thoughts=True)
    values = []
    for policy in (stopped, literal):
        losses, _ = policy.compute_losses(tiny_batch(policy.config))
        wae = losses["wae_rec"] + losses["mmd"]
        values.append(wae.detach())
        wae.mean().backward()
    assert values[0].abs().min() > 0 and torch.allclose(values[0], values[1], atol=1e-6)
    for module in ("encoder", "decoder"):
        ours, theirs = (getattr(p.model.thoughts, module).parameters() for p in (stopped, literal))
        for a, b in zip(ours, theirs, strict=True):
            assert a.grad.abs().sum() > 0 and torch.allclose(a.grad, b.grad, atol=1e-6), module
    assert stopped.model.thoughts.slot_queries.grad is None
    assert stopped.model.vlm.layers[0].mlp.up_proj.weight.grad is None
    assert literal.model.thoughts.slot_queries.grad.abs().sum() > 0
    assert literal.model.vlm.layers[0].mlp.up_proj.weight.grad.abs().sum() > 0


@pytest.mark.parametrize(("width", "latent_dim"), [(64, 128), (256, 32)])
def test_near_identity_init_starts_the_interface_as_a_projection(width, latent_dim):
    """`wae_near_identity_init`: p_psi(q_phi(tau)) = P^T P tau at init up to the GELU's error, the
    identity when d_z >= D and an orthogonal projection of rank d_z otherwise; PyTorch's init
    (near_identity=False) passes almost none of tau's sample-to-sample variation."""
    torch.manual_seed(0)
    tau = torch.randn(512, width)
    near = ThoughtInterface(1, width, latent_dim, gaussian_latent=True, near_identity=True)
    kept = near.decode(near.encode(tau))
    projection = near.decoder[0].weight @ near.encoder[2].weight  # P^T P
    assert torch.allclose(projection @ projection, projection, atol=1e-5)
    assert torch.trace(projection).round() == min(width, latent_dim)
    assert (kept - tau @ projection.T).pow(2).mean() < 1e-3 * tau.pow(2).mean()
    default = ThoughtInterface(1, width, latent_dim, gaussian_latent=True, near_identity=False)
    varied = default.decode(default.encode(tau))
    assert (varied - varied.mean(0)).pow(2).mean() < 0.05 * tau.var(0).mean()


def test_each_rank_draws_its_own_training_noise_from_one_shared_stream(monkeypatch):
    """The stream (rng_state) advances alike on every rank; each rank's draws are its own, and
    rank 0's are a single process's."""
    from lerobot_policy_cr import modeling_cr

    policy = make_policy()
    start = policy.rng_state.clone()

    def draw(rank):
        policy.rng_state.copy_(start)
        monkeypatch.setattr(modeling_cr.dist, "is_initialized", lambda: rank is not None)
        monkeypatch.setattr(modeling_cr.dist, "get_rank", lambda: rank)
        return (*policy._draw_training_noise(2, 2, "cpu"), policy.rng_state.clone())

    rank0, rank1, single = draw(0), draw(1), draw(None)
    assert torch.equal(rank0[3], rank1[3]) and not torch.equal(rank0[3], start)
    for mine, theirs in zip(rank0[:3], rank1[:3], strict=True):
        assert not torch.equal(mine, theirs)
    for mine, alone in zip(rank0, single, strict=True):
        assert torch.equal(mine, alone)


def test_the_teacher_reuses_the_students_prefix_exactly_when_its_vlm_is_the_students():
    """With the VLM frozen (train_expert_only) the teacher's VLM is the student's (`teacher_copy`
    shares it), so its prefix pass would compute the student's prefix: it reuses it instead, and
    L_verify and every gradient are those of the recomputation. A VLM that trains (full fine-tune,
    only the vision tower frozen) is recomputed."""
    for overrides, shares in (
        ({"train_expert_only": True}, True),
        ({}, False),
        ({"freeze_vision_encoder": True}, False),
    ):
        policy = make_policy(**overrides)
        policy.train()
        policy.ensure_teacher()
        assert policy.teacher.shares_prefix is shares, overrides
    policy = make_policy(train_expert_only=True, latent_dim=24)
    policy.train()
    teacher = policy.ensure_teacher()
    batch, stream = tiny_batch(policy.config), policy.rng_state.clone()
    vision_calls = []
    teacher.network.paligemma_with_expert.paligemma.model.vision_tower.register_forward_hook(
        lambda *_: vision_calls.append(1)
    )
    results = []
    for reuse in (True, False):
        policy.teacher.shares_prefix = reuse
        policy.rng_state.copy_(stream)  # the same noise, time and prior both times
        policy.zero_grad(set_to_none=True)
        vision_calls.clear()
        losses, _ = policy.compute_losses(batch)
        sum(w * losses[n] for n, w in policy.loss_weights().items()).mean().backward()
        grads = {n: p.grad.clone() for n, p in policy.model.named_parameters() if p.grad is not None}
        results.append(({n: loss.detach() for n, loss in losses.items()}, grads, len(vision_calls)))
    (reused, reused_grads, reused_calls), (recomputed, grads, calls) = results
    assert reused_calls == 0 < calls  # the teacher's prefix pass (a vision-tower call per camera) is skipped
    assert float(recomputed["verify"].mean()) > 0
    assert reused.keys() == recomputed.keys() and all(torch.equal(reused[n], recomputed[n]) for n in reused)
    assert reused_grads.keys() == grads.keys() and any(n.startswith("thoughts.") for n in grads)
    assert all(torch.equal(reused_grads[n], grads[n]) for n in grads)


def test_every_tensor_a_pass_makes_is_on_the_device_of_its_inputs():
    """The student's training pass, the sampler and the teacher's pass on the meta device (a device
    that is not the CPU default, as a GPU is not): a tensor made without its inputs' device would
    land on the CPU and the pass would fail. Shapes are those of the CPU run."""
    config = tiny_config()
    config.device = "meta"  # after the config's own device check, which knows real devices only
    with torch.device("meta"):
        policy = CRPolicy(config)
    policy.rng_state = torch.Generator().manual_seed(0).get_state()  # read on the CPU
    batch = {k: v.to("meta") for k, v in tiny_batch(config).items()}
    inputs = model_inputs(policy, batch)
    x_t, time = torch.randn(2, 16, 32, device="meta"), torch.rand(2, device="meta")
    slots = config.num_thought_slots
    velocity, thoughts, context = policy.model(inputs, x_t, time, slots)
    assert velocity.device.type == thoughts.code.device.type == context.pad.device.type == "meta"
    assert velocity.shape == (2, 16, 32) and thoughts.code.shape == (2, slots, config.latent_dim)
    teacher = policy.ensure_teacher()
    for prefix in (None, context):
        assert teacher.network.act_from_codes(inputs, thoughts.code, x_t, time, prefix).device.type == "meta"
    actions, _ = policy.model.sample_actions(inputs, noise=x_t, num_slots=slots)
    assert actions.device.type == "meta" and actions.shape == (2, 16, 32)
