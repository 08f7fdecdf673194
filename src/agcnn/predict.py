"""``agcnn predict``: observed trajectories in, forecasts out as CSV, JSON and a PNG."""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np
import torch

from .data import DataError, read_trajectory_file
from .metrics import ade_fde
from .plot import plot_scene
from .predictor import Predictor


def demo_scene(obs_len: int = 8, pred_len: int = 12) -> np.ndarray:
    """A made-up 2.5 Hz scene (meters, 'frame ped x y' rows): a pair walking side by side,
    a walker meeting them head-on and swerving, and a pedestrian standing still."""
    t = np.arange(obs_len + pred_len, dtype=np.float64)
    swerve = 0.6 / (1.0 + np.exp(-(t - 10.0)))
    tracks = {
        1: np.stack([0.5 * t, 1.0 + 0.02 * t], 1),
        2: np.stack([0.5 * t, 1.7 + 0.02 * t], 1),
        3: np.stack([14.0 - 0.55 * t, 2.8 + swerve], 1),
        4: np.stack([7.0 + 0.02 * np.sin(t), -0.5 + 0.0 * t], 1),
    }
    rows = [(10.0 * step, float(pid), x, y) for pid, xy in tracks.items() for step, (x, y) in enumerate(xy)]
    return np.asarray(sorted(rows))


def select_window(
    data: np.ndarray, obs_len: int, pred_len: int, start_frame: float | None, source: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
    """Pick the observed frames and the pedestrians seen in all of them.

    Returns ped ids (N,), observed (N, T_obs, 2), truth (N, T_pred, 2) or None
    (only when every chosen pedestrian has all the following frames), future frame ids.
    """
    frames = np.unique(data[:, 0])
    if start_frame is None:
        begin = len(frames) - obs_len
    else:
        hits = np.nonzero(frames == start_frame)[0]
        if len(hits) == 0:
            raise DataError(f"{source}: frame {start_frame:g} does not occur")
        begin = int(hits[0])
    if begin < 0 or begin + obs_len > len(frames):
        raise DataError(f"{source}: needs {obs_len} observed frames from the start frame, has {len(frames) - max(begin, 0)}")
    window = frames[begin : begin + obs_len]
    future = frames[begin + obs_len : begin + obs_len + pred_len]
    peds = [p for p in np.unique(data[:, 1]) if np.isin(window, data[data[:, 1] == p, 0]).all()]
    if not peds:
        raise DataError(f"{source}: no pedestrian is present in all {obs_len} observed frames")

    def track(pid: float, wanted: np.ndarray) -> np.ndarray | None:
        rows = data[data[:, 1] == pid]
        lookup = {f: xy for f, xy in zip(rows[:, 0], rows[:, 2:4])}
        return np.stack([lookup[f] for f in wanted]) if all(f in lookup for f in wanted) else None

    observed = np.stack([track(p, window) for p in peds])
    truth = None
    if len(future) == pred_len:
        futures = [track(p, future) for p in peds]
        truth = None if any(f is None for f in futures) else np.stack(futures)
    step = np.median(np.diff(frames)) if len(frames) > 1 else 1.0
    future_frames = window[-1] + step * np.arange(1, pred_len + 1)
    return np.asarray(peds), observed, truth, future_frames


def run_predict(args: argparse.Namespace) -> None:
    predictor = Predictor.from_checkpoint(args.model, num_samples=args.samples, sampler=args.sampler, seed=args.seed)
    obs_len, pred_len = predictor.config.obs_len, predictor.config.pred_len
    if args.input:
        data, source = read_trajectory_file(args.input), args.input
        start = args.start_frame
    else:
        data, source = demo_scene(obs_len, pred_len), "demo scene"
        start = 0.0 if args.start_frame is None else args.start_frame
    peds, observed, truth, future_frames = select_window(data, obs_len, pred_len, start, source)
    prediction = predictor.predict(observed)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)

    with open(out.with_suffix(".csv"), "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["frame", "ped_id", "x", "y", "sample"])
        for i, pid in enumerate(peds):
            for t, frame in enumerate(future_frames):
                writer.writerow([f"{frame:g}", f"{pid:g}", f"{prediction.point[i, t, 0]:.4f}",
                                 f"{prediction.point[i, t, 1]:.4f}", "point"])
                if prediction.samples is not None:
                    for k in range(len(prediction.samples)):
                        x, y = prediction.samples[k, i, t]
                        writer.writerow([f"{frame:g}", f"{pid:g}", f"{x:.4f}", f"{y:.4f}", k])

    summary: dict = {"source": source, "model": args.model, "head": predictor.config.head,
                     "ped_ids": peds.tolist(), "frames": future_frames.tolist(), "point": prediction.point.tolist()}
    if prediction.samples is not None:
        summary["samples"] = prediction.samples.tolist()
        summary["position_cov"] = prediction.position_cov.tolist()
    if truth is not None:
        ade, fde = ade_fde(torch.as_tensor(prediction.point).transpose(0, 1), torch.as_tensor(truth).transpose(0, 1))
        summary["ade"], summary["fde"] = float(ade.mean()), float(fde.mean())
    out.with_suffix(".json").write_text(json.dumps(summary) + "\n")
    title = f"{args.model} on {Path(source).name}"
    if truth is not None:
        title += f"  (ADE {summary['ade']:.2f} m, FDE {summary['fde']:.2f} m)"
    plot_scene(observed, out.with_suffix(".png"), point=prediction.point, samples=prediction.samples,
               truth=truth, title=title)
    print(f"{len(peds)} pedestrians from {source}; wrote {out.with_suffix('.csv')}, {out.with_suffix('.json')}, "
          f"{out.with_suffix('.png')}" + (f"; ADE/FDE {summary['ade']:.2f}/{summary['fde']:.2f}" if truth is not None else ""))

