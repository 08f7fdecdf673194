"""The classifier's 2D CNN branch on simulated logs with camera images (``agcnn simulate-log --images``).

``collect`` runs the front end with no classifier over simulated logs and labels each cluster by what
caused its box in the simulator's truth, optionally with each box's image patch (``patch_set``; without
patches it gives ``experiment.cluster_set``'s clusters); ``held_out_split`` and ``surface_offset`` are the
training recipe's split and offset; ``fit`` trains a ``ClusterNet`` on them with or without the image branch;
``agcnn label train-classifier LOGS --image-branch`` ships such a file, and
``agcnn label evaluate-image-branch DATA`` trains both kinds on ``DATA/train`` and scores them on the
held-out ``DATA/test`` logs (poster rejection, pedestrian retention): results/labelling_image_branch.json.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ..files import write_text_atomic
from .classifier import (
    ClassifierConfig,
    ClusterNet,
    fit_geometric_rule,
    pedestrian_probability,
    save_classifier,
    train_classifier,
)
from .config import Topics
from .experiment import SOURCES, ClusterSet, detection_sources, log_folders, nearest_truth, read_truth
from .inputs import require_images
from .pipeline import DETECTION_COLUMNS, LabelConfig, label_bag
from .rosio import BagError, BagReader

BEGIN, END = "<!-- BEGIN labelling-image-branch -->", "<!-- END labelling-image-branch -->"
MODELS = {"3d": "3D CNN (occupancy grid only)", "3d+2d": "3D CNN + 2D CNN on the image patch"}


@dataclass
class PatchSet:
    """Labelled clusters with their image patches (K, 3, H, W) uint8 and what caused each box (K,)."""

    clusters: ClusterSet
    patches: torch.Tensor | None  # None when collected without patches
    source: np.ndarray  # index into experiment.SOURCES: person, poster, clutter


def check_images(logs: list[Path], topics: Topics) -> None:
    """Refuse logs whose bag lacks a camera's image topic, naming the log and the topic."""
    for log in logs:
        with BagReader(log / "bag") as reader:
            for camera in topics.cameras:
                try:
                    require_images(reader, topics.image_topic(camera))
                except BagError as error:
                    raise ValueError(f"{log}: the image branch needs camera images: {error} "
                                     "(simulate the log with agcnn simulate-log --images)") from None


def collect(logs: list[Path], config: LabelConfig, patches: bool, progress: bool = True) -> PatchSet:
    """The front end (no classifier, no surface offset) over simulated logs; every cluster whose box the truth
    explains, labelled person 1 (poster or clutter 0), with the visible surface's distance to the body centre
    along the ray for persons, and with its box's image patch if ``patches``."""
    config = replace(config, classifier="none", surface_offset=0.0)
    col = {c: i for i, c in enumerate(DETECTION_COLUMNS)}
    parts, images = [], []
    for index, log in enumerate(tqdm(logs, desc="logs", disable=not progress)):
        result = label_bag(log / "bag", config=config, keep_voxels=True, keep_patches=patches, progress=False)
        if result.voxels is None or (patches and result.patches is None):
            continue
        truth = read_truth(log, result.first_ns)
        source = detection_sources(result, truth)
        known = source >= 0
        xy, _ = nearest_truth(result, truth)
        surface = result.detections[:, [col["x"], col["y"]]]
        ray = surface - result.detections[:, [col["sensor_x"], col["sensor_y"]]]
        along = np.einsum("kd,kd->k", xy - surface, ray / np.linalg.norm(ray, axis=1, keepdims=True))
        shape = result.detections[:, [col["thickness"], col["width"], col["height"]]]
        if result.patches is not None:
            images.append(torch.from_numpy(result.patches[known]))
        parts.append((result.voxels[torch.from_numpy(known)].float(), shape[known], (source[known] == 0).astype(np.int64),
                      np.where(source[known] == 0, along[known], np.nan), np.full(known.sum(), index), source[known]))
    if not parts:
        raise ValueError(f"no clusters in the logs {[str(log) for log in logs]}")
    clusters = ClusterSet(torch.cat([p[0] for p in parts]), *(np.concatenate([p[i] for p in parts]) for i in range(1, 5)))
    return PatchSet(clusters, torch.cat(images) if patches else None, np.concatenate([p[5] for p in parts]))


def patch_set(logs: list[Path], config: LabelConfig, progress: bool = True) -> PatchSet:
    """``collect`` with each cluster's image patch."""
    return collect(logs, config, True, progress)


def first_held_out(logs: list[Path], held_out: float) -> int:
    """Index of the first of the last ``held_out`` share of ``logs`` (len(logs) with ``held_out`` 0); refuses a
    share that holds out no log or every log."""
    count = len(logs)
    first = int(np.ceil(count * (1 - held_out)))
    if held_out > 0 and not 0 < first < count:
        raise ValueError(f"holding out {held_out:g} of {count} logs ({', '.join(str(p) for p in logs)}) leaves "
                         f"{count - first} to score and {first} to train; give more logs or --held-out 0 (no scores)")
    return first


def held_out_split(logs: np.ndarray, first_held: int, seed: int, max_clusters: int) -> tuple[np.ndarray, np.ndarray]:
    """Training and held-out cluster indices of clusters from log indices ``logs``: the logs from ``first_held`` on
    are held out (``first_held_out``); at most ``max_clusters`` random others train."""
    train = np.random.default_rng(seed).permutation(np.nonzero(logs < first_held)[0])[:max_clusters]
    return train, np.nonzero(logs >= first_held)[0]


def surface_offset(clusters: ClusterSet, rows: np.ndarray, where: str) -> float:
    """Median distance from the visible surface to the body centre of the pedestrian clusters among ``rows``
    (of the logs ``where``); refuses rows without one."""
    along = clusters.along_error[rows][clusters.label[rows] == 1]
    along = along[np.isfinite(along)]
    if len(along) == 0:
        raise ValueError(f"{where}: no pedestrian clusters to fit the surface offset on (and train on)")
    return float(np.median(along))


def fit(data: PatchSet, rows: np.ndarray, image_branch: bool, epochs: int, seed: int,
        progress: bool = True) -> ClusterNet:
    """A ClusterNet trained on the clusters ``rows`` of ``data``, with or without the image branch."""
    c = data.clusters
    if image_branch and data.patches is None:
        raise ValueError("an image branch needs clusters collected with their patches")
    return train_classifier(c.voxels[rows], torch.from_numpy(c.label[rows]),
                            data.patches[rows] if data.patches is not None and image_branch else None,
                            ClassifierConfig(image_branch=image_branch), epochs=epochs, seed=seed, progress=progress)


def probabilities(model: ClusterNet, data: PatchSet, rows: np.ndarray) -> np.ndarray:
    patches = data.patches[rows].float() / 255.0 if model.image is not None and data.patches is not None else None
    return pedestrian_probability(model, data.clusters.voxels[rows], patches)[0]


def scores(keep: np.ndarray, source: np.ndarray) -> dict[str, float | int]:
    """Share kept of the pedestrians' boxes, rejected of the posters' and the clutter's, and their counts."""
    out: dict[str, float | int] = counts(source)
    for index, key in enumerate(("pedestrians_kept", "posters_rejected", "clutter_rejected")):
        mine = source == index
        if mine.any():
            out[key] = float(keep[mine].mean() if index == 0 else (~keep[mine]).mean())
    return out


def counts(source: np.ndarray) -> dict[str, float | int]:
    return {f"{name}_count": int((source == index).sum()) for index, name in enumerate(SOURCES)}


def train_with_images(logs: list[Path], out: Path, config: LabelConfig, epochs: int = 10, seed: int = 0,
                      held_out: float = 0.2, max_clusters: int = 6000, progress: bool = True) -> dict:
    """``experiment.train_from_logs`` with the image branch: the last ``held_out`` share of the logs is scored,
    at most ``max_clusters`` random clusters of the others train; saves the file ``out``."""
    check_images(logs, Topics())
    first_held = first_held_out(logs, held_out)
    data = patch_set(logs, config, progress)
    c = data.clusters
    train, test = held_out_split(c.logs, first_held, seed, max_clusters)
    where = ", ".join(str(log) for log in logs[:first_held])
    offset = surface_offset(c, train, where)  # before training: refuses logs without pedestrians
    model = fit(data, train, True, epochs, seed, progress)
    report: dict[str, object] = {"logs": len(logs), "train_clusters": len(train), "held_out_clusters": len(test),
                                 "train_pedestrians": int(c.label[train].sum()), "epochs": epochs, "seed": seed,
                                 "image_branch": True}
    if len(test):
        report["held_out_cnn"] = scores(probabilities(model, data, test) >= 0.5, data.source[test])
    report["surface_offset"] = offset
    save(model, data, train, offset, out, report)
    return report


def save(model: ClusterNet, data: PatchSet, rows: np.ndarray, offset: float, out: Path, report: dict) -> None:
    """Save ``model`` with the geometric rule fitted on the clusters ``rows`` and the surface ``offset``, as
    ``load_classifier`` reads it."""
    c = data.clusters
    rule = fit_geometric_rule(c.shape[rows], c.label[rows])
    out.parent.mkdir(parents=True, exist_ok=True)
    save_classifier(model, rule, out, {"surface_offset": offset, "training": {**report, "surface_offset": offset}})


def evaluate(root: Path, weights: dict[str, Path], epochs: int = 10, seed: int = 0, max_clusters: int = 6000,
             progress: bool = True) -> dict:
    """Both classifiers trained on the clusters of ``root/train`` (the same ones, the same seed), scored on
    ``root/test``: poster and clutter rejection and pedestrian retention at probability 0.5; each saved as
    ``weights[name]`` (a file ``agcnn label --weights`` reads) for the names of ``MODELS``."""
    train_logs, test_logs = log_folders(root / "train"), log_folders(root / "test")
    check_images(train_logs + test_logs, Topics())
    config = LabelConfig()
    train, test = patch_set(train_logs, config, progress), patch_set(test_logs, config, progress)
    rows = np.random.default_rng(seed).permutation(len(train.source))[:max_clusters]
    offset = surface_offset(train.clusters, rows, ", ".join(str(p) for p in train_logs))
    if not (test.source == 0).any():
        raise ValueError(f"{', '.join(str(p) for p in test_logs)}: no pedestrian clusters in the test logs to score")
    every = np.arange(len(test.source))
    results: dict[str, object] = {
        "data": str(root), "train_logs": [p.name for p in train_logs], "test_logs": [p.name for p in test_logs],
        "train_clusters": counts(train.source[rows]), "epochs": epochs, "seed": seed}
    for name, branch in (("3d", False), ("3d+2d", True)):
        model = fit(train, rows, branch, epochs, seed, progress)
        results[name] = scores(probabilities(model, test, every) >= 0.5, test.source)
        save(model, train, rows, offset, weights[name],
             {"epochs": epochs, "seed": seed, "test": results[name]})
    return results


def format_section(results: dict) -> str:
    """The README paragraph and table of ``results`` (the JSON ``evaluate`` wrote)."""
    test = results["3d"]
    clusters = sum(results["train_clusters"].values())
    lines = [f"_Generated by `agcnn label evaluate-image-branch` from `results/labelling_image_branch.json`: "
             f"{len(results['train_logs'])} train logs ({clusters} clusters), {len(results['test_logs'])} held-out "
             f"test logs ({test['person_count']} pedestrian, {test['poster_count']} poster, {test['clutter_count']} "
             f"clutter boxes), {results['epochs']} epochs, seed {results['seed']}._", "",
             "| classifier | posters rejected | clutter rejected | pedestrians kept |", "|---|---|---|---|"]
    def share(r: dict, key: str) -> str:  # "–" where the test logs have no box of that kind
        return f"{100 * r[key]:.1f} %" if key in r else "–"

    for key, label in MODELS.items():
        r = results[key]
        lines.append(f"| {label} | {share(r, 'posters_rejected')} | {share(r, 'clutter_rejected')} | "
                     f"{share(r, 'pedestrians_kept')} |")
    return "\n".join(lines)


def write_section(readme: Path, results: dict) -> None:
    """Replace the text between the BEGIN / END markers of ``readme`` with ``format_section(results)``."""
    text = readme.read_text()
    pattern = re.compile(re.escape(BEGIN) + ".*?" + re.escape(END), re.S)
    if not pattern.search(text):
        raise ValueError(f"{readme}: no {BEGIN} ... {END} block to fill")
    write_text_atomic(readme, pattern.sub(lambda _: f"{BEGIN}\n{format_section(results)}\n{END}", text))


def write_results(results: dict, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results, indent=1) + "\n")
