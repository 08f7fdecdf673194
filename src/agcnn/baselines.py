"""Physics baselines on observed positions (B, N, T_obs, 2) → future positions (B, T_pred, N, 2)."""

from __future__ import annotations

import torch


def linear(obs: torch.Tensor, pred_len: int) -> torch.Tensor:
    """Least-squares straight line x(t), y(t) through the observed steps, extrapolated."""
    obs_len = obs.shape[2]
    t = torch.arange(obs_len, dtype=obs.dtype)
    t_mean = t.mean()
    centred = t - t_mean
    pos_mean = obs.mean(dim=2, keepdim=True)
    slope = ((obs - pos_mean) * centred[None, None, :, None]).sum(dim=2, keepdim=True) / (centred**2).sum()
    future_t = torch.arange(obs_len, obs_len + pred_len, dtype=obs.dtype) - t_mean
    future = pos_mean + slope * future_t[None, None, :, None]
    return future.transpose(1, 2)


def constant_velocity(obs: torch.Tensor, pred_len: int, window: int = 1) -> torch.Tensor:
    """Repeat the mean of the last ``window`` observed displacements (1: the last one)."""
    if not 1 <= window < obs.shape[2]:
        raise ValueError(f"window must be 1..{obs.shape[2] - 1} displacements of the {obs.shape[2]} observed steps, "
                         f"got {window}")
    velocity = (obs[:, :, -1:] - obs[:, :, -1 - window : -window]) / window
    steps = torch.arange(1, pred_len + 1, dtype=obs.dtype)
    return (obs[:, :, -1:] + velocity * steps[None, None, :, None]).transpose(1, 2)


def sampled_constant_velocity(
    obs: torch.Tensor,
    pred_len: int,
    num_samples: int,
    scale: float = 0.3,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """K constant-velocity futures, each velocity axis scaled by an independent factor 1 + scale·ε, ε ~ N(0, 1).

    Returns (K, B, T_pred, N, 2). A deliberately naive sampler: it shows how much
    per-pedestrian best-of-N rewards spread alone.
    """
    velocity = obs[:, :, -1:] - obs[:, :, -2:-1]  # (B, N, 1, 2)
    factors = 1.0 + scale * torch.randn((num_samples, *velocity.shape), generator=generator)
    return _extrapolate(obs, factors * velocity[None], pred_len)


def speed_spread_constant_velocity(
    obs: torch.Tensor,
    pred_len: int,
    num_samples: int,
    scale: float = 1.0,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """K constant-velocity futures whose velocity is the last displacement plus ``scale`` · s ⊙ ε, ε ~ N(0, I),
    s the per-axis standard deviation of the pedestrian's own observed displacements.

    Returns (K, B, T_pred, N, 2). No learning: a walker whose pace or heading varied while observed gets a
    wider fan of futures, a steady one a narrow fan.
    """
    steps_observed = obs.diff(dim=2)  # (B, N, T_obs - 1, 2)
    spread = steps_observed.std(dim=2, keepdim=True)  # (B, N, 1, 2)
    velocity = steps_observed[:, :, -1:]
    noise = torch.randn((num_samples, *velocity.shape), generator=generator)
    return _extrapolate(obs, velocity + scale * spread * noise, pred_len)


def _extrapolate(obs: torch.Tensor, velocities: torch.Tensor, pred_len: int) -> torch.Tensor:
    """K straight futures (K, B, T_pred, N, 2) from the last observed positions at velocities (K, B, N, 1, 2)."""
    steps = torch.arange(1, pred_len + 1, dtype=obs.dtype)
    return (obs[None, :, :, -1:] + velocities * steps[None, None, None, :, None]).transpose(2, 3)
