"""Load the official Social-STGCNN weights (a plain state_dict) into ``AttentionalGCNN``.

The reference forward pass runs its residual loop over TXP layers 1..3 only, so
``tpcnns.4`` / ``prelus.4`` exist in the file but never act: they are dropped and
the model is built with ``txp_layers=4`` and the reference's reshape
``layout``. Its graph is the ``stgcnn`` kernel with
the ``laplacian`` normalisation (NetworkX normalised Laplacian).
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import torch

from .checkpoint import read_checkpoint
from .model import AttentionalGCNN, ModelConfig

ANCHOR_CONFIG = ModelConfig(
    head="probabilistic", txp_layers=4, graph_kernel="stgcnn", normalisation="laplacian", layout="reference",
    velocity_prior=False,
)
UNUSED_KEYS = ("tpcnns.4.weight", "tpcnns.4.bias", "prelus.4.weight")

_RENAMES = [
    (r"^st_gcns\.0\.gcn\.conv\.", "stgcnn.graph_conv."),
    (r"^st_gcns\.0\.tcn\.0\.", "stgcnn.bn_in."),
    (r"^st_gcns\.0\.tcn\.1\.", "stgcnn.act_in."),
    (r"^st_gcns\.0\.tcn\.2\.", "stgcnn.temporal_conv."),
    (r"^st_gcns\.0\.tcn\.3\.", "stgcnn.bn_out."),
    (r"^st_gcns\.0\.residual\.0\.", "stgcnn.residual_conv."),
    (r"^st_gcns\.0\.residual\.1\.", "stgcnn.residual_bn."),
    (r"^st_gcns\.0\.prelu\.", "stgcnn.act_out."),
    (r"^tpcnns\.(\d+)\.", r"txpcnn.convs.\1."),
    (r"^prelus\.(\d+)\.", r"txpcnn.acts.\1."),
    (r"^tpcnn_ouput\.", "txpcnn.output."),
]


def convert_state_dict(reference: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Rename reference keys to ours, dropping the never-used TXP layer 4."""
    converted = {}
    for key, value in reference.items():
        if key in UNUSED_KEYS:
            continue
        new = key
        for pattern, replacement in _RENAMES:
            new = re.sub(pattern, replacement, new)
        if new == key:
            raise KeyError(f"unexpected key {key!r} in Social-STGCNN state_dict")
        converted[new] = value
    return converted


def load_social_stgcnn(path: str | os.PathLike) -> AttentionalGCNN:
    """Build the reference network from ``val_best.pth`` (and check ``args.json`` beside it, if present)."""
    path = Path(path)
    args_file = path.parent / "args.json"
    if args_file.exists():
        args = json.loads(args_file.read_text())["args"]
        expected = {"n_stgcnn": 1, "n_txpcnn": 5, "kernel_size": 3, "obs_seq_len": 8, "pred_seq_len": 12}
        wrong = {k: args.get(k) for k, v in expected.items() if args.get(k) != v}
        if wrong:
            raise ValueError(f"{args_file}: unsupported Social-STGCNN arguments {wrong}")
    model = AttentionalGCNN(ANCHOR_CONFIG)
    model.load_state_dict(convert_state_dict(read_checkpoint(path)))
    return model.eval()
