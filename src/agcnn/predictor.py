"""Inference API for one scene at a time: ``Predictor.predict`` and the streaming ``Predictor.update``.

Both backends run the same end-to-end graph (``export.EndToEnd``: float64 world positions in,
re-centring, graph construction, network, sampling transform, float64 positions out): PyTorch
eager, or ONNX Runtime on the exported file (faster on a vehicle CPU).

Guarantees: inputs must be real, finite numbers of the documented shape (``InputError``
otherwise); a forecast that is not finite is never returned (``NonFiniteForecastError`` from
``predict``; ``update`` leaves such a track out and lists it in ``Forecasts.non_finite``).
"""

from __future__ import annotations

import math
import os
import tempfile
import warnings
from collections.abc import Hashable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import torch

from .checkpoint import DEFAULT_MODEL, load_checkpoint
from .export import EndToEnd, OnnxForecaster, export_onnx
from .gaussian import SAMPLERS, StepGaussians, position_covariance, standard_normal
from .model import AttentionalGCNN

BACKENDS = ("torch", "onnx")
COVARIANCE_LIMIT = 1e37  # m², safely inside float32 (3.4e38): larger covariance bounds count as not finite
DEFAULT_TIME_STEP = 0.4  # seconds per model step of the ETH/UCY models, for checkpoints without "time_step"


class InputError(ValueError):
    """Histories, timestamps or detections that are not real finite numbers of the documented shape."""


class NonFiniteForecastError(ValueError):
    """The network's forecast (path, samples or covariances) is not finite for some pedestrians."""


def real_array(value, what: str) -> np.ndarray:
    """``value`` as a float64 array; refuses bool, complex, text and ragged input."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    try:
        array = np.asarray(value)
    except (ValueError, TypeError) as error:
        raise InputError(f"{what} is not an array of numbers: {error}") from None
    if array.dtype.kind not in "iuf":
        raise InputError(f"{what} must hold real numbers, got dtype {array.dtype}")
    return array.astype(np.float64)


@dataclass
class Prediction:
    """Forecast of one scene (or one track), world frame, meters, float64.

    ``point`` (N, T_pred, 2): the deterministic path, or the most-likely (μ) path.
    Probabilistic head only: ``samples`` (K, N, T_pred, 2) and ``raw`` (T_pred, N, 5)
    Gaussian parameters of each step's displacement, from which ``step_cov`` and
    ``position_cov`` (N, T_pred, 2, 2) are derived. The position at step t is the sum of
    the step displacements, so its covariance is the running sum of the step covariances
    when the steps are independent, and includes their cross terms when the model's
    ``step_correlation`` is not 0 (as the samples do); a recalibrated model's
    ``position_scale`` multiplies it per step.
    Streaming only: ``timestamps`` (T_pred,) of the forecast steps, and ``coasted``: the
    track was not detected in this frame, its history since its last detection (at most
    ``max_gap`` seconds) continues at its last velocity.
    """

    point: np.ndarray
    samples: np.ndarray | None = None
    raw: np.ndarray | None = None
    step_correlation: float = 0.0  # the model's AR(1) correlation of the steps (``ModelConfig.step_correlation``)
    position_scale: tuple[float, ...] | None = None  # per-step factors of position_cov (``ModelConfig.position_scale``)
    uncertainty: str = "steps"  # ``raw`` describes each step's displacement, or each position (``ModelConfig.uncertainty``)
    timestamps: np.ndarray | None = None
    coasted: bool = False

    @cached_property
    def step_mean(self) -> np.ndarray | None:
        return None if self.raw is None else self.raw[..., :2].swapaxes(0, 1)

    @cached_property
    def _gaussians(self) -> StepGaussians | None:
        return None if self.raw is None else StepGaussians.from_raw(torch.from_numpy(self.raw))

    @cached_property
    def step_cov(self) -> np.ndarray | None:
        if self._gaussians is None or self.uncertainty == "positions":
            return None
        return self._gaussians.covariance().numpy().swapaxes(0, 1)

    @cached_property
    def position_cov(self) -> np.ndarray | None:
        if self._gaussians is None:
            return None
        if self.uncertainty == "positions":
            cov = self._gaussians.covariance().numpy().swapaxes(0, 1)
        else:
            cov = position_covariance(self._gaussians, self.step_correlation).numpy().swapaxes(0, 1)
        return cov if self.position_scale is None else cov * np.asarray(self.position_scale)[:, None, None]

    def finite(self) -> np.ndarray:
        """(N,) whether every number of each pedestrian's forecast is finite, covariances included.

        The covariances are not computed for this: every entry of a step or position covariance is at
        most (Σ_t max σ_t)² times the largest ``position_scale`` (|ρ| ≤ 1, AR(1) weights ≤ 1), so a bound
        below ``COVARIANCE_LIMIT`` proves them finite in float32; a forecast above it counts as not finite.
        """
        ok = np.isfinite(self.point).all(axis=(1, 2))
        if self.samples is not None:
            ok &= np.isfinite(self.samples).all(axis=(0, 2, 3))
        if self.raw is not None:
            with np.errstate(all="ignore"):
                ok &= np.isfinite(self.raw).all(axis=(0, 2))
                spread = np.exp(self.raw[..., 2:4].astype(np.float64)).max(-1).sum(0) ** 2  # (N,)
                ok &= spread * max(self.position_scale or (1.0,)) < COVARIANCE_LIMIT
        return ok

    def track(self, index: int, timestamps: np.ndarray | None = None, coasted: bool = False) -> Prediction:
        """The part of a scene prediction that belongs to pedestrian ``index`` (derived covariances included)."""
        part = Prediction(
            point=self.point[index : index + 1],
            samples=None if self.samples is None else self.samples[:, index : index + 1],
            raw=None if self.raw is None else self.raw[:, index : index + 1],
            step_correlation=self.step_correlation,
            position_scale=self.position_scale,
            uncertainty=self.uncertainty,
            timestamps=timestamps,
            coasted=coasted,
        )
        for name in ("step_cov", "position_cov"):
            if name in self.__dict__ and self.__dict__[name] is not None:
                part.__dict__[name] = self.__dict__[name][index : index + 1]
        return part


class Forecasts(dict):
    """``Predictor.update``'s result: {track_id: Prediction} for every track forecast in this frame, plus
    ``timestamps`` (T_pred,) of the forecast steps and ``non_finite``: the ids of the tracks whose forecast
    was not finite, left out (never returned as NaN or inf)."""

    def __init__(self, items: dict, timestamps: np.ndarray, non_finite: tuple = ()):
        super().__init__(items)
        self.timestamps = timestamps
        self.non_finite = non_finite


def interpolate(times: np.ndarray, xy: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Linear interpolation of every track at its own query times, vectorised over tracks.

    ``times`` (F,) increasing frame timestamps; ``xy`` (M, F, 2) positions, NaN where a track has no
    detection; ``query`` (M, Q). Returns (M, Q, 2), NaN outside the span of a track's detections.
    """
    count = len(times)
    valid = ~np.isnan(xy[..., 0])
    index = np.arange(count)
    before = np.maximum.accumulate(np.where(valid, index, -1), axis=1)  # last detection at or before each frame
    after = np.minimum.accumulate(np.where(valid, index, count)[:, ::-1], axis=1)[:, ::-1]  # first at or after
    at_or_before = np.searchsorted(times, query, side="right") - 1
    at_or_after = np.searchsorted(times, query, side="left")
    lo = np.where(at_or_before >= 0, np.take_along_axis(before, at_or_before.clip(0), axis=1), -1)
    hi = np.where(at_or_after < count, np.take_along_axis(after, at_or_after.clip(max=count - 1), axis=1), count)
    inside = (lo >= 0) & (hi < count)
    lo, hi = lo.clip(0, count - 1), hi.clip(0, count - 1)
    span = times[hi] - times[lo]
    weight = np.where(span > 0, (query - times[lo]) / np.where(span > 0, span, 1.0), 0.0)[..., None]
    rows = np.arange(len(xy))[:, None]
    values = (1.0 - weight) * xy[rows, lo] + weight * xy[rows, hi]
    return np.where(inside[..., None], values, np.nan)


def first_and_last(times: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M,) time of each track's first and last detection in ``xy`` (M, F, 2); -inf for a track with none."""
    seen = ~np.isnan(xy[..., 0])
    if not seen.shape[1]:
        return np.full(len(xy), -np.inf), np.full(len(xy), -np.inf)
    any_seen = seen.any(1)
    first = np.where(any_seen, times[seen.argmax(1)], -np.inf)
    last = np.where(any_seen, times[seen.shape[1] - 1 - seen[:, ::-1].argmax(1)], -np.inf)
    return first, last


@dataclass
class _Tracks:
    """Streaming state: the kept frames' timestamps (F,) and every live track's detections (M, F, 2), NaN = missed."""

    ids: list = field(default_factory=list)
    times: np.ndarray = field(default_factory=lambda: np.zeros(0))
    xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 2)))


class Predictor:
    """A trained model ready for deployment; sampling, backend and streaming timing are fixed at construction.

    ``time_step``: seconds per model step (default: the checkpoint metadata's ``time_step``, else 0.4 s with
    a warning); ``max_gap``: the longest a track may go undetected (seconds) and still be bridged.
    """

    def __init__(
        self,
        model: AttentionalGCNN,
        metadata: dict | None = None,
        num_samples: int = 20,
        sampler: str | None = None,
        seed: int = 0,
        backend: str = "torch",
        onnx_path: str | os.PathLike | None = None,
        time_step: float | None = None,
        max_gap: float = 1.0,
    ):
        sampler = sampler or model.config.sampler  # None: the model's own (ModelConfig.sampler)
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
        self._time_step = time_step if time_step is not None else self.metadata.get("time_step")
        for name, value in (("time_step", self._time_step), ("max_gap", max_gap)):
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))
                                      or not 0 <= value < math.inf):
                raise ValueError(f"{name} must be a finite number of seconds, got {value!r}")
        if self._time_step == 0:
            raise ValueError("time_step must be positive")
        self.max_gap = float(max_gap)
        self._end_to_end = EndToEnd(self.model)
        self._onnx: OnnxForecaster | None = None
        if backend == "onnx":
            if onnx_path is None:
                onnx_path = Path(tempfile.mkdtemp(prefix="agcnn-")) / "model.onnx"
                export_onnx(self.model, onnx_path, num_samples)
            self._onnx = OnnxForecaster(onnx_path)
        self._state = _Tracks()

    @classmethod
    def from_checkpoint(cls, name_or_path: str | os.PathLike = DEFAULT_MODEL, **kwargs) -> Predictor:
        """Load a checkpoint file, or a shipped model by name (``zara1-probabilistic``); default ``DEFAULT_MODEL``."""
        model, metadata = load_checkpoint(name_or_path)
        return cls(model, metadata, **kwargs)

    @property
    def probabilistic(self) -> bool:
        return self.config.head == "probabilistic"

    @property
    def time_step(self) -> float:
        """Seconds per model step; 0.4 s (ETH/UCY) with a warning when neither argument nor checkpoint gives it."""
        if self._time_step is None:
            warnings.warn(f"the checkpoint metadata has no 'time_step'; assuming {DEFAULT_TIME_STEP} s (ETH/UCY)",
                          stacklevel=3)
            self._time_step = DEFAULT_TIME_STEP
        return float(self._time_step)

    def _forecast(self, histories: np.ndarray) -> Prediction:
        """The forecast of validated float64 histories (N, T_obs, 2), not yet checked for finiteness."""
        normal = None
        if self.probabilistic:
            shape = (self.config.pred_len, histories.shape[0], 2)
            normal = standard_normal(self.num_samples, shape, self.sampler, self.generator)
        if self._onnx is not None:
            outputs = self._onnx.run(histories, None if normal is None else normal.numpy())
        else:
            with torch.inference_mode():
                result = self._end_to_end(torch.from_numpy(histories), normal)
            outputs = [t.numpy() for t in (result if normal is not None else (result,))]
        if not self.probabilistic:
            return Prediction(point=outputs[0])
        point, samples, raw = outputs
        return Prediction(point=point, samples=samples, raw=raw, step_correlation=self.config.step_correlation,
                          position_scale=self.config.position_scale, uncertainty=self.config.uncertainty)

    def predict(self, histories: np.ndarray | torch.Tensor) -> Prediction:
        """Forecast one scene from (N, T_obs, 2) absolute observed positions (world frame, any origin).

        Raises ``InputError`` for input that is not (N, T_obs, 2) real finite numbers and
        ``NonFiniteForecastError`` when the forecast of any pedestrian is not finite.
        """
        array = real_array(histories, "histories")
        if array.ndim != 3 or array.shape[1:] != (self.config.obs_len, 2):
            raise InputError(f"histories must be (N, {self.config.obs_len}, 2), got {array.shape}")
        if array.shape[0] == 0:
            raise InputError("histories holds no pedestrian")
        if not np.isfinite(array).all():
            raise InputError("histories contain non-finite positions")
        prediction = self._forecast(array)
        bad = np.nonzero(~prediction.finite())[0]
        if len(bad):
            raise NonFiniteForecastError(
                f"the forecast of pedestrian(s) {bad.tolist()} of {len(array)} is not finite (inf or NaN in the "
                "path, samples or covariances): the input is far outside what the model was trained on, or its "
                "weights are broken")
        return prediction

    # --- streaming -------------------------------------------------------------------------

    def _parse_frame(self, timestamp: float, detections: Mapping[Hashable, tuple[float, float]]
                     ) -> tuple[float, list, np.ndarray]:
        if isinstance(timestamp, bool) or not isinstance(timestamp, (int, float, np.integer, np.floating)):
            raise InputError(f"timestamp must be a real number of seconds, got {timestamp!r}")
        timestamp = float(timestamp)
        if not math.isfinite(timestamp):
            raise InputError(f"timestamp {timestamp} is not finite")
        times = self._state.times
        if len(times) and timestamp <= times[-1]:
            raise InputError(
                f"timestamp {timestamp} is not after the previous frame's {times[-1]} (out of order or duplicate)")
        if not isinstance(detections, Mapping):
            raise InputError(f"detections must be a mapping {{track_id: (x, y)}}, got {type(detections).__name__}")
        ids = list(detections)
        try:
            xy = real_array(list(detections.values()), "detections") if ids else np.zeros((0, 2))
            ok = xy.shape == (len(ids), 2) and bool(np.isfinite(xy).all())
        except InputError:
            ok = False
        if not ok:  # name the first bad track (error path only)
            for track_id, position in detections.items():
                try:
                    one = real_array(position, f"track {track_id!r}")
                except InputError:
                    one = np.zeros(0)
                if one.shape != (2,) or not np.isfinite(one).all():
                    raise InputError(f"track {track_id!r}: position must be two finite real numbers, got {position!r}")
            raise InputError("detections must be two finite real numbers per track")
        return timestamp, ids, xy

    def _advance(self, timestamp: float, ids: list, xy: np.ndarray) -> _Tracks:
        """The state after this frame, built without touching the current one."""
        state = self._state
        index = {track_id: row for row, track_id in enumerate(state.ids)}
        new_ids = [t for t in ids if t not in index]
        all_ids = state.ids + new_ids
        index.update({t: len(state.ids) + i for i, t in enumerate(new_ids)})
        rows = np.array([index[t] for t in ids], dtype=np.int64)
        history = np.concatenate([state.xy, np.full((len(new_ids), state.xy.shape[1], 2), np.nan)])
        column = np.full((len(all_ids), 1, 2), np.nan)
        column[rows, 0] = xy
        _, last_seen = first_and_last(state.times, history)
        history[timestamp - last_seen > self.max_gap] = np.nan  # gone longer than a bridgeable gap: forgotten
        times = np.append(state.times, timestamp)
        history = np.concatenate([history, column], axis=1)
        keep_frames = times >= timestamp - (self.config.obs_len - 1) * self.time_step - self.max_gap
        history, times = history[:, keep_frames], times[keep_frames]
        alive = ~np.isnan(history[..., 0]).all(1)
        return _Tracks([t for t, a in zip(all_ids, alive) if a], times, history[alive])

    def _histories(self, state: _Tracks, timestamp: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rows of the tracks ready to forecast, their (N, T_obs, 2) histories on the model's time grid ending
        at ``timestamp``, and whether each was coasted."""
        step, obs_len = self.time_step, self.config.obs_len
        grid = timestamp - step * np.arange(obs_len - 1, -1, -1)
        first, last = first_and_last(state.times, state.xy)
        ready = np.nonzero((first <= grid[0] + 1e-9) & (last > first))[0]
        xy, first, last = state.xy[ready], first[ready], last[ready]
        back = np.minimum(step, last - first)
        query = np.concatenate([np.maximum(grid[None], first[:, None]), np.stack([last - back, last], axis=1)], 1)
        values, ends = np.split(interpolate(state.times, xy, query), [obs_len], axis=1)  # clipped: float rounding
        # past the last detection (a missed detection, at most max_gap ago): continue at the last velocity
        velocity = (ends[:, 1] - ends[:, 0]) / back[:, None]
        coast = (grid[None] - last[:, None]).clip(0)[..., None]
        values = np.where(coast > 0, ends[:, 1:2] + coast * velocity[:, None], values)
        return ready, values, last < timestamp

    def update(self, timestamp: float, detections: Mapping[Hashable, tuple[float, float]]) -> Forecasts:
        """Add one sensor frame {track_id: (x, y)} at ``timestamp`` (seconds) and forecast every track ready.

        Frames may come at any rate and with jitter: each track is resampled onto the model's time step
        (``time_step``) by linear interpolation on the timestamps, on a grid that ends at this frame. A
        track missed for up to ``max_gap`` seconds keeps its history (the gap is interpolated once it is
        seen again; until then it continues at its last velocity and its Prediction says ``coasted``); one
        missed for longer is dropped and starts afresh. A track is forecast once its detections cover
        ``(obs_len - 1) * time_step`` seconds; a younger one is kept, but neither forecast nor used as a
        neighbour. Memory is bounded by the live tracks × the frames of that span plus ``max_gap``.

        Timestamps must strictly increase and positions be two finite real numbers (``InputError``). A
        frame that is rejected, or whose inference raises, leaves the state exactly as it was, so it can be
        retried. Returns ``Forecasts``: {track_id: Prediction (N = 1, with ``timestamps``)}; tracks whose
        forecast is not finite are left out and listed in ``Forecasts.non_finite``.
        """
        timestamp, ids, xy = self._parse_frame(timestamp, detections)
        state = self._advance(timestamp, ids, xy)
        stamps = timestamp + self.time_step * np.arange(1, self.config.pred_len + 1)
        ready, histories, coasted = self._histories(state, timestamp)
        if not len(ready):
            self._state = state
            return Forecasts({}, stamps)
        generator = self.generator.get_state()
        try:
            scene = self._forecast(histories)
        except BaseException:
            self.generator.set_state(generator)  # the sampling draws too: a retry gives what this call would have
            raise
        finite = scene.finite()
        self._state = state
        out = {state.ids[row]: scene.track(i, stamps, bool(coasted[i]))
               for i, row in enumerate(ready) if finite[i]}
        return Forecasts(out, stamps, tuple(state.ids[row] for i, row in enumerate(ready) if not finite[i]))

    @property
    def tracks(self) -> dict[Hashable, int]:
        """{track_id: number of kept detections} of the live tracks."""
        counts = (~np.isnan(self._state.xy[..., 0])).sum(1)
        return {track_id: int(c) for track_id, c in zip(self._state.ids, counts)}

    def reset(self) -> None:
        """Forget every track and the last timestamp."""
        self._state = _Tracks()
