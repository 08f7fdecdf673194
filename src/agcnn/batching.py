"""Training data prepared once: per-scene step displacements and graph, gathered into padded batches.

Augmentation rotates whole scenes, and every edge kernel (NPA's distances, Social-STGCNN's
displacement differences) is rotation-invariant, so each scene's adjacency is built once,
before training; an epoch only rotates the positions (nodes and targets alike).
Only ``augment_scale`` (NPA is not scale-invariant) and ``augment_noise`` (noisy positions move the
distances) rebuild the graph per batch.

Scenes are stored grouped by size, unpadded; a batch gathers its scenes group by group and
pads them to its largest one. An epoch's batches come from a random order sorted by size
(scenes of one size shuffled among themselves), cut into near-equal batches, in random order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .data import SceneSet, make_batch
from .forecast import position_moments
from .gaussian import StepGaussians, gaussian_nll
from .graph import build_graph
from .model import AttentionalGCNN


@dataclass
class GraphBatch:
    """Padded scenes: positions (B, 2, T_obs + T_pred, N) relative to a point of each scene, zero on padding;
    adjacency (B, T_obs, N, N) or None (built per batch); mask (B, N)."""

    positions: torch.Tensor
    adjacency: torch.Tensor | None
    mask: torch.Tensor
    obs_len: int

    def to(self, device: torch.device) -> GraphBatch:
        adjacency = None if self.adjacency is None else self.adjacency.to(device)
        return GraphBatch(self.positions.to(device), adjacency, self.mask.to(device), self.obs_len)

    @property
    def network_mask(self) -> torch.Tensor | None:
        """The mask to hand the network: None when no slot is padding (its layers then skip the masking work)."""
        return None if bool(self.mask.all()) else self.mask

    @property
    def steps(self) -> torch.Tensor:
        """Step displacements (B, 2, T_obs + T_pred, N), first step zero."""
        moves = self.positions[:, :, 1:] - self.positions[:, :, :-1]
        return torch.cat([torch.zeros_like(self.positions[:, :, :1]), moves], dim=2)

    @property
    def nodes(self) -> torch.Tensor:
        """The network's node features (B, 2, T_obs, N)."""
        return self.steps[:, :, : self.obs_len]

    @property
    def future_steps(self) -> torch.Tensor:
        """True step displacements (B, T_pred, N, 2)."""
        return self.steps[:, :, self.obs_len :].permute(0, 2, 3, 1)


class PreparedScenes:
    """A ``SceneSet``'s positions and (with ``graph``) normalised adjacency, computed once."""

    def __init__(self, scenes: SceneSet, kernel: str, normalisation: str, graph: bool = True):
        self.sizes = scenes.sizes
        self.obs_len = scenes.obs_len
        self.kernel, self.normalisation = kernel, normalisation
        self.group_of = torch.empty(len(scenes), dtype=torch.long)
        self.row_of = torch.empty(len(scenes), dtype=torch.long)
        self.positions: list[torch.Tensor] = []  # per group (S_n, 2, T, n)
        self.adjacency: list[torch.Tensor | None] = []  # per group (S_n, T_obs, n, n)
        for group, size in enumerate(self.sizes.unique().tolist()):
            members = torch.nonzero(self.sizes == size).flatten()
            self.group_of[members], self.row_of[members] = group, torch.arange(len(members))
            positions = make_batch(scenes, members).positions.float()  # (S_n, n, T, 2), no padding
            self.positions.append(positions.permute(0, 3, 2, 1).contiguous())
            self.adjacency.append(
                build_graph(positions[:, :, : self.obs_len], None, kernel, normalisation)[1] if graph else None)

    def __len__(self) -> int:
        return len(self.sizes)

    def batch(self, indices: torch.Tensor) -> GraphBatch:
        """The scenes ``indices`` padded into one batch (grouped by size: their order within it changes).
        Each group is copied once, straight into the padded batch."""
        groups, rows, sizes = self.group_of[indices], self.row_of[indices], self.sizes[indices]
        width = int(sizes.max())
        template = self.positions[0]
        positions = template.new_zeros(len(indices), *template.shape[1:-1], width)
        adjacency = None if self.adjacency[0] is None else template.new_zeros(len(indices), self.obs_len, width, width)
        start = 0
        for group in groups.unique().tolist():  # ascending size
            chosen = rows[groups == group]
            end, size = start + len(chosen), self.positions[group].shape[-1]
            positions[start:end, ..., :size] = self.positions[group][chosen]
            group_adjacency = self.adjacency[group]
            if adjacency is not None and group_adjacency is not None:
                adjacency[start:end, :, :size, :size] = group_adjacency[chosen]
            start = end
        mask = torch.arange(width)[None, :] < sizes.sort().values[:, None]
        return GraphBatch(positions, adjacency, mask, self.obs_len)

    def epoch_order(self, batch_size: int, generator: torch.Generator) -> list[torch.Tensor]:
        """One epoch's batches of scene indices: a random order, sorted by size, cut into ⌈S / batch_size⌉
        near-equal batches (no scene sits in a small remainder batch every epoch), in random order.
        Each batch is sorted by size, so ``batch`` keeps its order."""
        shuffled = torch.randperm(len(self), generator=generator)
        order = shuffled[torch.argsort(self.sizes[shuffled], stable=True)]
        chunks = order.tensor_split(math.ceil(len(self) / batch_size))
        return [chunks[i] for i in torch.randperm(len(chunks), generator=generator)]

    def fixed(self, batch_size: int, slots: int | None = None) -> list[GraphBatch]:
        """Every scene once, sorted by size (validation), in batches of at most ``batch_size`` scenes and, with
        ``slots``, at most ``slots`` padded pedestrian slots (scenes × width) unless a scene alone is wider: the
        few crowded scenes then pad no batch of small ones to their width."""
        order = torch.argsort(self.sizes, stable=True)
        if slots is None:
            return [self.batch(chunk) for chunk in order.tensor_split(math.ceil(len(self) / batch_size))]
        cuts, start = [], 0
        for end, size in enumerate(self.sizes[order].tolist()):  # ascending: the newest scene sets the width
            if end - start == batch_size or (end - start + 1) * size > slots:
                cuts.append(end)
                start = end
        return [self.batch(chunk) for chunk in order.tensor_split(cuts) if len(chunk)]


def random_similarities(count: int, generator: torch.Generator, scale: float | None = None) -> torch.Tensor:
    """(count, 2, 2) matrices: a uniform random rotation each and, if ``scale`` is given, a log-uniform
    factor in [1/scale, scale] (faster and slower walkers, wider and tighter crowds)."""
    angle = torch.rand(count, generator=generator) * (2 * math.pi)
    factor = torch.ones(count)
    if scale is not None:
        factor = torch.exp((2 * torch.rand(count, generator=generator) - 1) * math.log(scale))
    cos, sin = angle.cos() * factor, angle.sin() * factor
    return torch.stack([torch.stack([cos, -sin], -1), torch.stack([sin, cos], -1)], -2)


def transformed(batch: GraphBatch, matrices: torch.Tensor) -> GraphBatch:
    """The batch with every scene's positions multiplied by its (2, 2) matrix; the adjacency is kept (rotation
    invariant; None stays None, for ``with_graph``)."""
    positions = torch.bmm(matrices, batch.positions.flatten(2)).view_as(batch.positions)
    return GraphBatch(positions, batch.adjacency, batch.mask, batch.obs_len)


def jittered(batch: GraphBatch, noise: torch.Tensor) -> GraphBatch:
    """The batch with ``noise`` (B, 2, T_obs, N) added to the observed positions of its real pedestrians, and no
    adjacency (``with_graph`` builds it from the noisy positions). The future stays as recorded: the targets are
    where each pedestrian went, seen from where the noisy sensor put it (sensor noise at training time)."""
    observed = batch.positions[:, :, : batch.obs_len] + noise * batch.mask[:, None, None, :].to(noise.dtype)
    positions = torch.cat([observed, batch.positions[:, :, batch.obs_len :]], dim=2)
    return GraphBatch(positions, None, batch.mask, batch.obs_len)


def with_graph(batch: GraphBatch, kernel: str, normalisation: str) -> GraphBatch:
    """The batch itself if it carries its adjacency, else with the adjacency built from its observed positions."""
    if batch.adjacency is not None:
        return batch
    observed = batch.positions[:, :, : batch.obs_len].permute(0, 3, 2, 1)  # (B, N, T_obs, 2)
    adjacency = build_graph(observed, batch.mask, kernel, normalisation)[1]
    return GraphBatch(batch.positions, adjacency, batch.mask, batch.obs_len)


def validation_metrics(model: AttentionalGCNN, batches: list[GraphBatch]) -> dict[str, float]:
    """Per-pedestrian ADE and FDE of the point forecast and, for the probabilistic head, the per-step NLL
    of the true steps and of the true positions (as ``evaluate`` computes them), without sampling."""
    model.eval()
    probabilistic = model.config.head == "probabilistic"
    step_head = model.config.uncertainty == "steps"
    totals = torch.zeros(4, dtype=torch.float64, device=batches[0].mask.device if batches else None)  # ade, fde,
    # position_nll, nll sums, on the batches' device (a GPU's sums cannot be added into a CPU tensor)
    pedestrians = 0
    with torch.inference_mode():
        for batch in batches:
            raw = model(batch.nodes, batch.adjacency, batch.network_mask)
            truth = batch.future_steps.cumsum(dim=1)  # offsets from the last observation
            errors = (raw[..., :2].cumsum(dim=1) - truth).norm(dim=-1)  # (B, T, N)
            weights = batch.mask[:, None, :].to(errors.dtype)
            sums = [(errors.mean(dim=1) * weights[:, 0]).sum(), (errors[:, -1] * weights[:, 0]).sum()]
            if probabilistic:  # position NLL for either head parametrisation, step NLL where the head has steps
                mean, cov = position_moments(raw, model.config)
                sums.append((gaussian_nll(truth - mean, cov) * weights).sum())
                if step_head:
                    sums.append((StepGaussians.from_raw(raw).nll(batch.future_steps) * weights).sum())
            totals[: len(sums)] += torch.stack(sums).double()
            pedestrians += int(batch.mask.sum())
    steps = pedestrians * model.config.pred_len
    ade, fde, pos_nll, nll = totals.tolist()
    metrics = {"ade": ade / pedestrians, "fde": fde / pedestrians}
    if probabilistic:
        metrics["position_nll"] = pos_nll / steps
        if step_head:
            metrics["nll"] = nll / steps
    return metrics
