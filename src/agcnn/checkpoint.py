"""Checkpoints: the one reader (weights only, digest checked), model reconstruction, atomic writes.

A checkpoint is a dict of plain data and tensors: ``model`` (the state dict), ``model_config``,
``weights_sha256`` (``weights_digest`` of ``model``, written by ``save_atomic``), ``time_step``
(seconds between the model's frames) and training metadata. ``read_checkpoint`` is the only
``torch.load`` in the package; it uses ``weights_only=True``, so a file that holds any other
Python object (a pickle that could run code) is refused, never executed.
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import math
import os
import pickle
import re
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from .files import atomic_output, written_by_torch_save
from .model import AttentionalGCNN, ModelConfig

PRETRAINED_DIR = Path(__file__).parent / "pretrained"
# the deployment default (``Predictor``, ``agcnn predict``, ``agcnn export``): the heading-frame model, which
# replaced the world-frame equivariant one under the rule fixed before the pace-shifted validation once it had its
# fitted heavy tail: averaged over frame strides 1 and 2 its position NLL is lower (0.519 against 1.541; the
# equivariant model's own tail failed the tail rule) and its best of 20 per scene no worse (ADE + FDE 1.786 against
# 2.151; results/ablation_tail_pace_stride{1,2}_val.json, ablation_pace_shift_stride{1,2}_val.json). Both are
# permutation-equivariant: a forecast does not depend on the order a tracker lists pedestrians
DEFAULT_KIND = "heading-probabilistic"
DEFAULT_MODEL = f"zara1-{DEFAULT_KIND}"
ETH_UCY_TIME_STEP = 0.4  # seconds between the frames of the ETH/UCY splits (2.5 Hz)
DIGEST_KEY = "weights_sha256"
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: unreadable, unsafe, tampered with or inconsistent; names the file."""


def weights_digest(state_dict: Mapping[str, torch.Tensor]) -> str:
    """SHA-256 over the tensors in name order: each name, dtype, shape and raw bytes (C order, CPU)."""
    digest = hashlib.sha256()
    for name in sorted(state_dict):
        tensor = state_dict[name].detach().cpu().contiguous()
        digest.update(f"{name}|{tensor.dtype}|{tuple(tensor.shape)}|".encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def save_atomic(obj: Any, path: str | os.PathLike) -> None:
    """Write ``obj`` with ``torch.save`` to a temporary file, then rename: never a half-written checkpoint.

    A dict holding a ``model`` state dict gets its ``weights_sha256`` (re)computed here.
    """
    path = Path(path)
    if isinstance(obj, dict) and "model" in obj:
        obj = {**obj, DIGEST_KEY: weights_digest(obj["model"])}
    with atomic_output(path) as tmp:
        torch.save(obj, tmp)


def read_checkpoint(path: str | os.PathLike, verify: bool = True) -> dict:
    """The checkpoint dict at ``path``, read with ``torch.load(weights_only=True)``.

    With ``verify``, a dict holding ``model`` must carry the matching ``weights_sha256``.
    Every failure is a ``CheckpointError`` naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    if not written_by_torch_save(path):  # an ONNX file, a text file: not unsafe, just not ours
        raise CheckpointError(f"{path}: not a readable checkpoint (not written by torch.save: neither its zip "
                              "archive nor a pickle of protocol 2 or later)")
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Detected pickle protocol")
            blob = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise CheckpointError(f"{path}: refused: it holds Python objects other than tensors and plain data, "
                              "which could run code when loaded") from None
    except Exception as error:  # truncated zip (OSError), empty (EOFError), not a torch file (KeyError, ...)
        raise CheckpointError(f"{path}: not a readable checkpoint (truncated or not written by torch.save): "
                              f"{type(error).__name__}: {error}") from None
    if not isinstance(blob, dict):
        raise CheckpointError(f"{path}: not a checkpoint dict (holds a {type(blob).__name__})")
    _check_fields(blob, path)
    if verify and "model" in blob:
        if DIGEST_KEY not in blob:
            raise CheckpointError(f"{path}: no {DIGEST_KEY} of its weights; if you trust the file, add one with "
                                  f"'agcnn upgrade-checkpoint {path}'")
        _check_digest(blob, path)
    return blob


def _check_fields(blob: dict, path: Path) -> None:
    """The fields a loader reads before building anything: weights as named dense CPU tensors, a config with
    named fields, a time step in seconds; anything else is a ``CheckpointError`` naming the file and field."""
    weights = blob.get("model")
    if "model" in blob:
        if not isinstance(weights, dict):
            raise CheckpointError(f"{path}: 'model' is a {type(weights).__name__}, not a state dict of tensors")
        for name, tensor in weights.items():
            if not isinstance(name, str):
                raise CheckpointError(f"{path}: 'model' has a key {name!r} that is not a parameter name")
            if not (isinstance(tensor, torch.Tensor) and tensor.layout == torch.strided and tensor.device.type == "cpu"):
                what = type(tensor).__name__ if not isinstance(tensor, torch.Tensor) else \
                    f"{tensor.layout} tensor on {tensor.device}"
                raise CheckpointError(f"{path}: 'model' entry {name!r} is a {what}, not a dense CPU tensor")
    config = blob.get("model_config")
    if isinstance(config, dict) and not all(isinstance(key, str) for key in config):
        raise CheckpointError(f"{path}: model_config has field names that are not strings "
                              f"{sorted(repr(k) for k in config if not isinstance(k, str))[:5]}")
    step = blob.get("time_step")
    if step is not None and (isinstance(step, bool) or not isinstance(step, (int, float)) or not 0 < step < math.inf):
        raise CheckpointError(f"{path}: time_step must be a positive finite number of seconds, got {step!r}")


def _check_digest(blob: dict, path: Path) -> None:
    if not isinstance(blob["model"], dict) or weights_digest(blob["model"]) != blob[DIGEST_KEY]:
        raise CheckpointError(f"{path}: the weights do not match their {DIGEST_KEY} (corrupted or modified)")


def model_config_from(blob: dict, source: str | os.PathLike) -> ModelConfig:
    """The validated ``ModelConfig`` of a checkpoint dict; unknown or bad fields raise, naming the field."""
    config = blob.get("model_config")
    if not isinstance(config, dict):
        raise CheckpointError(f"{source}: not an agcnn checkpoint (missing 'model_config' / 'model')")
    unknown = sorted(set(config) - {f.name for f in dataclasses.fields(ModelConfig)})
    if unknown:
        raise CheckpointError(f"{source}: model_config has unknown field(s) {unknown}")
    try:
        return ModelConfig(**config)
    except (TypeError, ValueError) as error:
        raise CheckpointError(f"{source}: model_config: {error}") from None


def resolve_checkpoint(name_or_path: str | os.PathLike) -> Path:
    """A checkpoint path, or the name of a shipped model such as ``zara1-probabilistic``.

    A ``Path``, or a string that looks like a path (holds a separator or ends in ``.pt``), is a file;
    any other string is a shipped name and resolves only inside the package's ``pretrained/``
    folder, so a file in the working directory cannot stand in for a shipped model.
    """
    text = os.fspath(name_or_path)
    separators = {"/", os.sep} | ({os.altsep} if os.altsep else set())
    if isinstance(name_or_path, os.PathLike) or text.endswith(".pt") or any(s in text for s in separators):
        path = Path(text).expanduser()
        if path.is_dir():  # a run folder of agcnn train, most likely
            final = " (a run folder: pass its final.pt)" if (path / "final.pt").is_file() or any(path.glob("*/final.pt")) \
                else ""
            raise FileNotFoundError(f"{path} is a folder, not a checkpoint file{final}")
        if not path.is_file():
            raise FileNotFoundError(f"no checkpoint file {path}")
        return path
    names = sorted(p.stem for p in PRETRAINED_DIR.glob("*.pt"))
    if not _NAME.fullmatch(text) or ".." in text or text not in names:
        close = difflib.get_close_matches(text, names, n=3, cutoff=0.6)
        hint = f"did you mean {', '.join(close)}? " if close else ""
        raise FileNotFoundError(f"no shipped model named {text!r} (a file path needs a '/' or the .pt suffix); "
                                f"{hint}'agcnn models' lists all {len(names)}")
    return PRETRAINED_DIR / f"{text}.pt"


def load_checkpoint(name_or_path: str | os.PathLike) -> tuple[AttentionalGCNN, dict]:
    """Model (eval mode) and the checkpoint's metadata dict; every failure names the file."""
    path = resolve_checkpoint(name_or_path)
    blob = read_checkpoint(path)
    return _build(blob, path), blob


def _build(blob: dict, path: Path) -> AttentionalGCNN:
    """The eval-mode model of a checkpoint dict; a config/weights mismatch raises, naming the file."""
    config = model_config_from(blob, path)
    if not isinstance(blob.get("model"), dict):
        raise CheckpointError(f"{path}: not an agcnn checkpoint (missing 'model_config' / 'model')")
    try:
        model = AttentionalGCNN(config)
        model.load_state_dict(blob["model"])
    except (RuntimeError, TypeError, ValueError) as error:  # missing/unexpected keys, wrong shapes
        first = str(error).strip().splitlines()
        raise CheckpointError(f"{path}: weights do not fit its model_config: "
                              f"{' '.join(line.strip() for line in first)[:400]}") from None
    return model.eval()


def save_calibrated(model: AttentionalGCNN, source: str | os.PathLike, path: str | os.PathLike,
                    **metadata: Any) -> None:
    """Checkpoint ``source`` written to ``path`` with ``model``'s config: the same weights, the calibration
    (``step_correlation``, ``position_scale``) fitted after training; ``metadata`` adds top-level keys."""
    blob = read_checkpoint(source)
    save_atomic({**blob, **metadata, "model_config": model.config.to_dict()}, path)


def upgrade_checkpoint(path: str | os.PathLike, **metadata: Any) -> dict:
    """Add ``weights_sha256`` (and ``metadata``, e.g. ``time_step``) to a checkpoint in place; weights unchanged.

    For files written before digests existed: the file is still read weights-only, its config is
    validated and its weights must load; a digest already present must match.
    """
    return upgrade_checkpoints([path], **metadata)[0]


def upgrade_checkpoints(paths: list[str | os.PathLike], **metadata: Any) -> list[dict]:
    """``upgrade_checkpoint`` of several files, every one checked before the first is rewritten (a refusal
    changes none); returns each file as read back."""
    blobs = [_upgraded(Path(path), **metadata) for path in paths]
    for path, blob in zip(paths, blobs, strict=True):
        save_atomic(blob, Path(path))
    return [read_checkpoint(Path(path)) for path in paths]


def _upgraded(path: Path, **metadata: Any) -> dict:
    """What ``upgrade_checkpoint`` writes for ``path``, every check made, nothing written."""
    if path.is_symlink():  # the rename would replace the link, leaving its target as it was
        raise CheckpointError(f"{path} is a symbolic link; upgrade its target ({path.resolve()}) instead")
    blob = read_checkpoint(path, verify=False)
    if DIGEST_KEY in blob:
        _check_digest(blob, path)
    _build(blob, path)
    changed = [key for key, value in metadata.items() if blob.get(key) is not None and blob[key] != value]
    if changed:  # a recorded time step is the one the model was trained on: another one would mistime every forecast
        raise CheckpointError(f"{path}: already records " + ", ".join(f"{k} {blob[k]!r}" for k in changed)
                              + "; upgrade-checkpoint only adds what a file lacks (retrain for another rate)")
    return {**blob, **metadata}
