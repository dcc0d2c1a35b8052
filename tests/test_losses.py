import pytest
import torch

from lerobot_policy_cr.losses import (
    global_imq_mmd,
    imq_kernel,
    imq_mmd,
    masked_velocity_loss,
    reconstruction_loss,
)


def test_masked_velocity_loss_hand_value_and_padding():
    v = torch.zeros(2, 3, 2)
    u = torch.tensor([[[1.0, 1.0], [2.0, 0.0], [9.0, 9.0]], [[0.0, 2.0], [0.0, 0.0], [0.0, 0.0]]])
    valid = torch.tensor([[True, True, False], [True, False, False]])
    # sample 0: ((1 + 1) / 2 + (4 + 0) / 2) / 2 = 1.5; sample 1: ((0 + 4) / 2) / 1 = 2
    assert torch.allclose(masked_velocity_loss(v, u, valid), torch.tensor([1.5, 2.0]))
    u_changed = u.clone()
    u_changed[0, 2] = -100.0  # a padded step adds nothing
    assert torch.equal(masked_velocity_loss(v, u, valid), masked_velocity_loss(v, u_changed, valid))


def test_reconstruction_loss_is_per_element_mean():
    tau = torch.zeros(2, 2, 3)
    tau_hat = torch.ones(2, 2, 3) * torch.tensor([1.0, 2.0])[:, None, None]
    assert torch.allclose(reconstruction_loss(tau, tau_hat), torch.tensor([1.0, 4.0]))


def test_imq_mmd_hand_computed_value():
    # d_z = 1, one scale: C = 2, k(a, b) = 2 / (2 + (a - b)^2)
    z, prior = torch.tensor([[0.0], [1.0]]), torch.tensor([[0.0], [2.0]])
    assert torch.allclose(imq_kernel(z, prior, (1.0,)), torch.tensor([[1.0, 1 / 3], [2 / 3, 2 / 3]]))
    # k_zz = 2 * (2/3) / 2, k_pp = 2 * (1/3) / 2, k_zp = (1 + 1/3 + 2/3 + 2/3) / 4
    expected = 2 / 3 + 1 / 3 - 2 * (8 / 3) / 4
    assert imq_mmd(z, prior, (1.0,)).item() == pytest.approx(expected, abs=1e-6)


def test_imq_mmd_near_zero_for_the_prior_and_large_for_shifted_codes():
    scales = (0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0)
    torch.manual_seed(0)
    matched = imq_mmd(torch.randn(400, 8), torch.randn(400, 8), scales).abs().item()
    shifted = imq_mmd(torch.randn(400, 8) + 1.0, torch.randn(400, 8), scales).item()
    collapsed = imq_mmd(0.1 * torch.randn(400, 8), torch.randn(400, 8), scales).item()
    assert matched < 0.02
    assert shifted > 20 * matched and shifted > 0.2
    assert collapsed > 1.0


def test_reconstruction_loss_hand_value_with_nonzero_thoughts():
    """Both tau and tau_hat non-zero: ||tau - tau_hat||^2 differs from ||tau + tau_hat||^2."""
    tau = torch.tensor([[[1.0, 2.0], [3.0, -1.0]]])
    tau_hat = torch.tensor([[[0.5, 2.0], [1.0, 1.0]]])
    # squared errors 0.25, 0, 4, 4: mean 8.25 / 4
    assert reconstruction_loss(tau, tau_hat).item() == pytest.approx(8.25 / 4)


def test_the_global_mmd_in_one_process_is_the_batch_mmd_and_zero_for_one_code():
    """Without a process group: the MMD of the batch from two codes on, and 0 (with a zero
    gradient) for a batch of one, which has no pair to compare."""
    scales = (0.1, 1.0, 10.0)
    generator = torch.Generator().manual_seed(0)
    z, prior = torch.randn(2, 3, generator=generator), torch.randn(2, 3, generator=generator)
    assert torch.equal(global_imq_mmd(z, prior, scales), imq_mmd(z, prior, scales))
    assert float(imq_mmd(z, prior, scales)) != 0.0
    one = torch.randn(1, 3, generator=generator).requires_grad_(True)
    loss = global_imq_mmd(one, prior[:1], scales)
    loss.backward()
    assert float(loss) == 0.0 and torch.equal(one.grad, torch.zeros_like(one))


def test_imq_kernel_scale_grows_with_the_latent_dimension():
    """C_s = s * 2 * d_z: at d_z = 2, x = (0, 0), y = (1, 1) (squared distance 2) and s = 1,
    k = 4 / (4 + 2)."""
    x, y = torch.zeros(1, 2), torch.ones(1, 2)
    assert torch.allclose(imq_kernel(x, y, (1.0,)), torch.tensor([[4.0 / 6.0]]))
    assert torch.allclose(imq_kernel(x, y, (0.5, 2.0)), torch.tensor([[2.0 / 4.0 + 8.0 / 10.0]]))


@pytest.mark.parametrize(("codes", "samples"), [(1, 1), (3, 2), (2, 3)])
def test_imq_mmd_refuses_fewer_than_two_codes_or_unequal_counts(codes, samples):
    with pytest.raises(ValueError, match=f"got {codes} and {samples}"):
        imq_mmd(torch.zeros(codes, 4), torch.zeros(samples, 4), (1.0,))
