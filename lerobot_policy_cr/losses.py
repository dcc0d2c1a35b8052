"""The four terms of the CR objective (paper, "Overall objective"):

    L = L_fm + lambda_rec ||tau - tau_hat^S||^2 + lambda_mmd MMD_IMQ(z, N(0, I)) + lambda_verify L_verify

Each per-sample function returns a (B,) tensor so that `forward(reduction="none")` can weight
samples; MMD is a batch-level discrepancy and returns a scalar.
"""

import torch
import torch.distributed as dist
from torch import Tensor


def flow_matching_target(actions: Tensor, noise: Tensor, time: Tensor) -> tuple[Tensor, Tensor]:
    """The noisy actions and target field of flow matching (paper, "Flow-matching action prediction"):

        x_t = (1 - t) a + t eps,    u_t = eps - a

    actions a, noise eps: (B, H, D); time t: (B,) in (0, 1]. Returns x_t, u_t, both (B, H, D).
    """
    t = time[:, None, None]
    return (1 - t) * actions + t * noise, noise - actions


def masked_velocity_loss(v: Tensor, u: Tensor, valid: Tensor) -> Tensor:
    """Flow-matching regression, used for both L_fm (student v_theta) and L_verify (teacher v_bar).

        L(b) = sum_{h, d} valid[b, h] (v[b, h, d] - u[b, h, d])^2 / (max(1, sum_h valid[b, h]) * D)

    v, u: (B, H, D) predicted and target field u_t = eps - a, over the dataset's D action dims;
    valid: (B, H) bool, False for padded steps (`action_is_pad`), which add nothing.
    Returns (B,).
    """
    squared = (v - u).pow(2).mean(dim=-1) * valid
    return squared.sum(dim=1) / valid.sum(dim=1).clamp(min=1)


def reconstruction_loss(tau: Tensor, tau_hat: Tensor) -> Tensor:
    """WAE reconstruction ||tau - tau_hat^S||^2 as a per-element mean.

    tau, tau_hat: (B, N, D) raw thoughts and their decoded interface p_psi(q_phi(tau)).
    Returns (B,).
    """
    return (tau - tau_hat).pow(2).mean(dim=(1, 2))


def imq_kernel(x: Tensor, y: Tensor, scales: tuple[float, ...]) -> Tensor:
    """k(x_i, y_j) = sum_s C_s / (C_s + ||x_i - y_j||^2), C_s = s * 2 * d_z (prior variance 1).

    x: (n, d_z), y: (m, d_z). Returns (n, m).
    """
    squared_distance = (x.pow(2).sum(-1)[:, None] + y.pow(2).sum(-1)[None, :] - 2.0 * x @ y.T).clamp(min=0)
    base = 2.0 * x.shape[-1]
    return sum(base * s / (base * s + squared_distance) for s in scales)


def imq_mmd(z: Tensor, prior: Tensor, scales: tuple[float, ...]) -> Tensor:
    """Unbiased MMD^2 between codes z and prior samples p with the IMQ kernel (WAE, Alg. 2):

        MMD = sum_{i != j} k(z_i, z_j) / (n (n - 1)) + sum_{i != j} k(p_i, p_j) / (n (n - 1))
              - 2 sum_{i, j} k(z_i, p_j) / n^2

    z, prior: (n, d_z) with n >= 2. Returns a scalar; its expectation is 0 iff z ~ N(0, I).
    """
    n = z.shape[0]
    if n < 2 or prior.shape[0] != n:
        raise ValueError(
            f"imq_mmd needs n >= 2 codes and as many prior samples, got {n} and {prior.shape[0]}"
        )

    def off_diagonal_mean(kernel: Tensor) -> Tensor:
        return (kernel.sum() - kernel.diagonal().sum()) / (n * (n - 1))

    k_zz = off_diagonal_mean(imq_kernel(z, z, scales))
    k_pp = off_diagonal_mean(imq_kernel(prior, prior, scales))
    k_zp = imq_kernel(z, prior, scales).sum() / (n * n)
    return k_zz + k_pp - 2.0 * k_zp


def gather_from_all_ranks(x: Tensor) -> tuple[Tensor, slice]:
    """Concatenate x (n_r, ...) of every rank along dim 0, without autograd; returns the
    concatenation (sum_r n_r, ...) and the rows of this rank in it.

    Ranks may hold different n_r (a short last batch): they are padded to the largest for the
    collective and trimmed after. Both collectives run in the forward pass: nothing is
    communicated in the backward, where DDP's gradient all-reduces run.
    """
    sizes = [torch.zeros((), dtype=torch.long, device=x.device) for _ in range(dist.get_world_size())]
    dist.all_gather(sizes, torch.tensor(x.shape[0], device=x.device))
    sizes = [int(n) for n in sizes]
    padded = torch.cat([x.detach(), x.new_zeros(max(sizes) - x.shape[0], *x.shape[1:])])
    parts = [torch.empty_like(padded) for _ in sizes]
    dist.all_gather(parts, padded)
    start = sum(sizes[: dist.get_rank()])
    return torch.cat([part[:n] for part, n in zip(parts, sizes, strict=True)]), slice(
        start, start + x.shape[0]
    )


def global_imq_mmd(z: Tensor, prior: Tensor, scales: tuple[float, ...]) -> Tensor:
    """IMQ-MMD of z (n, d_z) to N(0, I) on one global batch (paper, "Distributed WAE-MMD").

    Each rank brings its codes z and as many prior samples (n, d_z) ~ N(0, I); codes and
    samples of all ranks are gathered before the kernel sums, so the loss is that of the
    concatenated batch. Returns a scalar, the same on every rank (0 for a batch of 1 in one
    process; over ranks every rank brings a code, so the global batch has at least two).

    Gradient: the gathered copies carry no autograd, so on each rank only its own rows of the
    global batch do; d MMD / d z_i is still the global one (the other rows enter as constants).
    DDP averages parameter gradients over the W ranks, so the gradient is scaled by W,
    W * MMD - (W - 1) * sg(MMD) (value MMD, gradient W * dMMD), and the average is exactly the
    gradient of the global MMD.
    """
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return imq_mmd(z, prior, scales) if z.shape[0] >= 2 else z.sum() * 0.0
    both, mine = gather_from_all_ranks(torch.cat([z, prior], dim=-1))
    codes = torch.cat([both[: mine.start, : z.shape[1]], z, both[mine.stop :, : z.shape[1]]])
    mmd = imq_mmd(codes, both[:, z.shape[1] :], scales)
    world = dist.get_world_size()
    return world * mmd - (world - 1) * mmd.detach()
