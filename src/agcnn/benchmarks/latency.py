"""``agcnn benchmark``: latency and throughput of the deployment path, one CPU thread.

Timed paths, for both heads:
- model-only: the network on a prebuilt graph (what the paper's Table 4 times);
- end-to-end: absolute positions in → trajectories out, graph construction and
  (probabilistic) drawing and transforming K standard normals included;
each in PyTorch eager (inference mode) and ONNX Runtime.

The zara1 scenes and the streaming update are also timed interleaved with other work
(``other_work`` between two calls, as on a vehicle computer, where the forecast's code and
data have left the caches by its next call), beside the tight loop where they stay hot.
"""

from __future__ import annotations

import functools
import os
import resource
import statistics
import tempfile
import time
from collections.abc import Callable, Hashable
from pathlib import Path

import numpy as np
import torch

from ..checkpoint import ETH_UCY_TIME_STEP
from ..data import SceneSet, batch_order, make_batch
from ..export import OnnxForecaster, export_network_onnx, export_onnx, open_session
from ..forecast import run_network, sample_forecast
from ..graph import build_graph
from ..model import AttentionalGCNN, count_parameters
from ..predictor import Predictor

INTERLEAVE_BYTES = 64 << 20  # the buffer ``other_work`` sweeps: twice the 32 MiB last-level cache of the dev machine


def time_call(fn: Callable[[], object], repeats: int, warmup: int = 20) -> dict[str, float]:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    ms = np.asarray(times) * 1e3
    return {"median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)), "runs": repeats}


def other_work(buffer: np.ndarray) -> None:
    """What runs between two forecasts on a vehicle computer, in miniature: a read-write sweep over a buffer
    larger than the last-level cache (the forecast's code and data leave every cache level) and a little
    Python (the interpreter's and branch predictors' state)."""
    buffer += 1.0
    sorted(range(2000, 0, -1))


def _summary(seconds: list[float]) -> dict[str, float]:
    ms = np.asarray(seconds) * 1e3
    return {"median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99))}


def _seconds(call: Callable[[], object], buffer: np.ndarray | None = None) -> float:
    """Seconds of one ``call``; with a ``buffer``, right after ``other_work`` on it (caches cold)."""
    if buffer is not None:
        other_work(buffer)
    start = time.perf_counter()
    call()
    return time.perf_counter() - start


def synthetic_scene(count: int, obs_len: int, seed: int = 0) -> np.ndarray:
    """``count`` walkers spread over a 20 m square, 0.4 m steps in random directions: (N, T_obs, 2)."""
    rng = np.random.default_rng(seed)
    start = rng.uniform(0, 20, (count, 1, 2))
    heading = rng.uniform(0, 2 * np.pi, (count, 1))
    step = 0.4 * np.stack([np.cos(heading), np.sin(heading)], -1)
    return (start + step * np.arange(obs_len)[None, :, None]).astype(np.float32)


def latency_table(model: AttentionalGCNN, onnx_path: Path, sizes: tuple[int, ...], num_samples: int,
                  repeats: int) -> list[dict]:
    """Median/p99 per (N, path, backend)."""
    config = model.config
    probabilistic = config.head == "probabilistic"
    torch_predictor = Predictor(model, num_samples=num_samples)
    onnx_predictor = Predictor(model, num_samples=num_samples, backend="onnx", onnx_path=onnx_path)
    network_session = OnnxForecaster(onnx_path.with_name(onnx_path.stem + "-network.onnx"))
    rows = []
    for count in sizes:
        history = synthetic_scene(count, config.obs_len)
        obs = torch.from_numpy(history)[None]
        with torch.inference_mode():
            nodes, adjacency = build_graph(obs, None, config.graph_kernel, config.normalisation)

        def torch_model_only(nodes=nodes, adjacency=adjacency):
            with torch.inference_mode():
                return model(nodes, adjacency)

        feeds = {"nodes": nodes.numpy(), "adjacency": adjacency.numpy()}
        timings = {
            ("model-only", "torch"): time_call(torch_model_only, repeats),
            ("model-only", "onnxruntime"): time_call(functools.partial(network_session.session.run, None, feeds), repeats),
            ("end-to-end", "torch"): time_call(functools.partial(torch_predictor.predict, history), repeats),
            ("end-to-end", "onnxruntime"): time_call(functools.partial(onnx_predictor.predict, history), repeats),
        }
        for (path, backend), timing in timings.items():
            rows.append({"head": config.head, "pedestrians": count, "path": path, "backend": backend,
                         "samples": num_samples if probabilistic else 0, **timing})
    return rows


def scene_latency(model: AttentionalGCNN, onnx_path: Path, scenes: SceneSet, num_samples: int) -> dict:
    """End-to-end median / p99 over every scene of a split (float64 positions in, trajectories out), both
    backends: in a tight loop, and ``interleaved`` with ``other_work`` before every call."""
    buffer = np.zeros(INTERLEAVE_BYTES // 8)
    histories = [scenes.scene(i)[:, : scenes.obs_len].double().numpy() for i in range(len(scenes))]
    out = {}
    for backend in ("torch", "onnx"):
        predictor = Predictor(model, num_samples=num_samples, backend=backend,
                              onnx_path=onnx_path if backend == "onnx" else None)
        for history in histories[:20]:
            predictor.predict(history)
        tight = [_seconds(functools.partial(predictor.predict, history)) for history in histories]
        interleaved = [_seconds(functools.partial(predictor.predict, history), buffer) for history in histories]
        out[backend] = {**_summary(tight), "scenes": len(scenes), "interleaved": _summary(interleaved)}
    return out


def layout_comparison(model: AttentionalGCNN, onnx_path: Path, scenes: SceneSet, num_samples: int) -> dict:
    """ONNX Runtime's default CPU session (every optimisation, with the blocked NCHWc convolution layout) against
    ``Predictor``'s (``export.open_session``: NCHWc off), on every scene of a split, one thread each. The two run
    in turn on each scene, each call right after ``other_work`` (interleaved) and once more at once (tight), so a
    drift of the machine's speed reaches both alike."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    sessions = {"default": ort.InferenceSession(str(onnx_path), options, providers=["CPUExecutionProvider"]),
                "predictor": open_session(onnx_path)}
    draws = Predictor(model, num_samples=num_samples, backend="onnx", onnx_path=onnx_path)  # the draws predict feeds
    feeds = []
    for i in range(len(scenes)):
        positions = np.ascontiguousarray(scenes.scene(i)[:, : scenes.obs_len].double().numpy())
        feed = {"positions": positions}
        if draws.probabilistic:
            feed["normal"] = np.asarray(draws.draw_normal(len(positions)), dtype=np.float32)
        feeds.append(feed)
    buffer = np.zeros(INTERLEAVE_BYTES // 8)
    tight: dict[str, list[float]] = {name: [] for name in sessions}
    interleaved: dict[str, list[float]] = {name: [] for name in sessions}
    for feed in feeds[:20]:
        for session in sessions.values():
            session.run(None, feed)
    for index, feed in enumerate(feeds):
        for name in (("default", "predictor") if index % 2 == 0 else ("predictor", "default")):  # neither always first
            call = functools.partial(sessions[name].run, None, feed)
            interleaved[name].append(_seconds(call, buffer))
            tight[name].append(_seconds(call))
    return {name: {**_summary(tight[name]), "interleaved": _summary(interleaved[name])} for name in sessions}


def optimised_nodes(onnx_path: Path) -> int:
    """Nodes of the graph ONNX Runtime runs for ``onnx_path`` after its optimisations (fusions, constant folding),
    with ``Predictor``'s session options: each one is a kernel dispatch per call."""
    import onnx

    with tempfile.TemporaryDirectory(prefix="agcnn-nodes-") as folder:  # never beside the caller's file
        optimised = Path(folder) / "optimised.onnx"
        open_session(onnx_path, optimised_copy=optimised)
        return len(onnx.load(str(optimised)).graph.node)


def runtime_floor(repeats: int = 300) -> dict:
    """What the runtimes cost before any model work, tight and ``interleaved``: an ONNX Runtime session of one
    node (ReLU of 16 numbers, one thread) and one NumPy operation on the same 16 numbers. A forecast called
    after other work cannot be faster than these."""
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper

    value = functools.partial(helper.make_tensor_value_info, elem_type=TensorProto.FLOAT, shape=[1, 16])
    graph = helper.make_graph([helper.make_node("Relu", ["x"], ["y"])], "floor", [value("x")], [value("y")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.checker.check_model(model)
    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    session = ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])
    x = np.ones((1, 16), np.float32)
    calls = {"onnxruntime_one_node": functools.partial(session.run, None, {"x": x}),
             "numpy_one_op": functools.partial(np.add, x, 1.0)}
    buffer = np.zeros(INTERLEAVE_BYTES // 8)
    out = {}
    for name, call in calls.items():
        tight = time_call(call, repeats)
        interleaved = [_seconds(call, buffer) for _ in range(repeats)]
        out[name] = {"median_ms": tight["median_ms"], "interleaved": _summary(interleaved)}
    return out


def streaming_latency(model: AttentionalGCNN, onnx_path: Path, tracks: int, num_samples: int, frames: int) -> dict:
    """Median time of ``Predictor.update`` with ``tracks`` live tracks, every one predicted (ONNX backend), in a
    tight loop and (a second stream of the same frames) ``interleaved`` with ``other_work`` before every frame."""
    buffer = np.zeros(INTERLEAVE_BYTES // 8)
    scene = synthetic_scene(tracks, frames + model.config.obs_len)
    frame_detections: list[dict[Hashable, tuple[float, float]]] = [
        {f"track-{i}": (float(scene[i, frame, 0]), float(scene[i, frame, 1])) for i in range(tracks)}
        for frame in range(scene.shape[1])]
    out: dict = {"tracks": tracks}
    for mode in ("tight", "interleaved"):
        predictor = Predictor(model, num_samples=num_samples, backend="onnx", onnx_path=onnx_path,
                              time_step=ETH_UCY_TIME_STEP)  # the model object carries no checkpoint metadata
        times = []
        for frame, detections in enumerate(frame_detections):
            if mode == "interleaved":
                other_work(buffer)
            start = time.perf_counter()
            predictor.update(frame * ETH_UCY_TIME_STEP, detections)
            if frame >= model.config.obs_len:
                times.append(time.perf_counter() - start)
        median = float(statistics.median(times)) * 1e3
        out.update({"median_ms": median, "frames": len(times)} if mode == "tight" else {mode: {"median_ms": median}})
    return out


def throughput(model: AttentionalGCNN, scenes: SceneSet, num_samples: int, batch_size: int = 256) -> dict:
    """Scenes per second predicting a whole split in padded batches (PyTorch)."""
    generator = torch.Generator().manual_seed(0)
    start = time.perf_counter()
    with torch.inference_mode():
        for indices in batch_order(scenes, batch_size, shuffle=False):
            batch = make_batch(scenes, indices)
            raw = run_network(model, batch.obs, batch.mask)
            if model.config.head == "probabilistic":
                sample_forecast(raw, batch.obs, num_samples, model.config, generator=generator)
    seconds = time.perf_counter() - start
    return {"scenes": len(scenes), "pedestrians": scenes.num_peds, "seconds": seconds,
            "scenes_per_second": len(scenes) / seconds, "batch_size": batch_size}


def run_benchmark(models: dict[str, AttentionalGCNN], scenes: SceneSet, throughput_scenes: SceneSet,
                  sizes: tuple[int, ...] = (1, 4, 16, 64), num_samples: int = 20, repeats: int = 300) -> dict:
    """Everything ``agcnn benchmark`` reports; single-threaded PyTorch and ONNX Runtime."""
    torch.set_num_threads(1)
    results: dict = {"threads": 1, "torch": torch.__version__, "models": {},
                     "load_average": {"start": os.getloadavg()[0]}}  # 1-minute: other jobs on the machine
    with tempfile.TemporaryDirectory(prefix="agcnn-bench-") as workdir:
        for name, model in models.items():
            onnx_path = export_onnx(model, Path(workdir) / f"{name}.onnx", num_samples)
            export_network_onnx(model, onnx_path.with_name(onnx_path.stem + "-network.onnx"))
            print(f"benchmarking {name} …", flush=True)
            results["models"][name] = {
                "parameters": count_parameters(model),
                "onnx_nodes": optimised_nodes(onnx_path),
                "latency": latency_table(model, onnx_path, sizes, num_samples, repeats),
                "scene_latency": scene_latency(model, onnx_path, scenes, num_samples),
                "ort_layout": layout_comparison(model, onnx_path, scenes, num_samples),
                "streaming": streaming_latency(model, onnx_path, 20, num_samples, frames=200),
                "throughput": throughput(model, throughput_scenes, num_samples),
            }
    results["runtime_floor"] = runtime_floor(repeats)
    results["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    results["load_average"]["end"] = os.getloadavg()[0]
    results["scene_split"] = {"scenes": len(scenes)}
    return results


def _interleaved_table(scene_latency: dict, streaming: dict) -> str:
    """Tight loop beside interleaved with other work (``other_work``: caches cold), median / p99 in ms."""
    rows = ["| zara1 scenes, end-to-end | tight loop | interleaved |", "|---|---|---|"]
    for backend, label in (("onnx", "ORT"), ("torch", "torch")):
        tight, cold = scene_latency[backend], scene_latency[backend]["interleaved"]
        rows.append(f"| {label} | {tight['median_ms']:.3f} / {tight['p99_ms']:.3f} | "
                    f"{cold['median_ms']:.3f} / {cold['p99_ms']:.3f} |")
    rows.append(f"| ORT streaming update, {streaming['tracks']} tracks (median) | {streaming['median_ms']:.3f} | "
                f"{streaming['interleaved']['median_ms']:.3f} |")
    return "\n".join(rows)


def format_benchmark(results: dict) -> str:
    """Markdown tables of the latency results."""
    lines = []
    for name, res in results["models"].items():
        nodes = f", {res['onnx_nodes']} ONNX Runtime nodes" if "onnx_nodes" in res else ""  # older files: none
        lines.append(f"**{name}** ({res['parameters']} parameters{nodes}" +
                     (f", {res['latency'][0]['samples']} samples)" if res["latency"][0]["samples"] else ")"))
        lines.append("")
        lines.append("| N | model-only torch | model-only ORT | end-to-end torch | end-to-end ORT |")
        lines.append("|---|---|---|---|---|")
        by_n: dict[int, dict] = {}
        for row in res["latency"]:
            by_n.setdefault(row["pedestrians"], {})[(row["path"], row["backend"])] = row
        for n, cells in by_n.items():
            fmt = [f"{cells[k]['median_ms']:.3f} / {cells[k]['p99_ms']:.3f}" for k in
                   [("model-only", "torch"), ("model-only", "onnxruntime"), ("end-to-end", "torch"),
                    ("end-to-end", "onnxruntime")]]
            lines.append(f"| {n} | " + " | ".join(fmt) + " |")
        sl = res["scene_latency"]
        lines.append("")
        lines.append(f"zara1 test scenes, end-to-end median: ORT {sl['onnx']['median_ms']:.3f} ms, "
                     f"torch {sl['torch']['median_ms']:.3f} ms ({sl['onnx']['scenes']} scenes); "
                     f"streaming update, {res['streaming']['tracks']} tracks: {res['streaming']['median_ms']:.3f} ms; "
                     f"batched throughput: {res['throughput']['scenes_per_second']:.0f} scenes/s "
                     f"({res['throughput']['scenes']} scenes).")
        if "interleaved" in sl["onnx"]:  # files written before the interleaved timing have none
            lines.append("")
            lines.append(_interleaved_table(sl, res["streaming"]))
        if "ort_layout" in res:  # files written before the comparison have none
            layout = res["ort_layout"]
            default, ours = layout["default"], layout["predictor"]
            lines.append("")
            lines.append(f"ONNX Runtime's default session (blocked NCHWc convolutions) against `Predictor`'s (NCHWc off), "
                         f"the same zara1 scenes in turn, medians: tight {default['median_ms']:.3f} against "
                         f"{ours['median_ms']:.3f} ms, interleaved {default['interleaved']['median_ms']:.3f} against "
                         f"{ours['interleaved']['median_ms']:.3f} ms (`benchmarks.latency.layout_comparison`).")
        lines.append("")
    if "runtime_floor" in results:  # files written before it have none
        floor = results["runtime_floor"]
        ort_floor, numpy_floor = floor["onnxruntime_one_node"], floor["numpy_one_op"]
        lines.append(f"The runtimes' own floor, in the same run: an ONNX Runtime session of one node (ReLU of 16 "
                     f"numbers) takes {ort_floor['median_ms']:.3f} ms in the tight loop and "
                     f"{ort_floor['interleaved']['median_ms']:.3f} ms interleaved; one NumPy operation "
                     f"{numpy_floor['median_ms']:.3f} and {numpy_floor['interleaved']['median_ms']:.3f} ms "
                     f"(medians; `benchmarks.latency.runtime_floor`).")
        lines.append("")
    lines.append(f"Peak resident memory of the benchmark process: {results['peak_rss_mib']:.0f} MiB.")
    if "load_average" in results:
        load = results["load_average"]
        lines.append(f"1-minute load average of the machine: {load['start']:.2f} at the start, {load['end']:.2f} at the end.")
    return "\n".join(lines)
