"""Inference API for one scene at a time: ``Predictor.predict`` and the streaming ``Predictor.update``.

Both backends run the same end-to-end graph (``export.EndToEnd``: positions in,
graph construction, network, sampling transform, positions out): PyTorch eager,
or ONNX Runtime on the exported file (faster on a vehicle CPU).
"""

from __future__ import annotations

import math
import os
import tempfile
from collections import deque
from collections.abc import Hashable, Mapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import torch

from .checkpoint import DEFAULT_MODEL, load_checkpoint
from .export import EndToEnd, OnnxForecaster, export_onnx
from .gaussian import SAMPLERS, StepGaussians, position_covariance, standard_normal
from .model import AttentionalGCNN

BACKENDS = ("torch", "onnx")


@dataclass
class Prediction:
    """Forecast of one scene (or one track), world frame, meters.

    ``point`` (N, T_pred, 2): the deterministic path, or the most-likely (μ) path.
    Probabilistic head only: ``samples`` (K, N, T_pred, 2) and ``raw`` (T_pred, N, 5)
    Gaussian parameters of each step's displacement, from which ``step_cov`` and
    ``position_cov`` (N, T_pred, 2, 2) are derived on first use. The position at
    step t is the sum of the step displacements, so its covariance is the running sum
    of the step covariances when the steps are independent, and includes their
    cross terms when the model's ``step_correlation`` is not 0 (as the samples do);
    a recalibrated model's ``position_scale`` multiplies it per step.
    """

    point: np.ndarray
    samples: np.ndarray | None = None
    raw: np.ndarray | None = None
    step_correlation: float = 0.0  # the model's AR(1) correlation of the steps (``ModelConfig.step_correlation``)
    position_scale: tuple[float, ...] | None = None  # per-step factors of position_cov (``ModelConfig.position_scale``)

    @cached_property
    def step_mean(self) -> np.ndarray | None:
        return None if self.raw is None else self.raw[..., :2].swapaxes(0, 1)

    @cached_property
    def _gaussians(self) -> StepGaussians | None:
        return None if self.raw is None else StepGaussians.from_raw(torch.from_numpy(self.raw))

    @cached_property
    def step_cov(self) -> np.ndarray | None:
        return None if self.raw is None else self._gaussians.covariance().numpy().swapaxes(0, 1)

    @cached_property
    def position_cov(self) -> np.ndarray | None:
        if self.raw is None:
            return None
        cov = position_covariance(self._gaussians, self.step_correlation).numpy().swapaxes(0, 1)
        return cov if self.position_scale is None else cov * np.asarray(self.position_scale)[:, None, None]

    def track(self, index: int) -> Prediction:
        """The part of a scene prediction that belongs to pedestrian ``index``."""
        return Prediction(
            point=self.point[index : index + 1],
            samples=None if self.samples is None else self.samples[:, index : index + 1],
            raw=None if self.raw is None else self.raw[:, index : index + 1],
            step_correlation=self.step_correlation,
            position_scale=self.position_scale,
        )


class Predictor:
    """A trained model ready for deployment; sampling and backend are fixed at construction."""

    def __init__(
        self,
        model: AttentionalGCNN,
        metadata: dict | None = None,
        num_samples: int = 20,
        sampler: str = "mc",
        seed: int = 0,
        backend: str = "torch",
        onnx_path: str | os.PathLike | None = None,
    ):
        if sampler not in SAMPLERS:
            raise ValueError(f"unknown sampler {sampler!r}; choose from {SAMPLERS}")
        if backend not in BACKENDS:
            raise ValueError(f"unknown backend {backend!r}; choose from {BACKENDS}")
        self.model = model.eval()
        self.metadata = metadata or {}
        self.config = model.config
        self.num_samples = num_samples
        self.sampler = sampler
        self.backend = backend
        self.generator = torch.Generator().manual_seed(seed)
        self._end_to_end = EndToEnd(self.model)
        self._onnx: OnnxForecaster | None = None
        if backend == "onnx":
            if onnx_path is None:
                onnx_path = Path(tempfile.mkdtemp(prefix="agcnn-")) / "model.onnx"
                export_onnx(self.model, onnx_path, num_samples)
            self._onnx = OnnxForecaster(onnx_path)
        self._tracks: dict[Hashable, deque] = {}
        self._last_timestamp: float | None = None

    @classmethod
    def from_checkpoint(cls, name_or_path: str | os.PathLike = DEFAULT_MODEL, **kwargs) -> Predictor:
        """Load a checkpoint file, or a shipped model by name (``zara1-probabilistic``); default ``DEFAULT_MODEL``."""
        model, metadata = load_checkpoint(name_or_path)
        return cls(model, metadata, **kwargs)

    @property
    def probabilistic(self) -> bool:
        return self.config.head == "probabilistic"

    def predict(self, histories: np.ndarray | torch.Tensor) -> Prediction:
        """Forecast one scene from (N, T_obs, 2) absolute observed positions."""
        array = np.asarray(histories, dtype=np.float32)
        if array.ndim != 3 or array.shape[1:] != (self.config.obs_len, 2):
            raise ValueError(f"histories must be (N, {self.config.obs_len}, 2), got {array.shape}")
        if array.shape[0] == 0:
            raise ValueError("histories holds no pedestrian")
        if not np.isfinite(array).all():
            raise ValueError("histories contain non-finite positions")
        obs = torch.from_numpy(array)
        normal = None
        if self.probabilistic:
            shape = (self.config.pred_len, obs.shape[0], 2)
            normal = standard_normal(self.num_samples, shape, self.sampler, self.generator)
        if self._onnx is not None:
            outputs = self._onnx.run(array, None if normal is None else normal.numpy())
        else:
            with torch.inference_mode():
                result = self._end_to_end(obs, normal)
            outputs = [t.numpy() for t in (result if normal is not None else (result,))]
        if not self.probabilistic:
            return Prediction(point=outputs[0])
        point, samples, raw = outputs
        return Prediction(point=point, samples=samples, raw=raw, step_correlation=self.config.step_correlation,
                          position_scale=self.config.position_scale)

    # --- streaming -------------------------------------------------------------------------

    def update(self, timestamp: float, detections: Mapping[Hashable, tuple[float, float]]) -> dict[Hashable, Prediction]:
        """Add one sensor frame of tracked positions and forecast every track with enough history.

        Policy: a track is predicted once it has ``obs_len`` consecutive frames;
        a younger track is kept, but neither predicted nor used as a neighbour
        (the model needs a full history for every node of the graph). A track
        missing from a frame is dropped: if it comes back it starts a new history,
        since the model assumes one observation per step. So memory is bounded by
        the live tracks × ``obs_len``. Timestamps must strictly increase and
        positions be finite; a rejected frame changes nothing.

        Returns {track_id: Prediction} for the predicted tracks, fields as in
        ``predict`` with N = 1.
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
            xy = np.asarray(position, dtype=np.float32).reshape(-1)
            if xy.shape != (2,) or not np.isfinite(xy).all():
                raise ValueError(f"track {track_id!r}: position must be two finite numbers, got {position!r}")
            parsed[track_id] = xy
        self._last_timestamp = timestamp
        for gone in [t for t in self._tracks if t not in parsed]:
            del self._tracks[gone]
        for track_id, xy in parsed.items():
            self._tracks.setdefault(track_id, deque(maxlen=self.config.obs_len)).append(xy)
        ready = [t for t, h in self._tracks.items() if len(h) == self.config.obs_len]
        if not ready:
            return {}
        scene = self.predict(np.array([self._tracks[t] for t in ready]))
        return {track_id: scene.track(i) for i, track_id in enumerate(ready)}

    def reset(self) -> None:
        """Forget every track and the last timestamp."""
        self._tracks.clear()
        self._last_timestamp = None
