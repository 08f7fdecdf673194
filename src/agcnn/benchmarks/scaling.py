"""Large crowds: latency and memory versus N (dense and sparse graph), and what the sparse graph changes.

``agcnn benchmark --scaling`` times ``Predictor.predict`` (20 samples, one thread) on synthetic
crowds of constant density from 10 to 10,000 pedestrians with the dense and the sparse graph, in
PyTorch and (dense only: the export keeps the dense graph) ONNX Runtime, and plots latency
against N. ``agcnn benchmark --sparse-accuracy`` measures, on every ETH/UCY test split, how far
the sparse graph moves each split's shipped forecast from the dense one.
"""

from __future__ import annotations

import os
import resource
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..checkpoint import DEFAULT_KIND, load_checkpoint
from ..data import SPLITS, batch_order, load_split, make_batch
from ..export import export_onnx
from ..forecast import point_forecast
from ..graph import SPARSE_ABOVE, SPARSE_NEIGHBOURS, build_graph, build_sparse_graph, sparse_threshold
from ..model import AttentionalGCNN
from ..predictor import Predictor

SIZES = (10, 30, 100, 300, 1000, 3000, 10000)
DENSE_LIMIT = {"torch": 3000, "onnx": 1000}  # beyond these the dense N×N graph takes seconds and gigabytes
DENSITY = 0.25  # pedestrians per m² of the synthetic crowds (a busy plaza)


def crowd(count: int, obs_len: int = 8, seed: int = 0) -> np.ndarray:
    """``count`` walkers at ``DENSITY`` per m², 0.4 m steps in random directions: (N, T_obs, 2) float64."""
    rng = np.random.default_rng(seed)
    side = np.sqrt(count / DENSITY)
    start = rng.uniform(0, side, (count, 1, 2))
    heading = rng.uniform(0, 2 * np.pi, (count, 1))
    step = 0.4 * np.stack([np.cos(heading), np.sin(heading)], -1)
    return start + step * np.arange(obs_len)[None, :, None]


def _peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _timed(predictor: Predictor, history: np.ndarray) -> dict[str, float]:
    predictor.predict(history)
    repeats = int(np.clip(20000 // len(history), 3, 50))
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        predictor.predict(history)
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return {"median_ms": 1e3 * statistics.median(wall), "cpu_median_ms": 1e3 * statistics.median(cpu), "runs": repeats}


def latency_vs_n(model: AttentionalGCNN, sizes: tuple[int, ...] = SIZES, num_samples: int = 20) -> dict:
    """End-to-end latency per (graph, backend, N); sparse first, so each row's peak memory (the process's
    peak resident set after it) grows only with N."""
    torch.set_num_threads(1)
    load = {"start": os.getloadavg()[0]}  # 1-minute: other jobs on the machine
    rows = []
    runs = [("sparse", "torch"), ("dense", "torch"), ("dense", "onnx")]
    with tempfile.TemporaryDirectory(prefix="agcnn-scaling-") as folder:
        onnx_path = export_onnx(model, Path(folder) / "model.onnx", num_samples)
        for graph, backend in runs:
            predictor = Predictor(model, num_samples=num_samples, backend=backend,
                                  onnx_path=onnx_path if backend == "onnx" else None)
            for count in tqdm([n for n in sizes if graph == "sparse" or n <= DENSE_LIMIT[backend]],
                              desc=f"{graph}/{backend}"):
                with sparse_threshold(0 if graph == "sparse" else None):
                    timing = _timed(predictor, crowd(count, model.config.obs_len))
                rows.append({"graph": graph, "backend": backend, "pedestrians": count, **timing,
                             "peak_rss_mib": _peak_mib()})
    return {"threads": 1, "samples": num_samples, "density_per_m2": DENSITY, "neighbours": SPARSE_NEIGHBOURS,
            "sparse_above": SPARSE_ABOVE, "rows": rows, "load_average": {**load, "end": os.getloadavg()[0]},
            "allocator_environment": allocator_environment()}


def _run_label(graph: str, backend: str) -> str:
    """How a (graph, backend) row of the study is named in the README and the plot."""
    return f"{graph} graph, {'ONNX Runtime' if backend == 'onnx' else 'PyTorch'}"


def allocator_environment() -> dict[str, str]:
    """The environment that sets this process's memory allocator (glibc's ``MALLOC_*`` and ``GLIBC_TUNABLES``, a
    preloaded allocator): large crowds' latency depends on it."""
    return {k: v for k, v in sorted(os.environ.items())
            if k.startswith("MALLOC_") or k in ("GLIBC_TUNABLES", "LD_PRELOAD")}


def _allocator(results: dict) -> str:
    settings = results.get("allocator_environment", {})
    return ", ".join(f"`{k}={v}`" for k, v in settings.items()) or "glibc's defaults"


def format_allocator_comparison(plain: dict, tuned: dict) -> str:
    """README section: the rows of two scaling studies, run one after the other in fresh processes with different
    allocator settings, from N = 1,000 on (where the blocks reach tens of MB)."""
    other = {(r["graph"], r["backend"], r["pedestrians"]): r for r in tuned["rows"]}
    lines = [f"| from N = 1,000: CPU ms (process peak RSS so far, MiB) | {_allocator(plain)} | {_allocator(tuned)} |",
             "|---|---|---|"]
    for row in plain["rows"]:
        key = (row["graph"], row["backend"], row["pedestrians"])
        if row["pedestrians"] >= 1000 and key in other:
            lines.append(f"| {_run_label(row['graph'], row['backend'])}, N = {row['pedestrians']:,} | "
                         f"{row['cpu_median_ms']:.1f} ({row['peak_rss_mib']:.0f}) | "
                         f"{other[key]['cpu_median_ms']:.1f} ({other[key]['peak_rss_mib']:.0f}) |")
    return "\n".join(lines)


def plot_latency(results: dict, path: Path) -> None:
    """Log-log latency (median CPU time per call: robust to other jobs on the machine) versus N, one line per
    (graph, backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..plot import save_figure

    fig, ax = plt.subplots(figsize=(5, 3.4))
    for graph, backend in sorted({(r["graph"], r["backend"]) for r in results["rows"]}):
        rows = [r for r in results["rows"] if (r["graph"], r["backend"]) == (graph, backend)]
        ax.loglog([r["pedestrians"] for r in rows], [r["cpu_median_ms"] for r in rows], "o-" if graph == "sparse" else "s--",
                  label=_run_label(graph, backend), markersize=3)
    ax.set_xlabel("pedestrians N")
    ax.set_ylabel(f"Predictor.predict, CPU ms ({results['samples']} samples)")
    allocator = _allocator(results).replace("`", "")
    ax.set_title(f"end-to-end latency, one thread (sparse k = {results['neighbours']})\nallocator: {allocator}",
                 fontsize=7)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path, dpi=90)
    plt.close(fig)


def sparse_change(data_root: Path, ks: tuple[int, ...] = (4, 8, 16, 32), model_name: str = DEFAULT_KIND,
                  batch_size: int = 256, phase: str = "test") -> dict:
    """Per split and k: mean and max over pedestrians of the mean distance (m) between the μ path of
    ``<split>-<model_name>`` with the sparse and with the dense graph on the split's ``phase`` scenes, and the share
    of pedestrians in scenes with more than k + 1 pedestrians (the others are unchanged by construction). The
    training scenes choose k (``choose_neighbours``; validation's hold at most 42 pedestrians), the test scenes
    report what it changes."""
    torch.set_num_threads(1)
    out: dict = {"model": model_name, "phase": phase, "neighbours": list(ks), "splits": {}}
    for split in tqdm(SPLITS, desc=f"sparse vs dense, {phase}"):
        model, _ = load_checkpoint(f"{split}-{model_name}")
        model.eval()
        scenes = load_split(data_root, split, phase)
        config = model.config
        shifts: dict[int, list[torch.Tensor]] = {k: [] for k in ks}
        with torch.inference_mode():
            for indices in batch_order(scenes, batch_size, shuffle=False):
                batch = make_batch(scenes, indices)
                dense = point_forecast(model(*build_graph(batch.obs, batch.mask, config.graph_kernel,
                                                          config.normalisation), batch.mask), batch.obs)
                for k in ks:
                    nodes, adjacency = build_sparse_graph(batch.obs, batch.mask, k, config.graph_kernel,
                                                          config.normalisation)
                    sparse = point_forecast(model(nodes, adjacency, batch.mask), batch.obs)
                    shifts[k].append((sparse - dense).norm(dim=-1).mean(dim=1)[batch.mask])
        sizes = scenes.sizes.repeat_interleave(scenes.sizes)
        out["splits"][split] = {
            str(k): {"mean_m": float(torch.cat(shifts[k]).mean()), "max_m": float(torch.cat(shifts[k]).max()),
                     "affected_share": float((sizes > k + 1).double().mean())}
            for k in ks}
    return out


SPARSE_TOLERANCE_M = 1e-3  # the largest mean μ-path change (m) the default k may cause on any split


def choose_neighbours(change: dict, tolerance: float = SPARSE_TOLERANCE_M) -> int | None:
    """The smallest k of a ``sparse_change`` result whose mean change is within ``tolerance`` on every split
    (None: no k is)."""
    fits = [k for k in change["neighbours"]
            if all(by_k[str(k)]["mean_m"] <= tolerance for by_k in change["splits"].values())]
    return min(fits) if fits else None


def format_scaling(scaling: dict, change: dict, selection: dict | None = None) -> str:
    """README section: latency / memory versus N and the sparse graph's forecast change."""
    sizes = sorted({r["pedestrians"] for r in scaling["rows"]})
    runs = sorted({(r["graph"], r["backend"]) for r in scaling["rows"]}, reverse=True)
    cell = {(r["graph"], r["backend"], r["pedestrians"]): r for r in scaling["rows"]}
    lines = [f"`{scaling.get('model', 'the deployment default')}`, {scaling['samples']} samples, "
             f"{scaling['threads']} thread(s):", "",
             "| end-to-end, CPU ms / wall ms (process peak RSS so far, MiB) | " + " | ".join(f"N={n:,}" for n in sizes) + " |",
             "|---|" + "---|" * len(sizes)]
    for graph, backend in runs:
        values = [f"{cell[graph, backend, n]['cpu_median_ms']:.1f} / {cell[graph, backend, n]['median_ms']:.1f} "
                  f"({cell[graph, backend, n]['peak_rss_mib']:.0f})"
                  if (graph, backend, n) in cell else "–" for n in sizes]
        lines.append(f"| {_run_label(graph, backend)} | " + " | ".join(values) + " |")
    load = scaling["load_average"]
    lines += ["", f"1-minute load average of the machine: {load['start']:.2f} at the start, {load['end']:.2f} at the end."]
    if "allocator_environment" in scaling:  # files written before it have none
        lines[-1] += f" Allocator: {_allocator(scaling)}."
    ks = change["neighbours"]
    if selection is not None:
        chosen = choose_neighbours(selection)
        lines += ["", f"k is chosen on the training scenes (`results/sparse_graph_train.json`): the smallest k of "
                      f"{', '.join(map(str, selection['neighbours']))} whose mean μ-path change is at most "
                      f"{SPARSE_TOLERANCE_M:g} m on every split: k = {chosen} (the default: {scaling['neighbours']}). "
                      "The test scenes below report what it changes."]
    lines += ["", f"| μ-path change, sparse vs dense, m (`{change['model']}`, {change.get('phase', 'test')} scenes) | "
              + " | ".join(f"k={k} mean / max" for k in ks) + " |", "|---|" + "---|" * len(ks)]
    for split, by_k in change["splits"].items():
        lines.append(f"| {split} | " + " | ".join(f"{by_k[str(k)]['mean_m']:.1e} / {by_k[str(k)]['max_m']:.1e}"
                                                   for k in ks) + " |")
    return "\n".join(lines) + "\n\n![latency versus N](results/benchmark_scaling.png)\n"
