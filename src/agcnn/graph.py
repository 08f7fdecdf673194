"""Spatio-temporal scene graph: node features and normalised adjacency per timestep.

Nodes are per-step displacements (zero at the first observed step). Edge kernels:

``npa``          Near Pedestrian Attention, what the paper's text means: for each
                 pedestrian a softmax over the *other* pedestrians of ``-d_ij``
                 (Euclidean distance at that step), so closer neighbours get more
                 attention. Rows sum to 1 (0 for a pedestrian alone).
``npa-self``     NPA with the pedestrian itself (distance 0) in the softmax's denominator,
                 ``exp(-d_ij) / (1 + Σ_k exp(-d_ik))``: a far neighbour's weight falls to 0,
                 as being alone (under ``npa`` one neighbour weighs 1 at any distance). An
                 ablation; rows sum to less than 1.
``npa-literal``  the paper's Eq. 2 as printed, softmax of ``+d_ij``: farther
                 neighbours get more attention. Kept only as an ablation.
``stgcnn``       Social-STGCNN's kernel ``1 / ||v_i - v_j||`` of the displacements
                 (0 where they coincide), the baseline.

Normalisations:

``symmetric``    D̃^-1/2 (A + I) D̃^-1/2, the paper's Eq. 3 (Kipf & Welling).
``laplacian``    I - D̃^-1/2 (A + I) D̃^-1/2, what the Social-STGCNN reference code
                 actually feeds its network (NetworkX's normalised Laplacian of the
                 graph with unit self-loops); needed to reproduce its weights.

Sparse graph (``build_sparse_graph``, the NPA kernels ``npa`` and ``npa-self``): each pedestrian keeps its k nearest neighbours at
the last observed step, found in linear time by a k-d tree (SciPy's ``cKDTree``), and attends to
them at every observed step with NPA over their distances at that step. NPA weights fall as
exp(−d), so the dropped far neighbours weigh little (``results/sparse_graph.json``). The
adjacency is then one neighbour list (B, N, k) for every step, with weights (B, N, k, T) and self weights
(B, N, T), and the graph convolution gathers neighbour rows: memory and time linear in N. ``run_network``
uses it by default above ``SPARSE_ABOVE`` pedestrians (``graph_neighbours``); with k ≥ N − 1 it is
the dense graph within float32 rounding. The ONNX export keeps the dense graph (the k-d tree has no ONNX form).

Edge cases, all finite: a pedestrian alone has Â = [1] (``symmetric``) or [0]
(``laplacian``); coincident pedestrians have distance 0 and share attention
equally under ``npa``; padded slots have all-zero rows and columns.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import NamedTuple

import numpy as np
import torch
from scipy.spatial import cKDTree

KERNELS = ("npa", "npa-self", "npa-literal", "stgcnn")
SPARSE_KERNELS = ("npa", "npa-self")  # the kernels whose weights fall with distance: a k-nearest graph keeps them
_NO_EDGE = -1e9
NORMALISATIONS = ("symmetric", "laplacian")
# k of the default sparse graph: the smallest of 4, 8, 16, 32 whose mean μ-path change against the dense graph is
# at most 1e-3 m on every split's training scenes (results/sparse_graph_train.json; benchmarks.scaling.choose_neighbours)
SPARSE_NEIGHBOURS = 32
SPARSE_ABOVE = 64  # the sparse graph is the default for scenes with more pedestrians than this
_sparse_above: int | None = SPARSE_ABOVE  # what ``graph_neighbours`` applies (``sparse_threshold``)


class SparseAdjacency(NamedTuple):
    """Normalised adjacency as edges, node-major: Â_vv = ``self_weight`` (B, N, T) and Â_v,neighbour[v, j] =
    weight[v, j] for the (B, N, K) neighbour slots ``neighbour``, the same at every step (weights (B, N, K, T),
    0 where a slot holds no edge)."""

    neighbour: torch.Tensor
    weight: torch.Tensor
    self_weight: torch.Tensor


def sparse_applies(count: int, kernel: str) -> bool:
    """Whether a scene of ``count`` pedestrians gets the sparse graph outside an ONNX export (plain Python:
    the ONNX Runtime hot path asks it without calling PyTorch)."""
    return _sparse_above is not None and kernel in SPARSE_KERNELS and count > _sparse_above


def graph_neighbours(count: int, kernel: str) -> int | None:
    """k of the sparse graph ``run_network`` builds for ``count`` pedestrians, or None for the dense graph
    (up to ``SPARSE_ABOVE`` pedestrians, for kernels other than NPA, and inside an ONNX export)."""
    if torch.onnx.is_in_onnx_export() or not sparse_applies(count, kernel):  # export first: N is traced there
        return None
    return SPARSE_NEIGHBOURS


@contextmanager
def sparse_threshold(count: int | None) -> Iterator[None]:
    """Within the block ``graph_neighbours`` switches to the sparse graph above ``count`` pedestrians
    (0: always; None: never), e.g. to time both graphs at the same N."""
    global _sparse_above
    previous, _sparse_above = _sparse_above, count
    try:
        yield
    finally:
        _sparse_above = previous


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
    if kernel == "npa-self":  # the pedestrian itself (distance 0) in the softmax's denominator, not among the edges
        near = torch.exp(-_pairwise_distance(pos)).masked_fill(~valid, 0.0)
        return near / (1.0 + near.sum(dim=-1, keepdim=True))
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


def nearest_candidates(positions: torch.Tensor, mask: torch.Tensor | None, count: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``count`` nearest other pedestrians of each one at the last observed step, by a k-d tree per
    scene: indices (B, N, count) and a validity mask (fewer pedestrians than ``count`` + 1, padding)."""
    last = positions[:, :, -1].detach().double().cpu().numpy()  # (B, N, 2)
    real = np.ones(last.shape[:2], dtype=bool) if mask is None else mask.cpu().numpy()
    index = np.zeros((*last.shape[:2], count), dtype=np.int64)
    valid = np.zeros(index.shape, dtype=bool)
    for scene, (points, present) in enumerate(zip(last, real, strict=True)):
        slots = np.flatnonzero(present)
        if len(slots) < 2:
            continue
        width = min(count + 1, len(slots))  # the pedestrian itself comes back too, at distance 0
        found = cKDTree(points[slots]).query(points[slots], k=width)[1].reshape(len(slots), width)
        own = np.arange(len(slots))
        if (found[:, 0] == own).all():  # the usual case: each pedestrian first, at distance 0
            nearest = found[:, 1:]
        else:  # each row keeps its first ``width - 1`` others (itself dropped, wherever ties put it)
            order = np.argsort(found == own[:, None], axis=1, kind="stable")[:, : width - 1]
            nearest = np.take_along_axis(found, order, axis=1)
        index[scene, slots, : width - 1] = slots[nearest]
        valid[scene, slots, : width - 1] = True
    return torch.from_numpy(index).to(positions.device), torch.from_numpy(valid).to(positions.device)


def neighbour_rows(values: torch.Tensor, neighbour: torch.Tensor) -> torch.Tensor:
    """(B, N, *S) values → (B, N, K, *S): each node's neighbours' rows, for ``neighbour`` (B, N, K) indices
    (one contiguous copy of whole rows: node-major keeps the gather a memory copy)."""
    batch, count, slots = neighbour.shape
    if batch > 1:  # index the (B·N) rows of every scene at once
        neighbour = neighbour + torch.arange(batch, device=neighbour.device)[:, None, None] * count
    rows = values.reshape(batch * count, -1).index_select(0, neighbour.reshape(-1))  # 2-D rows: a fast copy
    return rows.view(batch, count, slots, *values.shape[2:])


def sparse_graph(positions: torch.Tensor, mask: torch.Tensor | None, neighbours: int,
                 normalisation: str = "symmetric", kernel: str = "npa") -> SparseAdjacency:
    """NPA (``npa`` or ``npa-self``) over the ``neighbours`` nearest pedestrians of each one (at the last observed
    step), normalised as ``normalise`` does: the dense graph's numbers where ``neighbours`` ≥ N − 1.
    ``positions`` (B, N, T, 2).

    An ``npa`` row sums to 1, so every pedestrian with a neighbour has degree 1 + 1 = 2 at every step and
    D̃^-1/2 (A + I) D̃^-1/2 = (A + I) / 2 (a pedestrian alone: degree 1, Â = [1]); an ``npa-self`` row sums to less,
    so each weight is divided by the square roots of both ends' degrees, gathered. The weights are computed in place,
    one (B, N, K, T) block at a time (10 MB each at N = 10,000: fresh blocks cost page faults), so they carry no
    gradient to the positions: they are data to the network, whose parameters and node features (displacements)
    keep theirs. The dense graph keeps the weights' gradient too."""
    count = positions.shape[1]
    candidates, edge = nearest_candidates(positions, mask, min(neighbours, max(count - 1, 1)))
    with torch.no_grad():
        x, y = positions[..., 0].contiguous(), positions[..., 1].contiguous()  # (B, N, T) each: contiguous gathers
        dx = neighbour_rows(x, candidates).sub_(x[:, :, None])
        # (B, N, K, T); the floor (1e-15 m) keeps a distance of coincident pedestrians positive
        dist = neighbour_rows(y, candidates).sub_(y[:, :, None]).square_().addcmul_(dx, dx).clamp_(min=1e-30).sqrt_()
        every_slot = bool(edge.all())  # more pedestrians than slots, no padding: no masking
        if not every_slot:
            dist.masked_fill_(~edge[..., None], -_NO_EDGE)
        real = torch.ones(edge.shape[:2], dtype=torch.bool, device=edge.device) if mask is None else mask
        if kernel == "npa-self":  # the pedestrian itself at distance 0 in the denominator: every exp ≤ 1 already
            weight = dist.neg_().exp_()  # an empty slot's 1e9 m gives exactly 0
            weight.div_(weight.sum(dim=2, keepdim=True).add_(1.0))
            degree = weight.sum(dim=2).add_(1.0)  # (B, N, T): 1 + the row's sum, as normalise's row sums
            scale = degree.rsqrt()
            weight.mul_(scale[:, :, None]).mul_(neighbour_rows(scale, candidates))
            self_weight = real[..., None].to(weight.dtype) / degree
        else:
            # softmax over the slots of −d, shifted by the nearest slot's distance (every exp ≤ 1, the nearest's = 1):
            # the numbers of torch.softmax, which over the middle dimension of this layout is several times slower
            nearest = dist.amin(dim=2, keepdim=True) if dist.shape[2] else dist  # k = 0: no slot, a self-only graph
            weight = torch.sub(nearest, dist).exp_()
            if not every_slot:
                weight.masked_fill_(~edge[..., None], 0.0)
            weight.mul_(0.5 / weight.sum(dim=2, keepdim=True).clamp_(min=1.0))  # a lone row sums to 0 and stays 0
            has_edge = edge.any(dim=2)  # (B, N)
            self_weight = (real.to(weight.dtype) / (1.0 + has_edge.to(weight.dtype)))[..., None]
            self_weight = self_weight.expand(*edge.shape[:2], positions.shape[2])
    if normalisation == "symmetric":
        return SparseAdjacency(candidates, weight, self_weight)
    if normalisation == "laplacian":
        return SparseAdjacency(candidates, weight.neg_(), real[..., None].to(weight.dtype) - self_weight)
    raise ValueError(f"unknown normalisation {normalisation!r}; choose from {NORMALISATIONS}")


def aggregate(features: torch.Tensor, adjacency: torch.Tensor | SparseAdjacency) -> torch.Tensor:
    """h_v = Σ_w Â_vw h_w for features (B, C, T, N): a dense (B, T, N, N) Â or gathered neighbours."""
    if isinstance(adjacency, torch.Tensor):
        return torch.einsum("bctw,btvw->bctv", features, adjacency)
    # one channel at a time (C is the 2 input displacements): each product and sum over the K neighbours then runs
    # on (B, N, K, T) blocks laid out as the weights are, several times faster than one (B, N, K, C, T) block
    out = [neighbour_rows(rows, adjacency.neighbour).mul_(adjacency.weight).sum(dim=2) + rows * adjacency.self_weight
           for rows in features.transpose(2, 3).contiguous().unbind(1)]  # each (B, N, T)
    return torch.stack(out, dim=1).transpose(2, 3)


def row_sums(adjacency: torch.Tensor | SparseAdjacency) -> torch.Tensor:
    """Σ_w Â_vw (B, T, N): what ``aggregate`` makes of a feature that is 1 at every node."""
    if isinstance(adjacency, torch.Tensor):
        return adjacency.sum(dim=-1)
    return (adjacency.self_weight + adjacency.weight.sum(dim=2)).transpose(1, 2)


def build_graph(
    positions: torch.Tensor, mask: torch.Tensor | None, kernel: str = "npa", normalisation: str = "symmetric"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Node features V (B, 2, T, N) and adjacency Â (B, T, N, N) of observed scenes.

    ``positions`` (B, N, T, 2) absolute, ``mask`` (B, N) bool (padded slots may hold
    anything) or None for unpadded scenes (the deployment fast path).
    """
    if mask is not None:
        positions = torch.where(mask[:, :, None, None], positions, 0.0)  # not × mask: a padded NaN × 0 is NaN
    nodes = displacements(positions).permute(0, 3, 2, 1)  # (B, 2, T, N)
    adjacency = normalise(edge_weights(positions, mask, kernel), mask, normalisation)
    return nodes, adjacency


def build_sparse_graph(
    positions: torch.Tensor, mask: torch.Tensor | None, neighbours: int, kernel: str = "npa",
    normalisation: str = "symmetric",
) -> tuple[torch.Tensor, SparseAdjacency]:
    """``build_graph`` with the sparse ``neighbours``-nearest NPA graph (see the module docstring)."""
    if kernel not in SPARSE_KERNELS:
        raise ValueError(f"the sparse graph needs an NPA kernel {SPARSE_KERNELS} (its weights fall with distance), "
                         f"got {kernel!r}")
    if mask is not None:
        positions = torch.where(mask[:, :, None, None], positions, 0.0)  # not × mask: a padded NaN × 0 is NaN
    nodes = displacements(positions).permute(0, 3, 2, 1)  # (B, 2, T, N)
    return nodes, sparse_graph(positions, mask, neighbours, normalisation, kernel)
