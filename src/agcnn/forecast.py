"""Observed positions → graph → network → future positions (deterministic, most-likely, or samples)."""

from __future__ import annotations

import torch

from .gaussian import StepGaussians, correlate_steps, position_covariance, standard_normal
from .graph import build_graph, build_sparse_graph, graph_neighbours
from .model import AttentionalGCNN, ModelConfig


def run_network(model: AttentionalGCNN, obs: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Raw head output (B, T_pred, N, 5) for observed positions (B, N, T_obs, 2); ``mask`` None: no padding."""
    config = model.config
    neighbours = graph_neighbours(obs.shape[1], config.graph_kernel)  # large crowds: the sparse k-nearest graph
    if neighbours is not None:
        return model(*build_sparse_graph(obs, mask, neighbours, config.graph_kernel, config.normalisation), mask)
    nodes, adjacency = build_graph(obs, mask, config.graph_kernel, config.normalisation)
    return model(nodes, adjacency, mask)


def to_positions(displacements: torch.Tensor, last_obs: torch.Tensor) -> torch.Tensor:
    """Cumulative sum of (..., T, N, 2) displacements from the last observed positions (B, N, 2)."""
    return last_obs[:, None] + displacements.cumsum(dim=-3)


def point_forecast(raw: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
    """Deterministic output, or the most-likely (μ) path of the probabilistic head: (B, T_pred, N, 2)."""
    return to_positions(raw[..., :2], obs[:, :, -1])


def position_gaussians(raw: torch.Tensor) -> StepGaussians:
    """Gaussians of the predicted positions, as offsets from the last observation, for a head with
    ``uncertainty="positions"``: means accumulated from the step means, spreads as the head gives them."""
    gaussians = StepGaussians.from_raw(raw)
    return StepGaussians(gaussians.mean.cumsum(dim=-3), gaussians.log_sigma, gaussians.rho_raw)


def position_moments(raw: torch.Tensor, config: ModelConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean offsets from the last observation (..., T, N, 2) and covariances (..., T, N, 2, 2) of the predicted
    positions, for either ``uncertainty`` of the head, recalibrated by the model's ``position_scale``."""
    if config.uncertainty == "positions":
        gaussians = position_gaussians(raw)
        mean, cov = gaussians.mean, gaussians.covariance()
    else:
        gaussians = StepGaussians.from_raw(raw)
        mean, cov = gaussians.mean.cumsum(dim=-3), position_covariance(gaussians, config.step_correlation)
    if config.position_scale is not None:
        cov = cov * torch.tensor(config.position_scale, dtype=cov.dtype)[:, None, None, None]
    return mean, cov


def sample_offsets(raw: torch.Tensor, config: ModelConfig, normal: torch.Tensor) -> torch.Tensor:
    """Sampled position offsets (K, ..., T, N, 2) from the last observation, from standard normals (K, ..., T, N, 2):
    each step's own draw for ``uncertainty="steps"`` (AR(1)-mixed over steps by ``step_correlation``, see
    ``gaussian.correlate_steps``), the first step's draw for all steps for ``"positions"``; a recalibrated
    model's samples spread √``position_scale`` around the mean path, as its covariances are scaled."""
    if config.uncertainty == "positions":
        gaussians = position_gaussians(raw)
        mean, offsets = gaussians.mean, gaussians.transform(normal[..., :1, :, :].expand_as(normal))
    else:
        gaussians = StepGaussians.from_raw(raw)
        mean = gaussians.mean.cumsum(dim=-3)
        offsets = gaussians.transform(correlate_steps(normal, config.step_correlation)).cumsum(dim=-3)
    if config.position_scale is not None:
        spread = torch.tensor(config.position_scale, dtype=offsets.dtype).sqrt()[:, None, None]
        offsets = mean + spread * (offsets - mean)
    return offsets


def sample_forecast(raw: torch.Tensor, obs: torch.Tensor, num_samples: int, config: ModelConfig,
                    sampler: str = "mc", generator: torch.Generator | None = None) -> torch.Tensor:
    """K sampled futures (K, B, T_pred, N, 2) of the probabilistic head ``raw`` (B, T_pred, N, 5)."""
    normal = standard_normal(num_samples, tuple(raw.shape[:-1]) + (2,), sampler, generator)
    return obs[:, :, -1][:, None] + sample_offsets(raw, config, normal)
