"""Training losses. Both average per scene first, then over the scenes of a batch,
as the reference trains one scene at a time and averages over 128 of them."""

from __future__ import annotations

import torch

from .forecast import position_gaussians
from .gaussian import StepGaussians, position_nll


class NonFiniteLossError(ValueError):
    """A training loss that is inf or NaN (the message names the epoch and batch)."""


def _scene_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """values (B, T, N), mask (B, N) → mean over scenes of each scene's mean over its real entries; padded
    entries are selected away (``where``), so an inf or NaN there changes nothing."""
    real = mask[:, None, :].expand_as(values)
    per_scene = torch.where(real, values, 0.0).sum(dim=(1, 2)) / real.sum(dim=(1, 2))
    return per_scene.mean()


def _real(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B, T, N, C) values with the padded slots of mask (B, N) set to 0: no inf or NaN reaches their gradients."""
    return torch.where(mask[:, None, :, None], values, 0.0)


def gaussian_nll_loss(raw: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """L_lh: NLL of the true displacements (B, T, N, 2) under the head's Gaussians (B, T, N, 5)."""
    return _scene_mean(StepGaussians.from_raw(_real(raw, mask)).nll(_real(target, mask)), mask)


def gaussian_position_nll_loss(raw: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """NLL of the true positions, as (B, T, N, 2) offsets from the last observation, under the running
    sums of the step Gaussians: fits the position uncertainty a planner uses (not in the paper)."""
    return _scene_mean(position_nll(StepGaussians.from_raw(_real(raw, mask)), _real(target, mask)), mask)


def position_gaussian_nll_loss(raw: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """NLL of the true positions, as (B, T, N, 2) offsets from the last observation, for a head whose
    Gaussians are of the positions themselves (``ModelConfig.uncertainty="positions"``)."""
    return _scene_mean(position_gaussians(_real(raw, mask)).nll(_real(target, mask)), mask)


def cde_loss(
    predicted: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, alpha: float
) -> torch.Tensor:
    """L_cde = α · mean step error + (1 - α) · final step error, on absolute positions (B, T, N, 2)."""
    error = (_real(predicted, mask) - _real(target, mask)).norm(dim=-1)  # (B, T, N)
    ade = _scene_mean(error, mask)
    fde = _scene_mean(error[:, -1:], mask)
    return alpha * ade + (1.0 - alpha) * fde
