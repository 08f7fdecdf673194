"""Spatio-temporal scene graph: node features and normalised adjacency per timestep.

Nodes are per-step displacements (zero at the first observed step). Edge kernels:

``npa``          Near Pedestrian Attention, what the paper's text means: for each
                 pedestrian a softmax over the *other* pedestrians of ``-d_ij``
                 (Euclidean distance at that step), so closer neighbours get more
                 attention. Rows sum to 1 (0 for a pedestrian alone).
``npa-literal``  the paper's Eq. 2 as printed, softmax of ``+d_ij``: farther
                 neighbours get more attention. Kept only as an ablation.
``stgcnn``       Social-STGCNN's kernel ``1 / ||v_i - v_j||`` of the displacements
                 (0 where they coincide), the baseline.

Normalisations:

``symmetric``    D̃^-1/2 (A + I) D̃^-1/2, the paper's Eq. 3 (Kipf & Welling).
``laplacian``    I - D̃^-1/2 (A + I) D̃^-1/2, what the Social-STGCNN reference code
                 actually feeds its network (NetworkX's normalised Laplacian of the
                 graph with unit self-loops); needed to reproduce its weights.

Edge cases, all finite: a pedestrian alone has Â = [1] (``symmetric``) or [0]
(``laplacian``); coincident pedestrians have distance 0 and share attention
equally under ``npa``; padded slots have all-zero rows and columns.
"""

from __future__ import annotations

import torch

KERNELS = ("npa", "npa-literal", "stgcnn")
_NO_EDGE = -1e9
NORMALISATIONS = ("symmetric", "laplacian")


def displacements(positions: torch.Tensor) -> torch.Tensor:
    """(..., T, 2) absolute positions → (..., T, 2) per-step displacements, first step zero."""
    steps = positions[..., 1:, :] - positions[..., :-1, :]
    return torch.cat([torch.zeros_like(positions[..., :1, :]), steps], dim=-2)


def _pairwise_distance(points: torch.Tensor) -> torch.Tensor:
    """(..., N, 2) → (..., N, N) exact Euclidean distances (no matmul shortcut: 0 stays 0)."""
    if torch.onnx.is_in_onnx_export():  # cdist has no ONNX form; same numbers, more memory
        return (points[..., :, None, :] - points[..., None, :, :]).norm(dim=-1)
    return torch.cdist(points, points, compute_mode="donot_use_mm_for_euclid_dist")


def edge_weights(positions: torch.Tensor, mask: torch.Tensor | None, kernel: str) -> torch.Tensor:
    """Raw edge weights A (B, T, N, N), zero diagonal and zero for padded slots.

    ``positions`` (B, N, T, 2) absolute observed positions, ``mask`` (B, N) bool
    or None when every slot is a real pedestrian.
    """
    pos = positions.transpose(1, 2)  # (B, T, N, 2)
    count = pos.shape[2]
    valid = torch.eye(count, device=pos.device) == 0
    if mask is not None:
        valid = valid & mask[:, None, :, None] & mask[:, None, None, :]
    if kernel in ("npa", "npa-literal"):
        dist = _pairwise_distance(pos)
        logits = -dist if kernel == "npa" else dist
        # a finite "no edge" logit: exp underflows to exactly 0 beside any real neighbour, and a row
        # with no neighbour at all (a lone pedestrian) stays finite and is zeroed below
        weights = torch.softmax(logits.masked_fill(~valid, _NO_EDGE), dim=-1)
        return weights.masked_fill(~valid, 0.0)
    if kernel == "stgcnn":
        vel = displacements(positions).transpose(1, 2)
        dist = _pairwise_distance(vel)
        nonzero = valid & (dist > 0)
        return torch.where(nonzero, 1.0 / dist.masked_fill(~nonzero, 1.0), torch.zeros_like(dist))
    raise ValueError(f"unknown graph kernel {kernel!r}; choose from {KERNELS}")


def normalise(weights: torch.Tensor, mask: torch.Tensor | None, normalisation: str = "symmetric") -> torch.Tensor:
    """Â = D̃^-1/2 (A + I) D̃^-1/2 over the valid nodes (or I - Â for ``laplacian``)."""
    if mask is None:
        eye = torch.eye(weights.shape[-1], dtype=weights.dtype, device=weights.device)
    else:
        eye = torch.diag_embed(mask.to(weights.dtype))[:, None]  # (B, 1, N, N), zero on padding
    with_loops = weights + eye
    degree = with_loops.sum(dim=-1)  # ≥ 1 on real nodes (self-loop), 0 on padding
    inv_sqrt = degree.rsqrt() if mask is None else torch.where(degree > 0, degree.clamp(min=1e-12).rsqrt(), 0.0)
    adjacency = inv_sqrt[..., :, None] * with_loops * inv_sqrt[..., None, :]
    if normalisation == "symmetric":
        return adjacency
    if normalisation == "laplacian":
        return eye - adjacency
    raise ValueError(f"unknown normalisation {normalisation!r}; choose from {NORMALISATIONS}")


def build_graph(
    positions: torch.Tensor, mask: torch.Tensor | None, kernel: str = "npa", normalisation: str = "symmetric"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Node features V (B, 2, T, N) and adjacency Â (B, T, N, N) of observed scenes.

    ``positions`` (B, N, T, 2) absolute, ``mask`` (B, N) bool (padded slots may hold
    anything) or None for unpadded scenes (the deployment fast path).
    """
    if mask is not None:
        positions = positions * mask[:, :, None, None]
    nodes = displacements(positions).permute(0, 3, 2, 1)  # (B, 2, T, N)
    adjacency = normalise(edge_weights(positions, mask, kernel), mask, normalisation)
    return nodes, adjacency
