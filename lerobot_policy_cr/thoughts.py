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

    def __init__(self, num_slots: int, width: int, latent_dim: int, gaussian_latent: bool):
        super().__init__()
        # Unit-RMS queries, on the scale of Gemma's sqrt(D)-scaled token embeddings.
        self.slot_queries = nn.Parameter(torch.randn(num_slots, width))
        self.encoder = self.decoder = None
        if gaussian_latent:
            self.encoder = nn.Sequential(nn.Linear(width, width), nn.GELU(), nn.Linear(width, latent_dim))
            self.decoder = nn.Sequential(nn.Linear(latent_dim, width), nn.GELU(), nn.Linear(width, width))

    def encode(self, tau: Tensor) -> Tensor:
        """tau (..., D) -> shared code z (..., d_z), or tau itself without the Gaussian latent."""
        return tau if self.encoder is None else self.encoder(tau)

    def decode(self, code: Tensor) -> Tensor:
        """code (..., d_z) -> interface tau_hat (..., D), or the code itself without the Gaussian latent."""
        return code if self.decoder is None else self.decoder(code)
