"""Checkpoints: atomic writes, model reconstruction, metadata."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import torch

from .model import AttentionalGCNN, ModelConfig

PRETRAINED_DIR = Path(__file__).parent / "pretrained"
# the deployment default (``Predictor``, ``agcnn predict``, ``agcnn export``): the permutation-equivariant
# probabilistic model, so a forecast does not depend on the order a tracker lists pedestrians (README)
DEFAULT_MODEL = "zara1-equivariant-probabilistic"


def save_atomic(obj: Any, path: str | os.PathLike) -> None:
    """Write ``obj`` with ``torch.save`` to a temporary file, then rename: never a half-written checkpoint."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    os.close(fd)
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_calibrated(model: AttentionalGCNN, source: str | os.PathLike, path: str | os.PathLike) -> None:
    """Checkpoint ``source`` written to ``path`` with ``model``'s config: the same weights, the calibration
    (``step_correlation``, ``position_scale``) fitted after training."""
    blob = torch.load(source, map_location="cpu", weights_only=False)
    save_atomic({**blob, "model_config": model.config.to_dict()}, path)


def resolve_checkpoint(name_or_path: str | os.PathLike) -> Path:
    """A checkpoint path, or the name of a shipped model such as ``zara1-probabilistic``."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    shipped = PRETRAINED_DIR / f"{name_or_path}.pt"
    if shipped.is_file():
        return shipped
    names = sorted(p.stem for p in PRETRAINED_DIR.glob("*.pt"))
    raise FileNotFoundError(f"no checkpoint file {path} and no shipped model of that name; shipped: {names}")


def load_checkpoint(name_or_path: str | os.PathLike) -> tuple[AttentionalGCNN, dict]:
    """Model (eval mode) and the checkpoint's metadata dict."""
    path = resolve_checkpoint(name_or_path)
    blob = torch.load(path, map_location="cpu", weights_only=False)
    if "model_config" not in blob or "model" not in blob:
        raise ValueError(f"{path}: not an agcnn checkpoint (missing 'model_config' / 'model')")
    model = AttentionalGCNN(ModelConfig(**blob["model_config"]))
    model.load_state_dict(blob["model"])
    return model.eval(), blob
