"""Displacement metrics over padded batches. Errors are in meters on absolute positions.

Shapes: predictions (B, T, N, 2) or samples (K, B, T, N, 2); truth (B, T, N, 2); mask (B, N).
Sums are returned so that results over many batches average per pedestrian.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch


def step_errors(predicted: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """Euclidean error per step: (..., T, N, 2) → (..., T, N)."""
    return (predicted - truth).norm(dim=-1)


def ade_fde(predicted: torch.Tensor, truth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pedestrian ADE and FDE: (..., T, N, 2) → two (..., N)."""
    errors = step_errors(predicted, truth)
    return errors.mean(dim=-2), errors[..., -1, :]


def best_of_n_per_pedestrian(samples: torch.Tensor, truth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Social-STGCNN protocol: for each pedestrian the smallest ADE and, separately, FDE over the K samples → (B, N)."""
    ade, fde = ade_fde(samples, truth)
    return ade.min(dim=0).values, fde.min(dim=0).values


def best_of_n_per_scene(
    samples: torch.Tensor, truth: torch.Tensor, mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Social-GAN protocol: per scene the sample with the smallest *summed* ADE (and, separately, FDE).

    Returns the scene sums (B,) of that sample's per-pedestrian ADE and FDE.
    """
    ade, fde = ade_fde(samples, truth)  # (K, B, N)
    weights = mask.to(ade.dtype)
    return (ade * weights).sum(-1).min(dim=0).values, (fde * weights).sum(-1).min(dim=0).values


@dataclass
class MetricSums:
    """Running sums over pedestrians; ``summary()`` turns them into means."""

    sums: dict[str, float] = field(default_factory=dict)
    pedestrians: int = 0
    steps: int = 0

    def add_per_pedestrian(self, name: str, values: torch.Tensor, mask: torch.Tensor) -> None:
        self.sums[name] = self.sums.get(name, 0.0) + float(values[mask].sum())

    def add_total(self, name: str, total: torch.Tensor | float) -> None:
        self.sums[name] = self.sums.get(name, 0.0) + float(total)

    def summary(self) -> dict[str, float]:
        out = {}
        for name, total in self.sums.items():
            denominator = self.steps if name.endswith("nll") else self.pedestrians  # NLLs are per step
            out[name] = total / max(denominator, 1)
        return out
