"""The EMA teacher in bfloat16, its shared frozen weights and its checkpoint."""

import pytest
import torch
from safetensors.torch import load_file, save_file

from lerobot_policy_cr.teacher import EMA_RESIDUAL
from lerobot_policy_cr.modeling_cr import CRPolicy
from tiny import tiny_batch, tiny_config, train_steps


def make_policy(**overrides) -> CRPolicy:
    torch.manual_seed(0)
    policy = CRPolicy(tiny_config(**overrides))
    policy.train()
    policy.ensure_teacher()
    return policy


def trained_teacher_params(policy) -> dict[str, torch.Tensor]:
    teacher = dict(policy.teacher.network.named_parameters())
    return {n: teacher[n] for n, p in policy.model.named_parameters() if p.requires_grad}


def move_student(policy, scale: float, seed: int) -> None:
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in policy.model.parameters():
            if p.requires_grad:
                noise = torch.randn(p.shape, generator=generator).to(p.dtype)
                p.mul_(1 + scale * noise)


def bf16_ulp(x: torch.Tensor) -> torch.Tensor:
    """The spacing of bfloat16 numbers (8 significant bits) at |x|."""
    return torch.exp2(torch.floor(torch.log2(x.abs().clamp(min=1e-30))) - 7)


def test_bfloat16_teacher_follows_a_float32_reference_ema_to_bf16_resolution():
    """k updates against a student that moves: every trained bf16 teacher weight stays within one
    ulp of the float32 EMA and closes the gap like it (a bf16 lerp by 0.006 closes none)."""
    policy = make_policy(dtype="bfloat16")
    teacher = trained_teacher_params(policy)
    bf16 = {n for n, t in teacher.items() if t.dtype == torch.bfloat16}
    assert len(bf16) > 20  # the Gemma layers; vision tower, norms and CR's modules stay float32
    reference = {n: t.detach().double() for n, t in teacher.items()}
    start = {n: r.clone() for n, r in reference.items()}
    student = dict(policy.model.named_parameters())
    gamma = policy.config.ema_decay
    for step in range(100):
        if step % 25 == 0:
            move_student(policy, 0.02, seed=step)
        policy.update()
        for n in reference:
            reference[n] += (1 - gamma) * (student[n].detach().double() - reference[n])
    closed, exact = [], []
    for n in bf16:
        error = (teacher[n].double() - reference[n]).abs()
        assert (error <= bf16_ulp(reference[n]).double()).all(), n
        moving = (reference[n] - start[n]).abs() > 4 * bf16_ulp(start[n]).double()
        closed.append(((teacher[n].double() - start[n])[moving] / (reference[n] - start[n])[moving]).mean())
        exact.append((teacher[n] == reference[n].to(torch.bfloat16)).float().mean())
    assert min(closed) > 0.97 and max(closed) < 1.03
    assert torch.stack(exact).mean() > 0.99  # nearly every weight is the reference rounded to bf16


def test_float32_update_is_one_exact_lerp_and_keeps_no_residual():
    policy = make_policy(ema_decay=0.75)
    assert policy.teacher.ema.state_dict() == {}
    move_student(policy, 0.5, seed=1)
    before = {n: t.detach().clone() for n, t in trained_teacher_params(policy).items()}
    student = dict(policy.model.named_parameters())
    policy.update()
    for n, t in trained_teacher_params(policy).items():
        assert torch.allclose(t - before[n], 0.25 * (student[n] - before[n]), atol=1e-6)
    assert int(policy.training_step) == 1


def test_frozen_parameters_are_shared_and_only_trained_ones_are_saved(tmp_path):
    policy = make_policy(freeze_vision_encoder=True, train_expert_only=True)
    student, teacher = dict(policy.model.named_parameters()), dict(policy.teacher.network.named_parameters())
    frozen = {n for n, p in student.items() if not p.requires_grad}
    assert any("vision_tower" in n for n in frozen) and any("language_model" in n for n in frozen)
    assert all(teacher[n] is student[n] for n in frozen)
    assert all(teacher[n].data_ptr() != student[n].data_ptr() for n in student if n not in frozen)
    policy.save_pretrained(tmp_path)
    assert set(load_file(tmp_path / "teacher.safetensors")) == set(student) - frozen
    loaded = CRPolicy.from_pretrained(tmp_path)
    loaded.train()
    loaded.ensure_teacher()
    assert all(dict(loaded.teacher.network.named_parameters())[n] is p for n, p in loaded.model.named_parameters()
               if not p.requires_grad)  # fmt: skip


def test_the_teacher_shares_every_parameter_no_loss_reaches_and_those_never_change():
    """The language-model heads get no gradient from any loss: shared with the student, not copied;
    every parameter the teacher copies gets a gradient, and no shared one ever does or moves."""
    policy = make_policy()
    student, teacher = dict(policy.model.named_parameters()), dict(policy.teacher.network.named_parameters())
    shared = {n for n in student if teacher[n] is student[n]}
    assert {n for n in shared if n.endswith("lm_head.weight")} == {
        "paligemma_with_expert.paligemma.lm_head.weight",
        "paligemma_with_expert.gemma_expert.lm_head.weight",
    }
    before = {n: student[n].detach().clone() for n in shared}
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-2)
    batch = tiny_batch(policy.config)
    for _ in range(2):
        loss, _ = policy(batch)
        loss.backward()
        assert all(student[n].grad is None for n in shared)
        assert all(student[n].grad is not None for n in student if n not in shared), [
            n for n in student if n not in shared and student[n].grad is None
        ]
        optimizer.step()
        optimizer.zero_grad()
        policy.update()
    assert all(torch.equal(student[n], before[n]) for n in shared)


def test_a_teacher_file_that_still_holds_the_untrained_heads_resumes(tmp_path):
    from safetensors.torch import save_file

    policy = make_policy()
    policy.save_pretrained(tmp_path)
    saved = load_file(tmp_path / "teacher.safetensors")
    heads = {
        n: p.detach().clone() for n, p in policy.model.named_parameters() if n.endswith("lm_head.weight")
    }
    save_file(saved | heads, tmp_path / "teacher.safetensors")  # as written before the heads were frozen
    loaded = CRPolicy.from_pretrained(tmp_path)
    loaded.train()
    loaded(tiny_batch(loaded.config))
    for name, value in policy.teacher.ema.trained_state().items():
        assert torch.equal(loaded.teacher.ema.trained_state()[name], value)
    heads["paligemma_with_expert.paligemma.lm_head.weight"] += 1.0  # a head that differs is not the student's
    save_file(saved | heads, tmp_path / "teacher.safetensors")
    loaded = CRPolicy.from_pretrained(tmp_path)
    loaded.train()
    with pytest.raises(KeyError, match="unexpected.*paligemma.lm_head"):
        loaded(tiny_batch(loaded.config))


@pytest.mark.parametrize("dtype", ["bfloat16", "float32"])
def test_resume_continues_the_teacher_and_its_residuals_exactly(tmp_path, dtype):
    policy = make_policy(dtype=dtype)
    optimizer = torch.optim.SGD(policy.get_optim_params(), lr=0.05)
    train_steps(policy, optimizer, 3)
    policy.save_pretrained(tmp_path)
    saved = load_file(tmp_path / "teacher.safetensors")
    residuals = {k for k in saved if k.startswith(EMA_RESIDUAL)}
    assert bool(residuals) == (dtype == "bfloat16")
    resumed = CRPolicy.from_pretrained(tmp_path)
    resumed.train()
    resumed_optimizer = torch.optim.SGD(resumed.get_optim_params(), lr=0.05)
    train_steps(policy, optimizer, 2)
    train_steps(resumed, resumed_optimizer, 2)
    teachers = policy.teacher.network, resumed.teacher.network
    for (name, a), b in zip(teachers[0].state_dict().items(), teachers[1].state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    for name, residual in policy.teacher.ema.state_dict().items():
        assert torch.equal(residual, resumed.teacher.ema.state_dict()[name]), name


def test_a_teacher_file_of_other_trained_parameters_is_an_error(tmp_path):
    make_policy(train_expert_only=True).save_pretrained(tmp_path)
    config = CRPolicy.from_pretrained(tmp_path).config
    config.train_expert_only = False
    loaded = CRPolicy.from_pretrained(tmp_path, config=config)
    loaded.train()
    with pytest.raises(KeyError, match="train_expert_only"):
        loaded(tiny_batch(loaded.config))


def test_bfloat16_update_over_many_chunks_equals_the_whole_tensor_compensated_sum(monkeypatch):
    """With CHUNK far below the tensors' sizes every chunk is updated, each exactly as the whole
    tensor would be: e = w + r, e' = lerp(e, theta, 1 - gamma), w' = bf16(e'), r' = bf16(e' - w')."""
    from lerobot_policy_cr import ema

    monkeypatch.setattr(ema, "CHUNK", 7)
    policy = make_policy(dtype="bfloat16")
    policy.update()
    move_student(policy, 0.05, seed=1)
    target, residual, source = (
        dict(policy.teacher.network.named_parameters()),
        policy.teacher.ema.residuals,
        dict(policy.model.named_parameters()),
    )
    names = [n for n in residual if target[n].numel() > 3 * ema.CHUNK]
    assert names
    expected = {}
    for n in names:
        exact = target[n].float() + residual[n].float()
        exact = exact + (1 - policy.config.ema_decay) * (source[n].float() - exact)
        w = exact.to(torch.bfloat16)
        expected[n] = (w, (exact - w.float()).to(torch.bfloat16))
    policy.update()
    for n in names:
        assert torch.equal(target[n], expected[n][0]), n
        assert torch.equal(residual[n], expected[n][1]), n


@pytest.mark.parametrize(("saved", "resumed"), [("bfloat16", "float32"), ("float32", "bfloat16")])
def test_a_teacher_resumed_in_the_other_precision_keeps_its_ema(tmp_path, saved, resumed):
    """bf16 -> float32: the teacher loads w + r, the EMA the file held (not w alone).
    float32 -> bf16: the teacher loads bf16(w) with the rounding kept as the residual, so w + r
    is the float32 EMA to bf16 precision."""
    policy = make_policy(dtype=saved)
    train_steps(policy, torch.optim.SGD(policy.get_optim_params(), lr=0.05), 3)
    policy.save_pretrained(tmp_path)
    file = load_file(tmp_path / "teacher.safetensors")
    config = CRPolicy.from_pretrained(tmp_path).config
    config.dtype = resumed
    loaded = CRPolicy.from_pretrained(tmp_path, config=config)
    loaded.train()
    loaded.ensure_teacher()
    teacher = trained_teacher_params(loaded)
    bf16 = [n for n in teacher if f"{EMA_RESIDUAL}{n}" in file or n in loaded.teacher.ema.residuals]
    assert bf16
    for name in bf16:
        if saved == "bfloat16":
            expected = file[name].float() + file[f"{EMA_RESIDUAL}{name}"].float()
            assert teacher[name].dtype == torch.float32 and torch.equal(teacher[name], expected), name
        else:
            residual = loaded.teacher.ema.residuals[name]
            assert teacher[name].dtype == torch.bfloat16 and residual.abs().sum() > 0, name
            error = (teacher[name].float() + residual.float() - file[name]).abs()
            assert (error <= bf16_ulp(file[name]) * 2**-7).all(), name
    train_steps(loaded, torch.optim.SGD(loaded.get_optim_params(), lr=0.05), 1)  # and it trains on


def test_a_bfloat16_teacher_file_missing_a_residual_is_an_error(tmp_path):
    policy = make_policy(dtype="bfloat16")
    train_steps(policy, torch.optim.SGD(policy.get_optim_params(), lr=0.05), 1)
    policy.save_pretrained(tmp_path)
    saved = load_file(tmp_path / "teacher.safetensors")
    dropped = next(k for k in saved if k.startswith(EMA_RESIDUAL))
    save_file({k: v for k, v in saved.items() if k != dropped}, tmp_path / "teacher.safetensors")
    loaded = CRPolicy.from_pretrained(tmp_path)
    loaded.train()
    with pytest.raises(KeyError, match="without its EMA residual"):
        loaded(tiny_batch(loaded.config))


def per_tensor_update(ema, decay: float) -> None:
    """The update before it was fused (d0bb1de): a lerp per float32 tensor; per bfloat16 tensor
    and CHUNK, e = f32(w) + r, lerp to f32(theta), w = bf16(e), r = bf16(e - w)."""
    from lerobot_policy_cr import ema as module

    with torch.no_grad():
        for name, (target, source) in ema.pairs.items():
            if name not in ema.residuals:
                target.lerp_(source, 1.0 - decay)
                continue
            chunks = (t.view(-1).split(module.CHUNK) for t in (target, ema.residuals[name], source))
            for w, r, theta in zip(*chunks, strict=True):
                exact = w.float().add_(r).lerp_(theta.float(), 1.0 - decay)
                w.copy_(exact)
                r.copy_(exact.sub_(w))


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_the_fused_update_equals_the_per_tensor_update_to_the_bit(monkeypatch, dtype):
    """Groups of foreach ops (several small tensors per group, large ones split over groups)
    compute exactly what one tensor and one chunk at a time did, over three steps."""
    from lerobot_policy_cr import ema as module

    monkeypatch.setattr(module, "CHUNK", 1000)
    fused, reference = make_policy(dtype=dtype), make_policy(dtype=dtype)
    sizes = [sum(group[3]) for group in fused.teacher.ema._groups]
    if dtype == "bfloat16":
        assert max(len(group[0]) for group in fused.teacher.ema._groups) > 1 and max(sizes) <= 1000
        assert any(p.numel() > 1000 for p, _ in fused.teacher.ema.pairs.values())
    for step in range(3):
        for policy in (fused, reference):
            move_student(policy, 0.05, seed=step)
        fused.teacher.ema.update(fused.config.ema_decay)
        per_tensor_update(reference.teacher.ema, reference.config.ema_decay)
        for (name, (w, _)), (_, (w_ref, _)) in zip(
            fused.teacher.ema.pairs.items(), reference.teacher.ema.pairs.items(), strict=True
        ):
            assert torch.equal(w, w_ref), (step, name)
        for name, r in fused.teacher.ema.residuals.items():
            assert torch.equal(r, reference.teacher.ema.residuals[name]), (step, name)
    assert any(bool(r.any()) for r in fused.teacher.ema.residuals.values()) == (dtype == "bfloat16")
