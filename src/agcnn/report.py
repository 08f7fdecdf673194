"""Results as tables and plots: the paper's Table 1 on ETH/UCY (every method through one evaluator, JSON and
markdown), the on-vehicle experiment, and the README sections generated from both."""

from __future__ import annotations

import json
import math
import re
import statistics
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from .anchors import load_social_stgcnn
from .checkpoint import PRETRAINED_DIR, load_checkpoint, read_checkpoint
from .data import SPLITS, load_split
from .evaluate import (
    SAMPLED_BASELINES,
    baseline_forecaster,
    coverage_gap,
    evaluate,
    fit_baseline_scale,
    network_forecaster,
    permutation_sensitivity,
    with_calibration,
)
from .files import OutputError, check_result_file, write_text_atomic
from .gaussian import region_probability
from .model import AttentionalGCNN

BASELINES = {"linear": "Linear", "cv": "Constant velocity",
             "cv-sampled": "Constant velocity, velocity axes scaled (σ on validation)",
             "cv-spread": "Constant velocity, observed speed spread (scale on validation)"}
ANCHOR = "social-stgcnn-official"
INDEPENDENT = "-independent"  # a model with fitted step correlation, evaluated with independent steps instead
LABELS = {
    **BASELINES,
    ANCHOR: "Social-STGCNN (official weights)",
    "stgcnn-probabilistic": "Social-STGCNN (trained here)",
    "stgcnn-probabilistic" + INDEPENDENT: "Social-STGCNN (trained here), independent steps",
    "probabilistic": "Ours, probabilistic",
    "probabilistic" + INDEPENDENT: "Ours, probabilistic, independent steps",
    "deterministic": "Ours, deterministic",
    "equivariant-probabilistic": "Ours, probabilistic, equivariant TXP",
    "equivariant-probabilistic" + INDEPENDENT: "Ours, probabilistic, equivariant TXP, independent steps",
    "equivariant-deterministic": "Ours, deterministic, equivariant TXP",
    "equivariant-probabilistic-position-nll": "Ours, probabilistic, equivariant TXP, trained on position NLL",
    "npa-literal-probabilistic": "Ours, probabilistic, NPA as printed (ablation)",
    "heading-probabilistic": "Ours, heading frame, position Gaussians with a fitted tail, fitted joint design",
    "heading-probabilistic" + "-mc": "Ours, heading frame, position Gaussians with a fitted tail, random samples",
    "heading-deterministic": "Ours, deterministic, heading frame",
    "heading-speed-probabilistic": "Ours, heading frame in units of the walker's speed, quantized joint samples",
    "heading-speed-probabilistic" + "-mc": "Ours, heading frame in units of the walker's speed, random samples",
    "heading-stgcnn-probabilistic": "Social-STGCNN kernel, heading frame, position Gaussians with a fitted tail, fitted design",
    "heading-stgcnn-probabilistic" + "-mc":
        "Social-STGCNN kernel, heading frame, position Gaussians with a fitted tail, random samples",
}
PLOTTED = (ANCHOR, "equivariant-probabilistic", "equivariant-probabilistic" + INDEPENDENT,
           "equivariant-probabilistic-position-nll")  # the reliability plot's curves
QMC_MODELS = (ANCHOR, "probabilistic", "equivariant-probabilistic", "equivariant-probabilistic" + INDEPENDENT)
OBS_LEN, PRED_LEN = 8, 12  # the benchmark's windows (what load_split cuts by default)
SPLIT_LABELS = {"eth": "ETH", "hotel": "Hotel", "univ": "Univ", "zara1": "Zara1", "zara2": "Zara2"}


def _model_files(models: str | Path, split: str) -> dict[str, Path]:
    """Models of ``split`` in a folder: shipped-style ``<split>-<name>.pt`` or run dirs ``<split>-<name>/final.pt``."""
    folder = PRETRAINED_DIR if str(models) == "pretrained" else Path(models)
    if not folder.is_dir():
        raise FileNotFoundError(f"--models {models}: " + ("is a file; --models takes a folder of <split>-<name>.pt or "
                                                          "<split>-<name>/final.pt" if folder.is_file() else "no such folder"))
    found = {p.stem[len(split) + 1 :]: p for p in sorted(folder.glob(f"{split}-*.pt"))}
    for run in sorted(p for p in folder.glob(f"{split}-*") if p.is_dir()):
        name, final = run.name[len(split) + 1 :], run / "final.pt"
        if not final.is_file():
            warnings.warn(f"{run}: no final.pt (an unfinished run?); skipped", stacklevel=2)
        elif name in found:  # agcnn fit-tail/fit-design --out writes <split>-<name>.pt beside the run it fitted
            raise FileNotFoundError(f"--models {models}: both {found[name]} and {final} are {split}-{name}; "
                                    "move one of them (which to score is not clear)")
        else:
            found[name] = final
    if not found:  # evaluating only the baselines would look like a result
        raise FileNotFoundError(f"--models {models}: no {split}-<name>.pt or {split}-<name>/final.pt in it")
    return found


def _warn_strays(models: str | Path, splits: list[str]) -> None:
    """Say which ``.pt`` files of a --models folder look meant for an evaluated split but miss its ``<split>-<name>.pt``
    pattern (``zara1_x.pt``, ``Zara1-x.pt``): a typo would otherwise drop a model without a word. Other models
    (another dataset's, the on-vehicle ones) are not meant for these splits and pass unremarked."""
    folder = PRETRAINED_DIR if str(models) == "pretrained" else Path(models)
    strays = sorted(p.name for p in folder.glob("*.pt")
                    if any(p.name.lower().startswith(s) and not p.name.startswith(f"{s}-") for s in splits))
    if strays:
        warnings.warn(f"--models {models}: {', '.join(strays[:5])}{', …' if len(strays) > 5 else ''} match no "
                      f"<split>-<name>.pt of {', '.join(splits)}; skipped", stacklevel=3)


def _split_model(path: Path, split: str) -> AttentionalGCNN:
    """The model at ``path``, refused when it was trained on another ETH/UCY split: each split's training data
    holds the other splits' test recordings, so its score would be a leak. Models of other datasets pass
    (a cross-dataset test)."""
    model, meta = load_checkpoint(path)
    windows = (model.config.obs_len, model.config.pred_len)
    if windows != (OBS_LEN, PRED_LEN):
        raise ValueError(f"{path}: observes {windows[0]} and predicts {windows[1]} steps; this benchmark's scenes are "
                         f"{OBS_LEN} + {PRED_LEN} (an on-vehicle model: agcnn experiment on-vehicle scores those)")
    recipe = meta.get("train_config")
    trained = recipe.get("split") if isinstance(recipe, dict) else None
    if trained in SPLITS and trained != split:
        raise ValueError(f"{path}: trained on the {trained} split, scored here as {split}: its training data holds "
                         f"{split}'s test recordings, so the score would be a leak; use the {split} model")
    return model


def evaluate_table(
    root: Path,
    splits: list[str],
    models: str | Path = "pretrained",
    anchors: str | Path | None = None,
    seeds: tuple[int, ...] = (0, 1, 2),
    sampler: str | None = None,
    num_samples: int = 20,
    baselines: bool = True,
    phase: str = "test",
    stride: int = 1,
) -> dict:
    """Evaluate baselines, the official Social-STGCNN weights (if ``anchors``) and every model per split, on its
    ``phase`` ("test", or "val": what model selection sees), with steps of ``stride`` annotated frames (2: a pace
    shift, the same people walking twice as far per step).

    ``sampler`` None: each model draws its own way (``ModelConfig.sampler``), and a model that does not draw
    Monte-Carlo samples gets a second row ``<name>-mc`` that does."""
    per_split: dict[str, dict[str, dict]] = {}
    # every model is loaded (and so checked) before any evaluation: a bad --models or file fails at once
    loaded = {split: {name: _split_model(path, split) for name, path in _model_files(models, split).items()}
              for split in splits}
    _warn_strays(models, splits)
    for split in splits:
        scenes = load_split(root, split, phase, stride=stride)
        rows: dict[str, dict] = {}
        for name in BASELINES if baselines else ():
            scale, fit = None, None
            if name in SAMPLED_BASELINES:  # the spread is chosen on validation, as a model's hyper-parameters
                scale, fit = fit_baseline_scale(name, load_split(root, split, "val", stride=stride), num_samples)
            rows[name] = evaluate(baseline_forecaster(name, scenes.pred_len, num_samples, scale=scale), scenes, seeds)
            if fit is not None:
                rows[name]["scale_fit"] = {"chosen": scale, "val_bon_ped_ade_plus_fde": fit}
        if anchors is not None:
            model = load_social_stgcnn(Path(anchors) / split / "val_best.pth")
            rows[ANCHOR] = evaluate(network_forecaster(model, num_samples, sampler or "mc"), scenes, seeds)
            rows[ANCHOR]["permutation"] = permutation_sensitivity(model, scenes)
        for name, model in loaded[split].items():
            rows[name] = evaluate(network_forecaster(model, num_samples, sampler), scenes, seeds)
            rows[name]["permutation"] = permutation_sensitivity(model, scenes)
            if sampler is None and model.config.head == "probabilistic" and model.config.sampler != "mc":
                rows[name + "-mc"] = evaluate(network_forecaster(model, num_samples, "mc"), scenes, seeds)
            if model.config.step_correlation:  # what the fitted step correlation changes (a tail fitted for the
                independent = with_calibration(model, step_correlation=0.0, position_tail=None)  # correlated one goes)
                rows[name + INDEPENDENT] = evaluate(network_forecaster(independent, num_samples, sampler), scenes, seeds)
        per_split[split] = rows
        print(f"evaluated {split}: {len(rows)} methods", flush=True)
    methods = [m for m in per_split[splits[0]] if all(m in per_split[s] for s in splits)]
    average = {
        m: {k: statistics.fmean(per_split[s][m][k] for s in splits)
            for k, v in per_split[splits[0]][m].items() if isinstance(v, (int, float))}
        for m in methods
    }
    for m in methods:
        if "permutation" in per_split[splits[0]][m]:
            average[m]["perm_mean_shift_m"] = statistics.fmean(
                per_split[s][m]["permutation"]["mean_shift_m"] for s in splits)
    return {
        "protocol": {"phase": phase, "frame_stride": stride, "obs_len": 8, "pred_len": 12, "samples": num_samples,
                     "sampler": sampler, "seeds": list(seeds),
                     "note": "bon_ped: min over samples per pedestrian (Social-STGCNN); bon_scene: per-scene "
                             "min of summed error (Social-GAN); nll: per step, displacement, nats"},
        "splits": per_split,
        "average": average,
    }


VELOCITY_WINDOWS = (1, 2, 3, 4, 7)
SELECTED_WINDOWS = {"chosen on validation": "k chosen on validation", "best on test": "best k on each test split (oracle)"}


def velocity_window_table(root: Path, splits: list[str], windows: tuple[int, ...] = VELOCITY_WINDOWS) -> dict:
    """How far a better velocity estimate takes a single path: constant velocity from the mean of the last k
    displacements, on validation and test of every split. The window a user could pick (lowest validation
    ADE + FDE, as the deterministic model is selected) and the one that is best on test (an oracle) bound
    what a CV-like single path reaches on these splits."""
    per_split: dict[str, dict] = {}
    for split in splits:
        row: dict = {}
        for phase in ("val", "test"):
            scenes = load_split(root, split, phase)
            row[phase] = {str(k): {m: v for m, v in evaluate(baseline_forecaster("cv", scenes.pred_len, window=k),
                                                             scenes, seeds=(0,)).items() if m in ("ade", "fde")}
                          for k in windows}
        score = {phase: {k: row[phase][str(k)]["ade"] + row[phase][str(k)]["fde"] for k in windows}
                 for phase in ("val", "test")}
        row["window"] = {"chosen on validation": min(windows, key=lambda k: score["val"][k]),
                         "best on test": min(windows, key=lambda k: score["test"][k])}
        per_split[split] = row
        print(f"{split}: window chosen on validation {row['window']['chosen on validation']}, "
              f"best on test {row['window']['best on test']}", flush=True)
    picks = {f"window {k}": dict.fromkeys(splits, k) for k in windows}  # average name → window per split
    picks.update({name: {s: per_split[s]["window"][name] for s in splits} for name in SELECTED_WINDOWS})
    average = {name: {m: statistics.fmean(per_split[s]["test"][str(pick[s])][m] for s in splits) for m in ("ade", "fde")}
               for name, pick in picks.items()}
    return {"windows": list(windows), "selection": "lowest ADE + FDE", "splits": per_split, "average": average}


def format_velocity_window(study: dict, table: dict | None = None) -> str:
    """Test ADE/FDE of windowed constant velocity per split, the validation-chosen and the best window, and
    (from Table 1's results) our deterministic model beside them."""
    splits = list(study["splits"])
    lines = _header("constant velocity, mean of the last k steps (test)", splits)
    for k in study["windows"]:
        cells = [_cell(study["splits"][s]["test"][str(k)], "ade", "fde") for s in splits]
        lines.append(f"| k = {k} | " + " | ".join(cells) + f" | {_cell(study['average'][f'window {k}'], 'ade', 'fde')} |")
    for name, label in SELECTED_WINDOWS.items():
        picked = {s: study["splits"][s]["window"][name] for s in splits}
        cells = [f"{_cell(study['splits'][s]['test'][str(picked[s])], 'ade', 'fde')} (k = {picked[s]})" for s in splits]
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {_cell(study['average'][name], 'ade', 'fde')} |")
    if table is not None:
        lines += [_method_row(table, name, "ade", "fde") for name in ("deterministic", "equivariant-deterministic")
                  if name in table["average"]]
    return "\n".join(lines)


def _cell(metrics: dict | None, ade: str, fde: str) -> str:
    if metrics is None or ade not in metrics:
        return "–"
    return f"{metrics[ade]:.2f}/{metrics[fde]:.2f}"


def _header(title: str, splits: list[str]) -> list[str]:
    return [f"| {title} | " + " | ".join(SPLIT_LABELS.get(s, s) for s in splits) + " | Average |",
            "|" + "---|" * (len(splits) + 2)]


def _method_row(results: dict, method: str, ade: str, fde: str) -> str:
    """One method of ``evaluate_table``'s results: its label, a cell per split and the average."""
    cells = [_cell(results["splits"][s].get(method), ade, fde) for s in results["splits"]]
    return f"| {LABELS.get(method, method)} | " + " | ".join(cells) + f" | {_cell(results['average'].get(method), ade, fde)} |"


def _table(results: dict, title: str, ade: str, fde: str, methods: list[str]) -> list[str]:
    return _header(title, list(results["splits"])) + [_method_row(results, m, ade, fde) for m in methods]


def format_table(results: dict) -> str:
    """Markdown: (1) best-of-N per pedestrian, (1b) per scene, NLL, (2) single-path ADE/FDE."""
    first = next(iter(results["splits"].values()))
    methods = [m for m in LABELS if m in first] + [m for m in first if m not in LABELS]  # any name: its own label
    sampled = [m for m in methods if "bon_ped_ade" in first[m]]
    with_nll = [m for m in methods if "position_nll" in first[m]]
    point = [m for m in methods if "ade" in first[m]]
    k = results["protocol"]["samples"]
    lines = _table(results, f"(1) ADE/FDE, best of {k}, per pedestrian", "bon_ped_ade", "bon_ped_fde", sampled)
    lines += [""] + _table(results, f"(1b) ADE/FDE, best of {k}, per scene", "bon_scene_ade", "bon_scene_fde", sampled)
    lines += [""] + _nll_table(results, with_nll)
    lines += [""] + _table(results, "(2) ADE/FDE, single path (most-likely for probabilistic)", "ade", "fde", point)
    return "\n".join(lines)


def _spread(values: list[float]) -> str:
    """Mean ± standard deviation over training seeds."""
    mean = statistics.fmean(values)
    return f"{mean:.2f} ± {statistics.stdev(values):.2f}" if len(values) > 1 else f"{mean:.2f}"


def _worst_coverage_gap(metrics: dict, pred_len: int) -> float:
    """Largest distance (percentage points) of the 2σ position coverage from its nominal share, over the steps."""
    return abs(coverage_gap(metrics, pred_len))


# shipped models trained once, shown beside the seeded rows: the deployment default (equivariant), its
# deterministic head and the speed-unit ablation (validation preferred the plain heading frame)
SINGLE_SEED_ROWS = ("equivariant-probabilistic", "equivariant-deterministic", "heading-speed-probabilistic")
SEED_COLUMNS = (("best of 20 per pedestrian", "bon_ped_ade", "bon_ped_fde"),
                ("best of 20 per scene", "bon_scene_ade", "bon_scene_fde"),
                ("single path", "ade", "fde"))


def format_seed_table(*runs: dict) -> str:
    """Models trained with several seeds (one ``evaluate_table`` result per seed, the first with the baselines):
    five-split averages as mean ± std over the seeds, and each split's single-path FDE against constant velocity."""
    first = runs[0]
    pred_len = first["protocol"]["pred_len"]
    for method in LABELS:  # a model of some seed runs but not all would silently lose its row
        present = [method in run["average"] for run in runs]
        if any(present[1:]) and not all(present):
            raise ValueError(f"{method!r} is in seed run(s) {[i for i, p in enumerate(present) if p]} but not in "
                             f"{[i for i, p in enumerate(present) if not p]}: evaluate it for every seed")
    seeded = [m for m in LABELS if all(m in run["average"] for run in runs)]
    single = [m for m in LABELS if m in first["average"] and m not in seeded
              and (m in BASELINES or m in SINGLE_SEED_ROWS)]
    lines = ["| five-split average, test | " + " | ".join(c[0] for c in SEED_COLUMNS)
             + " | NLL of the positions | worst step's 2σ coverage gap, points |", "|---|" + "---|" * 5]
    for method in single + seeded:
        values = [run["average"][method] for run in (runs if method in seeded else runs[:1])]
        cells = [f"{_spread([v[a] for v in values])} / {_spread([v[f] for v in values])}" if a in values[0] else "–"
                 for _, a, f in SEED_COLUMNS]
        nll = _spread([v["position_nll"] for v in values]) if "position_nll" in values[0] else "–"
        gap = (_spread([_worst_coverage_gap(v, pred_len) for v in values]) if "coverage_2sigma@1" in values[0]
               else "–")
        label = LABELS[method] + (" (seed 0 only)" if method in single and method not in BASELINES else "")
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {nll} | {gap} |")
    splits = list(first["splits"])
    lines += ["", "| single-path FDE, test | " + " | ".join(SPLIT_LABELS.get(s, s) for s in splits) + " |",
              "|---|" + "---|" * len(splits)]
    for method in ["cv", "linear"] + [m for m in single + seeded if m not in BASELINES and "fde" in first["average"][m]]:
        if method not in first["splits"][splits[0]]:
            continue
        pool = runs if method in seeded else runs[:1]
        label = LABELS[method] + (" (seed 0 only)" if method in single and method not in BASELINES else "")
        lines.append(f"| {label} | "
                     + " | ".join(_spread([run["splits"][s][method]["fde"] for run in pool]) for s in splits) + " |")
    lines.append(f"\n_{len(runs)} training seeds (0, 1, 2) for the heading-frame rows; the baselines have none._")
    return "\n".join(lines)


def _nll_table(results: dict, methods: list[str]) -> list[str]:
    splits = list(results["splits"])
    lines = ["| NLL of the true positions (nats/step) | " + " | ".join(SPLIT_LABELS.get(s, s) for s in splits)
             + " | Average |", "|" + "---|" * (len(splits) + 2)]
    for m in methods:
        cells = [f"{results['splits'][s][m]['position_nll']:.2f}" for s in splits]
        lines.append(f"| {LABELS.get(m, m)} | " + " | ".join(cells) + f" | {results['average'][m]['position_nll']:.2f} |")
    return lines


def _coverage_cell(metrics: dict, key: str) -> str:
    """Percent, with the bootstrap interval where the metrics carry one."""
    cell = f"{100 * metrics[key]:.0f}"
    if f"{key}_ci" in metrics:
        lo, hi = metrics[f"{key}_ci"]
        cell += f" ({100 * lo:.0f}–{100 * hi:.0f})"
    return cell


def format_coverage(curves: dict[str, dict], pred_len: int) -> str:
    """Markdown: 2σ and 1σ coverage of the position per prediction step, one row per labelled metrics dict."""
    steps = range(1, pred_len + 1)
    blocks = []
    for level in (2, 1):
        lines = [f"| {level}σ coverage of the position, % (nominal {100 * region_probability(level):.1f}) | "
                 + " | ".join(f"t{t}" for t in steps) + " |", "|---|" + "---|" * pred_len]
        for label, metrics in curves.items():
            lines.append(f"| {label} | " + " | ".join(_coverage_cell(metrics, f"coverage_{level}sigma@{t}")
                                                        for t in steps) + " |")
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def calibration_curves(results: dict, methods: tuple[str, ...] | None = None) -> dict[str, dict]:
    """Five-split averages of the coverage of every probabilistic method (or of ``methods``), keyed by label."""
    average = results["average"]
    return {label: average[m] for m, label in LABELS.items()
            if m in average and "coverage_2sigma@1" in average[m] and (methods is None or m in methods)}


def format_calibration(results: dict) -> str:
    """Calibration of every probabilistic model on ETH/UCY: NLL and per-step coverage (five-split average)."""
    pred_len = results["protocol"]["pred_len"]
    curves = calibration_curves(results)
    lines = ["| five-split average | NLL of the step displacements | NLL of the positions |", "|---|---|---|"]
    lines += [f"| {label} | {metrics['nll']:.2f} | {metrics['position_nll']:.2f} |" if "nll" in metrics
              else f"| {label} | – (a head of position Gaussians) | {metrics['position_nll']:.2f} |"
              for label, metrics in curves.items()]
    return "\n".join(lines) + "\n\n" + format_coverage(curves, pred_len)


def _replace_section(text: str, name: str, body: str, readme: Path | str = "README") -> str:
    begin, end = f"<!-- BEGIN {name} -->", f"<!-- END {name} -->"
    if begin not in text or end not in text:
        raise ValueError(f"{readme} has no section markers {begin} … {end}")
    head, rest = text.split(begin, 1)
    if end not in rest:
        raise ValueError(f"{readme}: {end} comes before {begin}, not after it")
    _, tail = rest.split(end, 1)
    return f"{head}{begin}\n{body.strip()}\n{end}{tail}"


def format_permutation(results: dict) -> str:
    """Faithful (mixes neighbouring pedestrian indices) versus equivariant TXP-CNN."""
    pairs = [("probabilistic", "equivariant-probabilistic", "bon_ped_ade", "bon_ped_fde", "best of 20"),
             ("deterministic", "equivariant-deterministic", "ade", "fde", "ADE/FDE")]
    splits = list(results["splits"])
    lines = ["| model | metric | " + " | ".join(SPLIT_LABELS.get(s, s) for s in splits)
             + " | Average | mean shift when pedestrians are reordered (m) |", "|" + "---|" * (len(splits) + 4)]
    for pair in pairs:
        for name in pair[:2]:
            if name not in results["average"]:
                continue
            cells = [_cell(results["splits"][s].get(name), pair[2], pair[3]) for s in splits]
            shift = results["average"][name].get("perm_mean_shift_m")
            lines.append(f"| {LABELS[name]} | {pair[4]} | " + " | ".join(cells)
                         + f" | {_cell(results['average'][name], pair[2], pair[3])} | "
                         + (f"{shift:.3f}" if shift is not None else "–") + " |")
    if ANCHOR in results["average"]:
        shift = results["average"][ANCHOR]["perm_mean_shift_m"]
        lines.append(f"| {LABELS[ANCHOR]} | | | | | | | | {shift:.3f} |")
    return "\n".join(lines)


def format_qmc(mc: dict, qmc: dict) -> str:
    """Best-of-20 with Monte-Carlo versus scrambled-Sobol sampling, same models and seeds."""
    splits = list(mc["splits"])
    lines = ["| model | sampler | " + " | ".join(SPLIT_LABELS.get(s, s) for s in splits) + " | Average |",
             "|" + "---|" * (len(splits) + 3)]
    for name in QMC_MODELS:
        if name not in qmc["average"] or name not in mc["average"]:
            continue
        for label, res in (("MC", mc), ("QMC", qmc)):
            for protocol, a, f in (("per pedestrian", "bon_ped_ade", "bon_ped_fde"),
                                   ("per scene", "bon_scene_ade", "bon_scene_fde")):
                cells = [_cell(res["splits"][s].get(name), a, f) for s in splits]
                lines.append(f"| {LABELS[name]} | {label}, {protocol} | " + " | ".join(cells)
                             + f" | {_cell(res['average'].get(name), a, f)} |")
    return "\n".join(lines)


def _shipped_eth_ucy(models_dir: Path) -> Iterator[tuple[str, str, dict]]:
    """(name, split, checkpoint) of every shipped ETH/UCY model ``<split>-<name>.pt``; the on-vehicle models
    (onvehicle-<head>) have their own section."""
    for path in sorted(models_dir.glob("*.pt")):
        blob = read_checkpoint(path)
        split = blob["train_config"]["split"]
        if split in SPLIT_LABELS:
            yield path.stem[len(split) + 1 :], split, blob


def format_training(models_dir: Path = PRETRAINED_DIR) -> str:
    """Training time of every shipped model (epochs + data preparation, from its checkpoint), minutes:seconds."""
    times: dict[str, dict[str, float]] = {}
    for name, split, blob in _shipped_eth_ucy(models_dir):
        times.setdefault(name, {})[split] = blob["train_seconds"]
    splits = [s for s in SPLIT_LABELS if any(s in row for row in times.values())]
    lines = ["| model | " + " | ".join(SPLIT_LABELS[s] for s in splits) + " |", "|" + "---|" * (len(splits) + 1)]
    for name, row in times.items():
        cells = [f"{int(row[s] // 60)}:{int(row[s] % 60):02d}" if s in row else "–" for s in splits]
        lines.append(f"| {LABELS.get(name, name)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def format_validation(velocity_window: dict, models_dir: Path = PRETRAINED_DIR) -> str:
    """What selection saw: every shipped ETH/UCY model's validation metrics at its best epoch (from its checkpoint),
    averaged over the five leave-one-out splits, under constant velocity's (from the velocity-window study); the
    test split plays no part in them."""
    rows: dict[str, list[dict]] = {}
    for name, _, blob in _shipped_eth_ucy(models_dir):
        val, fit = dict(blob["val"]), blob.get("step_correlation_fit")
        if "position_nll" not in val and fit:  # older checkpoints: the NLL with the fitted step correlation
            val["position_nll"] = fit["val_position_nll"][f"{fit['chosen']:g}"]
        rows.setdefault(name, []).append(val)
    lines = ["| validation, five-split average (best epoch) | ADE/FDE of the single path | "
             "NLL of the positions (the network's Gaussians, before any fitted tail) |",
             "|---|---|---|"]
    cv = [velocity_window["splits"][s]["val"]["1"] for s in SPLIT_LABELS]
    lines.append(f"| {LABELS['cv']} | {statistics.fmean(v['ade'] for v in cv):.3f}/"
                 f"{statistics.fmean(v['fde'] for v in cv):.3f} | – |")
    for name, label in LABELS.items():
        vals = rows.get(name, [])
        if len(vals) != len(SPLIT_LABELS):
            continue
        mean = {k: statistics.fmean(v[k] for v in vals) for k in ("ade", "fde", "position_nll") if k in vals[0]}
        nll = f"{mean['position_nll']:.3f}" if "position_nll" in mean else "–"
        lines.append(f"| {label} | {mean['ade']:.3f}/{mean['fde']:.3f} | {nll} |")
    return "\n".join(lines)


SINGLE_PATH_ABLATIONS = (  # (validation results file, what it changes in the shipped heading-deterministic recipe)
    ("ablation_heading_deterministic_width32_val.json", "32 ST-GCNN channels (`--width 32`)"),
    ("ablation_heading_deterministic_120_epochs_val.json", "120 epochs (`--epochs 120`)"),
    ("ablation_heading_deterministic_noise_0.02_val.json", "observation noise σ 0.02 m in training (`--augment-noise 0.02`)"),
    ("ablation_heading_deterministic_noise_0.05_val.json", "observation noise σ 0.05 m in training (`--augment-noise 0.05`)"),
    ("ablation_heading_deterministic_npa_self_val.json",
     "NPA with the pedestrian itself in the softmax (`--graph-kernel npa-self`: far neighbours weigh nothing)"),
)
ADOPTION_GAIN = 0.01  # the rule fixed before the runs: at least 1 % lower five-split ADE + FDE


def format_single_path_ablations(velocity_window: dict, shipped: dict, *ablations: dict) -> str:
    """What was tried on validation for the single path: the five-split average and per-split FDE of each
    ablation's ``heading-deterministic`` (``agcnn evaluate --phase val``) against the shipped one's and constant
    velocity's, and the rule's verdict (``ADOPTION_GAIN``)."""
    name = "heading-deterministic"
    splits = list(SPLIT_LABELS)
    lines = ["| validation, `heading-deterministic`, seed 0 | ADE/FDE, five-split average | ADE + FDE vs shipped | "
             + " | ".join(f"FDE {SPLIT_LABELS[s]}" for s in splits) + " | adopted (≥ 1 % lower) |",
             "|---|---|---|" + "---|" * len(splits) + "---|"]
    cv = {s: velocity_window["splits"][s]["val"]["1"] for s in splits}
    base = shipped["average"][name]
    base_sum = base["ade"] + base["fde"]

    def row(label: str, average: dict, per_split: dict, judged: bool = False) -> str:
        change = (average["ade"] + average["fde"]) / base_sum - 1
        verdict = ("yes" if -change >= ADOPTION_GAIN - 1e-12 else "no") if judged else "–"  # 1 % exactly, rounding aside
        return (f"| {label} | {average['ade']:.3f}/{average['fde']:.3f} | {100 * change:+.2f} % | "
                + " | ".join(f"{per_split[s]['fde']:.3f}" for s in splits) + f" | {verdict} |")

    cv_average = {k: statistics.fmean(cv[s][k] for s in splits) for k in ("ade", "fde")}
    lines.append(row(LABELS["cv"], cv_average, cv))
    lines.append(row("shipped recipe (`results/eth_ucy_val.json`)", base, {s: shipped["splits"][s][name] for s in splits}))
    for (_, label), results in zip(SINGLE_PATH_ABLATIONS, ablations, strict=True):
        lines.append(row(label, results["average"][name], {s: results["splits"][s][name] for s in splits}, judged=True))
    return "\n".join(lines)


DESIGN_METRICS = (("best of 20 per pedestrian", "bon_ped_ade", "bon_ped_fde"),
                  ("best of 20 per scene", "bon_scene_ade", "bon_scene_fde"))


def _by_model_and_seed(fit: dict) -> dict[tuple[str, str], list[dict]]:
    """A post-training fit file's records ({path: record}) grouped by (model kind, training seed), sorted; a file in
    a ``seed<k>`` folder is that seed's, a shipped one seed 0's."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for path, record in fit["models"].items():
        name = Path(path).stem.split("-", 1)[1]
        seed = Path(path).parent.name if Path(path).parent.name.startswith("seed") else "seed0"
        groups.setdefault((name, seed), []).append(record)
    return dict(sorted(groups.items()))


def format_design(*fits: dict) -> str:
    """Validation, five-split average per model kind and training seed: the quantized design against the design
    fitted on the training split (``agcnn fit-design`` files), ADE/FDE and the change of ADE + FDE."""
    header = "| validation, five-split average | " + " | ".join(
        f"{title}: quantized → fitted" for title, _, _ in DESIGN_METRICS) + " |"
    lines = [header, "|---|" + "---|" * len(DESIGN_METRICS)]
    for fit in fits:
        for (name, seed), records in _by_model_and_seed(fit).items():
            cells = []
            for _, ade, fde in DESIGN_METRICS:
                before = [statistics.fmean(r["val_quantized"][k] for r in records) for k in (ade, fde)]
                after = [statistics.fmean(r["val_design"][k] for r in records) for k in (ade, fde)]
                change = 100 * (sum(after) / sum(before) - 1)
                cells.append(f"{before[0]:.3f}/{before[1]:.3f} → {after[0]:.3f}/{after[1]:.3f} ({change:+.1f} %)")
            lines.append(f"| `{name}`, training {seed} ({len(records)} splits) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def format_tail(fit: dict) -> str:
    """Per model kind and training seed (``agcnn fit-tail`` file): the fitted tails and, on validation, the
    five-split average position NLL and the worst per-step 2σ-region coverage gap, Gaussian → with the tail."""
    lines = ["| validation, five splits | tail weight ε | tail scale k | position NLL: Gaussian → tail | "
             "worst 2σ-region coverage gap, points: Gaussian → tail |", "|---|---|---|---|---|"]
    for (name, seed), records in _by_model_and_seed(fit).items():
        weights, scales = [r["tail"][0] for r in records], [r["tail"][1] for r in records]
        nll = [statistics.fmean(r[key]["position_nll"] for r in records) for key in ("val_gaussian", "val_tail")]
        gap = [max((r[key]["coverage_2sigma_worst_gap"] for r in records), key=abs) for key in ("val_gaussian", "val_tail")]
        lines.append(f"| `{name}`, training {seed} ({len(records)} splits) | {min(weights):.3f}–{max(weights):.3f} | "
                     f"{min(scales):.2f}–{max(scales):.2f} | {nll[0]:.3f} → {nll[1]:.3f} | {gap[0]:+.1f} → {gap[1]:+.1f} |")
    return "\n".join(lines)


PACE_MODELS = ("heading-probabilistic", "equivariant-probabilistic")


def format_pace_tail(plain_1: dict, plain_2: dict, tail_1: dict, tail_2: dict) -> str:
    """The pace-shifted validation (``agcnn evaluate --phase val --frame-stride 1/2``) of the heading and the
    equivariant model, without and with their fitted tails (the equivariant model's was rejected by the tail
    rule and is not shipped): five-split average position NLL and best-of-20 per-scene ADE + FDE at each stride,
    their means over the strides, and stride 1's worst 2σ-region coverage gap over splits and steps."""
    lines = ["| validation | stride 1: NLL, per-scene ADE + FDE (five-split average) | stride 2: the same "
             "| mean over strides: NLL, per scene | stride 1: worst 2σ-region coverage gap over splits and steps, points |",
             "|---|---|---|---|---|"]
    for label, one, two in (("Gaussian", plain_1, plain_2), ("fitted tail", tail_1, tail_2)):
        for model in PACE_MODELS:
            if any(model not in split for run in (one, two) for split in run["splits"].values()):
                continue
            cells = []
            for run in (one, two):
                splits = [split[model] for split in run["splits"].values()]
                cells.append((statistics.fmean(r["position_nll"] for r in splits),
                              statistics.fmean(r["bon_scene_ade"] + r["bon_scene_fde"] for r in splits)))
            gaps = [coverage_gap(split[model], one["protocol"]["pred_len"]) for split in one["splits"].values()]
            mean = [(cells[0][i] + cells[1][i]) / 2 for i in (0, 1)]
            lines.append(f"| `{model}`, {label} | " + " | ".join(f"{nll:.3f}, {scene:.3f}" for nll, scene in cells)
                         + f" | {mean[0]:.3f}, {mean[1]:.3f} | {max(gaps, key=abs):+.1f} |")
    return "\n".join(lines)


def _read_results(path: Path) -> dict:
    """A result file's JSON object; a file that is not one is an error naming it."""
    try:
        data = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as error:
        raise ValueError(f"{path}: not a JSON results file ({error})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a results file holds a JSON object, this one a {type(data).__name__}")
    return data


def expected_protocol(name: str) -> dict[str, object]:
    """What a results file's name says it holds, as (``protocol`` field or top-level field) → value: the phase of
    ``*_val.json`` ablations and of the test tables, their frame stride and sampler, the dataset and seed of the
    on-vehicle experiments. ``check_results`` holds a file to it, so a file copied over another is refused."""
    expected: dict[str, object] = {}
    if name.endswith("_val.json"):
        expected["phase"] = "val"
    elif re.fullmatch(r"eth_ucy(_seed\d+|_qmc)?\.json|ablation_.*_test_seed\d+\.json", name):
        expected["phase"] = "test"
    stride = re.search(r"_stride(\d+)_", name)
    if stride:
        expected["frame_stride"] = int(stride.group(1))
    elif name.startswith("eth_ucy"):
        expected["frame_stride"] = 1
    if re.fullmatch(r"eth_ucy(_seed\d+)?\.json", name):
        expected["sampler"] = None
    elif name == "eth_ucy_qmc.json":
        expected["sampler"] = "qmc"
    sparse = re.fullmatch(r"sparse_graph(_train)?\.json", name)
    if sparse:
        expected["phase"] = "train" if sparse.group(1) else "test"
    experiment = re.fullmatch(r"on_vehicle(_eth_ucy)?(?:_seed(\d+))?\.json", name)
    if experiment:
        expected["dataset"] = "eth_ucy" if experiment.group(1) else "citr"
        expected["seed"] = int(experiment.group(2) or 0)
    return expected


def check_results(path: Path, data: dict) -> None:
    """Refuse a results file whose protocol is not what its name says (``expected_protocol``), naming the field."""
    protocol = data.get("protocol")
    protocol = protocol if isinstance(protocol, dict) else {}
    for field, value in expected_protocol(path.name).items():
        held = data.get(field, protocol.get(field, 1 if field == "frame_stride" else "missing"))
        if held != value:  # files written before the frame stride was recorded were all stride 1
            raise ValueError(f"{path}: {field} is {held!r}, but a file of this name holds {value!r} (another "
                             "run's file copied over it? rerun the command that writes it)")


EXTRA_SOURCES = {"validation": "the shipped checkpoints' metadata"}  # what a section reads besides its files


def update_readme(readme: Path, results_dir: Path) -> tuple[list[str], list[str]]:
    """Fill the README's generated sections from the result files; returns the sections whose text changed and
    the lines that say which were skipped, and why (a results file missing). A malformed result file, or one whose
    protocol is not what its name says, is an error naming it and the section, and the README is left as it was."""
    if not results_dir.is_dir():
        raise ValueError(f"{results_dir} is not a folder of results (--results)")
    if readme.is_symlink():  # rewritten in place, its target would be: refuse, as every other output
        raise OutputError(f"{readme} is a symbolic link; refusing to write through it (pass its target as --readme)")
    from .benchmarks.latency import format_benchmark
    from .benchmarks.scaling import format_allocator_comparison, format_scaling
    from .benchmarks.training import format_training_arithmetic

    sections: list[tuple[str, list[str], Callable[..., str]]] = [  # (marker, result files, formatter of their contents)
        ("table1", ["eth_ucy.json"], format_table),
        ("seeds", ["eth_ucy.json", "eth_ucy_seed1.json", "eth_ucy_seed2.json"], format_seed_table),
        ("validation", ["velocity_window.json"], format_validation),
        ("design", ["sample_design.json", "sample_design_stgcnn.json"], format_design),
        ("tail", ["position_tail.json"], format_tail),
        ("pace_tail", ["ablation_pace_shift_stride1_val.json", "ablation_pace_shift_stride2_val.json",
                       "ablation_tail_pace_stride1_val.json", "ablation_tail_pace_stride2_val.json"], format_pace_tail),
        ("permutation", ["eth_ucy.json"], format_permutation),
        ("calibration", ["eth_ucy.json"], format_calibration),
        ("qmc", ["eth_ucy.json", "eth_ucy_qmc.json"], format_qmc),
        ("velocity_window", ["velocity_window.json", "eth_ucy.json"], format_velocity_window),
        ("single_path_ablations", ["velocity_window.json", "eth_ucy_val.json", *(f for f, _ in SINGLE_PATH_ABLATIONS)],
         format_single_path_ablations),
        ("deploy", ["benchmark.json"], format_benchmark),
        ("scaling", ["benchmark_scaling.json", "sparse_graph.json", "sparse_graph_train.json"], format_scaling),
        ("scaling_allocator", ["benchmark_scaling.json", "benchmark_scaling_malloc.json"], format_allocator_comparison),
        ("training_arithmetic", ["training_arithmetic.json"], format_training_arithmetic),
        ("onvehicle", ["on_vehicle.json"], format_experiment),
        ("onvehicle_eth_ucy", ["on_vehicle_eth_ucy.json"], format_experiment),
        ("onvehicle_seeds", ["on_vehicle.json", "on_vehicle_seed1.json", "on_vehicle_seed2.json"], format_seed_check),
        ("onvehicle_cross", ["on_vehicle_cross.json"], format_cross),
        ("labelling", ["labelling.json"], format_labelling),
    ]
    text, updated, skipped = readme.read_text(), [], []

    def replace(name: str, body: str) -> None:
        nonlocal text
        new = _replace_section(text, name, body, readme)
        if new != text:
            updated.append(name)
        text = new

    for name, files, formatter in sections:
        paths = [results_dir / f for f in files]
        missing = [p.as_posix() for p in paths if not p.exists()]
        if missing:
            skipped.append(f"section {name!r} left as it was: {', '.join(missing)} missing")
            continue
        sources = " and ".join([f"`{p.as_posix()}`" for p in paths] + ([EXTRA_SOURCES[name]] if name in EXTRA_SOURCES else []))
        contents = [_read_results(p) for p in paths]
        for path, data in zip(paths, contents, strict=True):
            check_results(path, data)
        try:
            table = formatter(*contents)
        except (KeyError, TypeError, ValueError, IndexError, AttributeError) as error:  # a field missing or mistyped
            raise ValueError(f"section {name!r} from {sources.replace('`', '')}: {type(error).__name__}: {error} (a "
                             "field is missing or of the wrong type: rerun the command that writes the file)") from None
        replace(name, f"_Generated by `agcnn report` from {sources}._\n\n" + table)
    if any(PRETRAINED_DIR.glob("*.pt")):
        replace("training", "_Generated by `agcnn report` from the shipped checkpoints' metadata._\n\n"
                + format_training())
    branch = results_dir / "labelling_image_branch.json"  # its block names the command that measured it
    if branch.exists():
        from .labelling.image_branch import format_section

        replace("labelling-image-branch", format_section(_read_results(branch)))
    else:
        skipped.append(f"section 'labelling-image-branch' left as it was: {branch.as_posix()} missing")
    for plot, source in PLOT_SOURCES.items():  # a plot replaces an earlier plot only, never through a link: checked
        if (results_dir / source).exists():  # before any is drawn
            check_result_file(results_dir / plot, "png")
    for experiment in (results_dir / "on_vehicle.json", results_dir / "on_vehicle_eth_ucy.json"):
        if experiment.exists():
            plot_reliability(_read_results(experiment), experiment.with_suffix(".png"))
    if (results_dir / "eth_ucy.json").exists():
        from .plot import reliability_plot

        results = _read_results(results_dir / "eth_ucy.json")
        reliability_plot(calibration_curves(results, PLOTTED), results["protocol"]["pred_len"],
                         results_dir / "eth_ucy_calibration.png",
                         "ETH/UCY test, five-split average (grey: nominal)", step_label="prediction step (0.4 s)")
    if updated:  # atomically, and only when a section changed
        write_text_atomic(readme, text)
    return updated, skipped


PLOT_SOURCES = {"on_vehicle.png": "on_vehicle.json", "on_vehicle_eth_ucy.png": "on_vehicle_eth_ucy.json",
                "eth_ucy_calibration.png": "eth_ucy.json"}  # the plots agcnn report draws, and what each is drawn from


# --- the on-vehicle experiment (onvehicle.run_experiment) ------------------------------------------

ONVEHICLE_LABELS = {  # rows of the on-vehicle experiment (onvehicle.EXPERIMENT_MODELS and baselines)
    "linear": "Linear", "cv": "Constant velocity", "stgcnn-probabilistic": "Social-STGCNN kernel, probabilistic",
    "probabilistic": "Ours, probabilistic", "deterministic": "Ours, deterministic",
    "probabilistic-recalibrated": "Ours, probabilistic, covariance rescaled per step on validation",
    "probabilistic-full-view": "Ours, probabilistic, trained on the full view",
    "probabilistic-position-nll": "Ours, probabilistic, trained on position NLL",
    "probabilistic-position-nll-recalibrated": "Ours, probabilistic, position NLL, rescaled per step on validation",
}


def _pair(row: dict, ade: str, fde: str) -> str:
    return f"{row[ade]:.2f}/{row[fde]:.2f}" if ade in row else "–"


def format_experiment(results: dict) -> str:
    """Table 3 layout plus the calibration comparison, markdown."""
    rows = results["rows"]
    lines = [f"| {results['dataset']} on-vehicle (obs {results['obs_len']}, pred {results['pred_len']}, 10 Hz) "
             "| ADE/FDE | best of 20 per pedestrian | best of 20 per scene | NLL steps / positions |",
             "|---|---|---|---|---|"]
    for name, label in ONVEHICLE_LABELS.items():
        r = rows.get(name)
        if r is None:
            continue
        nll = f"{r['nll']:.2f} / {r['position_nll']:.2f}" if "nll" in r else "–"
        lines.append(f"| {label} | {_pair(r, 'ade', 'fde')} | {_pair(r, 'bon_ped_ade', 'bon_ped_fde')} | "
                     f"{_pair(r, 'bon_scene_ade', 'bon_scene_fde')} | {nll} |")
    calibrated = {ONVEHICLE_LABELS[n]: rows[n] for n in ONVEHICLE_LABELS if n in rows and "coverage_2sigma@1" in rows[n]}
    lines += ["", format_coverage(calibrated, results["pred_len"])]
    return "\n".join(lines)


SEED_CHECK = ("probabilistic", "probabilistic-full-view", "probabilistic-recalibrated",
              "probabilistic-position-nll-recalibrated", "deterministic")


def format_seed_check(*experiments: dict) -> str:
    """One row per training seed and model: how much of the comparison survives a new seed.

    Columns: the most-likely path, the position NLL, the range of the 2σ coverage over the
    prediction steps and at how many steps it is within ±5 points of nominal.
    """
    lines = ["| training seed | model | ADE/FDE, single path | NLL of the positions | 2σ coverage over the steps, % "
             "| steps within ±5 points |", "|---|---|---|---|---|---|"]
    for results in experiments:
        for name in SEED_CHECK:
            r = results["rows"].get(name)
            if r is None:
                continue
            steps = range(1, results["pred_len"] + 1)
            coverage = np.array([r[f"coverage_2sigma@{t}"] for t in steps]) if "coverage_2sigma@1" in r else None
            cells = [f"{r['ade']:.2f}/{r['fde']:.2f}", f"{r['position_nll']:.2f}" if "position_nll" in r else "–",
                     f"{100 * coverage.min():.0f}–{100 * coverage.max():.0f}" if coverage is not None else "–",
                     f"{int((np.abs(coverage - region_probability(2)) <= 0.05).sum())}/{len(coverage)}"
                     if coverage is not None else "–"]
            lines.append(f"| {results['seed']} | {ONVEHICLE_LABELS[name]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_reliability(results: dict, path: Path) -> None:
    """Reliability plot of the calibration comparison: visible- vs full-view-trained, recalibrated, position NLL."""
    from .plot import reliability_plot

    names = ("probabilistic", "probabilistic-recalibrated", "probabilistic-full-view", "probabilistic-position-nll",
             "probabilistic-position-nll-recalibrated")
    curves = {ONVEHICLE_LABELS[n]: results["rows"][n] for n in names if n in results["rows"]}
    reliability_plot(curves, results["pred_len"], path, "Calibration on visible-only test inputs (grey: nominal)",
                     step_label="prediction step (0.1 s)")


# --- the labelling pipeline (labelling.experiment.run_experiment) ---------------------------------

LABELLING_METHODS = {"cnn": "3D CNN (shipped)", "geometric": "geometric rule (PCA thickness, width, height)",
                     "none": "no classifier (2D detector only)"}


def format_labelling(results: dict) -> str:
    """Tracking, classifier, speed and the on-vehicle model on auto-labels versus on the truth."""
    lines = ["| classifier | truth | MOTA | IDF1 | HOTA (DetA / AssA) | ID switches | precision | recall "
             "| position error median / 95 % (m) | sweeps/s (one core) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for method, label in LABELLING_METHODS.items():
        for truth, name in (("visible", "visible (lidar or camera)"), ("camera_visible", "visible to a camera")):
            t = results["tracking"][method][truth]
            hota = f"{t['hota']:.3f} ({t['deta']:.3f} / {t['assa']:.3f})"
            lines.append(f"| {label} | {name} | {t['mota']:.3f} | {t['idf1']:.3f} | {hota} | {int(t['num_switches'])} | "
                         f"{t['precision']:.3f} | {t['recall']:.3f} | {t['position_error_median_m']:.3f} / "
                         f"{t['position_error_p95_m']:.3f} | {results['speed'][method]['sweeps_per_second']:.1f} |")
    lines += ["", "| classifier | poster detections rejected | pedestrian detections kept |", "|---|---|---|"]
    for method, label in LABELLING_METHODS.items():
        c = results["classifier"][method]
        shares = ["–" if c[key] is None else f"{100 * c[key]:.1f} %" for key in ("poster_rejected", "pedestrians_kept")]
        lines.append(f"| {label} | {shares[0]} of {c['posters']} | {shares[1]} of {c['pedestrians']} |")
    ov = results.get("on_vehicle")
    if ov is None:  # experiment labelling --part tracking only
        return "\n".join(lines)
    seeds = len(ov["seeds"])
    # files written before the spread was the sample one (n − 1) hold the population one: the same numbers, rescaled
    to_sample = 1.0 if ov.get("seed_std") == "sample" or seeds < 2 else math.sqrt(seeds / (seeds - 1))
    lines += ["", f"| on-vehicle model (obs 4, pred 12 at 10 Hz, {ov['epochs']} epochs, mean ± sample std of {seeds} "
              "training seeds), "
              f"tested on the truth ({ov['test']['scenes']} scenes) | ADE/FDE | best of 20 per pedestrian "
              "| 2σ coverage at 0.4 / 1.2 s |", "|---|---|---|---|"]
    for name in ("linear", "cv"):
        r = ov["rows"][name]
        lines.append(f"| {BASELINES[name]} | {r['ade']:.3f}/{r['fde']:.3f} | – | – |")
    for head, setting in ov["settings"].items():
        for name, label in (("auto", "trained on auto-labels"), ("truth", "trained on the ground truth")):
            r = ov["rows"][f"{head}-{name}"]
            sampled = (f"{r['bon_ped_ade']:.3f}/{r['bon_ped_fde']:.3f} | {100 * r['coverage_2sigma@4']:.0f} % / "
                       f"{100 * r['coverage_2sigma@12']:.0f} %" if head == "probabilistic" else "– | –")
            lines.append(f"| {head} (`{setting}`, as the shipped `onvehicle-{head}`), {label} | "
                         f"{r['ade']:.3f} ± {to_sample * r['ade_seed_std']:.3f} / {r['fde']:.3f} ± "
                         f"{to_sample * r['fde_seed_std']:.3f} | "
                         f"{sampled} |")
    lines += ["", "ADE on auto-labels / ADE on the truth: "
              + ", ".join(f"{head} {ratio:.3f}" for head, ratio in ov["ade_ratio"].items()) + "."]
    return "\n".join(lines)


# --- the cross-dataset on-vehicle table (onvehicle.run_cross_experiment) ---------------------------------

CROSS_LABELS = {  # methods of the cross-dataset table, in table order
    "linear": "Linear", "cv": "Constant velocity",
    "cv-sampled": "Constant velocity, velocity axes scaled", "cv-spread": "Constant velocity, observed speed spread",
    "deterministic": "Ours, deterministic", "probabilistic": "Ours, probabilistic (μ path)",
}
POINT_METHODS = ("linear", "cv", "deterministic", "probabilistic")  # the single-path table's rows


def _cross_rows(results: dict, methods) -> list[dict]:
    return sorted((r for r in results["rows"] if r["method"] in methods),
                  key=lambda r: (list(CROSS_LABELS).index(r["method"]), list(results["sources"]).index(r["trained_on"])
                                 if r["trained_on"] is not None else -1))


def _trained_on(results: dict, source: str | None) -> str:
    return "–" if source is None else " + ".join(results["sources"][source])


def _coverage_range(metrics: dict, pred_len: int) -> str:
    coverage = [100 * metrics[f"coverage_2sigma@{t}"] for t in range(1, pred_len + 1)]
    return f"{min(coverage):.0f}–{max(coverage):.0f}"


def format_cross(results: dict) -> str:
    """Markdown: single-path ADE/FDE on every test set (FDE against Linear's), the probabilistic metrics,
    and the validation choice of the models' setting."""
    tests, pred_len = results["datasets"], results["pred_len"]
    linear = next(r for r in results["rows"] if r["method"] == "linear")["tests"]
    lines = ["| single path: ADE/FDE, m (FDE vs Linear) | trained on | " + " | ".join(f"test: {t}" for t in tests)
             + " |", "|---|---|" + "---|" * len(tests)]
    for r in _cross_rows(results, POINT_METHODS):
        cells = [f"{m['ade']:.3f}/{m['fde']:.3f} ({100 * (m['fde'] / linear[t]['fde'] - 1):+.0f} %)"
                 for t, m in r["tests"].items()]
        lines.append(f"| {CROSS_LABELS[r['method']]} | {_trained_on(results, r['trained_on'])} | "
                     + " | ".join(cells) + " |")
    lines += ["", "| sampled: best of 20 per pedestrian / per scene, position NLL, 2σ coverage over the steps % "
              "(nominal 86.5) | trained on | " + " | ".join(f"test: {t}" for t in tests) + " |",
              "|---|---|" + "---|" * len(tests)]
    for r in _cross_rows(results, ("cv-sampled", "cv-spread", "probabilistic")):
        label = "Ours, probabilistic (20 samples)" if r["method"] == "probabilistic" else \
            f"{CROSS_LABELS[r['method']]} ({'σ' if r['method'] == 'cv-sampled' else 'scale'} {r['scale']:g} on validation)"
        cells = []
        for m in r["tests"].values():
            cell = f"{m['bon_ped_ade']:.3f}/{m['bon_ped_fde']:.3f} / {m['bon_scene_ade']:.3f}/{m['bon_scene_fde']:.3f}"
            if "position_nll" in m:
                cell += f", NLL {m['position_nll']:.2f}, 2σ {_coverage_range(m, pred_len)}"
            cells.append(cell)
        lines.append(f"| {label} | {_trained_on(results, r['trained_on'])} | "
                     + " | ".join(cells) + " |")
    heads = list(results["selection"])
    sources = list(results["selection"][heads[0]])
    columns = [(h, source) for h in heads for source in sources]
    lines += ["", "| validation: each source's own split (all data: the mean over the datasets') | setting | "
              + " | ".join(f"{h} on {_trained_on(results, source)}: {'ADE + FDE' if h == 'deterministic' else 'position NLL'}"
                           for h, source in columns) + " |", "|---|---|" + "---|" * len(columns)]
    for name, candidate in results["selection"][heads[0]][sources[0]]["candidates"].items():
        cells = []
        for h, source in columns:
            chosen = results["selection"][h][source]
            score = f"{chosen['candidates'][name]['score']:.3f}"
            cells.append(f"**{score}** (chosen)" if chosen["chosen"] == name else score)
        setting = ", ".join(f"{k}={v}" for k, v in candidate["fields"].items())
        eligible = results["selection"][heads[0]][sources[0]].get("eligible")  # files before it: every setting
        if eligible is not None and name not in eligible:
            setting += " (not eligible)"
        lines.append(f"| {name} | {setting} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
