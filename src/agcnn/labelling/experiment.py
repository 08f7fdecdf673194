"""``agcnn experiment labelling``: the pipeline against the simulator's ground truth.

Tracking: py-motmetrics (MOTA, IDF1, ID switches) on the pedestrians the sensors could see, matched
within ``MATCH_RADIUS`` on the ground plane; a hypothesis on a pedestrian the truth marks invisible
is neither a hit nor a false positive (it is dropped, as MOT16 drops boxes on distractors).
Classifier: each detection that reached the classifier is traced to what caused it (the simulator's
truth/detections.csv: person, poster or clutter).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import motmetrics as mm
import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from tqdm import tqdm

from .pipeline import DETECTION_COLUMNS, LabelConfig, LabelResult

MATCH_RADIUS = 0.5  # m
SOURCES = ("person", "poster", "clutter")


@dataclass
class Truth:
    pedestrians: np.ndarray  # (R, 5) time offset from the log's first sweep (ns), ped_id, x, y, visible
    detections: dict[tuple[int, int], list[tuple[float, float, int]]]  # (image time, camera) → (cx, cy, source)


def read_truth(log: Path, first_ns: int) -> Truth:
    """The simulator's truth/ folder beside the bag, times relative to ``first_ns``."""
    with open(log / "truth" / "pedestrians.csv", newline="") as handle:
        rows = [(int(r["time_ns"]) - first_ns, int(r["ped_id"]), float(r["x"]), float(r["y"]), int(r["visible"]))
                for r in csv.DictReader(handle)]
    detections: dict[tuple[int, int], list[tuple[float, float, int]]] = {}
    with open(log / "truth" / "detections.csv", newline="") as handle:
        for r in csv.DictReader(handle):
            key = (int(r["time_ns"]) - first_ns, int(r["camera"]))
            detections.setdefault(key, []).append((float(r["cx"]), float(r["cy"]), SOURCES.index(r["source"])))
    return Truth(np.array(rows, dtype=np.float64).reshape(-1, 5), detections)


def truth_rows(truth: Truth, rate_hz: float) -> np.ndarray:
    """(R, 4) frame, ped_id, x, y of the visible pedestrians."""
    p = truth.pedestrians[truth.pedestrians[:, 4] == 1]
    return np.column_stack([np.round(p[:, 0] * 1e-9 * rate_hz), p[:, 1:4]])


@dataclass
class TrackedLog:
    """One log's tracks against its truth, frame by frame: a motmetrics accumulator (CLEAR, identity) and
    TrackEval's HOTA input (contiguous ids and similarities per frame)."""

    accumulator: mm.MOTAccumulator
    hota_data: dict[str, Any]


def accumulate(rows: np.ndarray, truth: Truth, rate_hz: float) -> TrackedLog:
    """Visible pedestrians versus tracks (frame, id, x, y) over the log's frames. HOTA's similarity of a pair is
    ``1 - d / MATCH_RADIUS`` (0 beyond it), so its thresholds α = 0.05 … 0.95 are radii of 0.475 … 0.025 m."""
    acc = mm.MOTAccumulator(auto_id=False)
    p = truth.pedestrians
    frame_of = np.round(p[:, 0] * 1e-9 * rate_hz).astype(np.int64)
    hyp_frame = rows[:, 0].astype(np.int64)
    gt_ids, hyp_ids, similarities = [], [], []
    # every frame with a pedestrian or a track: a track where nobody is (a poster, after the last walker) is a false
    # positive, which a loop over the truth's frames alone never saw
    for frame in np.union1d(frame_of, hyp_frame):  # evaluation only: one motmetrics update per frame
        gt = p[frame_of == frame]
        hyp = rows[hyp_frame == frame]
        hidden = gt[gt[:, 4] == 0]
        if len(hidden) and len(hyp):  # drop hypotheses that sit on an invisible pedestrian
            both = np.concatenate([gt[gt[:, 4] == 1], hidden])
            d = np.linalg.norm(hyp[:, None, 2:4] - both[None, :, 2:4], axis=-1)
            r, c = linear_sum_assignment(np.where(d <= MATCH_RADIUS, d, 1e6))
            on_hidden = r[(d[r, c] <= MATCH_RADIUS) & (c >= len(both) - len(hidden))]
            hyp = np.delete(hyp, on_hidden, axis=0)
        gt = gt[gt[:, 4] == 1]
        gap = np.linalg.norm(gt[:, None, 2:4] - hyp[None, :, 2:4], axis=-1)  # (G, H) even when one side is empty
        distances = np.where(gap <= MATCH_RADIUS, gap**2, np.nan)  # motmetrics: squared, NaN = no match
        acc.update(gt[:, 1].astype(int).tolist(), hyp[:, 1].astype(int).tolist(), distances, frameid=int(frame))
        gt_ids.append(gt[:, 1].astype(np.int64))
        hyp_ids.append(hyp[:, 1].astype(np.int64))
        similarities.append(np.clip(1.0 - gap / MATCH_RADIUS, 0.0, 1.0))
    return TrackedLog(acc, hota_input(gt_ids, hyp_ids, similarities))


def hota_input(gt_ids: list[np.ndarray], hyp_ids: list[np.ndarray], similarities: list[np.ndarray]) -> dict:
    """TrackEval's per-sequence data: ids renumbered 0 … K-1 over the sequence, one similarity matrix per frame."""
    data: dict[str, Any] = {"num_timesteps": len(gt_ids), "similarity_scores": similarities}
    for side, ids in (("gt", gt_ids), ("tracker", hyp_ids)):
        every = np.concatenate(ids) if ids else np.zeros(0, dtype=np.int64)
        unique = np.unique(every)
        data[f"{side}_ids"] = [np.searchsorted(unique, frame_ids) for frame_ids in ids]
        data[f"num_{side}_ids"], data[f"num_{side}_dets"] = len(unique), len(every)
    return data


def hota_metric() -> Any:
    """TrackEval's HOTA metric, or an ImportError saying how to install TrackEval."""
    import contextlib
    import io

    try:
        with contextlib.redirect_stdout(io.StringIO()):  # TrackEval prints about datasets it cannot load
            from trackeval.metrics import HOTA
    except ImportError as error:
        raise ImportError("HOTA needs TrackEval: pip install --no-deps trackeval==1.3.0 (its metadata asks for "
                          "opencv-python, which clashes with opencv-python-headless; HOTA uses numpy and scipy only)"
                          ) from error
    return HOTA()


def hota(sequences: list[dict[str, Any]]) -> dict[str, float]:
    """HOTA, DetA, AssA and LocA (means over the thresholds α) of all sequences together, by TrackEval."""
    metric = hota_metric()
    combined = metric.combine_sequences({str(i): metric.eval_sequence(data) for i, data in enumerate(sequences)})
    return {name: float(np.mean(combined[name])) for name in ("HOTA", "DetA", "AssA", "LocA")}


def tracking_metrics(logs: list[TrackedLog], names: list[str]) -> dict:
    """MOTA, IDF1, ID switches (py-motmetrics), HOTA (TrackEval) and the position error of matched pairs over all
    logs together."""
    accumulators = [s.accumulator for s in logs]
    metrics = ["mota", "idf1", "num_switches", "num_false_positives", "num_misses", "num_objects", "precision",
               "recall", "num_unique_objects", "mostly_tracked"]
    summary = mm.metrics.create().compute_many(accumulators, metrics=metrics, names=names, generate_overall=True)
    overall = summary.loc["OVERALL"]
    errors = np.sqrt(np.concatenate([a.mot_events.loc[a.mot_events["Type"].isin(["MATCH", "SWITCH"]), "D"]
                                     .to_numpy(dtype=float) for a in accumulators]))
    scores = hota([s.hota_data for s in logs])
    return {**{k: float(overall[k]) for k in metrics}, **{k.lower(): v for k, v in scores.items()},
            "matched": len(errors),
            "position_error_median_m": float(np.median(errors)) if len(errors) else float("nan"),
            "position_error_p95_m": float(np.percentile(errors, 95)) if len(errors) else float("nan"),
            "match_radius_m": MATCH_RADIUS}


def detection_sources(result: LabelResult, truth: Truth) -> np.ndarray:
    """What caused each detection that reached the classifier: index into SOURCES (-1 if not found)."""
    col = {c: i for i, c in enumerate(DETECTION_COLUMNS)}
    out = np.full(len(result.detections), -1)
    for i, row in enumerate(result.detections):
        candidates = truth.detections.get((int(row[col["image_offset_ns"]]), int(row[col["camera"]])), [])
        for cx, cy, source in candidates:
            if abs(cx - row[col["cx"]]) < 0.01 and abs(cy - row[col["cy"]]) < 0.01:
                out[i] = source
                break
    return out


# --- training the classifier on simulated logs ----------------------------------------------------

def nearest_truth(result: LabelResult, truth: Truth) -> tuple[np.ndarray, np.ndarray]:
    """Each detection's nearest truth pedestrian at its sweep: (D, 2) position and (D,) distance."""
    col = {c: i for i, c in enumerate(DETECTION_COLUMNS)}
    p = truth.pedestrians
    xy, distance = np.full((len(result.detections), 2), np.nan), np.full(len(result.detections), np.inf)
    for t in np.unique(result.detections[:, col["sweep_offset_ns"]]):
        rows = np.nonzero(result.detections[:, col["sweep_offset_ns"]] == t)[0]
        peds = p[p[:, 0] == t]
        if len(peds) == 0:
            continue
        d = np.linalg.norm(result.detections[rows][:, None, [col["x"], col["y"]]] - peds[None, :, 2:4], axis=-1)
        best = d.argmin(1)
        xy[rows], distance[rows] = peds[best, 2:4], d[np.arange(len(rows)), best]
    return xy, distance


@dataclass
class ClusterSet:
    """Clusters of simulated logs with their labels: voxels (K, 1, G, G, G), shape (K, 3), label (K,) 1 = person."""

    voxels: torch.Tensor
    shape: np.ndarray
    label: np.ndarray
    along_error: np.ndarray  # person clusters: distance from the visible surface to the body centre along the ray (m)
    logs: np.ndarray  # index of the log each cluster comes from


def cluster_set(logs: list[Path], config: LabelConfig, progress: bool = True) -> ClusterSet:
    """Run the front end (no classifier, no surface offset) over simulated logs and label every cluster
    by what caused its detection (person 1; poster or clutter 0): ``image_branch.collect`` without patches."""
    from .image_branch import collect

    return collect(logs, config, patches=False, progress=progress).clusters


def train_from_logs(logs: list[Path], out: Path, config: LabelConfig, epochs: int = 10, seed: int = 0,
                    held_out: float = 0.2, max_clusters: int = 6000, progress: bool = True) -> dict:
    """Train the 3D CNN and fit the geometric rule and the surface offset on the clusters of simulated logs;
    the last ``held_out`` share of the logs is kept out of training and scored. Consecutive sweeps give
    nearly the same clusters, so at most ``max_clusters`` random ones train. Saves the file ``out``."""
    from .classifier import fit_geometric_rule, pedestrian_probability, save_classifier, train_classifier
    from .image_branch import surface_offset

    data = cluster_set(logs, config, progress)
    first_held = int(np.ceil(len(logs) * (1 - held_out))) if len(logs) > 1 else len(logs)
    train, test = data.logs < first_held, data.logs >= first_held
    chosen = np.random.default_rng(seed).permutation(np.nonzero(train)[0])[:max_clusters]
    train = np.isin(np.arange(len(train)), chosen)
    # refused before training: logs without a pedestrian cluster had given a NaN offset, saved in the file
    offset = surface_offset(data, train, f"the training logs {[str(log) for log in logs[:first_held]][:3]}")
    model = train_classifier(data.voxels[torch.from_numpy(train)], torch.from_numpy(data.label[train]), epochs=epochs, seed=seed,
                             progress=progress)
    rule = fit_geometric_rule(data.shape[train], data.label[train])

    def scores(keep: np.ndarray, label: np.ndarray) -> dict:
        return {"pedestrians_kept": float(keep[label == 1].mean()), "others_rejected": float((~keep[label == 0]).mean())}

    report: dict[str, object] = {"logs": len(logs), "train_clusters": int(train.sum()), "held_out_clusters": int(test.sum()),
              "train_pedestrians": int(data.label[train].sum()), "surface_offset": offset, "epochs": epochs,
              "seed": seed}
    if test.any():
        probability, _ = pedestrian_probability(model, data.voxels[torch.from_numpy(test)])
        report["held_out_cnn"] = scores(probability >= 0.5, data.label[test])
        report["held_out_geometric"] = scores(rule(data.shape[test]), data.label[test])
    save_classifier(model, rule, out, {"surface_offset": offset, "training": report})
    return report


# --- the experiment -------------------------------------------------------------------------------

def log_folders(root: Path) -> list[Path]:
    """The simulated logs (folders with bag/ and truth/) under ``root``, sorted."""
    logs = sorted(p for p in root.iterdir() if (p / "bag").is_dir() and (p / "truth").is_dir()) if root.is_dir() else []
    if not logs:
        raise FileNotFoundError(f"{root}: no simulated logs (<log>/bag, <log>/truth); run agcnn simulate-log")
    return logs


def camera_visible(truth: Truth, logs_truth: Path, first_ns: int, min_visibility: float) -> Truth:
    """The truth restricted to pedestrians a camera could detect (the labeller starts a track only from a box)."""
    with open(logs_truth / "truth" / "pedestrians.csv", newline="") as handle:
        share = np.array([float(r["camera_visibility"]) for r in csv.DictReader(handle)])
    p = truth.pedestrians.copy()
    p[:, 4] = p[:, 4] * (share >= min_visibility)
    return Truth(p, truth.detections)


def classifier_rows(result: LabelResult, truth: Truth, rule: object) -> dict:
    """Poster rejection and pedestrian retention of the CNN, the geometric rule and no classifier on the
    detections that reached the classifier, traced to their cause."""
    col = {c: i for i, c in enumerate(DETECTION_COLUMNS)}
    source = detection_sources(result, truth)
    shape = result.detections[:, [col["thickness"], col["width"], col["height"]]]
    decisions = {"cnn": result.detections[:, col["pedestrian"]] > 0, "geometric": rule(shape),  # type: ignore[operator]
                 "none": np.ones(len(source), dtype=bool)}
    return {name: {"posters_rejected": int((~keep[source == 1]).sum()), "pedestrians_kept": int(keep[source == 0].sum()),
                   "posters": int((source == 1).sum()), "pedestrians": int((source == 0).sum())}
            for name, keep in decisions.items()}  # counts: a log without posters pools as it is, not as NaN


def pool_classifier_rows(rows: list[dict]) -> dict:
    """``classifier_rows`` of several logs pooled: each method's shares over all their detections (None where
    there were none to share)."""
    pooled = {}
    for name in rows[0]:
        total = {key: sum(row[name][key] for row in rows) for key in rows[0][name]}
        pooled[name] = {
            "poster_rejected": total["posters_rejected"] / total["posters"] if total["posters"] else None,
            "pedestrians_kept": total["pedestrians_kept"] / total["pedestrians"] if total["pedestrians"] else None,
            "posters": total["posters"], "pedestrians": total["pedestrians"]}
    return pooled


PARTS = ("all", "tracking", "on-vehicle")


def run_experiment(data: Path, out: Path, weights: Path | None = None, epochs: int = 100,
                   seeds: tuple[int, ...] = (0, 1, 2), part: str = "all", progress: bool = True) -> dict:
    """Tracking and classifier scores on the test logs, speed, and the on-vehicle model trained on auto-labels
    versus on the truth (both tested on the truth of the test logs); ``part`` runs one of the two."""
    from dataclasses import replace

    from ..onvehicle import OBS_LEN, PRED_LEN
    from .classifier import load_classifier
    from .output import write_dataset
    from .pipeline import label_bag
    from .world import fill_gaps

    if part != "on-vehicle":
        hota_metric()  # TrackEval missing: say so now, not after labelling every test log
    _, rule, blob = load_classifier(weights)
    config = LabelConfig()
    results: dict[str, object] = {"classifier_training": blob.get("training"), "label_config": {
        "max_gap": config.max_gap, "min_score": config.min_score, "n_init": config.tracker.n_init,
        "max_misses": config.tracker.max_misses}}
    tracking, classifier, speed = {}, {}, {}
    labelled: dict[str, list[tuple[Path, LabelResult]]] = {}
    for method in ("cnn", "geometric", "none") if part != "on-vehicle" else ():
        runs = [(log, label_bag(log / "bag", config=replace(config, classifier=method), classifier=weights,
                                progress=False)) for log in tqdm(log_folders(data / "test"), desc=f"test ({method})",
                                                                disable=not progress)]
        labelled[method] = runs
        truths = [read_truth(log, r.first_ns) for log, r in runs]
        names = [log.name for log, _ in runs]
        tracking[method] = {
            "visible": tracking_metrics([accumulate(r.rows, t, config.rate_hz) for (_, r), t in zip(runs, truths)],
                                        names),
            "camera_visible": tracking_metrics(
                [accumulate(r.rows, camera_visible(t, log, r.first_ns, 0.25), config.rate_hz)
                 for (log, r), t in zip(runs, truths)], names)}
        sweeps, cpu = sum(r.counts["sweeps"] for _, r in runs), sum(r.cpu_seconds for _, r in runs)
        speed[method] = {"sweeps": sweeps, "cpu_seconds": cpu, "sweeps_per_second": sweeps / cpu,
                         "wall_seconds": sum(r.seconds for _, r in runs)}
        if method == "cnn":
            classifier = pool_classifier_rows([classifier_rows(r, t, rule) for (_, r), t in zip(runs, truths)])
    if part != "on-vehicle":
        results.update({"tracking": tracking, "classifier": classifier, "speed": speed})
    if part == "tracking":
        return results

    # the on-vehicle model on auto-labels versus on the truth (visible pedestrians, gaps filled the same way)
    root = out / "datasets"
    for phase in ("train", "val", "test"):
        logs = log_folders(data / phase)
        runs = labelled["cnn"] if phase == "test" and "cnn" in labelled else [
            (log, label_bag(log / "bag", config=config, classifier=weights, progress=False))
            for log in tqdm(logs, desc=f"{phase} (labelling)", disable=not progress)]
        for log, r in runs:
            write_dataset(root, "auto", log.name, r.rows, phase)
            truth_filled, _, _ = fill_gaps(truth_rows(read_truth(log, r.first_ns), config.rate_hz), config.max_gap)
            write_dataset(root, "truth", log.name, truth_filled, phase)
    results["on_vehicle"] = train_compare(root, out, epochs, seeds, OBS_LEN, PRED_LEN)
    return results


def train_compare(root: Path, out: Path, epochs: int, seeds: tuple[int, ...], obs_len: int, pred_len: int) -> dict:
    """Train each shipped on-vehicle model's recipe (its head and the setting ``experiment on-vehicle-cross``
    chose on validation) on ``auto`` and on ``truth``, once per seed; test all on the truth. Rows hold the mean
    and std over the seeds; ``ade_ratio`` per head is the mean auto ADE over the mean truth ADE."""
    from ..checkpoint import load_checkpoint
    from ..data import load_split
    from ..evaluate import baseline_forecaster, coverage_intervals, evaluate, network_forecaster
    from ..onvehicle import CROSS_HEADS, SHIPPED, _cross_model

    test = load_split(root, "truth", "test", obs_len, pred_len, min_peds=1)
    rows: dict[str, dict[str, Any]] = {b: evaluate(baseline_forecaster(b, pred_len), test, seeds=(0,))
                                       for b in ("linear", "cv")}
    ratios, settings = {}, {}
    for head in CROSS_HEADS:
        settings[head] = str(load_checkpoint(SHIPPED[head])[1]["selection"]["chosen"])
        for name in ("auto", "truth"):
            runs: list[dict[str, Any]] = []
            for seed in seeds:
                model, _ = _cross_model(root, name, head, settings[head], out / f"seed{seed}", epochs, seed, None)
                forecaster = network_forecaster(model)
                runs.append({**evaluate(forecaster, test, seeds=(seed,)),
                             **(coverage_intervals(forecaster, test) if head == "probabilistic" else {})})
            rows[f"{head}-{name}"] = {**{k: float(np.mean([r[k] for r in runs])) for k in runs[0]
                                         if isinstance(runs[0][k], float)},
                                      # the sample spread (n − 1), as every other "± over seeds" of the README
                                      **{f"{k}_seed_std": float(np.std([r[k] for r in runs], ddof=1))
                                         if len(runs) > 1 else 0.0 for k in ("ade", "fde")},
                                      "train_scenes": len(load_split(root, name, "train", obs_len, pred_len, min_peds=1))}
        ratios[head] = rows[f"{head}-auto"]["ade"] / rows[f"{head}-truth"]["ade"]
    return {"test": {"scenes": len(test), "pedestrians": test.num_peds}, "epochs": epochs, "seeds": list(seeds),
            "seed_std": "sample", "settings": settings, "rows": rows, "ade_ratio": ratios}
