"""Train → select → test → ship: what ``agcnn train`` runs for each split."""

from __future__ import annotations

import json
import shutil
from contextlib import nullcontext
from dataclasses import replace
from pathlib import Path
from typing import Any

from . import distributed
from .checkpoint import (
    ETH_UCY_TIME_STEP,
    PRETRAINED_DIR,
    CheckpointError,
    load_checkpoint,
    read_checkpoint,
    save_atomic,
)
from .data import load_split
from .evaluate import (
    evaluate,
    fit_position_tail,
    fit_sample_design,
    fit_step_correlation,
    network_forecaster,
    with_calibration,
)
from .files import OutputError, atomic_output, run_lock
from .model import ModelConfig
from .train import TrainConfig, check_run_folder, train

VARIANTS: dict[str, dict[str, Any]] = {
    "agcnn": {},
    "equivariant": {"equivariant": True},
    # the Social-STGCNN baseline as published: its kernel, no velocity prior
    "stgcnn": {"graph_kernel": "stgcnn", "normalisation": "laplacian", "velocity_prior": False},
    "npa-literal": {"graph_kernel": "npa-literal"},
    # beyond the paper (README, "A forecaster worth learning"): each pedestrian in its own heading frame,
    # Gaussians of the positions moved by one latent per pedestrian, joint samples (a fitted design), wider ST-GCNN
    "heading": {"equivariant": True, "frame": "heading", "uncertainty": "positions", "sampler": "quantized",
                "width": 16},
}
VARIANTS["heading-stgcnn"] = {**VARIANTS["heading"], "graph_kernel": "stgcnn"}  # NPA vs the kernel, same recipe
VARIANTS["heading-speed"] = {**VARIANTS["heading"], "speed_floor": 0.2}  # motion in units of the walker's own pace
# training recipe of a variant where it is not the paper's (150 epochs, SGD 0.01 / Adam 0.0015, constant), per head
TRAINING: dict[str, dict[str, dict[str, Any]]] = {
    # probabilistic: 120 epochs, chosen on validation over 60 (position NLL 0.264 against 0.293, five-split average,
    # results/ablation_heading_120_epochs_val.json)
    "heading": {"probabilistic": {"optimizer": "adam", "lr": 0.003, "schedule": "cosine", "epochs": 120},
                "deterministic": {"optimizer": "adam", "lr": 0.0015, "schedule": "cosine", "epochs": 60}},
}
TRAINING["heading-stgcnn"] = TRAINING["heading"]  # NPA against the kernel under one recipe
# heading-frame variants whose samples come from a design fitted on the training split after training (network
# frozen: evaluate.fit_sample_design), chosen on validation over the quantized design (results/sample_design.json)
DESIGN_VARIANTS = ("heading", "heading-stgcnn")
# variants whose probabilistic models get a heavy position tail fitted on the training split after training
# (network frozen: evaluate.fit_position_tail), chosen on validation by a rule fixed beforehand for the selected
# heading model (results/ablation_tail_pace_stride{1,2}_val.json); the world-frame equivariant model's tail
# failed the same rule's coverage condition, so it has none
TAIL_VARIANTS = ("heading", "heading-stgcnn")
# the speed-unit ablation as validation compared it with the heading frame: both at 60 epochs
TRAINING["heading-speed"] = {**TRAINING["heading"], "probabilistic": {**TRAINING["heading"]["probabilistic"], "epochs": 60}}


def model_name(head: str, variant: str = "agcnn", nll_on: str = "steps") -> str:
    """``probabilistic`` for the paper's model, else ``<variant>-<head>``; ``-position-nll`` when trained on it."""
    name = head if variant == "agcnn" else f"{variant}-{head}"
    return f"{name}-position-nll" if nll_on == "positions" else name


def model_config(head: str, variant: str = "agcnn", **overrides) -> ModelConfig:
    """The variant's config; ``overrides`` with value None are ignored."""
    fields = dict(VARIANTS[variant])
    fields.update({k: v for k, v in overrides.items() if v is not None})
    return ModelConfig(head=head, **fields)


def _say(line: str) -> None:
    """Print ``line`` once: on rank 0 of a torchrun launch (every rank runs the same search)."""
    if distributed.setup().is_main:
        print(line)


def search_alpha(
    root: Path, config: TrainConfig, alphas: list[float], epochs: int, out_dir: Path, resume: bool, label: str
) -> tuple[float, list[dict]]:
    """Short runs per α; the α with the lowest validation ADE + FDE wins. ``label`` (``split/name``) prefixes
    what they print."""
    trials = []
    for alpha in alphas:
        trial = replace(config, alpha=alpha, epochs=epochs)
        best_path = train(trial, root, out_dir / f"alpha-{alpha:g}", resume=resume, label=f"{label} α={alpha:g}")
        val = read_checkpoint(best_path)["val"]
        trials.append({"alpha": alpha, "epochs": epochs, "val_ade": val["ade"], "val_fde": val["fde"]})
        _say(f"{label}: α={alpha:g}: val ADE/FDE {val['ade']:.3f}/{val['fde']:.3f}")
    best = min(trials, key=lambda t: t["val_ade"] + t["val_fde"])
    return best["alpha"], trials


def _logged_seconds(runs: list[Path]) -> float:
    """Training time of every epoch of the ``train`` runs in ``runs`` (their folders), from their logs: survives
    resumes; a caller names the runs of this training only (not an earlier α search's trials in the same folder)."""
    logs = [run / "log.jsonl" for run in runs]
    return sum(json.loads(line)["seconds"] for log in logs if log.is_file() for line in log.read_text().splitlines())


RUN_FILES = ("final.pt", "*/best.pt", "*/last.pt", "*/log.jsonl")  # what a run folder's training writes or removes


def train_and_ship(
    root: Path,
    split: str,
    head: str = "probabilistic",
    variant: str = "agcnn",
    epochs: int | None = None,
    seed: int = 0,
    alphas: list[float] | None = None,
    alpha_epochs: int = 30,
    out_dir: Path = Path("runs"),
    ship: bool | Path = False,
    resume: bool = True,
    limit_scenes: int | None = None,
    augment: bool = True,
    augment_scale: float | None = None,
    augment_noise: float | None = None,
    nll_on: str = "steps",
    fit_correlation: bool = True,
    overrides: dict | None = None,
    time_step: float | None = None,
    min_peds: int = 2,
) -> Path:
    """Train one model on ``split`` and write ``<out_dir>/<split>-<name>/final.pt`` with test metrics.

    ``epochs`` None: the variant's recipe (``TRAINING``), else the paper's 150. ``time_step``: seconds per frame
    of the data (None: ETH/UCY's 0.4 s), kept in the checkpoint."""
    name = model_name(head, variant, nll_on)
    run_dir, label = out_dir / f"{split}-{name}", f"{split}/{name}"  # label: what its bars and lines say
    shipped = ship_target(ship, split, name)
    if shipped is not None:  # before any training: a refused install would waste it
        check_ship_target(shipped)
    recipe: dict[str, Any] = {"epochs": 150, **TRAINING.get(variant, {}).get(head, {})}
    if epochs is not None:
        recipe["epochs"] = epochs
    config = TrainConfig(split=split, model=model_config(head, variant, **(overrides or {})), seed=seed,
                         limit_scenes=limit_scenes, augment=augment, augment_scale=augment_scale,
                         augment_noise=augment_noise, nll_on=nll_on,
                         min_peds=min_peds, **recipe)
    check_run_folder(run_dir, RUN_FILES)
    # the test part is read before any training: a missing or too short one would otherwise fail after every epoch
    test_set = load_split(root, split, "test", config.model.obs_len, config.model.pred_len, min_peds)
    # one training of this run folder at a time, its fits, test and final.pt included (rank 0 alone writes)
    with run_lock(run_dir) if distributed.setup().is_main else nullcontext():
        search = None
        alphas = alphas or [config.alpha]
        if head == "deterministic":
            if len(alphas) > 1:
                _say(f"{label}: searching α over {alphas} ({alpha_epochs} epochs each)")
                alpha, search = search_alpha(root, config, alphas, alpha_epochs, run_dir, resume, label)
            else:
                alpha = alphas[0]
            config = replace(config, alpha=alpha)
        best_path = train(config, root, run_dir / "main", resume=resume, label=label)
        if not distributed.setup().is_main:  # under torchrun, rank 0 alone tests and ships
            return best_path
        model, blob = load_checkpoint(best_path)
        runs = [run_dir / "main", *(run_dir / f"alpha-{t['alpha']:g}" for t in search or [])]  # this search's trials
        train_seconds = _logged_seconds(runs) + blob["prepare_seconds"]  # every epoch, α trials and resumes included
        correlation_fit = None
        if head == "probabilistic" and fit_correlation and model.config.uncertainty == "steps":
            val_set = load_split(root, split, "val", config.model.obs_len, config.model.pred_len, min_peds)
            correlation, scores = fit_step_correlation(model, val_set)
            correlation_fit = {"chosen": correlation, "val_position_nll": scores}
            model = with_calibration(model, step_correlation=correlation)
            print(f"{label}: step correlation {correlation:g} (validation position NLL "
                  f"{scores['0']:.3f} independent → {scores[f'{correlation:g}']:.3f})")
        design_fit = tail_fit = None
        if head == "probabilistic" and variant in DESIGN_VARIANTS + TAIL_VARIANTS:  # both fits read the training split
            train_set = load_split(root, split, "train", config.model.obs_len, config.model.pred_len, min_peds)
        if head == "probabilistic" and variant in DESIGN_VARIANTS:
            design, fit = fit_sample_design(model, train_set)
            model = with_calibration(model, sampler="design", sample_design=design)
            design_fit = {"fit": fit}  # as agcnn fit-design records it (that command adds validation before and after)
            print(f"{label}: sampling design fitted on the training split (best of 20 per pedestrian ADE of its "
                  f"sample, quantized → fitted: {fit['train_bon_ped_ade_before']:.3f} → {fit['train_bon_ped_ade_after']:.3f})")
        if head == "probabilistic" and variant in TAIL_VARIANTS:
            tail, fit = fit_position_tail(model, train_set)
            model = with_calibration(model, position_tail=tail)
            tail_fit = {"tail": list(tail), "fit": fit}  # as agcnn fit-tail records it (that command adds validation)
            print(f"{label}: position tail fitted on the training split (weight {tail[0]:.3f}, scale {tail[1]:.2f}; "
                  f"position NLL of its sample, Gaussian → tail: {fit['train_position_nll_before']:.3f} → "
                  f"{fit['train_position_nll_after']:.3f})")
        test = evaluate(network_forecaster(model), test_set, seeds=(0, 1, 2))
        final = {
            **{k: blob[k] for k in ("train_config", "parameters", "library_version", "epoch", "val")},
            "threads": blob.get("threads"),  # None: a run begun before checkpoints recorded it
            "threads_used": blob.get("threads_used"),  # every session's count, if it was resumed on another
            "model_config": model.config.to_dict(),
            "step_correlation_fit": correlation_fit,
            "design_fit": design_fit,
            "tail_fit": tail_fit,
            "model": blob["model"],
            "name": f"{split}-{name}",
            # seconds per frame: what the streaming API resamples tracks onto
            "time_step": ETH_UCY_TIME_STEP if time_step is None else time_step,
            "seed": seed,
            "data_fingerprint": {**blob["data_fingerprint"], "test": test_set.fingerprint()},
            "alpha_search": search,
            "test": test,
            "train_seconds": train_seconds,
        }
        final_path = run_dir / "final.pt"
        save_atomic(final, final_path)
        summary = f"test ADE/FDE {test['ade']:.3f}/{test['fde']:.3f}"
        if "bon_ped_ade" in test:
            summary += f", best of 20 {test['bon_ped_ade']:.3f}/{test['bon_ped_fde']:.3f}"
        print(f"{label}: best on validation after {blob['epoch'] + 1} of {config.epochs} epochs (checkpoint and "
              f"log epoch {blob['epoch']}), {summary}, {train_seconds:.0f}s on {blob.get('threads', '?')} thread(s) "
              f"→ {final_path}")
        if shipped is not None:  # True: the package's shipped models; a folder: a set of models beside them (other seeds)
            check_ship_target(shipped)
            with atomic_output(shipped) as tmp:  # renamed into place: never half a file, never through a link
                shutil.copyfile(final_path, tmp)
            print(f"  installed as {shipped}")
        return final_path


def ship_target(ship: bool | Path, split: str, name: str) -> Path | None:
    """Where ``--ship`` (True: the package's shipped models) or ``--ship-to DIR`` installs ``<split>-<name>.pt``;
    None without either."""
    if ship is False:
        return None
    return (PRETRAINED_DIR if ship is True else Path(ship)) / f"{split}-{name}.pt"


def check_ship_target(path: Path) -> None:
    """Refuse to install a model at ``path`` if that is a link or a folder, or an existing file that is not an agcnn
    checkpoint (an earlier model of that name is replaced; no other file is)."""
    if path.is_symlink():
        raise OutputError(f"{path} is a symbolic link; refusing to install a model through it")
    if path.is_dir():
        raise OutputError(f"{path} is a directory")
    existing = next(folder for folder in path.parents if folder.exists())  # the nearest folder that exists
    if not existing.is_dir():  # before: found only after training, as [Errno 17] or [Errno 20]
        raise OutputError(f"--ship-to {path.parent}: {existing} is a file, not a folder")
    if path.exists():
        try:
            blob = read_checkpoint(path, verify=False)
        except CheckpointError:
            blob = None
        if not (isinstance(blob, dict) and isinstance(blob.get("model"), dict)):
            raise OutputError(f"{path} exists and is not an agcnn checkpoint; refusing to replace it with the "
                              "trained model (move it, or choose another --ship-to)")
