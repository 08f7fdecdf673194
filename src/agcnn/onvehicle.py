"""On-vehicle datasets (the paper's USyd setting) built from public top-down data, and the Table 3 experiment.

``build_dataset`` writes, for every source clip, the visible-only tracks and the full
top-down tracks at 10 Hz in the 4-column format, split by time 3/5 : 1/5 : 1/5 over each
recording session (a CITR scenario folder, its clips in recording order; an ETH/UCY file):

    <out>/<name>/{train,val,test}/<clip>.txt        what the vehicle sees (visible only)
    <out>/<name>-full/{train,val,test}/<clip>.txt   every pedestrian (full observability)
    <out>/<name>/hidden.csv                         clip, frame, ped_id, reason for every hidden point
    <out>/<name>/summary.json                       sensor config and hidden fractions
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import tempfile
from dataclasses import asdict
from pathlib import Path

import numpy as np

from .data import PHASES, read_trajectory_file
from .files import OutputError, overlaps
from .vehicle import HIDDEN_REASONS, SensorConfig, citr_clip, resample, synthetic_platform, vehicle_view

SPLIT_FRACTIONS = (0.6, 0.2, 0.2)


def _phase_of(frames: np.ndarray, total: int) -> np.ndarray:
    """Phase index (0 train, 1 val, 2 test) of each frame of a session of ``total`` frames, by time."""
    edges = np.cumsum(SPLIT_FRACTIONS)[:-1] * total
    return np.searchsorted(edges, frames, side="right")


def session_offsets(sessions: list[str], frames: list[int]) -> tuple[list[int], list[int]]:
    """Each clip's first frame on its session's time axis, and its session's length in frames.

    Clips of one session follow one another in the given (recording) order. Splitting the
    session rather than every clip leaves whole clips in the test phase: a short clip cut
    3/5 : 1/5 : 1/5 on its own has a test part barely longer than one window, and the same
    walk would sit in train and test.
    """
    offsets, ends = [], {}
    for session, length in zip(sessions, frames):
        offsets.append(ends.get(session, 0))
        ends[session] = offsets[-1] + length
    return offsets, [ends[s] for s in sessions]


def _write_rows(path: Path, rows: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, rows, fmt=["%d", "%d", "%.4f", "%.4f"], delimiter="\t")


def _full_rows(positions: np.ndarray, ped_ids: np.ndarray) -> np.ndarray:
    frame, ped = np.nonzero(~np.isnan(positions[..., 0]))
    return np.column_stack([frame, ped_ids[ped], positions[frame, ped]])


def _write_clip(out: Path, name: str, clip: str, rows_visible: np.ndarray, rows_full: np.ndarray,
                offset: int, total: int) -> None:
    for rows, folder in ((rows_visible, name), (rows_full, f"{name}-full")):
        phases = _phase_of(offset + rows[:, 0], total)
        for index, phase in enumerate(PHASES):
            part = rows[phases == index]
            if len(part):
                _write_rows(out / folder / phase / f"{clip}.txt", part)


def _clips(citr: Path | None, eth_ucy: Path | None, config: SensorConfig):
    """(session, clip name, ped ids, (F, P, 2) positions at 10 Hz, platform, platform kind) per source clip."""
    if citr is not None:
        for ped_csv in sorted(citr.glob("*/*_traj_ped_filtered.csv")):
            ped_ids, positions, platform, kind = citr_clip(ped_csv, config)
            clip = ped_csv.name.replace("_traj_ped_filtered.csv", "")
            yield ped_csv.parent.name, clip, ped_ids, positions, platform, kind
    if eth_ucy is not None:
        for path in sorted(eth_ucy.glob("*.txt")):
            data = read_trajectory_file(path)
            # ETH/UCY: annotations every 10 video frames = 0.4 s, i.e. 25 frames per second
            ped_ids, positions, _ = resample(data[:, 0] / 25.0, data[:, 1], data[:, 2:4], config.rate_hz)
            yield path.stem, path.stem, ped_ids, positions, synthetic_platform(positions), "synthetic"


def _entries(folder: Path) -> set[str]:
    """Every file or link under ``folder``, relative to its parent (as a manifest lists them)."""
    return {str(p.relative_to(folder.parent)) for p in folder.rglob("*") if p.is_symlink() or not p.is_dir()}


def _check_replaceable(out: Path, name: str) -> None:
    """A rebuild may replace ``<out>/<name>`` and ``<out>/<name>-full`` only if every file in them is listed
    in the manifest (``files`` of ``<out>/<name>/summary.json``) of the run that wrote them."""
    targets = [t for t in (out / name, out / f"{name}-full") if t.exists() or t.is_symlink()]
    if not targets:
        return
    try:
        listed = set(json.loads((out / name / "summary.json").read_text())["files"])
    except (OSError, ValueError, KeyError, TypeError):
        raise OutputError(f"{targets[0]} exists and was not written by agcnn vehicle-view (no summary.json file "
                          "list); move it or choose another --out") from None
    foreign = sorted(set().union(*(_entries(t) for t in targets)) - listed)
    if foreign:
        raise OutputError(f"{out} holds files agcnn vehicle-view did not write ({', '.join(foreign[:5])}"
                          f"{', …' if len(foreign) > 5 else ''}); move them or choose another --out")


def build_dataset(out: Path, name: str, config: SensorConfig, citr: Path | None = None,
                  eth_ucy: Path | None = None, seed: int = 0) -> dict:
    """Run the sensor model over every clip and write the visible-only and full datasets.

    Everything is built in a temporary folder beside the target and swapped in at the end, so an
    interrupted run leaves the previous dataset as it was; ``summary.json`` lists every file written
    (the manifest), and a rebuild replaces only folders whose files all appear in it.
    """
    for source in (citr, eth_ucy):
        if source is not None and overlaps(out, source):
            raise OutputError(f"--out {out} overlaps the input {source}; choose an output folder outside it")
    _check_replaceable(out, name)
    clips = list(_clips(citr, eth_ucy, config))
    if not clips:
        raise ValueError("no source clips found (CITR: <dir>/*/*_traj_ped_filtered.csv; ETH/UCY: <dir>/*.txt)")
    out.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=out, prefix=f".{name}.building-"))
    try:
        summary = _build(staging, name, config, clips, seed)
        for target in (out / name, out / f"{name}-full"):  # old folder into the staging area, new one into place
            if target.exists() or target.is_symlink():
                os.replace(target, staging / f"previous-{target.name}")
            os.replace(staging / target.name, target)
    finally:
        shutil.rmtree(staging)  # ours: the previous run's files (checked against its manifest) or a failed build
    return summary


def _build(out: Path, name: str, config: SensorConfig, clips: list, seed: int) -> dict:
    hidden_rows: list[tuple] = []
    per_clip: list[dict] = []
    counts = np.zeros(len(HIDDEN_REASONS))
    offsets, totals = session_offsets([c[0] for c in clips], [c[3].shape[0] for c in clips])
    for index, (session, clip, ped_ids, positions, platform, kind) in enumerate(clips):
        view = vehicle_view(positions, ped_ids, platform, config, seed=seed + index)
        # the full view carries the same sensor noise: the two datasets differ only in who is seen
        _write_clip(out, name, clip, view.rows, _full_rows(view.noisy, ped_ids), offsets[index], totals[index])
        frame, ped = np.nonzero(view.reason > 0)
        hidden_rows.extend(zip([clip] * len(frame), frame.tolist(), ped_ids[ped].tolist(),
                               [HIDDEN_REASONS[r] for r in view.reason[frame, ped]]))
        counts += np.bincount(view.reason[view.reason >= 0], minlength=len(HIDDEN_REASONS))
        per_clip.append({"session": session, "clip": clip, "platform": kind, "frames": int(positions.shape[0]),
                         "phase_frames": np.bincount(_phase_of(offsets[index] + np.arange(positions.shape[0]),
                                                               totals[index]), minlength=3).tolist(),
                         "pedestrians": len(ped_ids), "tracks": view.tracks, "interpolated": view.interpolated})
        print(f"{clip}: {kind} platform, {len(ped_ids)} pedestrians → {view.tracks} tracks, "
              f"{view.summary['visible']:.0%} visible", flush=True)
    for folder in (name, f"{name}-full"):
        (out / folder).mkdir(parents=True, exist_ok=True)
    with open(out / name / "hidden.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["clip", "frame", "ped_id", "reason"])
        writer.writerows(hidden_rows)
    files = sorted(_entries(out / name) | _entries(out / f"{name}-full") | {f"{name}/summary.json"})
    summary = {"sensor": asdict(config), "seed": seed, "split_fractions": SPLIT_FRACTIONS,
               "fractions": {r: float(c / counts.sum()) for r, c in zip(HIDDEN_REASONS, counts)}, "clips": per_clip,
               "files": files}
    (out / name / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary




# --- the experiment ------------------------------------------------------------------------------

OBS_LEN, PRED_LEN = 4, 12  # 0.4 s observed, 1.2 s predicted at 10 Hz, as the paper's Table 3

# No velocity prior in this setting: at 10 Hz with sensor noise the last displacement is mostly
# noise (constant velocity trails the linear fit by a factor of two), so it is a poor starting point.
EXPERIMENT_MODELS = {
    # name: (training data, head, NLL on steps or positions, model overrides)
    "stgcnn-probabilistic": ("visible", "probabilistic", "steps",
                             {"graph_kernel": "stgcnn", "normalisation": "laplacian", "velocity_prior": False}),
    "probabilistic": ("visible", "probabilistic", "steps", {"velocity_prior": False}),
    "deterministic": ("visible", "deterministic", "steps", {"velocity_prior": False}),
    "probabilistic-full-view": ("full", "probabilistic", "steps", {"velocity_prior": False}),
    "probabilistic-position-nll": ("visible", "probabilistic", "positions", {"velocity_prior": False}),
}
RECALIBRATED = ("probabilistic", "probabilistic-position-nll")  # also evaluated with per-step rescaled covariances


def run_experiment(root: Path, name: str, out_dir: Path, epochs: int = 150, seed: int = 0,
                   seeds: tuple[int, ...] = (0, 1, 2)) -> dict:
    """Train every Table-3 model on ``<root>/<name>`` (visible) or ``<name>-full``, test all on visible test."""
    from .checkpoint import load_checkpoint, save_calibrated, upgrade_checkpoint
    from .data import load_split
    from .evaluate import (
        baseline_forecaster,
        coverage_intervals,
        coverage_scales,
        evaluate,
        fit_step_correlation,
        network_forecaster,
        with_calibration,
    )
    from .model import ModelConfig
    from .train import TrainConfig, train

    test = load_split(root, name, "test", OBS_LEN, PRED_LEN, min_peds=1)
    rows = {b: evaluate(baseline_forecaster(b, PRED_LEN), test, seeds=(0,)) for b in ("linear", "cv")}
    val = load_split(root, name, "val", OBS_LEN, PRED_LEN, min_peds=1)
    time_step = 1.0 / SensorConfig().rate_hz  # seconds per frame of the vehicle-view data, kept in every checkpoint
    for model_name, (source, head, nll_on, overrides) in EXPERIMENT_MODELS.items():
        config = TrainConfig(split=name if source == "visible" else f"{name}-full",
                             model=ModelConfig(head=head, obs_len=OBS_LEN, pred_len=PRED_LEN, **overrides),
                             epochs=epochs, seed=seed, min_peds=1, nll_on=nll_on)
        best = train(config, root, out_dir / model_name)
        upgrade_checkpoint(best, time_step=time_step)
        model, _ = load_checkpoint(best)
        if head == "probabilistic":  # as agcnn train does: the steps' noise correlation, fit on validation
            correlation, _ = fit_step_correlation(model, val)
            model = with_calibration(model, step_correlation=correlation)
            rows[model_name] = {**evaluate(network_forecaster(model), test, seeds=seeds),
                                **coverage_intervals(network_forecaster(model), test), "step_correlation": correlation}
        else:
            rows[model_name] = evaluate(network_forecaster(model), test, seeds=seeds)
        if model_name in RECALIBRATED:  # the same model, covariances rescaled per step on validation
            recalibrated = with_calibration(model, position_scale=tuple(coverage_scales(model, val).tolist()))
            save_calibrated(recalibrated, best, out_dir / model_name / "recalibrated.pt", time_step=time_step)
            forecaster = network_forecaster(recalibrated)
            rows[f"{model_name}-recalibrated"] = {**evaluate(forecaster, test, seeds=seeds),
                                                   **coverage_intervals(forecaster, test),
                                                   "position_scale": list(recalibrated.config.position_scale)}
        print(f"{model_name}: {rows[model_name].get('bon_ped_ade', rows[model_name]['ade']):.3f}", flush=True)
    return {"dataset": name, "obs_len": OBS_LEN, "pred_len": PRED_LEN, "rate_hz": 10,
            "test": {"scenes": len(test), "pedestrians": test.num_peds}, "epochs": epochs, "seed": seed,
            "rows": rows}
