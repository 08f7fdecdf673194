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
import math
import os
import shutil
import tempfile
import warnings
from dataclasses import asdict
from pathlib import Path

import numpy as np

from .data import PHASES, DataError, read_trajectory_file
from .files import OutputError, refuse_overlap
from .vehicle import (
    HIDDEN_REASONS,
    SensorConfig,
    VehicleView,
    build_tracks,
    citr_clip,
    resample,
    synthetic_platform,
    track_walks,
    vehicle_view,
)

SPLIT_FRACTIONS = (0.6, 0.2, 0.2)


def phase_of(frames: np.ndarray, total: int) -> np.ndarray:
    """Phase index (0 train, 1 val, 2 test) of each frame of a session of ``total`` frames, by time."""
    edges = np.cumsum(SPLIT_FRACTIONS)[:-1] * total
    return np.searchsorted(edges, frames, side="right")


def start_phases(phases: np.ndarray, walks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The walks of a time-ordered split (sorted ids) and the phase each one's first row is in."""
    ids, walk = np.unique(walks, return_inverse=True)
    first = np.full(len(ids), len(PHASES))
    np.minimum.at(first, walk, phases)
    return ids, first


def track_phases(phases: np.ndarray, tracks: np.ndarray, starts: tuple[np.ndarray, np.ndarray] | None = None
                 ) -> np.ndarray:
    """The phase of each row of a time-ordered split (``phases``, by ``phase_of``) as the phase where the row's
    walk (``tracks``) starts, -1 (dropped) for the rows of a walk past the cut it crossed: a walk that crosses from
    training into validation, or from validation into test, stays in its first phase, so no walk is in two phases.
    ``starts`` (``start_phases`` of another view of the same walks, e.g. the full view's): where each walk starts
    there, so two views of one recording split every walk alike."""
    ids, first = start_phases(phases, tracks) if starts is None else starts
    start = first[np.searchsorted(ids, tracks)]
    return np.where(phases == start, phases, -1)


def session_offsets(sessions: list[str], frames: list[int]) -> tuple[list[int], list[int]]:
    """Each clip's first frame on its session's time axis, and its session's length in frames.

    Clips of one session follow one another in the given (recording) order. Splitting the
    session rather than every clip leaves whole clips in the test phase: a short clip cut
    3/5 : 1/5 : 1/5 on its own has a test part barely longer than one window, and the same
    walk would sit in train and test.
    """
    offsets: list[int] = []
    ends: dict[str, int] = {}
    for session, length in zip(sessions, frames):
        offsets.append(ends.get(session, 0))
        ends[session] = offsets[-1] + length
    return offsets, [ends[s] for s in sessions]


def _write_rows(path: Path, rows: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, rows, fmt=["%d", "%d", "%.4f", "%.4f"], delimiter="\t")


def _full_rows(positions: np.ndarray, ped_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every present position of (F, P, 2) as rows (frame, track id, x, y) in frame order, one track per unbroken
    stretch of a walk, as the visible view's: under one id, a window of the data loader could step across a hole
    in the annotation where nobody else is present (2.5 m in one "0.1 s" step). And each row's walk (ped id)."""
    rows, _, owners = build_tracks(positions, ~np.isnan(positions[..., 0]), max_gap=0)
    rows = rows[np.lexsort((rows[:, 1], rows[:, 0]))] if len(rows) else rows
    return rows, track_walks(rows, owners, ped_ids)


def _write_clip(out: Path, name: str, clip: str, view: VehicleView, full: tuple[np.ndarray, np.ndarray],
                offset: int, total: int) -> dict[str, list[int]]:
    """Both views of a clip, split by time: each walk (pedestrian) in the phase where it first appears in the
    recording (the full view, its ``(rows, walks)``), in both datasets, however often the vehicle lost and found
    it. Returns the rows written per phase of each view."""
    rows_full, walks_full = full
    starts = start_phases(phase_of(offset + rows_full[:, 0], total), walks_full)
    written = {}
    for rows, walks, view_name, folder in ((view.rows, view.walks, "visible", name),
                                           (rows_full, walks_full, "full", f"{name}-full")):
        phases = track_phases(phase_of(offset + rows[:, 0], total), walks, starts)
        written[view_name] = [int((phases == index).sum()) for index in range(len(PHASES))]
        for index, phase in enumerate(PHASES):
            part = rows[phases == index]
            if len(part):
                _write_rows(out / folder / phase / f"{clip}.txt", part)
    return written


def _clips(citr: Path | None, eth_ucy: Path | None, config: SensorConfig):
    """(session, clip name, ped ids, (F, P, 2) positions at 10 Hz, platform, platform kind) per source clip.
    Clip names must be unique: each becomes one ``<phase>/<clip>.txt`` (and one log of ``simulate-log``)."""
    seen: dict[str, Path] = {}

    def unique(clip: str, path: Path) -> str:
        if clip in seen:
            raise DataError(f"{path}: clip name {clip!r} also names {seen[clip]}; each clip is written as "
                            f"<phase>/{clip}.txt, so one would overwrite the other: rename one")
        seen[clip] = path
        return clip

    if citr is not None:
        for ped_csv in sorted(citr.glob("*/*_traj_ped_filtered.csv")):
            clip = unique(ped_csv.name.replace("_traj_ped_filtered.csv", ""), ped_csv)
            ped_ids, positions, platform, kind = citr_clip(ped_csv, config)
            yield ped_csv.parent.name, clip, ped_ids, positions, platform, kind
    if eth_ucy is not None:
        for path in sorted(eth_ucy.glob("*.txt")):
            unique(path.stem, path)
            data = read_trajectory_file(path)
            # ETH/UCY: annotations every 10 video frames = 0.4 s, i.e. 25 frames per second
            ped_ids, positions, _ = resample(data[:, 0] / 25.0, data[:, 1], data[:, 2:4], config.rate_hz, 0.4,
                                             str(path))
            yield path.stem, path.stem, ped_ids, positions, synthetic_platform(positions, rate_hz=config.rate_hz), \
                "synthetic"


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
    refuse_overlap(out, [source for source in (citr, eth_ucy) if source is not None])
    _check_replaceable(out, name)
    clips = list(_clips(citr, eth_ucy, config))
    if not clips:
        raise ValueError("no source clips found (CITR: <dir>/*/*_traj_ped_filtered.csv; ETH/UCY: <dir>/*.txt)")
    out.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=out, prefix=f".{name}.building-"))
    try:
        summary = _build(staging, name, config, clips, seed)
        _check_replaceable(out, name)  # again: a file the user added while the build ran stays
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
        phase_rows = _write_clip(out, name, clip, view, _full_rows(view.noisy, ped_ids), offsets[index], totals[index])
        frame, ped = np.nonzero(view.reason > 0)
        hidden_rows.extend(zip([clip] * len(frame), frame.tolist(), ped_ids[ped].tolist(),
                               [HIDDEN_REASONS[r] for r in view.reason[frame, ped]]))
        counts += np.bincount(view.reason[view.reason >= 0], minlength=len(HIDDEN_REASONS))
        per_clip.append({"session": session, "clip": clip, "platform": kind, "frames": int(positions.shape[0]),
                         "phase_frames": np.bincount(phase_of(offsets[index] + np.arange(positions.shape[0]),
                                                               totals[index]), minlength=3).tolist(),
                         "phase_rows": phase_rows,  # what was written: a walk counts in the part where it starts
                         "pedestrians": len(ped_ids), "tracks": view.tracks, "interpolated": view.interpolated})
        print(f"{clip}: {kind} platform, {len(ped_ids)} pedestrians → {view.tracks} tracks, "
              f"{view.summary['visible']:.0%} visible", flush=True)
    for folder in (name, f"{name}-full"):
        (out / folder).mkdir(parents=True, exist_ok=True)
    sessions = {c["session"] for c in per_clip}
    for session in sorted(sessions):  # a part no walk starts in: said, not silent (a session of one short clip)
        rows = np.sum([c["phase_rows"]["visible"] for c in per_clip if c["session"] == session], axis=0)
        empty = [phase for phase, count in zip(PHASES, rows, strict=True) if count == 0]
        if empty:
            warnings.warn(f"{name} session {session}: no visible walk starts in its {' or '.join(empty)} part, "
                          f"so it adds nothing there", stacklevel=2)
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
EXPERIMENT_MODELS: dict[str, tuple[str, str, str, dict]] = {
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
    """Train every Table-3 model on ``<root>/<name>`` (visible) or ``<name>-full``, test all on visible test.
    Without a ``<name>-full`` folder (``agcnn label`` writes what the vehicle saw only) the full-view model is
    left out, said before any training."""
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
    rows: dict[str, dict] = {b: evaluate(baseline_forecaster(b, PRED_LEN), test, seeds=(0,)) for b in ("linear", "cv")}
    val = load_split(root, name, "val", OBS_LEN, PRED_LEN, min_peds=1)
    time_step = 1.0 / SensorConfig().rate_hz  # seconds per frame of the vehicle-view data, kept in every checkpoint
    models = EXPERIMENT_MODELS
    if not (root / f"{name}-full").is_dir():
        models = {k: v for k, v in models.items() if v[0] != "full"}
        print(f"no {root / (name + '-full')} (every pedestrian, not only those the vehicle saw): the full-view "
              f"model is left out", flush=True)
    for model_name, (source, head, nll_on, overrides) in models.items():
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
                                                   "position_scale": list(recalibrated.config.position_scale or ())}
        print(f"{model_name}: {rows[model_name].get('bon_ped_ade', rows[model_name]['ade']):.3f}", flush=True)
    return {"dataset": name, "obs_len": OBS_LEN, "pred_len": PRED_LEN, "rate_hz": 10,
            "test": {"scenes": len(test), "pedestrians": test.num_peds}, "epochs": epochs, "seed": seed,
            "rows": rows}


# --- generalisation: every on-vehicle dataset, and the cross-dataset table ----------------------------

# Candidate settings of both heads, compared on validation only (each training source's own; the all-data
# models: the mean over the datasets of each one's score, so the largest does not decide alone). "no-prior" is
# the CITR-only models' setting of `experiment on-vehicle`: trained and reported, but not eligible, since a model
# for 10 Hz sensor data needs a velocity prior that is robust to its noise (the issue: "a learned or
# least-squares velocity prior instead of none")
CROSS_SETTINGS: dict[str, dict] = {
    "no-prior": {"velocity_prior": False},
    "lsq": {"velocity_estimate": "lsq"},
    "lsq-heading": {"velocity_estimate": "lsq", "frame": "heading"},
    "last-heading": {"velocity_estimate": "last", "frame": "heading"},
}
CROSS_ELIGIBLE = ("lsq", "lsq-heading", "last-heading")  # the settings validation chooses from
CROSS_HEADS: dict[str, tuple[dict, dict]] = {  # head: (model fields, training recipe); all permutation-equivariant
    "deterministic": ({"equivariant": True}, {"optimizer": "adam", "lr": 0.0015, "schedule": "cosine"}),
    "probabilistic": ({"equivariant": True, "uncertainty": "positions"},  # trained on the NLL of the positions
                      {"optimizer": "adam", "lr": 0.003, "schedule": "cosine", "nll_on": "positions"}),
}
ALL = "all"  # the training source that holds every dataset
SHIPPED = {head: f"onvehicle-{head}" for head in CROSS_HEADS}  # names of the shipped models in pretrained/
CROSS_BASELINES = ("linear", "cv", "cv-sampled", "cv-spread")


def dataset_folders(root: Path, datasets: list[str]) -> dict[str, Path]:
    """Each dataset (a folder under ``root``, such as ``citr``, or any path: e.g. what ``agcnn label`` wrote)
    → its folder, which must hold train/, val/ and test/ with 4-column .txt files."""
    from .data import split_files

    folders: dict[str, Path] = {}
    for dataset in datasets:
        folder = root / dataset if (root / dataset).is_dir() else Path(dataset)
        if not folder.is_dir():
            raise FileNotFoundError(f"dataset {dataset!r}: neither {root / dataset} nor {dataset} is a folder")
        if folder.name in folders or folder.name == ALL:
            raise ValueError(f"dataset {folder}: the name {folder.name!r} is taken; give each dataset its own name")
        for phase in PHASES:
            split_files(folder.parent, folder.name, phase)  # names the missing or empty phase folder
        folders[folder.name] = folder
    return folders


def combined_dataset(folders: dict[str, Path], out: Path) -> Path:
    """``out``/{train,val,test}/ linking every phase file of every dataset as ``<dataset>--<file>``: one dataset
    folder ``train`` reads as all of them. Only links are ever replaced there."""
    from .data import split_files

    for phase in PHASES:
        folder = out / phase
        folder.mkdir(parents=True, exist_ok=True)
        # this experiment's links are named <dataset>--<file>: anything else is someone's, and stays
        foreign = [p for p in folder.iterdir() if not p.is_symlink() or "--" not in p.name]
        if foreign:
            raise OutputError(f"{folder} holds {foreign[0].name}, which is not a link this experiment made")
        for link in folder.iterdir():
            link.unlink()
        for name, source in folders.items():
            for path in split_files(source.parent, source.name, phase):
                (folder / f"{name}--{path.name}").symlink_to(path.resolve())
    return out


def _cross_model(root: Path, split: str, head: str, setting: str, out_dir: Path, epochs: int, seed: int,
                 limit_scenes: int | None):
    """Train one candidate on ``root/split``; probabilistic: per-step covariance scales fit on its validation."""
    from .checkpoint import load_checkpoint, upgrade_checkpoint
    from .data import load_split
    from .evaluate import coverage_scales, with_calibration
    from .model import ModelConfig
    from .pipeline import _logged_seconds
    from .train import TrainConfig, train

    fields, recipe = CROSS_HEADS[head]
    config = TrainConfig(split=split, model=ModelConfig(head=head, obs_len=OBS_LEN, pred_len=PRED_LEN, **fields,
                                                        **CROSS_SETTINGS[setting]),
                         epochs=epochs, seed=seed, min_peds=1, limit_scenes=limit_scenes, **recipe)
    run_dir = out_dir / f"{split}-{head}-{setting}"
    best = train(config, root, run_dir)
    upgrade_checkpoint(best, time_step=1.0 / SensorConfig().rate_hz)
    model, blob = load_checkpoint(best)
    blob = {**blob, "train_seconds": _logged_seconds([run_dir]) + blob["prepare_seconds"]}
    if head == "probabilistic":
        val = load_split(root, split, "val", OBS_LEN, PRED_LEN, min_peds=1)
        model = with_calibration(model, position_scale=tuple(coverage_scales(model, val).tolist()))
    return model, blob


def _val_score(model, val_sets: dict) -> dict:
    """Validation ADE, FDE (and position NLL) per dataset, and the selection ``score``: the mean over the datasets
    of ADE + FDE (deterministic) or of the position NLL (probabilistic, before the covariance rescaling)."""
    from .evaluate import evaluate, network_forecaster, with_calibration

    model = with_calibration(model, position_scale=None)
    per = {name: evaluate(network_forecaster(model, num_samples=0), scenes, seeds=(0,))
           for name, scenes in val_sets.items()}
    per = {name: {k: m[k] for k in ("ade", "fde", "position_nll") if k in m} for name, m in per.items()}
    key = (lambda m: m["ade"] + m["fde"]) if model.config.head == "deterministic" else (lambda m: m["position_nll"])
    return {"per_dataset": per, "score": sum(key(m) for m in per.values()) / len(per)}


def run_cross_experiment(root: Path, datasets: list[str], out_dir: Path, epochs: int = 60, seed: int = 0,
                         seeds: tuple[int, ...] = (0, 1, 2), settings: tuple[str, ...] = tuple(CROSS_SETTINGS),
                         limit_scenes: int | None = None, ship: Path | None = None,
                         eligible: tuple[str, ...] = CROSS_ELIGIBLE) -> dict:
    """Train on each dataset alone and on all of them, test every model on every dataset's test split.

    Every setting of ``settings`` is trained; each head's is chosen among those also ``eligible`` for each
    training source on that source's own validation split (the all-data models: the mean over every dataset's).
    Sampled baselines get their spread on the training source's validation. ``epochs`` is the all-data models';
    a single dataset's model takes as many optimiser steps (more epochs over its fewer batches), so a small
    dataset is not also trained less.
    ``ship``: a folder to write the chosen all-data models into (``SHIPPED`` names, time_step 0.1 s).
    """
    from .data import load_split
    from .evaluate import baseline_forecaster, evaluate, fit_baseline_scale, network_forecaster
    from .train import TrainConfig

    unknown = set(settings) - set(CROSS_SETTINGS) | set(eligible) - set(CROSS_SETTINGS)
    if unknown:
        raise ValueError(f"unknown on-vehicle settings {sorted(unknown)}; choose from {list(CROSS_SETTINGS)}")
    choices = [s for s in settings if s in eligible]
    if not choices:
        raise ValueError(f"none of the settings {list(settings)} is eligible ({list(eligible)})")
    folders = dataset_folders(root, datasets)
    sources = dict(folders)
    if len(folders) > 1:
        sources[ALL] = combined_dataset(folders, out_dir / "data" / ALL)
    load = {name: (lambda phase, f=folder: load_split(f.parent, f.name, phase, OBS_LEN, PRED_LEN, min_peds=1))
            for name, folder in sources.items()}
    tests = {name: load[name]("test") for name in folders}
    vals = {name: load[name]("val") for name in folders}
    rows: list[dict] = [{"method": b, "trained_on": None, "tests": {t: evaluate(baseline_forecaster(b, PRED_LEN), s, seeds=(0,))
                                                        for t, s in tests.items()}} for b in ("linear", "cv")]
    for name in ("cv-sampled", "cv-spread"):
        for source in sources:
            scale, fit = fit_baseline_scale(name, load[source]("val"))
            forecaster = baseline_forecaster(name, PRED_LEN, scale=scale)
            rows.append({"method": name, "trained_on": source, "scale": scale, "val_bon_ped_ade_plus_fde": fit,
                         "tests": {t: evaluate(forecaster, s, seeds=seeds) for t, s in tests.items()}})
    largest = ALL if ALL in sources else next(iter(sources))
    batches = {s: math.ceil(min(len(load[s]("train")), limit_scenes or math.inf) / TrainConfig().batch_size)
               for s in sources}
    epochs_of = {s: max(1, round(epochs * batches[largest] / batches[s])) for s in sources}
    selection: dict[str, dict[str, dict]] = {}
    shipped = {}
    for head in CROSS_HEADS:
        selection[head] = {}
        for source, folder in sources.items():
            # each source's setting is chosen on the validation data a user of that source has: its own (the
            # all-data models: every dataset's), so no test dataset's validation split steers a cross-dataset row
            own_val = {source: vals[source]} if source in vals else vals
            trained = {s: _cross_model(folder.parent, folder.name, head, s, out_dir, epochs_of[source], seed,
                                       limit_scenes) for s in settings}
            scores = {s: {"fields": CROSS_SETTINGS[s], **_val_score(model, own_val)} for s, (model, _) in trained.items()}
            chosen = min(choices, key=lambda s: scores[s]["score"])
            selection[head][source] = {"trained_on": source, "candidates": scores, "eligible": choices, "chosen": chosen}
            summary = ", ".join(f"{s} {v['score']:.3f}" for s, v in scores.items())
            print(f"{head} on {source}: validation {summary} → {chosen}", flush=True)
            model, blob = trained[chosen]
            rows.append({"method": head, "trained_on": source, "setting": chosen, "epochs": epochs_of[source],
                         "best_epoch": blob["epoch"],
                         "tests": {t: evaluate(network_forecaster(model), s, seeds=seeds) for t, s in tests.items()}})
            if source == largest:
                shipped[head] = trained[chosen]
    results = {"datasets": list(folders), "sources": {s: list(folders) if s == ALL else [s] for s in sources},
               "obs_len": OBS_LEN, "pred_len": PRED_LEN, "rate_hz": int(SensorConfig().rate_hz), "epochs": epochs,
               "seed": seed, "test": {t: {"scenes": len(s), "pedestrians": s.num_peds} for t, s in tests.items()},
               "selection": selection, "rows": rows}
    if ship is not None:
        for head, (model, blob) in shipped.items():
            ship_model(model, blob, ship / f"{SHIPPED[head]}.pt", results, load[largest]("test"), largest)
    return results


def ship_model(model, blob: dict, path: Path, results: dict, test, source: str) -> None:
    """Write a chosen all-data model as a shipped checkpoint: its (calibrated) config, weights and digest,
    time_step 0.1 s, its test metrics on every dataset's test split together and the validation choice."""
    from .checkpoint import save_atomic
    from .evaluate import evaluate, network_forecaster

    head = model.config.head
    save_atomic({**{k: blob[k] for k in ("train_config", "parameters", "library_version", "epoch", "val",
                                         "data_fingerprint", "model")}, "threads": blob.get("threads"),
                 "model_config": model.config.to_dict(), "name": path.stem, "time_step": 1.0 / SensorConfig().rate_hz,
                 "datasets": results["datasets"], "selection": results["selection"][head][source],
                 "test": evaluate(network_forecaster(model), test, seeds=(0, 1, 2)),
                 "train_seconds": blob["train_seconds"]}, path)
