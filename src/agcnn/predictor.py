"""Inference API for one scene at a time: ``Predictor.predict`` and the streaming ``Predictor.update``.

Both backends run the same end-to-end graph (``export.EndToEnd``: float64 world positions in,
re-centring, graph construction, network, sampling transform, float64 positions out): PyTorch
eager, or ONNX Runtime on the exported file (faster on a vehicle CPU).

The ONNX Runtime path calls no PyTorch per call: its standard normals come from numpy
(``NumpyGenerator``, ``numpy_normal``), inputs are converted once (a float64 array is used as
given), the finiteness of the input and of the whole forecast is one number the graph computes
(``EndToEnd``'s ``check``; each number is tested only when it is not finite), and per-track
results are built only when read (``Forecasts``). The ``qmc`` sampler draws with PyTorch on
either backend. Large crowds: where ``graph.sparse_applies`` picks the sparse graph (NPA models
above ``graph.SPARSE_ABOVE`` pedestrians) the ONNX backend runs the PyTorch graph instead, since the
exported file holds the dense graph, quadratic in N; the numpy normals stay the same.

Guarantees: inputs must be real, finite numbers of the documented shape (``InputError``
otherwise); a forecast that is not finite is never returned (``NonFiniteForecastError`` from
``predict``; ``update`` leaves such a track out and lists it in ``Forecasts.non_finite``).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import warnings
from collections.abc import Hashable, Iterator, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from itertools import chain
from operator import attrgetter
from pathlib import Path

import numpy as np
import torch

from .checkpoint import DEFAULT_MODEL, load_checkpoint, weights_digest
from .export import COVARIANCE_LIMIT, FLOAT64, EndToEnd, OnnxForecaster, export_onnx
from .forecast import effective_sampler
from .gaussian import (
    SAMPLERS,
    StepGaussians,
    position_covariance,
    quantizer,
    region_radius2,
    standard_normal,
    tail_mixture_nll,
)
from .graph import sparse_applies
from .model import AttentionalGCNN, ModelConfig

BACKENDS = ("torch", "onnx")
NOISE = ("torch", "numpy")  # where the standard normals come from (``Predictor(noise=...)``)
DEFAULT_TIME_STEP = 0.4  # seconds per model step of the ETH/UCY models, for checkpoints without "time_step"
# m or s: input whose float type spaces its numbers wider than this was rounded before it came (float32: beyond
# 131 km or 36 h; a UTM northing is 0.5 m apart, Unix time 128 s)
ROUNDING_LIMIT = 1e-2
LARGEST_SECONDS = 1e11  # a timestamp above this (the year 5138 as Unix time) is in ms, µs or ns, not seconds


class InputError(ValueError):
    """Histories, timestamps or detections that are not real finite numbers of the documented shape."""


class NonFiniteForecastError(ValueError):
    """The network's forecast (path, samples or covariances) is not finite for some pedestrians."""


JUMP_SLACK = 0.5  # meters of detection noise a track's jump may add to what ``max_speed`` allows


class TrackJumpWarning(UserWarning):
    """``Predictor.update``: a track's new detection lies further from its last one than ``max_speed`` allows (a
    tracker reusing an id for another person), so that track restarted from the new detection."""


class GapWarning(UserWarning):
    """``Predictor.update``: a frame came more than ``max_gap`` after the previous one, so every track restarted."""


class RoundedInputError(InputError):
    """Positions or timestamps in a float type too narrow for them: they were rounded before they came."""


BOOLS = frozenset((bool, np.bool_))  # what numpy would silently turn into 0.0 or 1.0 inside a position
PLAIN = frozenset((float, int))  # Python numbers: exact in float64
SEQUENCES = frozenset((tuple, list))
ARRAYS, FLOAT64_ONLY, DTYPE = frozenset((np.ndarray,)), frozenset((FLOAT64,)), attrgetter("dtype")


def _check_rounding(value: np.ndarray, what: str) -> None:
    """Refuse positions in a float type narrower than float64 that spaces them wider than ``ROUNDING_LIMIT``."""
    if value.dtype.kind == "f" and value.dtype.itemsize < 8 and value.size:
        largest = np.maximum(value.max(), -value.min())  # NaN if any is NaN: the finiteness checks say that
        if math.isfinite(largest) and np.spacing(largest) > ROUNDING_LIMIT:
            raise RoundedInputError(f"{what} came as {value.dtype}: at {float(largest):.0f} m from the origin its "
                                    f"numbers are {float(np.spacing(largest)):.3g} m apart, so they were rounded "
                                    "before they came; pass float64 (world coordinates such as UTM need it)")


def _check_numbers(value: list | tuple, what: str) -> None:
    """Refuse a bool, or a rounded narrow float, anywhere in nested tuples and lists (numpy arrays and torch tensors
    among them): numpy would turn True into 1.0, and a float32 among float64 numbers into float64 without a trace.
    Python numbers pass in two C-level set builds (the usual frame of (x, y) tuples)."""
    containers = set(map(type, value))
    if containers <= PLAIN or (containers <= SEQUENCES and set(map(type, chain.from_iterable(value))) <= PLAIN):
        return
    if containers == ARRAYS and set(map(DTYPE, value)) == FLOAT64_ONLY:  # rows of float64 arrays
        return
    for item in value:
        kind = type(item)
        if kind in BOOLS:
            raise InputError(f"{what} must hold real numbers, got a bool in {value!r}")
        if kind in SEQUENCES:
            _check_numbers(item, what)
        elif kind is np.ndarray or isinstance(item, (np.floating, torch.Tensor)):
            try:
                item = item.detach().cpu().numpy() if isinstance(item, torch.Tensor) else np.asarray(item)
            except (TypeError, RuntimeError) as error:  # a bfloat16 or complex-only tensor numpy cannot hold
                raise InputError(f"{what} is not an array of numbers: {error}") from None
            if item.dtype.kind == "b":
                raise InputError(f"{what} must hold real numbers, got a bool in {value!r}")
            _check_rounding(item, what)


def real_array(value, what: str) -> np.ndarray:
    """Positions ``value`` (m) as a float64 array (a float64 ndarray as it is, never written to); refuses bool
    (anywhere inside nested tuples and lists too), complex, text and ragged input, and positions in a narrower
    float type that spaces them wider than 1 cm (``RoundedInputError``: float32 is 0.5 m apart at a UTM northing)."""
    if type(value) is not np.ndarray:
        if isinstance(value, torch.Tensor):
            value = value.detach().cpu().numpy()
        elif type(value) in SEQUENCES:
            _check_numbers(value, what)
        try:
            value = np.asarray(value)
        except (ValueError, TypeError) as error:
            raise InputError(f"{what} is not an array of numbers: {error}") from None
    if value.dtype is FLOAT64:  # the usual case, decided without a numpy call
        return value
    if value.dtype.kind not in "iuf":
        raise InputError(f"{what} must hold real numbers, got dtype {value.dtype}")
    _check_rounding(value, what)
    return value.astype(np.float64)


def all_finite(array: np.ndarray) -> bool:
    """Whether every number of ``array`` is finite: one sum (NaN and inf reach it), the elementwise test
    only when the sum is not finite (it may overflow from large finite numbers)."""
    return math.isfinite(array.sum()) or bool(np.isfinite(array).all())


class NumpyGenerator:
    """The random source of the numpy draws: ``np.random.Generator(np.random.PCG64(seed))`` behind
    ``torch.Generator``'s seeding methods, so code that reseeds ``Predictor.generator`` works on both."""

    def __init__(self, seed: int = 0):
        self.manual_seed(seed)

    def manual_seed(self, seed: int) -> NumpyGenerator:
        self.rng = np.random.Generator(np.random.PCG64(seed))
        return self

    def get_state(self) -> Mapping:
        return self.rng.bit_generator.state

    def set_state(self, state: Mapping) -> NumpyGenerator:
        self.rng.bit_generator.state = state
        return self


def numpy_normal(rng: np.random.Generator, num_samples: int, shape: tuple[int, ...], sampler: str,
                 design: np.ndarray | None = None) -> np.ndarray:
    """float32 standard normals for ``shape`` (T, N, 2), drawn by numpy with the distributions of
    ``gaussian.standard_normal`` (other numbers than PyTorch's for the same seed), in the smallest shape
    that broadcasts to (K, T, N, 2) (``export.EndToEnd`` expands it):

    ``mc``: (K, T, N, 2) independent draws, ``rng.standard_normal(..., dtype=float32)``;
    ``quantized``: (K, 1, 1, 2), the (K, 2) ``design`` (``gaussian.quantizer(K)``, float64) turned by one
    angle 2π·``rng.random()`` in float64: (cos·x − sin·y, sin·x + cos·y), one design for the whole scene;
    ``design``: (K, 1, 1, 2), the model's fitted (K, 2) ``design`` as it is (no draw at all).
    """
    if sampler == "mc":
        return rng.standard_normal((num_samples, *shape), dtype=np.float32)
    if sampler == "quantized":
        if design is None or design.shape != (num_samples, 2):
            raise ValueError(f"the quantized sampler needs its ({num_samples}, 2) design")
        angle = 2 * math.pi * rng.random()
        cos, sin = math.cos(angle), math.sin(angle)
        turned = design @ np.array([[cos, sin], [-sin, cos]])
        return turned.astype(np.float32).reshape(num_samples, *([1] * (len(shape) - 1)), 2)
    if sampler == "design":
        if design is None or design.shape != (num_samples, 2):
            raise ValueError(f"the design sampler needs its ({num_samples}, 2) design")
        return design.astype(np.float32).reshape(num_samples, *([1] * (len(shape) - 1)), 2)
    raise ValueError(f"numpy draws exist for the mc, quantized and design samplers, not {sampler!r}")


@dataclass
class Prediction:
    """Forecast of one scene (or one track), world frame, meters, float64.

    ``point`` (N, T_pred, 2): the deterministic path, or the most-likely (μ) path.
    Probabilistic head only: ``samples`` (K, N, T_pred, 2) and ``raw`` (T_pred, N, 5)
    Gaussian parameters of each step's displacement (or, for ``uncertainty="positions"``, of each
    position around the μ path), from which ``step_cov`` and ``position_cov`` (N, T_pred, 2, 2) are
    derived. For step Gaussians the position at step t is the sum of the step displacements, so its
    covariance is the running sum of the step covariances when the steps are independent, and
    includes their cross terms when the model's ``step_correlation`` is not 0 (as the samples do); a
    recalibrated model's
    ``position_scale`` multiplies it per step. ``position_log_density`` scores points under each
    position's forecast density: N(point, position_cov), or with a fitted ``position_tail`` (ε, k) the
    mixture (1 − ε) N(point, position_cov) + ε N(point, k² position_cov); the samples stay the core's.
    Streaming only: ``timestamps`` (T_pred,) of the forecast steps, and ``coasted``: the
    track was not detected in this frame, its history since its last detection (at most
    ``max_gap`` seconds) continues at its last velocity. The covariances are computed when
    first read; a track's (``track``) are its rows of its scene's, computed once for the scene.
    """

    point: np.ndarray
    samples: np.ndarray | None = None
    raw: np.ndarray | None = None
    step_correlation: float = 0.0  # the model's AR(1) correlation of the steps (``ModelConfig.step_correlation``)
    position_scale: tuple[float, ...] | None = None  # per-step factors of position_cov (``ModelConfig.position_scale``)
    uncertainty: str = "steps"  # ``raw`` describes each step's displacement, or each position (``ModelConfig.uncertainty``)
    timestamps: np.ndarray | None = None
    coasted: bool = False
    position_tail: tuple[float, float] | None = None  # (weight, scale) of the heavy tail (``ModelConfig.position_tail``)
    scene_row: tuple[Prediction, int] | None = field(default=None, repr=False, compare=False)  # set by ``track``

    def _scene_rows(self, name: str) -> np.ndarray | None:
        scene, row = self.scene_row  # type: ignore[misc]
        value = getattr(scene, name)
        return None if value is None else value[row : row + 1]

    @cached_property
    def step_mean(self) -> np.ndarray | None:
        return None if self.raw is None else self.raw[..., :2].swapaxes(0, 1)

    @cached_property
    def _gaussians(self) -> StepGaussians | None:
        return None if self.raw is None else StepGaussians.from_raw(torch.from_numpy(self.raw))

    @cached_property
    def step_cov(self) -> np.ndarray | None:
        if self.scene_row is not None:
            return self._scene_rows("step_cov")
        if self._gaussians is None or self.uncertainty == "positions":
            return None
        return self._gaussians.covariance().numpy().swapaxes(0, 1)

    @cached_property
    def position_cov(self) -> np.ndarray | None:
        if self.scene_row is not None:
            return self._scene_rows("position_cov")
        if self._gaussians is None:
            return None
        if self.uncertainty == "positions":
            cov = self._gaussians.covariance().numpy().swapaxes(0, 1)
        else:
            cov = position_covariance(self._gaussians, self.step_correlation).numpy().swapaxes(0, 1)
        return cov if self.position_scale is None else cov * np.asarray(self.position_scale)[:, None, None]

    def region_radius2(self, probability: float = 1 - math.exp(-2)) -> float:
        """Squared Mahalanobis radius (under ``position_cov``) of the region that holds ``probability`` of each
        position's forecast density: 4 for Gaussians and 86.5 %, wider with a fitted ``position_tail``."""
        return region_radius2(probability, self.position_tail)

    def position_log_density(self, points: np.ndarray) -> np.ndarray:
        """(N, T_pred) log-density of world points (N, T_pred, 2) under each pedestrian's forecast position
        density at each step (see the class docstring); float64."""
        cov = self.position_cov
        if cov is None:
            raise ValueError("a deterministic forecast has no density")
        points = np.asarray(points, dtype=np.float64)
        if points.shape != self.point.shape:
            raise ValueError(f"points must have the forecast's shape {self.point.shape}, got {points.shape}")
        residual, covariance = torch.from_numpy(points - self.point), torch.from_numpy(cov.astype(np.float64))
        return -tail_mixture_nll(residual, covariance, self.position_tail).numpy()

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
        """The part of a scene prediction that belongs to pedestrian ``index`` (its covariances are its rows
        of the scene's)."""
        return Prediction(
            point=self.point[index : index + 1],
            samples=None if self.samples is None else self.samples[:, index : index + 1],
            raw=None if self.raw is None else self.raw[:, index : index + 1],
            step_correlation=self.step_correlation,
            position_scale=self.position_scale,
            uncertainty=self.uncertainty,
            position_tail=self.position_tail,
            timestamps=timestamps,
            coasted=coasted,
            scene_row=(self, index),
        )


class Forecasts(Mapping):
    """``Predictor.update``'s result: a read-only mapping {track_id: Prediction (N = 1, with ``timestamps``)}
    of every track forecast in this frame, each built when first read, plus ``timestamps`` (T_pred,) of the
    forecast steps and ``non_finite``: the ids of the tracks whose forecast was not finite, left out (never
    returned as NaN or inf). ``scene`` holds every forecast track's arrays at once (rows ``rows`` of it
    belong to ``ids``, in that order), for callers that want them vectorised."""

    def __init__(self, timestamps: np.ndarray, scene: Prediction | None = None, ids: tuple = (),
                 rows: np.ndarray | None = None, coasted: np.ndarray | None = None, non_finite: tuple = ()):
        self.timestamps, self.scene, self.ids, self.non_finite = timestamps, scene, ids, non_finite
        self.rows = np.arange(len(ids)) if rows is None else rows
        self.coasted = np.zeros(len(ids), dtype=bool) if coasted is None else coasted  # (len(scene),)
        self._index = dict(zip(ids, self.rows.tolist(), strict=True))
        self._built: dict[Hashable, Prediction] = {}

    def __getitem__(self, track_id: Hashable) -> Prediction:
        if track_id not in self._built:
            row = self._index[track_id]
            assert self.scene is not None
            self._built[track_id] = self.scene.track(row, self.timestamps, bool(self.coasted[row]))
        return self._built[track_id]

    def __contains__(self, track_id: object) -> bool:
        return track_id in self._index

    def __iter__(self) -> Iterator[Hashable]:
        return iter(self.ids)

    def __len__(self) -> int:
        return len(self.ids)

    def __repr__(self) -> str:
        return f"Forecasts({list(self.ids)!r}, non_finite={self.non_finite!r})"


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
    rows = np.arange(len(xy))[:, None]
    return np.where(inside[..., None], _blend(times, lo, hi, query, xy[rows, lo], xy[rows, hi]), np.nan)


def _blend(times: np.ndarray, lo: np.ndarray, hi: np.ndarray, query: np.ndarray, at_lo: np.ndarray,
           at_hi: np.ndarray) -> np.ndarray:
    """Linear interpolation at ``query`` between the positions ``at_lo`` and ``at_hi`` (..., 2) detected at the frames
    ``lo`` and ``hi`` (the shape of ``query``); the earlier one where both frames are one."""
    span = times[hi] - times[lo]
    weight = np.where(span > 0, (query - times[lo]) / np.where(span > 0, span, 1.0), 0.0)[..., None]
    return (1.0 - weight) * at_lo + weight * at_hi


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
    a warning); ``max_gap``: the longest a track may go undetected (seconds) and still be bridged;
    ``max_speed``: the fastest (m/s) a track may move between two of its detections and stay one walker (a faster
    jump restarts it, with a ``TrackJumpWarning``: a tracker reusing an id).

    ``noise``: where the standard normals come from, ``"torch"`` (``gaussian.standard_normal`` on a
    ``torch.Generator``: the evaluator's draws for the same seed) or ``"numpy"`` (``numpy_normal`` on a
    ``NumpyGenerator``: no PyTorch per call, same distributions, other numbers); default numpy on the ONNX
    backend, torch otherwise and for ``qmc``. ``generator`` is the one in use, seeded with ``seed``; both
    kinds take ``manual_seed``, ``get_state`` and ``set_state``. Same seed and noise: same forecast on
    either backend.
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
        noise: str | None = None,
        max_speed: float = 10.0,
    ):
        if sampler is not None and sampler not in SAMPLERS:
            raise ValueError(f"unknown sampler {sampler!r}; choose from {SAMPLERS}")
        # None: the model's own (ModelConfig.sampler); a fitted design of another count: the quantized design
        sampler = effective_sampler(model.config, num_samples, sampler)
        if backend not in BACKENDS:
            raise ValueError(f"unknown backend {backend!r}; choose from {BACKENDS}")
        noise = noise or ("numpy" if backend == "onnx" and sampler != "qmc" else "torch")
        if noise not in NOISE:
            raise ValueError(f"unknown noise {noise!r}; choose from {NOISE}")
        if noise == "numpy" and sampler == "qmc":
            raise ValueError("the qmc sampler draws with PyTorch's Sobol engine: use noise='torch'")
        self.model = model.eval()
        self.metadata = metadata or {}
        self.config = model.config
        self.num_samples = num_samples
        self.sampler = sampler
        self.backend = backend
        self.noise = noise
        self.generator: torch.Generator | NumpyGenerator = (
            NumpyGenerator(seed) if noise == "numpy" else torch.Generator().manual_seed(seed))
        # numpy draws: one per pedestrian for a head of position Gaussians (EndToEnd uses the first step's)
        self._normal_steps = 1 if self.config.uncertainty == "positions" else self.config.pred_len
        self._design = (quantizer(num_samples).double().numpy()
                        if noise == "numpy" and sampler == "quantized" and self.probabilistic else None)
        if sampler == "design" and self.probabilistic:  # the model's fitted points (effective_sampler checked them)
            self._design = np.asarray(self.config.sample_design, dtype=np.float64)
        self._time_step = time_step if time_step is not None else self.metadata.get("time_step")
        for name, value, unit in (("time_step", self._time_step, "seconds"), ("max_gap", max_gap, "seconds"),
                                  ("max_speed", max_speed, "m/s")):
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))
                                      or not 0 < value < math.inf):
                raise ValueError(f"{name} must be a positive finite number of {unit}, got {value!r}")
        self.max_gap = float(max_gap)
        self.max_speed = float(max_speed)
        self._end_to_end = EndToEnd(self.model, checked=True, heading_frame=sampler == "design")
        self._onnx: OnnxForecaster | None = None
        if backend == "onnx":
            if onnx_path is None:  # the session holds the model once loaded: the file goes again at once
                with tempfile.TemporaryDirectory(prefix="agcnn-") as folder:
                    path = export_onnx(self.model, Path(folder) / "model.onnx", num_samples,
                                       heading_frame=sampler == "design")
                    self._onnx = OnnxForecaster(path)
            else:
                self._onnx = OnnxForecaster(onnx_path)
                self._check_onnx_file(Path(onnx_path))
        self._state = _Tracks()

    def _check_onnx_file(self, path: Path) -> None:
        """Refuse an ONNX file exported from another model (its config or weights digest differ, or it lacks them),
        one that reads its draws in another way than ``sampler`` gives them, and one that does not compute this
        model's forecast or flag a non-finite input (``_probe_onnx_file``)."""
        assert self._onnx is not None
        written, digest = self._onnx.metadata.get("agcnn.model_config"), self._onnx.metadata.get("agcnn.weights_sha256")
        if written is None or digest is None:
            raise ValueError(f"{path} lacks agcnn's metadata (agcnn.model_config, agcnn.weights_sha256): it was not "
                             "written by agcnn export, or its metadata was removed; export this model (agcnn export) "
                             "or pass its own file")
        ours = self.config.to_dict()  # as configs: a file written before a field existed has that field's default
        try:
            theirs = ModelConfig(**json.loads(written)).to_dict()
        except (TypeError, ValueError, RecursionError) as error:
            raise ValueError(f"{path}: its agcnn.model_config is not a model config ({error})") from None
        differ = sorted(k for k in ours if ours[k] != theirs[k])
        if differ:
            raise ValueError(f"{path} was exported from another model: its agcnn.model_config differs in "
                             f"{', '.join(differ[:6])}; export this model (agcnn export) or pass its own file")
        if digest != weights_digest(self.model.state_dict()):
            raise ValueError(f"{path} holds other weights than this model (agcnn.weights_sha256 differs): it was "
                             "exported from another checkpoint; export this one or pass its own file")
        if self.probabilistic and self._onnx.scene_design != (self.sampler == "design"):
            reads = ("a fitted design's points, one (K, 1, 1, 2) set per scene read in each pedestrian's heading "
                     "frame" if self._onnx.scene_design else "standard normals in the world frame")
            raise ValueError(f"{path} reads {reads}; the {self.sampler!r} sampler gives "
                             f"{'the design' if self.sampler == 'design' else 'other draws'}: export the file for "
                             f"this sampler (export_onnx(..., heading_frame={self.sampler == 'design'})) or use "
                             "the sampler it was exported for")
        self._probe_onnx_file(path)

    def _probe_onnx_file(self, path: Path) -> None:
        """Run a file from disk and this model on one probe scene, and refuse the file unless its outputs are this
        model's (within float32 rounding) and its ``check`` flags a non-finite input: metadata can be copied onto
        altered weights or another graph, and ``predict`` trusts ``check`` to show a forecast finite."""
        assert self._onnx is not None
        steps = np.arange(self.config.obs_len, dtype=np.float64)[:, None]
        probe = np.stack([[1.0, 2.0] + 0.4 * steps * [1.0, 0.1], [4.0, 1.0] + 0.3 * steps * [-0.2, 1.0],
                          [6.0, 5.0] + 0.02 * steps * [1.0, 1.0]])  # three walkers, one nearly standing: (3, T_obs, 2)
        normal = None
        if self._onnx.scene_design and self._design is not None:  # the design sampler's file (checked above)
            normal = self._design.astype(np.float32).reshape(-1, 1, 1, 2)
        elif self.probabilistic:
            normal = np.random.default_rng(0).standard_normal((self.num_samples, self.config.pred_len, 3, 2),
                                                              dtype=np.float32)
        outputs, check = self._onnx.run_checked(probe, normal)
        with torch.inference_mode():
            *expected, _ = self._end_to_end(torch.from_numpy(probe), None if normal is None else torch.from_numpy(normal))
        for name, got, want in zip(("path", "samples", "raw"), outputs, expected):
            want = want.numpy()
            if got.shape != want.shape or not np.allclose(got, want, rtol=1e-4, atol=1e-3):
                gap = float(np.max(np.abs(got - want))) if got.shape == want.shape else math.inf
                raise ValueError(f"{path} does not compute this model's forecast: on a probe scene its {name} differs "
                                 f"by {gap:.3g} (other weights or another graph under this model's metadata); "
                                 "export this model (agcnn export) or pass its own file")
        if check is not None:  # a file written before check existed has none: predict then tests every number
            broken = probe.copy()
            broken[0, 0, 0] = math.nan
            flagged = self._onnx.run_checked(broken, normal)[1]
            if flagged is not None and math.isfinite(flagged):
                raise ValueError(f"{path}: its check output is finite for a non-finite input, so it cannot show a "
                                 "forecast finite; export this model (agcnn export) or pass its own file")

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

    def draw_normal(self, count: int) -> np.ndarray | torch.Tensor:
        """The standard normals of one scene of ``count`` pedestrians, broadcastable to (K, T_pred, N, 2): what
        ``predict`` feeds the network for it (the next draw of this predictor's generator)."""
        if isinstance(self.generator, NumpyGenerator):
            return numpy_normal(self.generator.rng, self.num_samples, (self._normal_steps, count, 2), self.sampler,
                                self._design)
        design = None if self._design is None else torch.from_numpy(self._design)
        # the design points as they are (K, 1, 1, 2): what the heading-frame graph takes
        shape = (1, 1, 2) if self.sampler == "design" else (self.config.pred_len, count, 2)
        return standard_normal(self.num_samples, shape, self.sampler, self.generator, design)

    def _onnx_for(self, count: int) -> OnnxForecaster | None:
        """The ONNX session for a scene of ``count`` pedestrians, or None where PyTorch runs it (the torch
        backend; a crowd large enough for the sparse graph, which the exported file lacks)."""
        if self._onnx is None or sparse_applies(count, self.config.graph_kernel):
            return None
        return self._onnx

    def _forecast(self, histories: np.ndarray) -> tuple[Prediction, bool]:
        """The forecast of float64 histories (N, T_obs, 2), and whether the graph's ``check`` shows every number
        of them and of the forecast finite (False: not shown; the caller tests each number)."""
        normal = self.draw_normal(len(histories)) if self.probabilistic else None
        session = self._onnx_for(len(histories))
        if session is not None:
            outputs, check = session.run_checked(histories, None if normal is None else np.asarray(normal))
        else:
            contiguous = np.ascontiguousarray(histories)  # a reversed view has negative strides: torch needs a copy
            positions = torch.from_numpy(contiguous if contiguous.flags.writeable else contiguous.copy())
            with torch.inference_mode():
                *result, check_tensor = self._end_to_end(positions, None if normal is None else torch.as_tensor(normal))
            outputs, check = [t.numpy() for t in result], float(check_tensor)
        shown = check is not None and math.isfinite(check)
        if not self.probabilistic:
            return Prediction(point=outputs[0]), shown
        point, samples, raw = outputs
        return Prediction(point=point, samples=samples, raw=raw, step_correlation=self.config.step_correlation,
                          position_scale=self.config.position_scale, uncertainty=self.config.uncertainty,
                          position_tail=self.config.position_tail), shown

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
        if self._onnx_for(len(array)) is None and not all_finite(array):  # before the PyTorch graph (a k-d tree)
            raise InputError("histories contain non-finite positions")
        prediction, shown_finite = self._forecast(array)
        if shown_finite:
            return prediction
        if not all_finite(array):  # ONNX Runtime ran on it harmlessly; its check says which case this is
            raise InputError("histories contain non-finite positions")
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
        if isinstance(timestamp, np.floating) and np.spacing(abs(timestamp)) > ROUNDING_LIMIT:  # float32 Unix time
            raise RoundedInputError(f"timestamp {timestamp} came as {timestamp.dtype}, whose numbers there are "
                                    f"{float(np.spacing(abs(timestamp))):.3g} s apart: pass float64 seconds")
        timestamp = float(timestamp)
        if not math.isfinite(timestamp):
            raise InputError(f"timestamp {timestamp} is not finite")
        if abs(timestamp) > LARGEST_SECONDS:  # a Unix time in ms, µs or ns, or a clock since boot in ns past 100 s
            raise InputError(f"timestamp {timestamp:.6g} is not in seconds (it would be after the year 5000 as Unix "
                             "time): pass seconds, dividing milliseconds by 1e3, microseconds by 1e6 or nanoseconds "
                             "(ROS stamps) by 1e9")
        times = self._state.times
        if len(times) and timestamp <= times[-1]:
            raise InputError(
                f"timestamp {timestamp} is not after the previous frame's {times[-1]} (out of order or duplicate)")
        if not isinstance(detections, Mapping):
            raise InputError(f"detections must be a mapping {{track_id: (x, y)}}, got {type(detections).__name__}")
        ids = list(detections)
        try:
            xy = real_array(list(detections.values()), "detections") if ids else np.zeros((0, 2))
            ok = xy.shape == (len(ids), 2) and all_finite(xy)
        except InputError:
            ok = False
        if not ok:  # name the first bad track (error path only)
            for track_id, position in detections.items():
                try:
                    one = real_array(position, f"track {track_id!r}")
                except RoundedInputError:  # two real numbers, rounded by a narrow float type: say so
                    raise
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
        history = state.xy.copy() if not new_ids else np.concatenate(
            [state.xy, np.full((len(new_ids), state.xy.shape[1], 2), np.nan)])
        column = np.full((len(all_ids), 1, 2), np.nan)
        column[rows, 0] = xy
        _, last_seen = first_and_last(state.times, history)
        # a ten-thousandth of a step of tolerance, as for readiness: a max_gap of exactly the frame interval must not
        # depend on how the stamps round
        max_gap = self.max_gap + 1e-4 * self.time_step
        self._restart_jumps(timestamp, ids, rows, xy, history, last_seen, len(state.ids))
        if len(state.times) and timestamp - state.times[-1] > max_gap and len(state.ids):
            warnings.warn(GapWarning(
                f"frames came further apart than max_gap ({self.max_gap:g} s): every track restarts, as after a "
                "sensor blackout; if the sensor's frames are this far apart, construct the Predictor with a "
                "max_gap above its frame interval"), stacklevel=3)
        history[timestamp - last_seen > max_gap] = np.nan  # gone longer than a bridgeable gap: forgotten
        times = np.append(state.times, timestamp)
        history = np.concatenate([history, column], axis=1)
        # what a forecast can read: the history window and the detection before it (up to max_gap earlier); for a
        # track coasting since a detection up to max_gap ago, the step before that detection and the one before it
        # (before: the window alone, so with max_gap above it a coasting track lost its velocity or its forecast)
        span = max((self.config.obs_len - 1) * self.time_step, max_gap + self.time_step)
        keep_frames = times >= timestamp - span - max_gap
        history, times = history[:, keep_frames], times[keep_frames]
        alive = ~np.isnan(history[..., 0]).all(1)
        return _Tracks([t for t, a in zip(all_ids, alive) if a], times, history[alive])

    def _restart_jumps(self, timestamp: float, ids: list, rows: np.ndarray, xy: np.ndarray, history: np.ndarray,
                       last_seen: np.ndarray, known: int) -> None:
        """Forget, in ``history``, the earlier detections of every track whose new detection ``xy`` lies more than
        ``max_speed`` × the time since its last one (+ ``JUMP_SLACK`` of detection noise) from it: another person
        under a reused id, who starts afresh. ``rows``: each detection's track row; rows from ``known`` on are new."""
        old = np.flatnonzero(rows < known)
        if not len(old):
            return
        tracks = rows[old]
        seen = ~np.isnan(history[tracks, :, 0])  # (k, F)
        last = history[tracks, seen.shape[1] - 1 - seen[:, ::-1].argmax(1)]  # (k, 2): NaN for a track never seen
        reach = self.max_speed * (timestamp - last_seen[tracks]) + JUMP_SLACK
        jumped = np.linalg.norm(xy[old] - last, axis=1) > reach  # False where ``last`` is NaN
        if not jumped.any():
            return
        history[tracks[jumped]] = np.nan
        named = [ids[i] for i in old[jumped][:5].tolist()]
        warnings.warn(TrackJumpWarning(
            f"track(s) {named}{' …' if jumped.sum() > 5 else ''} moved faster than max_speed ({self.max_speed:g} "
            "m/s) since their last detection: restarted as new walkers (a tracker reusing an id for another person?)"),
            stacklevel=4)

    def _histories(self, state: _Tracks, timestamp: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rows of the tracks ready to forecast, their (N, T_obs, 2) histories on the model's time grid ending
        at ``timestamp``, and whether each was coasted."""
        step, obs_len = self.time_step, self.config.obs_len
        grid = timestamp - step * np.arange(obs_len - 1, -1, -1)
        first, last = first_and_last(state.times, state.xy)
        # a tolerance of a ten-thousandth of a step: Unix-time stamps summed frame by frame fall a few ulps short
        ready = np.nonzero((first <= grid[0] + 1e-4 * step) & (last > first))[0]
        xy, first, last = state.xy[ready], first[ready], last[ready]
        # the usual frame: a track detected at the frames around every grid time is interpolated between them with
        # the weights every such track shares (what ``interpolate`` gives it), and is not coasted
        times = state.times
        lo = (np.searchsorted(times, grid, side="right") - 1).clip(0)
        hi = np.searchsorted(times, grid, side="left").clip(max=len(times) - 1)
        values = _blend(times, lo, hi, grid, xy[:, lo], xy[:, hi])
        seen = ~np.isnan(values[..., 0]).any(1)
        if seen.all():
            return ready, values, last < timestamp
        rest = np.flatnonzero(~seen)
        values[rest] = self._gap_histories(times, xy[rest], first[rest], last[rest], grid)
        return ready, values, last < timestamp

    def _gap_histories(self, times: np.ndarray, xy: np.ndarray, first: np.ndarray, last: np.ndarray,
                       grid: np.ndarray) -> np.ndarray:
        """The (M, T_obs, 2) histories on ``grid`` of tracks with a missed detection around a grid time: a gap is
        interpolated between the detections on either side, and past the last one the track continues at its
        last velocity (coasted)."""
        step, obs_len = self.time_step, self.config.obs_len
        back = np.minimum(step, last - first)
        query = np.concatenate([np.maximum(grid[None], first[:, None]), np.stack([last - back, last], axis=1)], 1)
        values, ends = np.split(interpolate(times, xy, query), [obs_len], axis=1)  # clipped: float rounding
        # past the last detection (a missed detection, at most max_gap ago): continue at the last velocity
        velocity = (ends[:, 1] - ends[:, 0]) / back[:, None]
        coast = (grid[None] - last[:, None]).clip(0)[..., None]
        return np.where(coast > 0, ends[:, 1:2] + coast * velocity[:, None], values)

    def update(self, timestamp: float, detections: Mapping[Hashable, tuple[float, float]]) -> Forecasts:
        """Add one sensor frame {track_id: (x, y)} at ``timestamp`` (seconds) and forecast every track ready.

        Frames may come at any rate and with jitter: each track is resampled onto the model's time step
        (``time_step``) by linear interpolation on the timestamps, on a grid that ends at this frame. A
        track missed for up to ``max_gap`` seconds keeps its history (the gap is interpolated once it is
        seen again; until then it continues at its last velocity and its Prediction says ``coasted``); one
        missed for longer is dropped and starts afresh. A track is forecast once its detections cover
        ``(obs_len - 1) * time_step`` seconds; a younger one is kept, but neither forecast nor used as a
        neighbour. Memory is bounded by the live tracks × the frames of that span (or of ``max_gap`` and a step, if
        longer) plus ``max_gap``.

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
            return Forecasts(stamps)
        generator = self.generator.get_state()
        try:
            scene, shown_finite = self._forecast(histories)
        except BaseException:
            self.generator.set_state(generator)  # type: ignore[arg-type]  # the draws too: a retry gives the same
            raise
        finite = None if shown_finite else scene.finite()
        self._state = state
        ids = [state.ids[row] for row in ready.tolist()]
        if finite is None or finite.all():
            return Forecasts(stamps, scene, tuple(ids), coasted=coasted)
        rows = np.flatnonzero(finite)
        return Forecasts(stamps, scene, tuple(ids[i] for i in rows.tolist()), rows, coasted,
                         tuple(ids[i] for i in np.flatnonzero(~finite).tolist()))

    @property
    def tracks(self) -> dict[Hashable, int]:
        """{track_id: number of kept detections} of the live tracks."""
        counts = (~np.isnan(self._state.xy[..., 0])).sum(1)
        return {track_id: int(c) for track_id, c in zip(self._state.ids, counts)}

    def reset(self) -> None:
        """Forget every track and the last timestamp."""
        self._state = _Tracks()
