"""The reasoning interface: N_tau learned slot queries and the WAE that codes each thought.

Paper, "Shareable latent geometry": z = q_phi(tau), tau_hat^S = p_psi(z). The teacher owns
its own copy of this module, so `decode` with its EMA weights is p_psi_bar(z).
"""

import torch
from torch import Tensor, nn


class ThoughtInterface(nn.Module):
    """Slot queries (N_tau, D), encoder q_phi: R^D -> R^{d_z} and decoder p_psi: R^{d_z} -> R^D.

    Without the Gaussian latent (`use_gaussian_latent=false`) there is no encoder or decoder:
    the shared code is the raw thought itself and decoding is the identity.
    """

    def __init__(
        self, num_slots: int, width: int, latent_dim: int, gaussian_latent: bool, near_identity: bool
    ):
        super().__init__()
        # Unit-RMS queries, on the scale of Gemma's sqrt(D)-scaled token embeddings.
        self.slot_queries = nn.Parameter(torch.randn(num_slots, width))
        self.encoder = self.decoder = None
        if gaussian_latent:
            self.encoder = nn.Sequential(nn.Linear(width, width), nn.GELU(), nn.Linear(width, latent_dim))
            self.decoder = nn.Sequential(nn.Linear(latent_dim, width), nn.GELU(), nn.Linear(width, width))
            if near_identity:
                self.start_near_identity()

    def start_near_identity(self, margin: float = 4.0) -> None:
        """Initialise p_psi(q_phi(tau)) ~ P^T P tau, P (d_z, D) semi-orthogonal (`wae_near_identity_init`).

        Each MLP Linear(W1, b1) -> GELU -> Linear(W2, b2) gets b1 = m, b2 = -W2 m, so that
        GELU(x + m) ~ x + m for x >> -m makes it ~ W2 W1 x: the encoder W1 = I, W2 = P, the decoder
        W1 = P^T, W2 = I, hence q_phi(tau) ~ P tau and p_psi(z) ~ P^T z. With d_z >= D (the tiny
        size) P^T P = I and the interface starts as the identity; with d_z < D (pi0.5: 128 < 2048)
        it starts keeping tau's component in a random d_z-dim subspace. Why, with the measurement:
        `CRConfig.wae_near_identity_init`.
        """
        with torch.no_grad():
            width, latent = self.encoder[0].in_features, self.encoder[2].out_features
            projection = nn.init.orthogonal_(torch.empty(latent, width))  # orthonormal rows or columns
            shift = torch.full((width,), margin)
            layers = {  # (the layer before the GELU, the layer after it): weights
                (self.encoder[0], self.encoder[2]): (torch.eye(width), projection),
                (self.decoder[0], self.decoder[2]): (projection.T, torch.eye(width)),
            }
            for (first, last), (first_weight, last_weight) in layers.items():
                first.weight.copy_(first_weight)
                first.bias.copy_(shift)
                last.weight.copy_(last_weight)
                last.bias.copy_(-last_weight @ shift)

    def encode(self, tau: Tensor) -> Tensor:
        """tau (..., D) -> shared code z (..., d_z), or tau itself without the Gaussian latent."""
        return tau if self.encoder is None else self.encoder(tau)

    def decode(self, code: Tensor) -> Tensor:
        """code (..., d_z) -> interface tau_hat (..., D), or the code itself without the Gaussian latent."""
        return code if self.decoder is None else self.decoder(code)
