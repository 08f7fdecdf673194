"""Inference API for one scene at a time: ``Predictor.predict`` and the streaming ``Predictor.update``."""

from __future__ import annotations

import math
import os
from collections import deque
from dataclasses import dataclass
from typing import Hashable, Mapping

import numpy as np
import torch

from .checkpoint import load_checkpoint
from .forecast import point_forecast, run_network, to_positions
from .gaussian import SAMPLERS, StepGaussians, sample_displacements
from .model import AttentionalGCNN


@dataclass
class Prediction:
    """Forecast of one scene, world frame, meters.

    ``point`` (N, T_pred, 2): the deterministic path, or the most-likely (μ) path.
    ``samples`` (K, N, T_pred, 2), ``step_mean`` (N, T_pred, 2) and
    ``step_cov`` (N, T_pred, 2, 2): per-step displacement Gaussians; only for the
    probabilistic head. ``position_cov`` (N, T_pred, 2, 2): covariance of the
    position at each step, the running sum of the step covariances (steps are
    independent under the model).
    """

    point: np.ndarray
    samples: np.ndarray | None = None
    step_mean: np.ndarray | None = None
    step_cov: np.ndarray | None = None
    position_cov: np.ndarray | None = None


class Predictor:
    """A trained model ready for deployment; thread-count and sampling set once."""

    def __init__(
        self,
        model: AttentionalGCNN,
        metadata: dict | None = None,
        num_samples: int = 20,
        sampler: str = "mc",
        seed: int = 0,
    ):
        if sampler not in SAMPLERS:
            raise ValueError(f"unknown sampler {sampler!r}; choose from {SAMPLERS}")
        self.model = model.eval()
        self.metadata = metadata or {}
        self.config = model.config
        self.num_samples = num_samples
        self.sampler = sampler
        self.generator = torch.Generator().manual_seed(seed)
        self._tracks: dict[Hashable, deque] = {}
        self._last_timestamp: float | None = None

    @classmethod
    def from_checkpoint(cls, name_or_path: str | os.PathLike, **kwargs) -> "Predictor":
        """Load a checkpoint file, or a shipped model by name (``zara1-probabilistic``)."""
        model, metadata = load_checkpoint(name_or_path)
        return cls(model, metadata, **kwargs)

    @property
    def probabilistic(self) -> bool:
        return self.config.head == "probabilistic"

    def predict(self, histories: np.ndarray | torch.Tensor) -> Prediction:
        """Forecast one scene from (N, T_obs, 2) absolute observed positions."""
        obs = torch.as_tensor(histories, dtype=torch.float32)
        if obs.ndim != 3 or obs.shape[1:] != (self.config.obs_len, 2):
            raise ValueError(f"histories must be (N, {self.config.obs_len}, 2), got {tuple(obs.shape)}")
        if obs.shape[0] == 0:
            raise ValueError("histories holds no pedestrian")
        if not torch.isfinite(obs).all():
            raise ValueError("histories contain non-finite positions")
        with torch.inference_mode():
            obs = obs[None]
            raw = run_network(self.model, obs, None)
            point = point_forecast(raw, obs)[0].transpose(0, 1)
            if not self.probabilistic:
                return Prediction(point=point.numpy())
            gaussians = StepGaussians.from_raw(raw[0])  # (T, N, ...)
            steps = sample_displacements(gaussians, self.num_samples, self.sampler, self.generator)
            samples = to_positions(steps, obs[:, :, -1]).transpose(1, 2)
            step_cov = gaussians.covariance()
            return Prediction(
                point=point.numpy(),
                samples=samples.numpy(),
                step_mean=gaussians.mean.transpose(0, 1).numpy(),
                step_cov=step_cov.transpose(0, 1).numpy(),
                position_cov=step_cov.cumsum(dim=0).transpose(0, 1).numpy(),
            )

    # --- streaming -------------------------------------------------------------------------

    def update(self, timestamp: float, detections: Mapping[Hashable, tuple[float, float]]) -> dict[Hashable, Prediction]:
        """Add one sensor frame of tracked positions and forecast every track with enough history.

        Policy: a track is predicted only once it has ``obs_len`` consecutive
        frames (a track seen for fewer frames is kept but not predicted, and
        gives no input to others' graphs). A track missing from a frame loses its
        history: when it returns it starts again, since the model assumes one
        observation per step. Tracks are forgotten once missing, so memory stays
        bounded by the live tracks × ``obs_len``. Timestamps must strictly
        increase; positions must be finite.

        Returns {track_id: Prediction of that track alone (T_pred, 2) fields}.
        """
        timestamp = float(timestamp)
        if not math.isfinite(timestamp):
            raise ValueError(f"timestamp {timestamp} is not finite")
        if self._last_timestamp is not None and timestamp <= self._last_timestamp:
            raise ValueError(
                f"timestamp {timestamp} is not after the previous frame's {self._last_timestamp} (out of order or duplicate)"
            )
        parsed = {}
        for track_id, position in detections.items():
            xy = np.asarray(position, dtype=np.float64).reshape(-1)
            if xy.shape != (2,) or not np.isfinite(xy).all():
                raise ValueError(f"track {track_id!r}: position must be two finite numbers, got {position!r}")
            parsed[track_id] = xy
        self._last_timestamp = timestamp
        for gone in [t for t in self._tracks if t not in parsed]:
            del self._tracks[gone]
        for track_id, xy in parsed.items():
            history = self._tracks.setdefault(track_id, deque(maxlen=self.config.obs_len))
            history.append(xy)
        ready = [t for t, h in self._tracks.items() if len(h) == self.config.obs_len]
        if not ready:
            return {}
        histories = np.stack([np.stack(self._tracks[t]) for t in ready])
        scene = self.predict(histories)
        return {track_id: _select(scene, i) for i, track_id in enumerate(ready)}

    def reset(self) -> None:
        """Forget every track and the last timestamp."""
        self._tracks.clear()
        self._last_timestamp = None


def _select(scene: Prediction, index: int) -> Prediction:
    """One pedestrian's part of a scene prediction."""
    def pick(array: np.ndarray | None, axis: int = 0) -> np.ndarray | None:
        return None if array is None else np.take(array, index, axis=axis)

    return Prediction(
        point=pick(scene.point),
        samples=pick(scene.samples, axis=1),
        step_mean=pick(scene.step_mean),
        step_cov=pick(scene.step_cov),
        position_cov=pick(scene.position_cov),
    )
