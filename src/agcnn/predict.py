"""``agcnn predict``: observed trajectories in, forecasts out as CSV, JSON and a PNG."""

from __future__ import annotations

import argparse
import csv
import json
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .checkpoint import resolve_checkpoint
from .data import DataError, FrameWarning, id_rounding, read_trajectory_file
from .files import OutputError, atomic_output, check_outputs
from .metrics import ade_fde
from .plot import plot_scene
from .predictor import Prediction, Predictor

OUTPUT_SUFFIXES = (".csv", ".json", ".png")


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


def number_text(value: float) -> str:
    """A frame or pedestrian id as the file could have written it: an integer in full, else the shortest exact
    decimal (``:g`` kept 6 digits: ids 1234567 and 1234568 became one)."""
    return str(int(value)) if float(value).is_integer() else repr(float(value))


@dataclass
class Window:
    """The observed window of a scene file and what follows it."""

    ped_ids: np.ndarray  # (N,) pedestrians present in every observed frame
    observed: np.ndarray  # (N, T_obs, 2)
    truth: np.ndarray | None  # (N, T_pred, 2) positions in the following frames, NaN where absent; None: no frames
    future_frames: np.ndarray  # (T_pred,) frame ids of the forecast steps
    incomplete_ids: np.ndarray  # pedestrians seen in some observed frames but not all: not forecast

    @property
    def scored(self) -> np.ndarray:
        """(N,) whether a pedestrian has all T_pred following frames (and can be scored)."""
        if self.truth is None:
            return np.zeros(len(self.ped_ids), dtype=bool)
        return np.isfinite(self.truth).all(axis=(1, 2))


def select_window(data: np.ndarray, obs_len: int, pred_len: int, start_frame: float | None, source: str) -> Window:
    """Pick the observed frames and the pedestrians seen in all of them, and their positions in the
    ``pred_len`` unique frames that follow (the windowing of the data loader)."""
    frames, peds = np.unique(data[:, 0]), np.unique(data[:, 1])
    if start_frame is None:
        begin = len(frames) - obs_len
    else:
        hits = np.nonzero(frames == start_frame)[0]
        if len(hits) == 0:
            raise DataError(f"{source}: frame {start_frame:g} does not occur")
        begin = int(hits[0])
    if begin < 0 or begin + obs_len > len(frames):
        raise DataError(f"{source}: needs {obs_len} observed frames from the start frame, has {len(frames) - max(begin, 0)}")
    grid = np.full((len(frames), len(peds), 2), np.nan)  # (frame, pedestrian) → position
    grid[np.searchsorted(frames, data[:, 0]), np.searchsorted(peds, data[:, 1])] = data[:, 2:4]
    window = grid[begin : begin + obs_len]
    observed_frames = frames[begin : begin + obs_len]
    gaps = np.diff(observed_frames)
    step = float(np.median(gaps)) if len(gaps) else 1.0  # the observed window's own step, not the file's
    rounding = id_rounding(observed_frames)  # the ids' own rounding is no gap (Unix-time frames at 1.7e9 s)
    if len(gaps) and not np.allclose(gaps, step, rtol=1e-6, atol=rounding):
        warnings.warn(FrameWarning(
            f"{source}: the observed frames {number_text(observed_frames[0])}..{number_text(observed_frames[-1])} are "
            f"not evenly spaced (gaps {', '.join(number_text(g) for g in gaps)}): the model reads them as equal "
            f"steps, and the forecast frames follow the median gap {number_text(step)}"), stacklevel=2)
    present = np.isfinite(window).all(axis=(0, 2))
    if not present.any():
        raise DataError(f"{source}: no pedestrian is present in all {obs_len} observed frames")
    future_frames = frames[begin + obs_len - 1] + step * np.arange(1, pred_len + 1)
    # the truth of each forecast frame is the file's frame nearest to it within half a step (a jittered sensor
    # clock), looked up by its id: a frame missing from the log (a dropped sensor frame) is no truth, not the next
    # frame's positions read one step late
    tolerance = max(rounding, 0.5 * abs(step) * (1 - 1e-6))
    after = np.minimum(np.searchsorted(frames, future_frames), len(frames) - 1)
    before = np.maximum(after - 1, 0)
    at = np.where(np.abs(frames[before] - future_frames) < np.abs(frames[after] - future_frames), before, after)
    found = (np.abs(frames[at] - future_frames) <= tolerance) & (at > begin + obs_len - 1)
    truth = None
    if found.any():
        truth = np.full((pred_len, int(present.sum()), 2), np.nan)
        truth[found] = grid[at[found]][:, present]
        absent = ~found & (future_frames <= frames[-1] + tolerance)
        if absent.any():
            warnings.warn(FrameWarning(
                f"{source}: the forecast frame(s) {', '.join(number_text(f) for f in future_frames[absent][:3])}"
                f"{' and more' if absent.sum() > 3 else ''} are not in the file: their truth is unknown, so no "
                "pedestrian is scored there"), stacklevel=2)
    seen = np.isfinite(window).all(axis=2).any(axis=0)
    return Window(ped_ids=peds[present], observed=window[:, present].swapaxes(0, 1),
                  truth=None if truth is None else truth.swapaxes(0, 1),
                  future_frames=future_frames, incomplete_ids=peds[seen & ~present])


def output_paths(prefix: str) -> list[Path]:
    """PREFIX.csv, PREFIX.json, PREFIX.png; a prefix ending in one of those suffixes is taken without it."""
    if not prefix.strip():
        raise OutputError("--out is empty: give a file prefix such as results/prediction")
    base = Path(prefix)
    if prefix.endswith(("/", os.sep)) or base.is_dir():
        raise OutputError(f"--out {prefix} is a directory: give a file prefix such as {base / 'prediction'}")
    if base.suffix in OUTPUT_SUFFIXES:
        base = base.with_suffix("")
    return [base.parent / (base.name + suffix) for suffix in OUTPUT_SUFFIXES]


def _write_csv(path: Path, peds: np.ndarray, frames: np.ndarray, prediction: Prediction) -> None:
    with open(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["frame", "ped_id", "x", "y", "sample"])
        for i, pid in enumerate(peds):
            for t, frame in enumerate(frames):
                writer.writerow([number_text(frame), number_text(pid), f"{prediction.point[i, t, 0]:.4f}",
                                 f"{prediction.point[i, t, 1]:.4f}", "point"])
                if prediction.samples is not None:
                    for k in range(len(prediction.samples)):
                        x, y = prediction.samples[k, i, t]
                        writer.writerow([number_text(frame), number_text(pid), f"{x:.4f}", f"{y:.4f}", k])


def run_predict(args: argparse.Namespace) -> None:
    csv_path, json_path, png_path = output_paths(args.out)
    inputs = [Path(args.input)] if args.input else []
    model_path = resolve_checkpoint(args.model)
    check_outputs([csv_path, json_path, png_path], inputs + [model_path], force=args.force)
    predictor = Predictor.from_checkpoint(model_path, num_samples=args.samples, sampler=args.sampler, seed=args.seed)
    obs_len, pred_len = predictor.config.obs_len, predictor.config.pred_len
    if args.input:
        data, source = read_trajectory_file(args.input), args.input
        start = args.start_frame
    else:
        data, source = demo_scene(obs_len, pred_len), "demo scene"
        start = 0.0 if args.start_frame is None else args.start_frame
    window = select_window(data, obs_len, pred_len, start, source)
    peds, scored = window.ped_ids, window.scored
    prediction = predictor.predict(window.observed)

    summary: dict = {"source": source, "model": args.model, "head": predictor.config.head,
                     "ped_ids": peds.tolist(), "frames": window.future_frames.tolist(),
                     "point": prediction.point.tolist(), "scored_ped_ids": peds[scored].tolist(),
                     "unscored_ped_ids": peds[~scored].tolist(), "unforecast_ped_ids": window.incomplete_ids.tolist()}
    if prediction.samples is not None and prediction.position_cov is not None:
        summary["samples"] = prediction.samples.tolist()
        summary["position_cov"] = prediction.position_cov.tolist()
        # the density is (1 − weight) N(point, cov) + weight N(point, scale² cov) with a fitted tail, else N(point, cov)
        tail = prediction.position_tail
        summary["position_tail"] = None if tail is None else {"weight": tail[0], "scale": tail[1]}
    title = f"{args.model} on {Path(source).name}"
    notes = []
    if window.truth is None:
        notes.append("no forecast frame is in the file: nothing to score")
    elif not scored.all():
        missing = ", ".join(number_text(p) for p in peds[~scored])
        notes.append(f"not scored (not in all {pred_len} forecast frames): pedestrian(s) {missing}")
    if len(window.incomplete_ids):  # neither forecast nor anyone's neighbour: say so
        missing = ", ".join(number_text(p) for p in window.incomplete_ids)
        notes.append(f"not forecast (missing from some of the {obs_len} observed frames): pedestrian(s) {missing}")
    if window.truth is not None and scored.any():
        point, truth = torch.as_tensor(prediction.point[scored]), torch.as_tensor(window.truth[scored])
        ade, fde = ade_fde(point.transpose(0, 1), truth.transpose(0, 1))
        summary["ade"], summary["fde"] = float(ade.mean()), float(fde.mean())
        title += f"  (ADE {summary['ade']:.2f} m, FDE {summary['fde']:.2f} m, {int(scored.sum())} scored)"
        notes.insert(0, f"ADE/FDE {summary['ade']:.2f}/{summary['fde']:.2f} over {int(scored.sum())} of {len(peds)}")

    with atomic_output(csv_path) as csv_tmp, atomic_output(json_path) as json_tmp, atomic_output(png_path) as png_tmp:
        _write_csv(csv_tmp, peds, window.future_frames, prediction)
        json_tmp.write_text(json.dumps(summary) + "\n")
        plot_scene(window.observed, png_tmp, point=prediction.point, samples=prediction.samples,
                   truth=window.truth, title=title)
    print(f"{len(peds)} pedestrians from {source}; wrote {csv_path}, {json_path}, {png_path}"
          + "".join(f"; {note}" for note in notes))
