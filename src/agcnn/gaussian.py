"""Bivariate Gaussians per prediction step: parameters, log-density and sampling.

The probabilistic head emits, per pedestrian and step, a Gaussian over the
*displacement* of that step: (μx, μy, log σx, log σy, r) with ρ = tanh(r).
Positions are the running sum of displacements from the last observed position.
Samples draw each step from its Gaussian; the standard normals behind them are
independent over steps or AR(1)-correlated (``correlate_steps``), which leaves every
step's Gaussian as it is and changes only how the steps add up to positions.
A fitted heavy tail (``tail_mixture_nll``, ``region_radius2``) turns a position's Gaussian
into a scale mixture of two of the same shape, for its density and its probability regions.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch.nn.functional import softplus

SAMPLERS = ("mc", "qmc", "quantized", "design")
_LOG_2PI = math.log(2 * math.pi)


def region_probability(sigmas: float) -> float:
    """Probability that a bivariate Gaussian's ``sigmas``-σ Mahalanobis region holds a draw: 39.3 % (1σ), 86.5 % (2σ)."""
    return 1.0 - math.exp(-(sigmas**2) / 2)


@dataclass
class StepGaussians:
    """Per-step displacement Gaussians, each field (..., T_pred, N) or (..., T_pred, N, 2)."""

    mean: torch.Tensor  # (..., 2)
    log_sigma: torch.Tensor  # (..., 2)
    rho_raw: torch.Tensor  # (...), ρ = tanh(rho_raw)

    @classmethod
    def from_raw(cls, raw: torch.Tensor) -> StepGaussians:
        """Split the probabilistic head's (..., 5) output."""
        return cls(raw[..., 0:2], raw[..., 2:4], raw[..., 4])

    @property
    def sigma(self) -> torch.Tensor:
        return self.log_sigma.exp()

    @property
    def rho(self) -> torch.Tensor:
        return torch.tanh(self.rho_raw)

    def log_one_minus_rho2(self) -> torch.Tensor:
        """log(1 - tanh(r)²) = -2 log cosh r, evaluated without cancellation as |ρ| → 1."""
        r = self.rho_raw.abs()
        return -2.0 * (r + softplus(-2.0 * r) - math.log(2.0))

    def covariance(self) -> torch.Tensor:
        """(..., 2, 2) covariance matrices."""
        sx, sy = self.sigma.unbind(-1)
        cross = self.rho * sx * sy
        return torch.stack([torch.stack([sx * sx, cross], -1), torch.stack([cross, sy * sy], -1)], -2)

    def cholesky(self) -> torch.Tensor:
        """(..., 2, 2) lower Cholesky factors of the covariances, as ``transform`` applies them."""
        sx, sy = self.sigma.unbind(-1)
        zero = torch.zeros_like(sx)
        return torch.stack([torch.stack([sx, zero], -1),
                            torch.stack([sy * self.rho, sy * torch.exp(0.5 * self.log_one_minus_rho2())], -1)], -2)

    def nll(self, target: torch.Tensor) -> torch.Tensor:
        """Negative log-density of (..., 2) displacements; finite for tiny σ and |ρ| → 1."""
        a, b = ((target - self.mean) / self.sigma).unbind(-1)
        rho = self.rho
        log_det_term = self.log_one_minus_rho2()
        mahalanobis = (a - rho * b) ** 2 * torch.exp(-log_det_term) + b**2
        return _LOG_2PI + self.log_sigma.sum(-1) + 0.5 * log_det_term + 0.5 * mahalanobis

    def transform(self, normal: torch.Tensor) -> torch.Tensor:
        """Map standard normal draws (K, ..., 2) to displacement samples via the Cholesky factor."""
        sx, sy = self.sigma.unbind(-1)
        z1, z2 = normal.unbind(-1)
        dx = sx * z1
        dy = sy * (self.rho * z1 + torch.exp(0.5 * self.log_one_minus_rho2()) * z2)
        return self.mean + torch.stack([dx, dy], -1)


def step_correlation_matrix(steps: int, correlation: float) -> torch.Tensor:
    """(T, T) correlation c^|s-r| of the standard normals behind the steps (an AR(1) process; 0: independent)."""
    index = torch.arange(steps, dtype=torch.float64)
    return (correlation ** (index[:, None] - index[None, :]).abs()).float()


def step_noise_factor(steps: int, correlation: float) -> torch.Tensor:
    """(T, T) lower Cholesky factor of ``step_correlation_matrix``: maps independent normals to correlated ones."""
    return torch.linalg.cholesky(step_correlation_matrix(steps, correlation).double()).float()


def apply_noise_factor(normal: torch.Tensor, factor: torch.Tensor) -> torch.Tensor:
    """Mix standard normals (..., T, N, 2) over T with a (T, T) ``step_noise_factor``."""
    return torch.einsum("ts,...snd->...tnd", factor.to(normal.dtype), normal)


def correlate_steps(normal: torch.Tensor, correlation: float) -> torch.Tensor:
    """Standard normals (..., T, N, 2), independent over T, made AR(1)-correlated over T with the same
    standard-normal marginals, so every step keeps its Gaussian and only the joint changes."""
    if correlation == 0.0:
        return normal
    return apply_noise_factor(normal, step_noise_factor(normal.shape[-3], correlation))


def position_covariance(gaussians: StepGaussians, correlation: float = 0.0) -> torch.Tensor:
    """(..., T_pred, N, 2, 2) covariance of the position at each step, the sum of the steps so far.

    With independent steps (``correlation`` 0, as Social-STGCNN samples) it is the running sum of
    the step covariances; with AR(1)-correlated normals it is Σ_{s,r≤t} c^|s-r| A_s A_rᵀ, A the
    steps' Cholesky factors.
    """
    if correlation == 0.0:
        return gaussians.covariance().cumsum(dim=-4)
    factor = gaussians.cholesky()  # (..., T, N, 2, 2)
    weights = step_correlation_matrix(factor.shape[-4], correlation).to(factor.dtype)
    pairs = torch.einsum("ts,...tnij,...snkj->...tsnik", weights, factor, factor)  # (..., T, T, N, 2, 2)
    prefix = pairs.cumsum(dim=-5).cumsum(dim=-4)
    return torch.diagonal(prefix, dim1=-5, dim2=-4).movedim(-1, -4)


def _scaled_terms(residual: torch.Tensor, cov: torch.Tensor,
                  log_det_floor: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(log det Σ, rᵀ Σ⁻¹ r) in float64, for residuals (..., 2) and covariances (..., 2, 2).

    Σ is divided by its trace first, so the determinant lies in [0, 1/4] whatever the scale
    (σ = 1e-8 gives no under- or overflow, in values or gradients); a determinant lost to
    rounding (|ρ| → 1) is replaced by ``log_det_floor`` (a proven lower bound) where that is
    larger, and is at least 1e-30 of the squared trace.
    """
    cov, residual = cov.double(), residual.double()
    trace = cov[..., 0, 0] + cov[..., 1, 1]
    a, b, d = cov[..., 0, 0] / trace, cov[..., 0, 1] / trace, cov[..., 1, 1] / trace
    x, y = (residual / trace.sqrt()[..., None]).unbind(-1)
    det = (a * d - b * b).clamp_min(1e-30)
    if log_det_floor is not None:
        det = torch.maximum(det, torch.exp(log_det_floor.double() - 2 * trace.log()))
    mahalanobis = (d * x * x - 2 * b * x * y + a * y * y) / det
    return det.log() + 2 * trace.log(), mahalanobis


def log_det_and_mahalanobis(residual: torch.Tensor, cov: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(log det Σ, rᵀ Σ⁻¹ r) in float64 (see ``_scaled_terms``): the two terms of every Gaussian log-density."""
    return _scaled_terms(residual, cov)


def mahalanobis_squared(residual: torch.Tensor, cov: torch.Tensor) -> torch.Tensor:
    """r^T Σ^-1 r for residuals (..., 2) and covariances (..., 2, 2)."""
    return _scaled_terms(residual, cov)[1].to(residual.dtype)


def gaussian_nll(residual: torch.Tensor, cov: torch.Tensor, log_det_floor: torch.Tensor | None = None) -> torch.Tensor:
    """NLL of (..., 2) residuals under zero-mean bivariate Gaussians with (..., 2, 2) covariances, computed in
    float64 on the trace-normalised covariance (see ``_scaled_terms``), returned in the residuals' dtype."""
    log_det, mahalanobis = _scaled_terms(residual, cov, log_det_floor)
    return (_LOG_2PI + 0.5 * log_det + 0.5 * mahalanobis).to(residual.dtype)


def mixture_log_shape(mahalanobis: torch.Tensor, weight: torch.Tensor | float, scale: torch.Tensor | float
                      ) -> torch.Tensor:
    """log[(1 − ε) exp(−m/2) + ε k⁻² exp(−m/(2k²))] of squared Mahalanobis distances m: the part of the scale
    mixture's log-density that is not the Gaussian's −log(2π) − ½ log det Σ (ε, k floats or tensors)."""
    weight, scale = torch.as_tensor(weight, dtype=mahalanobis.dtype), torch.as_tensor(scale, dtype=mahalanobis.dtype)
    core = torch.log1p(-weight) - 0.5 * mahalanobis
    wide = weight.log() - 2 * scale.log() - 0.5 * mahalanobis / scale**2
    return torch.logaddexp(core, wide)


def tail_mixture_nll(residual: torch.Tensor, cov: torch.Tensor, tail: tuple[float, float] | None) -> torch.Tensor:
    """NLL of (..., 2) residuals under the scale mixture (1 − ε) N(0, Σ) + ε N(0, k² Σ), ``tail`` = (ε, k): a
    Gaussian core and a heavy tail of the same shape (``ModelConfig.position_tail``), in float64 as
    ``gaussian_nll``, returned in the residuals' dtype; ``tail`` None: the Gaussian's, ``gaussian_nll``."""
    if tail is None:
        return gaussian_nll(residual, cov)
    log_det, mahalanobis = _scaled_terms(residual, cov)
    return (_LOG_2PI + 0.5 * log_det - mixture_log_shape(mahalanobis, *tail)).to(residual.dtype)


def region_radius2(probability: float, tail: tuple[float, float] | None = None) -> float:
    """Squared Mahalanobis radius (under Σ) of the region that holds ``probability`` of N(0, Σ), or of the
    ``tail`` mixture of ``tail_mixture_nll``: 4 for a Gaussian's 86.5 %, more with a tail. The radial CDF
    1 − exp(−r²/2) (per component) is inverted by bisection."""
    if not 0.0 < probability < 1.0:
        raise ValueError(f"a region holds a probability in (0, 1), got {probability!r}")
    if tail is None:
        return -2.0 * math.log1p(-probability)
    weight, scale = tail
    low, high = 0.0, -2.0 * math.log1p(-probability) * scale**2  # the wide component alone reaches it there
    for _ in range(200):
        middle = 0.5 * (low + high)
        held = (1 - weight) * -math.expm1(-middle / 2) + weight * -math.expm1(-middle / (2 * scale**2))
        low, high = (middle, high) if held < probability else (low, middle)
    return 0.5 * (low + high)


def position_nll(gaussians: StepGaussians, offsets: torch.Tensor, cov: torch.Tensor | None = None) -> torch.Tensor:
    """NLL of the true positions, given as (..., T_pred, N, 2) offsets from the last observed position,
    under N(running sum of the step means, ``cov``), by default ``position_covariance``: what a
    planner's position uncertainty is judged by.

    The default is as safe as the step NLL (finite values and gradients for tiny σ and |ρ| → 1): it is
    computed in float64 from the step parameters, and the determinant of the running sum is kept at
    least Minkowski's bound (Σ_s √det Σ_s)², from each step's exactly computed log-determinant.
    """
    floor = None
    if cov is None:
        double = StepGaussians(gaussians.mean.double(), gaussians.log_sigma.double(), gaussians.rho_raw.double())
        cov = position_covariance(double)
        half_log_det = double.log_sigma.sum(-1) + 0.5 * double.log_one_minus_rho2()  # log √det Σ_s, (..., T, N)
        floor = 2 * torch.logcumsumexp(half_log_det, dim=-2)
    return gaussian_nll(offsets - gaussians.mean.cumsum(dim=-3), cov, floor)


def standard_normal(
    num_samples: int, shape: tuple[int, ...], sampler: str = "mc", generator: torch.Generator | None = None,
    design: torch.Tensor | None = None,
) -> torch.Tensor:
    """(num_samples, *shape) standard normal draws for ``shape`` (..., T, N, 2), Monte-Carlo or
    randomised quasi-Monte-Carlo.

    For ``qmc`` the K draws of each pedestrian are the K points of one scrambled Sobol
    sequence over its T × 2 dimensions, moved by a random shift (mod 1) of that
    pedestrian's own (Cranley–Patterson rotation: unbiased, and pedestrians stay
    independent), mapped through the inverse normal CDF.

    For ``quantized`` the K draws are the K points of an optimal quantizer of the 2-D standard
    normal (``quantizer``), turned by one random angle per scene (the leading dimensions) and shared
    by every step and pedestrian of that scene: a joint design for models whose samples move along one
    latent per pedestrian (``ModelConfig.uncertainty="positions"``), where it covers the Gaussian with
    K points far more evenly than K random draws do.

    For ``design`` the K draws are the (K, 2) points of a model's fitted ``design``
    (``ModelConfig.sample_design``), as they are, shared by every step and pedestrian of a scene;
    the model reads them in each pedestrian's heading frame (``forecast.heading_frame_samples``).
    """
    if sampler == "mc":
        return torch.randn((num_samples, *shape), generator=generator)
    if sampler == "qmc":
        *lead, steps, peds, two = shape
        dim = steps * two
        seed = int(torch.randint(0, 2**31 - 1, (1,), generator=generator))
        points = torch.quasirandom.SobolEngine(dim, scramble=True, seed=seed).draw(num_samples, dtype=torch.float64)
        shift = torch.rand((*lead, peds, dim), generator=generator, dtype=torch.float64)
        uniform = ((points.reshape(num_samples, *([1] * (len(lead) + 1)), dim) + shift) % 1.0).clamp(1e-7, 1 - 1e-7)
        normal = (math.sqrt(2.0) * torch.erfinv(2.0 * uniform - 1.0)).float()  # (K, ..., N, T * 2)
        return normal.reshape(num_samples, *lead, peds, steps, two).transpose(-3, -2)
    if sampler == "quantized":
        *lead, steps, peds, two = shape
        angle = torch.rand(lead, generator=generator, dtype=torch.float64) * (2 * math.pi)
        cos, sin = angle.cos()[None], angle.sin()[None]  # (1, *lead)
        x, y = (axis.view(num_samples, *([1] * len(lead))) for axis in quantizer(num_samples).double().unbind(-1))
        turned = torch.stack([cos * x - sin * y, sin * x + cos * y], dim=-1)  # (K, *lead, 2)
        return turned.float()[..., None, None, :].expand(num_samples, *lead, steps, peds, two)
    if sampler == "design":
        if design is None or tuple(design.shape) != (num_samples, 2):
            raise ValueError(f"the design sampler needs ({num_samples}, 2) design points, got "
                             f"{None if design is None else tuple(design.shape)}: a fitted design has a fixed count")
        *lead, steps, peds, two = shape
        return design.float().view(num_samples, *([1] * len(lead)), 1, 1, 2).expand(num_samples, *shape)
    raise ValueError(f"unknown sampler {sampler!r}; choose from {SAMPLERS}")


@functools.lru_cache(maxsize=8)
def quantizer(count: int, draws: int = 20_000, seed: int = 0, iterations: int = 20) -> torch.Tensor:
    """(count, 2) points that minimise the expected *distance* from a 2-D standard normal draw to the nearest of
    them (a k-medians design: best-of-N scores distances, not squared distances).

    Lloyd's iteration on ``draws`` seeded draws from scikit-learn's k-means centres: assign each draw to its
    nearest point, move each point to the geometric median of its draws (Weiszfeld steps). The k-medians points
    sit closer in than the k-means centres; on validation they gave lower best-of-20 errors on every split tried.
    """
    from sklearn.cluster import KMeans

    points = np.random.default_rng(seed).standard_normal((draws, 2))
    centres = KMeans(count, n_init=4, random_state=seed).fit(points).cluster_centers_
    for _ in range(iterations):
        nearest = np.linalg.norm(points[:, None] - centres[None], axis=-1).argmin(axis=1)
        for _ in range(3):  # Weiszfeld: the geometric median is the fixed point of 1/distance-weighted means
            weight = 1.0 / np.maximum(np.linalg.norm(points - centres[nearest], axis=1), 1e-9)
            total = np.bincount(nearest, weight, minlength=count)
            centres = np.stack([np.bincount(nearest, weight * points[:, axis], minlength=count) for axis in (0, 1)],
                               axis=1) / total[:, None]
    return torch.from_numpy(centres - centres.mean(axis=0)).float()
