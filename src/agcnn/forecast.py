"""Observed positions → graph → network → future positions (deterministic, most-likely, or samples)."""

from __future__ import annotations

import torch

from .gaussian import StepGaussians, sample_displacements
from .graph import build_graph
from .model import AttentionalGCNN


def run_network(model: AttentionalGCNN, obs: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Raw head output (B, T_pred, N, 5) for observed positions (B, N, T_obs, 2); ``mask`` None: no padding."""
    config = model.config
    nodes, adjacency = build_graph(obs, mask, config.graph_kernel, config.normalisation)
    return model(nodes, adjacency, mask)


def to_positions(displacements: torch.Tensor, last_obs: torch.Tensor) -> torch.Tensor:
    """Cumulative sum of (..., T, N, 2) displacements from the last observed positions (B, N, 2)."""
    return last_obs[:, None] + displacements.cumsum(dim=-3)


def point_forecast(raw: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
    """Deterministic output, or the most-likely (μ) path of the probabilistic head: (B, T_pred, N, 2)."""
    return to_positions(raw[..., :2], obs[:, :, -1])


def sample_forecast(
    raw: torch.Tensor,
    obs: torch.Tensor,
    num_samples: int,
    sampler: str = "mc",
    generator: torch.Generator | None = None,
    correlation: float = 0.0,
) -> torch.Tensor:
    """K sampled futures (K, B, T_pred, N, 2) from the probabilistic head (steps AR(1)-correlated by ``correlation``)."""
    gaussians = StepGaussians.from_raw(raw)
    displacements = sample_displacements(gaussians, num_samples, sampler, generator, correlation)
    return to_positions(displacements, obs[:, :, -1])
