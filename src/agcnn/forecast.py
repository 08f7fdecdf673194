"""Observed positions → graph → network → future positions (deterministic, most-likely, or samples)."""

from __future__ import annotations

import warnings
from typing import NamedTuple

import torch

from .gaussian import StepGaussians, correlate_steps, position_covariance, standard_normal
from .graph import SparseAdjacency, build_graph, build_sparse_graph, displacements, graph_neighbours
from .model import AttentionalGCNN, ModelConfig, covariance_to_raw, gaussian_to_world, heading, observed_velocity, rotate


def scene_graph(model: AttentionalGCNN, obs: torch.Tensor, mask: torch.Tensor | None
                ) -> tuple[torch.Tensor, torch.Tensor | SparseAdjacency]:
    """Nodes and adjacency of observed positions (B, N, T_obs, 2) for ``model``: the dense graph, or for large
    crowds the sparse k-nearest one (``graph_neighbours``)."""
    config = model.config
    neighbours = graph_neighbours(obs.shape[1], config.graph_kernel)
    if neighbours is not None:
        return build_sparse_graph(obs, mask, neighbours, config.graph_kernel, config.normalisation)
    return build_graph(obs, mask, config.graph_kernel, config.normalisation)


def run_network(model: AttentionalGCNN, obs: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Raw head output (B, T_pred, N, 5) for observed positions (B, N, T_obs, 2); ``mask`` None: no padding."""
    return model(*scene_graph(model, obs, mask), mask)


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


def effective_sampler(config: ModelConfig, num_samples: int, sampler: str | None = None) -> str:
    """The sampler that draws ``num_samples``: ``sampler``, or the model's own (``config.sampler``). A model's
    fitted design has a fixed number of points: for another count its own sampler becomes the quantized design
    (with a warning); asking for ``"design"`` explicitly then, or of a model without one, is an error."""
    chosen = sampler or config.sampler
    if chosen != "design":
        return chosen
    fitted = config.sample_design
    if fitted is not None and len(fitted) == num_samples:
        return chosen
    if sampler == "design" or fitted is None:
        raise ValueError(f"sampler 'design' needs the model's fitted design of {num_samples} points; it has "
                         f"{'none' if fitted is None else len(fitted)}")
    warnings.warn(f"the model's fitted design has {len(fitted)} points: drawing {num_samples} samples from the "
                  "quantized design instead", stacklevel=2)
    return "quantized"


def heading_of(obs: torch.Tensor, config: ModelConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Cosine and sine (B, N) of each pedestrian's heading frame, as the model computes it from its
    observed positions (B, N, T_obs, 2)."""
    nodes = displacements(obs).permute(0, 3, 2, 1)  # (B, 2, T_obs, N)
    return heading(observed_velocity(nodes, config.velocity_estimate))


def _heading_frame_terms(raw: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor
                         ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
    """World mean offsets (..., T, N, 2) and the columns (..., T, N, 2) of F = R Lₕ for position Gaussians given in each
    pedestrian's heading frame (Lₕ = [[σx, 0], [σy ρ, σy √(1 − ρ²)]] their Cholesky factor there, R the rotation to
    the world): R (σx, σy ρ) and R (0, σy √(1 − ρ²))."""
    gaussians = position_gaussians(raw)
    sy = gaussians.sigma[..., 1:]
    first = torch.cat([gaussians.sigma[..., :1], sy * gaussians.rho[..., None]], dim=-1)
    diagonal = sy * torch.exp(0.5 * gaussians.log_one_minus_rho2())[..., None]
    second = diagonal * torch.stack([-sin, cos], dim=-1)  # R (0, d) = d (−sin, cos)
    return rotate(gaussians.mean, cos, sin), (rotate(first, cos, sin), second)


def heading_frame_factor(raw: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """World mean offsets μ (..., T, N, 2) and factors F = R Lₕ (..., T, N, 2, 2) of a head's position Gaussians given
    in each pedestrian's heading frame (``AttentionalGCNN.forward_in_frame``): a draw z reads as μ + F z."""
    mean, columns = _heading_frame_terms(raw, cos, sin)
    return mean, torch.stack(columns, dim=-1)


class HeadingFrameForecast(NamedTuple):
    """What a head of position Gaussians given in each pedestrian's heading frame forecasts, in the world frame:
    ``raw`` (..., T, N, 5) (as ``AttentionalGCNN.to_world`` gives it), the position offsets ``mean`` (..., T, N, 2)
    from the last observation, and the two columns (..., T, N, 2) of F = R Lₕ."""

    raw: torch.Tensor
    mean: torch.Tensor
    factor: tuple[torch.Tensor, torch.Tensor]

    def design_samples(self, design: torch.Tensor, path: torch.Tensor, spread: torch.Tensor | None = None
                       ) -> tuple[torch.Tensor, torch.Tensor]:
        """Samples path + F z_k (K, N, T, 2) of one scene's (T, N) forecast for K design points ``design`` (K, 2) shared
        by its pedestrians, around ``path`` (N, T, 2), in its dtype (float64 world coordinates); ``spread`` (T, 1)
        scales F per step (a recalibrated model). One matrix product, written in the output's layout; also returns the
        (2, N·T·2) matrix of F's columns it multiplied, whose numbers decide whether the samples are finite."""
        columns = torch.stack(self.factor)  # (2, T, N, 2)
        if not torch.onnx.is_in_onnx_export():  # an export traces N: comparing it would warn, and decides nothing
            if columns.dim() != 4 or tuple(path.shape) != (columns.shape[2], columns.shape[1], 2):
                raise ValueError(f"design_samples takes one scene: factors (T, N, 2) and a path (N, T, 2), got "
                                 f"{tuple(columns.shape[1:])} and {tuple(path.shape)}")
            if spread is not None and tuple(spread.shape) != (columns.shape[1], 1):
                raise ValueError(f"the spread must be (T, 1) = ({columns.shape[1]}, 1), got {tuple(spread.shape)}")
        if spread is not None:
            columns = columns * spread[..., None]
        matrix = columns.transpose(1, 2).reshape(2, -1).to(path.dtype)
        samples = torch.addmm(path.reshape(1, -1), design.to(path.dtype), matrix)
        return samples.view(-1, *path.shape), matrix


def _factor_samples(mean: torch.Tensor, factor: tuple[torch.Tensor, torch.Tensor], normal: torch.Tensor) -> torch.Tensor:
    first, second = factor
    return mean + (first * normal[..., :1] + second * normal[..., 1:])


def heading_frame_forecast(raw: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> HeadingFrameForecast:
    """World outputs, position means and factors of a head's outputs given in each pedestrian's heading frame, from one
    set of factor entries: the world covariance of each position is F Fᵀ = R Σₕ Rᵀ, so the world ``raw`` needs no
    rotation of its own (the deployment graph computes the three together). ``raw`` describes the Gaussians that
    ``to_world`` gives, within float32 rounding of their parameters (nearer float64's for nearly degenerate ones),
    except that its correlations are clamped to ±(1 − 1e-6), where ``to_world`` reads them from the determinant: a
    Gaussian whose axes are beyond about 1000 : 1 comes out wider here than its samples (the exact form would cost
    the deployment graph 22 nodes a call)."""
    mean, (first, second) = _heading_frame_terms(raw, cos, sin)
    variances = first * first + second * second  # the diagonal of F Fᵀ, (..., 2)
    covariance = (first[..., 0] * first[..., 1] + second[..., 0] * second[..., 1])
    world = covariance_to_raw(rotate(raw[..., :2], cos, sin), variances, covariance)
    return HeadingFrameForecast(world, mean, (first, second))


def heading_frame_samples(raw: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor,
                          normal: torch.Tensor) -> torch.Tensor:
    """Position offsets μ + R Lₕ z (K, ..., T, N, 2) from a head's outputs given in each pedestrian's heading frame
    (``AttentionalGCNN.forward_in_frame``: (..., T, N, 5), uncertainty "positions"): the draws ``normal``
    (K, ..., T, N, 2) read in that frame (Lₕ the Cholesky factor of its Gaussian there) and rotated to the world
    (R; ``cos``/``sin`` broadcast against (..., T, N)). For isotropic draws this is the same Gaussian as the world
    frame's; for a fixed design, z = (1, 0) is a move along the heading. F = R Lₕ is formed once per pedestrian and
    step, so each of the K draws costs one 2 × 2 product."""
    return _factor_samples(*_heading_frame_terms(raw, cos, sin), normal)


def heading_frame_offsets(raw: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor,
                          normal: torch.Tensor) -> torch.Tensor:
    """``heading_frame_samples`` from world-frame outputs (B, T, N, 5) and each pedestrian's heading (B, N):
    they are rotated into the heading frames first (what ``AttentionalGCNN.to_world`` undid)."""
    if raw.dim() != 4 or tuple(cos.shape) != (raw.shape[0], raw.shape[2]):
        raise ValueError(f"heading_frame_offsets takes outputs (B, T, N, 5) and headings (B, N), got {tuple(raw.shape)} "
                         f"and {tuple(cos.shape)}")
    return heading_frame_samples(gaussian_to_world(raw, cos, -sin), cos[:, None], sin[:, None], normal)


def sample_offsets(raw: torch.Tensor, config: ModelConfig, normal: torch.Tensor,
                   obs: torch.Tensor | None = None, heading_frame: bool = False) -> torch.Tensor:
    """Sampled position offsets (K, ..., T, N, 2) from the last observation, from standard normals (K, ..., T, N, 2):
    each step's own draw for ``uncertainty="steps"`` (AR(1)-mixed over steps by ``step_correlation``, see
    ``gaussian.correlate_steps``), the first step's draw for all steps for ``"positions"`` (read in each
    pedestrian's heading frame, from ``obs`` (B, N, T_obs, 2), with ``heading_frame``: the fitted design's
    coupling); a recalibrated model's samples spread √``position_scale`` around the mean path, as its
    covariances are scaled."""
    if config.uncertainty == "positions":
        gaussians, first = position_gaussians(raw), normal[..., :1, :, :].expand_as(normal)
        mean = gaussians.mean
        if heading_frame:
            if obs is None:
                raise ValueError("a model with a fitted design reads its draws in the heading frame: pass obs")
            cos, sin = heading_of(obs, config)
            offsets = heading_frame_offsets(raw, cos, sin, first)
        else:
            offsets = gaussians.transform(first)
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
    design = torch.tensor(config.sample_design) if sampler == "design" and config.sample_design else None
    normal = standard_normal(num_samples, tuple(raw.shape[:-1]) + (2,), sampler, generator, design)
    return obs[:, :, -1][:, None] + sample_offsets(raw, config, normal, obs, heading_frame=sampler == "design")
