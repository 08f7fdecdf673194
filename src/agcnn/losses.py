"""Training losses. Both average per scene first, then over the scenes of a batch,
as the reference trains one scene at a time and averages over 128 of them."""

from __future__ import annotations

import torch

from .gaussian import StepGaussians, position_nll


def _scene_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """values (B, T, N), mask (B, N) → mean over scenes of each scene's mean over its real entries."""
    weights = mask[:, None, :].to(values.dtype).expand_as(values)
    per_scene = (values * weights).sum(dim=(1, 2)) / weights.sum(dim=(1, 2))
    return per_scene.mean()


def gaussian_nll_loss(raw: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """L_lh: NLL of the true displacements (B, T, N, 2) under the head's Gaussians (B, T, N, 5)."""
    return _scene_mean(StepGaussians.from_raw(raw).nll(target), mask)


def gaussian_position_nll_loss(raw: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """NLL of the true positions, as (B, T, N, 2) offsets from the last observation, under the running
    sums of the step Gaussians: fits the position uncertainty a planner uses (not in the paper)."""
    return _scene_mean(position_nll(StepGaussians.from_raw(raw), target), mask)


def cde_loss(
    predicted: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, alpha: float
) -> torch.Tensor:
    """L_cde = α · mean step error + (1 - α) · final step error, on absolute positions (B, T, N, 2)."""
    error = (predicted - target).norm(dim=-1)  # (B, T, N)
    ade = _scene_mean(error, mask)
    fde = _scene_mean(error[:, -1:], mask)
    return alpha * ade + (1.0 - alpha) * fde
