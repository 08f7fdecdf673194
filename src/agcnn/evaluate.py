"""Evaluate forecasters on scene sets with the field's protocols.

Every forecaster maps a padded ``Batch`` to a ``Forecast``: a point prediction
(deterministic output or most-likely path), K samples, and/or per-step NLL of
the truth. Metrics average over pedestrians; sample-based ones are repeated over
several sampling seeds and reported as mean and standard deviation.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import torch

from . import baselines
from .data import Batch, SceneSet, batch_order, make_batch
from .forecast import (
    effective_sampler,
    heading_frame_factor,
    point_forecast,
    position_moments,
    run_network,
    sample_forecast,
    scene_graph,
)
from .gaussian import (
    StepGaussians,
    log_det_and_mahalanobis,
    mahalanobis_squared,
    mixture_log_shape,
    position_covariance,
    position_nll,
    quantizer,
    region_probability,
    region_radius2,
    tail_mixture_nll,
)
from .metrics import MetricSums, ade_fde, best_of_n_per_pedestrian, best_of_n_per_scene
from .model import AttentionalGCNN


@dataclass
class Forecast:
    point: torch.Tensor | None = None  # (B, T, N, 2), like samples in the batch's re-centred frame (+ Batch.origin: world)
    samples: torch.Tensor | None = None  # (K, B, T, N, 2)
    nll: torch.Tensor | None = None  # (B, T, N), displacement NLL of the truth
    position_nll: torch.Tensor | None = None  # (B, T, N), NLL of the true position
    position_cov: torch.Tensor | None = None  # (B, T, N, 2, 2), covariance of ``point`` (probabilistic head)
    # squared Mahalanobis radii (under position_cov) of the regions that hold the 1σ and 2σ shares (39.3 %,
    # 86.5 %) of the forecast's density: (1, 4) for Gaussians, wider with a fitted tail (``ModelConfig.position_tail``)
    region_radius2: tuple[float, float] = (1.0, 4.0)


def region_radii2(tail: tuple[float, float] | None) -> tuple[float, float]:
    """``Forecast.region_radius2`` of a density with the fitted ``tail`` (None: Gaussian)."""
    return region_radius2(region_probability(1.0), tail), region_radius2(region_probability(2.0), tail)


Forecaster = Callable[[Batch, torch.Generator], Forecast]


def network_forecaster(model: AttentionalGCNN, num_samples: int = 20, sampler: str | None = None) -> Forecaster:
    """Wrap a trained network: deterministic head → point; probabilistic → μ path, samples and NLL.

    ``num_samples=0`` skips sampling (validation during training); ``sampler`` None: the model's own
    (``ModelConfig.sampler``). The model's ``position_scale`` (post-hoc recalibration, see
    ``coverage_scales``) multiplies the position covariances, and its square root the samples'
    deviations from the μ path. The step NLL exists only for a head of step Gaussians; a fitted
    ``position_tail`` makes the position NLL and the coverage regions the mixture's.
    """
    model.eval()
    config = model.config
    pred_len = config.pred_len
    sampler = effective_sampler(config, num_samples, sampler) if num_samples else (sampler or config.sampler)
    tail, radii = config.position_tail, region_radii2(config.position_tail)

    def forecast(batch: Batch, generator: torch.Generator) -> Forecast:
        with torch.inference_mode():
            raw = run_network(model, batch.obs, batch.mask)
            point = point_forecast(raw, batch.obs)
            if config.head == "deterministic":
                return Forecast(point=point)
            samples = sample_forecast(raw, batch.obs, num_samples, config, sampler, generator) if num_samples else None
            truth_steps = torch.diff(batch.positions[:, :, -pred_len - 1 :], dim=2).transpose(1, 2)
            mean, position_cov = position_moments(raw, config)
            step_nll = StepGaussians.from_raw(raw).nll(truth_steps) if config.uncertainty == "steps" else None
            residual = truth_steps.cumsum(dim=1) - mean
            return Forecast(point=point, samples=samples, nll=step_nll, position_cov=position_cov,
                            position_nll=tail_mixture_nll(residual, position_cov, tail), region_radius2=radii)

    return forecast


SAMPLED_BASELINES = {"cv-sampled": baselines.sampled_constant_velocity,
                     "cv-spread": baselines.speed_spread_constant_velocity}
BASELINE_SCALES = (0.1, 0.2, 0.3, 0.4, 0.5, 0.7, 1.0, 1.5, 2.0, 3.0, 4.0)  # the spreads a sampled baseline is chosen from


def baseline_forecaster(name: str, pred_len: int, num_samples: int = 20, window: int = 1,
                        scale: float | None = None) -> Forecaster:
    """``linear``, ``cv`` (constant velocity: the mean of the last ``window`` displacements), ``cv-sampled``
    (K futures, each velocity axis scaled by 1 + ``scale``·ε) or ``cv-spread`` (K futures, velocity plus
    ``scale`` × the pedestrian's observed per-axis speed spread × ε); ``scale`` None: each sampler's default."""
    sampler = SAMPLED_BASELINES.get(name)
    if name not in ("linear", "cv") and sampler is None:
        raise ValueError(f"unknown baseline {name!r}")
    spread = {} if scale is None else {"scale": scale}

    def forecast(batch: Batch, generator: torch.Generator) -> Forecast:
        if name == "linear":
            return Forecast(point=baselines.linear(batch.obs, pred_len))
        point = baselines.constant_velocity(batch.obs, pred_len, window)
        if sampler is None:
            return Forecast(point=point)
        return Forecast(point=point, samples=sampler(batch.obs, pred_len, num_samples, generator=generator, **spread))

    return forecast


def fit_baseline_scale(name: str, scenes: SceneSet, num_samples: int = 20,
                       scales: tuple[float, ...] = BASELINE_SCALES) -> tuple[float, dict[str, float]]:
    """The spread of a sampled baseline with the lowest best-of-N (per pedestrian) ADE + FDE on ``scenes``
    (validation), and that score for every candidate: the baseline gets the same selection as a model.
    Every candidate sees the same noise (one generator seed per batch), so the grid compares spreads alone."""
    sampler = SAMPLED_BASELINES[name]
    totals, pedestrians = [0.0] * len(scales), 0
    for indices in batch_order(scenes, 1024, shuffle=False):
        batch = make_batch(scenes, indices)
        truth = batch.future.transpose(1, 2)
        for i, scale in enumerate(scales):
            noise = torch.Generator().manual_seed(int(indices[0]))
            ade, fde = best_of_n_per_pedestrian(sampler(batch.obs, scenes.pred_len, num_samples, scale=scale,
                                                        generator=noise), truth)
            totals[i] += float((ade + fde)[batch.mask].sum())
        pedestrians += int(batch.mask.sum())
    scores = {f"{scale:g}": total / pedestrians for scale, total in zip(scales, totals)}
    best = min(scales, key=lambda scale: scores[f"{scale:g}"])
    return best, scores


def _one_pass(forecaster: Forecaster, scenes: SceneSet, seed: int, batch_size: int) -> dict[str, float]:
    generator = torch.Generator().manual_seed(seed)
    sums = MetricSums()
    for indices in batch_order(scenes, batch_size, shuffle=False):
        batch = make_batch(scenes, indices)
        truth = batch.future.transpose(1, 2)  # (B, T, N, 2)
        mask = batch.mask
        out = forecaster(batch, generator)
        sums.pedestrians += int(mask.sum())
        sums.steps += int(mask.sum()) * truth.shape[1]
        if out.point is not None:
            ade, fde = ade_fde(out.point, truth)
            sums.add_per_pedestrian("ade", ade, mask)
            sums.add_per_pedestrian("fde", fde, mask)
        if out.samples is not None:
            ade, fde = best_of_n_per_pedestrian(out.samples, truth)
            sums.add_per_pedestrian("bon_ped_ade", ade, mask)
            sums.add_per_pedestrian("bon_ped_fde", fde, mask)
            scene_ade, scene_fde = best_of_n_per_scene(out.samples, truth, mask)
            sums.add_total("bon_scene_ade", scene_ade.sum())
            sums.add_total("bon_scene_fde", scene_fde.sum())
        if out.nll is not None:
            sums.add_total("nll", (out.nll * mask[:, None, :]).sum())
        if out.position_nll is not None:
            sums.add_total("position_nll", (out.position_nll * mask[:, None, :]).sum())
        if out.position_cov is not None and out.point is not None:
            maha2 = mahalanobis_squared(truth - out.point, out.position_cov)  # (B, T, N)
            for k, radius2 in zip((1, 2), out.region_radius2, strict=True):
                covered = ((maha2 <= radius2) & mask[:, None, :]).sum(dim=(0, 2))  # (T,) real pedestrians inside
                for step, count in enumerate(covered.tolist(), start=1):
                    sums.add_total(f"coverage_{k}sigma@{step}", count)
    return sums.summary()


def evaluate(
    forecaster: Forecaster, scenes: SceneSet, seeds: tuple[int, ...] = (0, 1, 2), batch_size: int = 256
) -> dict[str, float]:
    """Metrics over ``scenes``, sample-based ones as mean and ``<name>_std`` over ``seeds``."""
    runs = [_one_pass(forecaster, scenes, seed, batch_size) for seed in seeds]
    result: dict[str, float] = {}
    for name in runs[0]:
        values = [run[name] for run in runs]
        result[name] = statistics.fmean(values)
        if name.startswith("bon_") and len(values) > 1:
            result[name + "_std"] = statistics.stdev(values)
    result["scenes"] = len(scenes)
    result["pedestrians"] = scenes.num_peds
    return result


def permutation_sensitivity(model: AttentionalGCNN, scenes: SceneSet, permutations: int = 3, seed: int = 0,
                            batch_size: int = 256) -> dict[str, float]:
    """How much the point forecast moves when the pedestrians of each scene are listed in another order.

    Returns the mean and max over pedestrians of the average displacement (m) between
    the forecast in file order and in a random order, over ``permutations`` orders.
    """
    model.eval()
    generator = torch.Generator().manual_seed(seed)
    total, count, worst = 0.0, 0, 0.0
    for indices in batch_order(scenes, batch_size, shuffle=False):
        batch = make_batch(scenes, indices)
        with torch.inference_mode():
            reference = point_forecast(run_network(model, batch.obs, batch.mask), batch.obs)
            for _ in range(permutations):
                # a random order of the real pedestrians of each scene; padding stays at the end
                keys = torch.rand(batch.mask.shape, generator=generator).masked_fill(~batch.mask, 2.0)
                order = keys.argsort(dim=1)
                obs = torch.gather(batch.obs, 1, order[:, :, None, None].expand_as(batch.obs))
                moved = point_forecast(run_network(model, obs, batch.mask), obs)
                back = torch.empty_like(moved).scatter_(2, order[:, None, :, None].expand_as(moved), moved)
                shift = (back - reference).norm(dim=-1).mean(dim=1)[batch.mask]  # per pedestrian
                total, count = total + float(shift.sum()), count + shift.numel()
                worst = max(worst, float(shift.max()))
    return {"mean_shift_m": total / count, "max_shift_m": worst, "permutations": permutations}


def _position_mahalanobis(forecaster: Forecaster, scenes: SceneSet, batch_size: int = 256,
                          seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, tuple[float, float]]:
    """Squared Mahalanobis distance of every true position under the forecast's position Gaussian,
    (pedestrian windows, T_pred), the index of each row's pedestrian in ``scenes`` and the forecast's
    ``region_radius2``."""
    values: list[torch.Tensor] = []
    rows: list[torch.Tensor] = []
    radii = (1.0, 4.0)
    for indices in batch_order(scenes, batch_size, shuffle=False):
        batch = make_batch(scenes, indices)
        out = forecaster(batch, torch.Generator().manual_seed(seed))
        if out.point is None or out.position_cov is None:
            raise ValueError("coverage needs a forecaster with a point forecast and position covariances")
        maha2 = mahalanobis_squared(batch.future.transpose(1, 2) - out.point, out.position_cov)  # (B, T, N)
        radii = out.region_radius2
        values.append(maha2.transpose(1, 2)[batch.mask])  # real pedestrians, scene by scene
        rows.extend(torch.arange(int(scenes.starts[i]), int(scenes.starts[i + 1])) for i in indices.tolist())
    return torch.cat(values), torch.cat(rows), radii


def coverage_scales(model: AttentionalGCNN, scenes: SceneSet, sigmas: float = 2.0,
                    batch_size: int = 256) -> torch.Tensor:
    """Per-step factors (T_pred,) for the model's unscaled position covariances so that the ``sigmas``-σ
    region (of the fitted tail's mixture, if the model has one) covers its nominal share of ``scenes`` (fit on
    validation data, applied to test: post-hoc recalibration)."""
    unscaled = with_calibration(model, position_scale=None)
    maha2, _, _ = _position_mahalanobis(network_forecaster(unscaled, num_samples=0), scenes, batch_size)
    share = region_probability(sigmas)
    return torch.quantile(maha2, share, dim=0) / region_radius2(share, model.config.position_tail)


def coverage_intervals(forecaster: Forecaster, scenes: SceneSet, resamples: int = 2000, seed: int = 0,
                       confidence: float = 0.95, batch_size: int = 256) -> dict[str, list[float]]:
    """Bootstrap intervals of the per-step 1σ and 2σ position coverage: ``coverage_{k}sigma@{t}_ci`` → [lo, hi].

    The overlapping windows of one pedestrian are not independent, so whole tracks
    (source file, pedestrian id) are resampled, not windows: with few tracks the
    intervals say how far a measured coverage can be trusted.
    """
    maha2, rows, radii = _position_mahalanobis(forecaster, scenes, batch_size, seed)
    hits = (maha2[..., None] <= torch.tensor(radii)).numpy()  # (windows, T, 2): inside the 1σ, 2σ regions
    row_index = rows.numpy()
    scene_of_row = np.searchsorted(scenes.starts.numpy(), row_index, side="right") - 1
    file_index = np.unique(np.asarray(scenes.scene_files), return_inverse=True)[1][scene_of_row]
    tracks = np.unique(np.stack([file_index, scenes.ped_ids.numpy()[row_index]]), axis=1, return_inverse=True)[1]
    groups = int(tracks.max()) + 1
    hit_sums = np.zeros((groups,) + hits.shape[1:])
    np.add.at(hit_sums, tracks, hits)
    windows = np.bincount(tracks, minlength=groups)
    counts = np.random.default_rng(seed).multinomial(groups, np.full(groups, 1 / groups), size=resamples)
    coverage = (counts @ hit_sums.reshape(groups, -1)) / (counts @ windows)[:, None]  # (resamples, T * 2)
    tail = 100 * (1 - confidence) / 2
    lo, hi = (np.percentile(coverage, q, axis=0).reshape(hits.shape[1:]) for q in (tail, 100 - tail))
    return {f"coverage_{k}sigma@{t + 1}_ci": [float(lo[t, i]), float(hi[t, i])]
            for t in range(hits.shape[1]) for i, k in enumerate((1, 2))}


CALIBRATION = ("step_correlation", "position_scale", "sampler", "sample_design", "position_tail")


def with_calibration(model: AttentionalGCNN, **changes) -> AttentionalGCNN:
    """The same trained network with other ``step_correlation`` / ``position_scale`` / ``sampler``,
    ``sample_design`` and ``position_tail`` (eval mode): how its Gaussians combine into positions, how they
    are drawn and how heavy their tails are, not its weights."""
    if not set(changes) <= set(CALIBRATION):
        raise ValueError(f"only {', '.join(CALIBRATION)} are calibration, got {sorted(changes)}")
    copy = AttentionalGCNN(replace(model.config, **changes))
    copy.load_state_dict(model.state_dict())
    return copy.eval()


def fit_sample_design(model: AttentionalGCNN, scenes: SceneSet, count: int = 20, steps: int = 300,
                      lr: float = 0.02, pedestrians: int = 12000, seed: int = 0, batch_size: int = 512
                      ) -> tuple[tuple[tuple[float, float], ...], dict]:
    """``count`` design points fitted to ``scenes`` (the training split), for a head of position Gaussians in the
    heading frame: the points z_k that minimise the mean over pedestrians of min_k ADE(μ + R Lₕ z_k, truth),
    full-batch Adam from the k-medians design of N(0, I₂) (``gaussian.quantizer``) over a seeded sample of
    ``pedestrians`` of them. The network is frozen; reproducible. Returns the points and the fit's objective
    before and after (meters)."""
    config = model.config
    if config.frame != "heading" or config.uncertainty != "positions" or config.head != "probabilistic":
        raise ValueError("a sampling design is fitted for probabilistic heading-frame models of position Gaussians")
    if config.position_scale is not None:
        raise ValueError("fit the design before recalibrating the covariances (the model has a position_scale)")
    model.eval()
    means, factors, truths = [], [], []
    for indices in batch_order(scenes, batch_size, shuffle=False):
        batch = make_batch(scenes, indices)
        with torch.inference_mode():
            in_frame, frame = model.forward_in_frame(*scene_graph(model, batch.obs, batch.mask), batch.mask)
            assert frame is not None  # a heading-frame model (checked above)
            cos, sin = frame[0][:, None], frame[1][:, None]
            mean, factor = heading_frame_factor(in_frame, cos, sin)  # (B, T, N, 2), (B, T, N, 2, 2)
        mask = batch.mask
        means.append(mean.transpose(1, 2)[mask])  # (P, T, 2) offsets from the last observation
        factors.append(factor.transpose(1, 2)[mask])  # (P, T, 2, 2): world offset = factor @ z
        truths.append((batch.future - batch.obs[:, :, -1:])[mask])  # (P, T, 2) offsets from the last observation
    mean, factor, truth = torch.cat(means), torch.cat(factors), torch.cat(truths)
    chosen = torch.randperm(len(mean), generator=torch.Generator().manual_seed(seed))[:pedestrians]
    mean, factor, truth = mean[chosen], factor[chosen], truth[chosen]

    def errors(points: torch.Tensor) -> torch.Tensor:
        """(K, P): each pedestrian's ADE under each design point."""
        return (mean + torch.einsum("ptij,kj->kpti", factor, points) - truth).norm(dim=-1).mean(dim=-1)

    points = quantizer(count).clone().requires_grad_(True)
    optimizer = torch.optim.Adam([points], lr=lr)
    with torch.no_grad():
        before = float(errors(points).min(dim=0).values.mean())
    for _ in range(steps):
        # the gradient of the mean of minima is that of each pedestrian's nearest point alone: find it without a
        # graph, then differentiate the (P, T, 2) offsets of those points, not all K of them
        with torch.no_grad():
            nearest = errors(points).argmin(dim=0)
        optimizer.zero_grad()
        offsets = mean + torch.einsum("ptij,pj->pti", factor, points[nearest]) - truth
        offsets.norm(dim=-1).mean().backward()
        optimizer.step()
    with torch.no_grad():
        after = float(errors(points).min(dim=0).values.mean())
    design = tuple((float(x), float(y)) for x, y in points.detach().tolist())
    return design, {"train_bon_ped_ade_before": before, "train_bon_ped_ade_after": after, "steps": steps,
                    "pedestrians": len(mean), "seed": seed}


def fit_position_tail(model: AttentionalGCNN, scenes: SceneSet, steps: int = 300, lr: float = 0.05,
                      pedestrians: int = 12000, seed: int = 0, batch_size: int = 512
                      ) -> tuple[tuple[float, float], dict]:
    """The heavy tail (ε, k) of ``ModelConfig.position_tail`` fitted to ``scenes`` (the training split) by maximum
    likelihood of the true positions under (1 − ε) N(μ, Σ) + ε N(μ, k² Σ), the model's position Gaussians frozen:
    full-batch Adam on (logit ε, log(k − 1)) from ε = 0.05, k = 3, over a seeded sample of ``pedestrians``
    pedestrian windows. Reproducible. Returns the tail and the fit's mean position NLL per step before (the
    Gaussians alone) and after."""
    config = model.config
    if config.head != "probabilistic":
        raise ValueError("a position tail is fitted for a probabilistic head")
    if config.position_scale is not None:
        raise ValueError("fit the tail before recalibrating the covariances (the model has a position_scale)")
    model.eval()
    log_dets, mahalanobis = [], []
    for indices in batch_order(scenes, batch_size, shuffle=False):
        batch = make_batch(scenes, indices)
        with torch.inference_mode():
            mean, cov = position_moments(run_network(model, batch.obs, batch.mask), config)
            residual = (batch.future - batch.obs[:, :, -1:]).transpose(1, 2) - mean  # (B, T, N, 2)
            log_det, maha2 = log_det_and_mahalanobis(residual, cov)
        log_dets.append(log_det.transpose(1, 2)[batch.mask])  # (P, T)
        mahalanobis.append(maha2.transpose(1, 2)[batch.mask])
    log_det, maha2 = torch.cat(log_dets), torch.cat(mahalanobis)
    chosen = torch.randperm(len(log_det), generator=torch.Generator().manual_seed(seed))[:pedestrians]
    log_det, maha2 = log_det[chosen], maha2[chosen]
    constant = float((math.log(2 * math.pi) + 0.5 * log_det).mean())

    def nll(logit_weight: torch.Tensor, log_excess: torch.Tensor) -> torch.Tensor:
        return constant - mixture_log_shape(maha2, torch.sigmoid(logit_weight), 1.0 + log_excess.exp()).mean()

    start = torch.tensor([np.log(0.05 / 0.95), np.log(2.0)], dtype=torch.float64)
    parameters = start.clone().requires_grad_(True)
    optimizer = torch.optim.Adam([parameters], lr=lr)
    for _ in range(steps):
        optimizer.zero_grad()
        nll(*parameters).backward()
        optimizer.step()
    logit_weight, log_excess = parameters.detach().tolist()
    tail = (float(1 / (1 + np.exp(-logit_weight))), float(1 + np.exp(log_excess)))
    before = constant + 0.5 * float(maha2.mean())
    with torch.no_grad():
        after = float(nll(*parameters.detach()))
    return tail, {"train_position_nll_before": before, "train_position_nll_after": after, "steps": steps,
                  "pedestrians": len(log_det), "seed": seed}


def coverage_gap(metrics: dict, pred_len: int) -> float:
    """The per-step 2σ-region coverage's largest departure from its nominal 86.5 % (signed, percentage points)."""
    nominal = region_probability(2.0)
    return max((100 * (metrics[f"coverage_2sigma@{t}"] - nominal) for t in range(1, pred_len + 1)), key=abs)


def tail_summary(metrics: dict[str, float], pred_len: int) -> dict[str, float]:
    """What a fitted tail is judged by: the position NLL and ``coverage_gap``."""
    return {"position_nll": metrics["position_nll"], "coverage_2sigma_worst_gap": coverage_gap(metrics, pred_len)}


CORRELATION_GRID = (0.0, 0.2, 0.4, 0.5, 0.6, 0.7, 0.8, 0.85, 0.9, 0.95)


def fit_step_correlation(model: AttentionalGCNN, scenes: SceneSet, grid: tuple[float, ...] = CORRELATION_GRID,
                         batch_size: int = 512) -> tuple[float, dict[str, float]]:
    """The AR(1) step correlation with the lowest position NLL on ``scenes`` (validation), and the NLL of
    every candidate. The steps' own Gaussians are untouched, only how they combine into positions."""
    model.eval()
    pred_len = model.config.pred_len
    totals, steps = dict.fromkeys(grid, 0.0), 0
    for indices in batch_order(scenes, batch_size, shuffle=False):
        batch = make_batch(scenes, indices)
        with torch.inference_mode():
            gaussians = StepGaussians.from_raw(run_network(model, batch.obs, batch.mask))
        offsets = (batch.future - batch.obs[:, :, -1:]).transpose(1, 2)  # (B, T, N, 2) from the last observation
        weights = batch.mask[:, None, :].expand(-1, pred_len, -1)
        steps += int(weights.sum())
        for correlation in grid:
            nll = position_nll(gaussians, offsets, position_covariance(gaussians, correlation))
            totals[correlation] += float(nll[weights].sum())
    scores = {f"{c:g}": total / steps for c, total in totals.items()}
    best = min(grid, key=lambda c: totals[c])
    return best, scores
