"""Export the whole positions → forecast path (graph construction included) to ONNX, and run it with ONNX Runtime."""

from __future__ import annotations

import json
import math
import os
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .checkpoint import weights_digest
from .forecast import effective_sampler, heading_frame_forecast, position_gaussians, scene_graph
from .gaussian import StepGaussians, apply_noise_factor, step_noise_factor
from .model import AttentionalGCNN

FLOAT64, FLOAT32 = np.dtype(np.float64), np.dtype(np.float32)  # native dtype objects, shared by native arrays
COVARIANCE_LIMIT = 1e37  # m², safely inside float32 (3.4e38): larger covariance bounds count as not finite


def scene_origin(positions: torch.Tensor) -> torch.Tensor:
    """(2,) the centroid of a scene's (N, T_obs, 2) positions at the last observed step, in their own dtype."""
    return positions[:, -1].mean(dim=0)


class EndToEnd(nn.Module):
    """One scene, no padding: world positions (N, T_obs, 2) float64 [and standard normals (K, T_pred, N, 2), or
    any shape that broadcasts to it: (K, 1, N, 2) for a head with ``uncertainty="positions"``, which uses one
    draw per pedestrian, or (K, 1, 1, 2) for the ``quantized`` design shared by a scene; ``heading_frame``: only
    (K, 1, 1, 2), the design points shared by the scene, read in each pedestrian's heading frame] →

    deterministic head: ``path`` (N, T_pred, 2) float64;
    probabilistic head: ``path`` (μ), ``samples`` (K, N, T_pred, 2) float64 and ``raw`` (T_pred, N, 5) float32
    Gaussian parameters;
    ``checked=True`` (the exported file, ``Predictor``): and last ``check``, a float64 scalar that is finite
    when every number of the input and the outputs is finite and the covariance bound of ``Prediction.finite``
    holds for the whole scene: the sum of every number, which NaN and inf reach (it may also overflow from huge
    finite numbers; the caller then tests each number), plus a log that is finite exactly when the bound holds. A
    design model's samples are path + F z: its sum takes F and the design in their place (finite float32 factors
    and points cannot make a float64 sample overflow).

    The scene is re-centred on ``scene_origin`` in float64 before anything becomes float32, and the origin is
    added back in float64: UTM-sized coordinates (10⁶ m, float32 spacing 0.5 m) keep their centimetres.
    """

    def __init__(self, model: AttentionalGCNN, checked: bool = False, heading_frame: bool | None = None):
        super().__init__()
        self.model = model
        self.checked = checked
        # the draws read in each pedestrian's heading frame (the fitted design's coupling); None: the model's own
        self.heading_frame = model.config.sampler == "design" if heading_frame is None else heading_frame
        if self.heading_frame and (model.config.frame != "heading" or model.config.uncertainty != "positions"):
            raise ValueError("draws read in the heading frame need a heading-frame model of position Gaussians")
        self.spread_limit = math.sqrt(COVARIANCE_LIMIT / max(model.config.position_scale or (1.0,)))  # on Σ_t max σ_t
        correlation = model.config.step_correlation
        # the AR(1) mixing of the sampling noise over steps, precomputed (ONNX has no Cholesky)
        self.noise_factor = step_noise_factor(model.config.pred_len, correlation) if correlation else None
        self.step_ones = torch.ones(model.config.pred_len, 1, 1)  # (T, 1, 1): spreads a (K, 1, ·, 2) draw over the steps
        scale = model.config.position_scale  # recalibration: samples spread √scale around the μ path
        self.sample_spread = None if scale is None else torch.tensor(scale).sqrt()[:, None]  # (T, 1)
        self.eval()  # the wrapper too: exporters restore the wrapper's mode, recursively

    def forward(self, positions: torch.Tensor, normal: torch.Tensor | None = None):
        positions = positions.double()
        origin = scene_origin(positions)
        local = (positions - origin).float()  # the only float64 → float32 step
        in_frame, frame = self.model.forward_in_frame(*scene_graph(self.model, local[None], None))
        last = local[:, -1][None]  # (1, N, 2)
        # draws read in each heading frame: the world outputs, the μ path and the samples from one set of factors
        forecast = heading_frame_forecast(in_frame[0], *frame) if self.heading_frame and frame else None
        raw = self.model.to_world(in_frame, frame)[0] if forecast is None else forecast.raw  # (T, N, 5)
        local_path = (last + (raw[..., :2].cumsum(0) if forecast is None else forecast.mean)).transpose(0, 1)
        path = local_path.double() + origin
        if normal is None:
            return (path, self._check(positions, path)) if self.checked else path
        if forecast is not None:  # the design points (K, 1, 1, 2), shared by the scene: one matrix product
            samples, factors = forecast.design_samples(normal.reshape(normal.shape[0], 2), path, self.sample_spread)
            # finite factors, design and path make finite samples (float32 numbers cannot overflow float64 here)
            outputs = (path, samples, raw)
            finite_terms: tuple[torch.Tensor, ...] = (factors, normal)
        else:
            # broadcasting, not an explicit expand (a dozen shape nodes in the ONNX graph), fills the (K, T, N, 2) draws
            if self.model.config.uncertainty == "positions":  # one latent per pedestrian, shared by the steps
                offsets = position_gaussians(raw).transform(normal[:, :1])  # (K, T, N, 2)
            else:
                if self.noise_factor is not None:  # the mixing over steps needs every step's draw
                    normal = apply_noise_factor(normal * self.step_ones, self.noise_factor)
                offsets = StepGaussians.from_raw(raw).transform(normal).cumsum(1)
            samples = (last[None] + offsets).transpose(1, 2)
            if self.sample_spread is not None:
                samples = local_path + self.sample_spread * (samples - local_path)
            outputs = (path, samples.double() + origin, raw)
            finite_terms = (outputs[1],)
        return (*outputs, self._check(positions, path, finite_terms, raw)) if self.checked else outputs

    def _check(self, positions: torch.Tensor, path: torch.Tensor, sample_terms: tuple[torch.Tensor, ...] = (),
               raw: torch.Tensor | None = None) -> torch.Tensor:
        """``sample_terms``: the samples, or the terms whose finiteness makes them finite (a design model's)."""
        # sums kept 1-element, not 0-d: the TorchScript exporter casts 0-d float64 arithmetic to float32
        total = lambda x: x.sum(dim=tuple(range(x.dim())), keepdim=True)  # noqa: E731
        check = total(positions) + total(path)
        if raw is not None:
            # every pedestrian's covariance entries are at most (Σ_t max σ_t)² · scale: bound them all at once;
            # the log is finite exactly when the bound holds (NaN above it, or for a NaN spread)
            spread = total(raw[..., 2:4].amax(dim=(1, 2)).double().exp())
            check = check + sum(total(term.double()) for term in sample_terms) + total(raw.double())
            check = check + (self.spread_limit - spread).log()
        return check.reshape(())


class NetworkOnly(nn.Module):
    """The network on a prebuilt graph: nodes (1, 2, T_obs, N), adjacency (1, T_obs, N, N) → raw (1, T_pred, N, 5)."""

    def __init__(self, model: AttentionalGCNN):
        super().__init__()
        self.model = model
        self.eval()

    def forward(self, nodes: torch.Tensor, adjacency: torch.Tensor) -> torch.Tensor:
        return self.model(nodes, adjacency)


def _export(module: nn.Module, args: tuple, path: str | os.PathLike, inputs: list[str], outputs: list[str],
            axes: dict) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # the TorchScript exporter needs no onnxscript
        torch.onnx.export(module, args, str(path), input_names=inputs, output_names=outputs, dynamic_axes=axes,
                          opset_version=17, dynamo=False)
    return path


def _describe(path: Path, model: AttentionalGCNN, heading_frame: bool, time_step: float | None) -> Path:
    """Write into the file's metadata what a caller without agcnn needs: ``agcnn.interface`` (inputs and outputs)
    and ``agcnn.model_config`` (JSON: the design points to feed a design model, its tail, its recalibration),
    ``agcnn.weights_sha256`` (``checkpoint.weights_digest`` of the weights: which model the file is);
    ``agcnn.time_step`` (seconds per step) when known. ONNX Runtime reads them as ``custom_metadata_map``."""
    import onnx

    config = model.config
    if config.head == "deterministic":
        interface = "positions (N, T_obs, 2) float64 world positions -> path (N, T_pred, 2) float64, check"
    else:
        quantized = ("agcnn's Predictor feeds it the K k-means centres of the 2-D standard normal, turned by one "
                     "random angle per scene, as (K, 1, 1, 2)")
        draws = ("the scene's design points (K, 1, 1, 2) float32: agcnn.model_config's sample_design"
                 if heading_frame else "standard normals (K, T_pred, N, 2) float32, or a shape that broadcasts"
                 + {"quantized": f"; for this sampler 'quantized' {quantized}",
                    # exported for another sample count than the fitted design's: its own points are not the draws
                    "design": "; not agcnn.model_config's sample_design (this file was exported for another sample "
                              f"count than the design's points, and reads its draws in the world frame): {quantized}",
                    }.get(config.sampler, ""))
        what = ("each future position's Gaussian" if config.uncertainty == "positions" else
                "each step displacement's Gaussian, the steps' noise correlated by step_correlation")
        interface = (f"positions (N, T_obs, 2) float64 world positions, normal = {draws} -> path (N, T_pred, 2) "
                     "float64 mean path, samples (K, N, T_pred, 2) float64, raw (T_pred, N, 5) float32 "
                     f"(mu offsets, log sigma x, log sigma y, atanh rho: {what}, in agcnn.model_config's "
                     "terms: before its position_scale, which multiplies the covariances, and without its "
                     "position_tail), check")
    interface += ("; check is a float64 scalar, finite when every input and output number is finite "
                  f"(T_obs = {config.obs_len}, T_pred = {config.pred_len}); N >= 1 (ONNX Runtime can crash on an "
                  "empty scene: skip the call); one non-finite position makes every output NaN (drop that "
                  "track first); positions must not have been rounded by float32 (agcnn's Predictor refuses "
                  "those, the file cannot tell)")
    proto = onnx.load(str(path))
    # the fixed sizes of each output, where the exporter left a symbolic name a C++ caller cannot read as a size
    fixed = {"path": {1: config.pred_len, 2: 2}, "samples": {2: config.pred_len, 3: 2}, "raw": {0: config.pred_len, 2: 5}}
    for output in proto.graph.output:
        for axis, size in fixed.get(output.name, {}).items():
            dim = output.type.tensor_type.shape.dim[axis]
            if not dim.HasField("dim_value"):
                dim.dim_value = size
    props = {"agcnn.interface": interface, "agcnn.model_config": json.dumps(config.to_dict()),
             "agcnn.weights_sha256": weights_digest(model.state_dict())}
    if time_step is not None:
        props["agcnn.time_step"] = repr(float(time_step))
    for key, value in props.items():
        proto.metadata_props.add(key=key, value=value)
    onnx.save(proto, str(path))
    return path


def export_onnx(model: AttentionalGCNN, path: str | os.PathLike, num_samples: int = 20,
                heading_frame: bool | None = None, time_step: float | None = None) -> Path:
    """Write the end-to-end ONNX file, dynamic in the number of pedestrians (and of samples); ``positions`` and
    the returned paths are float64 world coordinates, the last output is ``check`` (see ``EndToEnd``;
    ``heading_frame``: how it reads the draws, None: as the model's own sampler does). Its metadata describes
    the interface and holds the model's config (``_describe``), ``time_step`` too when given."""
    config = model.config
    positions = torch.randn(3, config.obs_len, 2, dtype=torch.float64).cumsum(1)
    if heading_frame is None:  # as Predictor draws for this many samples (a design of another count: quantized)
        heading_frame = effective_sampler(config, num_samples, None) == "design"
    if config.head == "probabilistic":
        module = EndToEnd(model, checked=True, heading_frame=heading_frame)
        # draws read in the heading frames are the scene's K design points (K, 1, 1, 2); others broadcast
        normal_axes = {0: "K"} if module.heading_frame else {0: "K", 1: "T_normal", 2: "N_normal"}
        normal = torch.randn(num_samples, *((1, 1) if module.heading_frame else (config.pred_len, 3)), 2)
        axes = {"positions": {0: "N"}, "normal": normal_axes, "path": {0: "N"}, "samples": {0: "K", 1: "N"},
                "raw": {1: "N"}}
        written = _export(module, (positions, normal), path, ["positions", "normal"],
                          ["path", "samples", "raw", "check"], axes)
        return _describe(written, model, module.heading_frame, time_step)
    axes = {"positions": {0: "N"}, "path": {0: "N"}}
    written = _export(EndToEnd(model, checked=True), (positions,), path, ["positions"], ["path", "check"], axes)
    return _describe(written, model, False, time_step)


def export_network_onnx(model: AttentionalGCNN, path: str | os.PathLike) -> Path:
    """Write the network alone (graph built elsewhere), for model-only timing."""
    nodes, adjacency = torch.randn(1, 2, model.config.obs_len, 3), torch.rand(1, model.config.obs_len, 3, 3)
    axes = {"nodes": {3: "N"}, "adjacency": {2: "N", 3: "N"}, "raw": {2: "N"}}
    return _export(NetworkOnly(model), (nodes, adjacency), path, ["nodes", "adjacency"], ["raw"], axes)


def _feed(array: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """``array`` as a C-contiguous array of ``dtype``, itself when it is one already (no numpy call)."""
    if type(array) is np.ndarray and array.dtype is dtype and array.flags.c_contiguous:
        return array
    return np.ascontiguousarray(array, dtype=dtype)


# ONNX Runtime's blocked (NCHWc) convolution layout: on these tensors (12 channels, a few dozen pedestrians) its
# layout conversions, one node each, cost more than the blocked kernels save (``agcnn benchmark``'s ``ort_layout``)
DISABLED_OPTIMIZERS = ("NchwcTransformer",)


def open_session(path: str | os.PathLike, threads: int = 1, optimised_copy: str | os.PathLike | None = None):
    """An ONNX Runtime CPU session as ``Predictor`` runs it: every graph optimisation but ``DISABLED_OPTIMIZERS``,
    ``threads`` intra-op threads; ``optimised_copy``: where ONNX Runtime also writes the graph it runs."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if optimised_copy is not None:
        options.optimized_model_filepath = str(optimised_copy)
        options.log_severity_level = 3  # not the warning that the saved file is tuned to this CPU
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"],
                                disabled_optimizers=list(DISABLED_OPTIMIZERS))


class OnnxForecaster:
    """ONNX Runtime session for an exported model (``open_session``), single-threaded by default."""

    def __init__(self, path: str | os.PathLike, threads: int = 1):
        self.session = open_session(path, threads)
        self.probabilistic = len(self.session.get_inputs()) == 2
        # a design model's file reads one set of K points per scene, (K, 1, 1, 2), in each heading frame
        self.scene_design = self.probabilistic and list(self.session.get_inputs()[1].shape[1:]) == [1, 1, 2]
        self.checked = self.session.get_outputs()[-1].name == "check"  # files exported before it have none
        self.metadata: dict[str, str] = dict(self.session.get_modelmeta().custom_metadata_map)  # see ``_describe``

    def run(self, positions: np.ndarray, normal: np.ndarray | None = None) -> list[np.ndarray]:
        """``path`` [, ``samples``, ``raw``] of a scene (see ``EndToEnd``)."""
        return self.run_checked(positions, normal)[0]

    def run_checked(self, positions: np.ndarray, normal: np.ndarray | None = None
                    ) -> tuple[list[np.ndarray], float | None]:
        """The outputs of ``run`` and the file's ``check`` (None when it has none)."""
        feeds = {"positions": _feed(positions, FLOAT64)}
        if self.probabilistic:
            if normal is None:
                raise ValueError("the probabilistic model needs draws 'normal': its design points (K, 1, 1, 2) for a "
                                 "design model's file, else standard normals (K, T_pred, N, 2) or a shape that "
                                 "broadcasts to it")
            feeds["normal"] = _feed(normal, FLOAT32)
        outputs = self.session.run(None, feeds)
        return (outputs[:-1], float(outputs[-1])) if self.checked else (outputs, None)
