"""Evaluate forecasters on scene sets with the field's protocols.

Every forecaster maps a padded ``Batch`` to a ``Forecast``: a point prediction
(deterministic output or most-likely path), K samples, and/or per-step NLL of
the truth. Metrics average over pedestrians; sample-based ones are repeated over
several sampling seeds and reported as mean and standard deviation.
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass
from typing import Callable

import torch

from . import baselines
from .data import Batch, SceneSet, batch_order, make_batch
from .forecast import point_forecast, run_network, sample_forecast
from .gaussian import StepGaussians
from .metrics import MetricSums, ade_fde, best_of_n_per_pedestrian, best_of_n_per_scene
from .model import AttentionalGCNN


@dataclass
class Forecast:
    point: torch.Tensor | None = None  # (B, T, N, 2)
    samples: torch.Tensor | None = None  # (K, B, T, N, 2)
    nll: torch.Tensor | None = None  # (B, T, N), displacement NLL of the truth


Forecaster = Callable[[Batch, torch.Generator], Forecast]


def network_forecaster(model: AttentionalGCNN, num_samples: int = 20, sampler: str = "mc") -> Forecaster:
    """Wrap a trained network: deterministic head → point; probabilistic → μ path, samples and NLL.

    ``num_samples=0`` skips sampling (validation during training).
    """
    model.eval()
    pred_len = model.config.pred_len

    def forecast(batch: Batch, generator: torch.Generator) -> Forecast:
        with torch.inference_mode():
            raw = run_network(model, batch.obs, batch.mask)
            point = point_forecast(raw, batch.obs)
            if model.config.head == "deterministic":
                return Forecast(point=point)
            samples = sample_forecast(raw, batch.obs, num_samples, sampler, generator) if num_samples else None
            truth_steps = torch.diff(batch.positions[:, :, -pred_len - 1 :], dim=2).transpose(1, 2)
            nll = StepGaussians.from_raw(raw).nll(truth_steps)
            return Forecast(point=point, samples=samples, nll=nll)

    return forecast


def baseline_forecaster(name: str, pred_len: int, num_samples: int = 20) -> Forecaster:
    """``linear``, ``cv`` (constant velocity) or ``cv-sampled`` (K scaled-velocity futures)."""

    def forecast(batch: Batch, generator: torch.Generator) -> Forecast:
        if name == "linear":
            return Forecast(point=baselines.linear(batch.obs, pred_len))
        if name == "cv":
            return Forecast(point=baselines.constant_velocity(batch.obs, pred_len))
        if name == "cv-sampled":
            samples = baselines.sampled_constant_velocity(batch.obs, pred_len, num_samples, generator=generator)
            return Forecast(point=baselines.constant_velocity(batch.obs, pred_len), samples=samples)
        raise ValueError(f"unknown baseline {name!r}")

    return forecast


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
