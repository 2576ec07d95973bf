"""Training losses beyond the paper's reconstruction and regression terms."""

from __future__ import annotations

import torch
from torch import nn


def node_contrastive(
    latent_a: torch.Tensor, latent_b: torch.Tensor, nodes: torch.Tensor, temperature: float
) -> torch.Tensor:
    """Supervised InfoNCE between two views of a batch (the paper's future work for the other lane).

    ``latent_a[i]`` and ``latent_b[i]`` are two augmented views of frames of node ``nodes[i]``;
    every ``latent_b[j]`` of the same node is a positive for ``latent_a[i]``, the rest negatives.
    Cosine similarity, so the term shapes directions and leaves the latent's scale to the
    reconstruction. Returns the mean over the batch of ``-log`` the softmax mass on the positives.
    """
    if latent_a.shape != latent_b.shape or latent_a.shape[0] != nodes.shape[0]:
        raise ValueError(f"views {tuple(latent_a.shape)} / {tuple(latent_b.shape)} and nodes {tuple(nodes.shape)}")
    if temperature <= 0:
        raise ValueError(f"temperature must be positive, got {temperature}")
    a = nn.functional.normalize(latent_a, dim=1)
    b = nn.functional.normalize(latent_b, dim=1)
    log_p = torch.log_softmax(a @ b.T / temperature, dim=1)
    positive = (nodes[:, None] == nodes[None, :]).to(log_p.dtype)
    return -(torch.logsumexp(log_p.masked_fill(positive == 0, float("-inf")), dim=1)).mean()
