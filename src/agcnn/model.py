"""Attentional-GCNN: one ST-GCNN layer embeds the scene graph, TXP-CNN extrapolates in time.

Tensors are batched scenes padded to N pedestrians: features (B, C, T, N), adjacency
(B, T, N, N) and a (B, N) mask. Every layer re-zeros padded slots, and batch norm
takes its statistics over real pedestrians only, so a scene gives the same output
alone or inside a padded batch.

Parameter names and shapes follow the Social-STGCNN reference so its published
weights load (see ``anchors.py``). Between the stages TXP-CNN needs time as its
channel axis. The paper describes a transpose, (B, C, T, N) → (B, T, C, N), which
is our default; the reference code instead *reshapes* the memory (a ``view``),
which scrambles features and timesteps. ``layout="reference"`` reproduces that,
for the official weights.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from itertools import pairwise

import torch
from torch import nn

HEADS = ("probabilistic", "deterministic")
LAYOUTS = ("transpose", "reference")
OUT_CHANNELS = 5  # μx, μy, log σx, log σy, atanh ρ; the deterministic head is trained on (μx, μy) alone


@dataclass(frozen=True)
class ModelConfig:
    head: str = "probabilistic"
    obs_len: int = 8
    pred_len: int = 12
    kernel_size: int = 3
    txp_layers: int = 5  # first TXP conv + residual convs, before the output conv
    equivariant: bool = False  # TXP kernels (3, 1): no mixing across the pedestrian axis
    graph_kernel: str = "npa"
    normalisation: str = "laplacian"  # see graph.py; the paper's Eq. 3 is "symmetric"
    dropout: float = 0.0
    velocity_prior: bool = True  # add the last observed displacement to every predicted step's mean (not in the paper)
    layout: str = "transpose"  # ST-GCNN → TXP hand-over: "transpose" (time becomes channels) or "reference"
    # probabilistic head: AR(1) correlation of the sampling noise across steps, fit on validation after
    # training (gaussian.correlate_steps; 0: independent steps, as Social-STGCNN samples); not a weight
    step_correlation: float = 0.0
    # probabilistic head: per-step factors (T_pred,) of the position covariances, fit on validation
    # (evaluate.coverage_scales: post-hoc recalibration); samples spread by their square root. None: 1
    position_scale: tuple[float, ...] | None = None

    def __post_init__(self):
        if self.position_scale is not None:
            scale = tuple(float(s) for s in self.position_scale)  # a checkpoint's JSON-like dict holds a list
            if len(scale) != self.pred_len or not all(s > 0 for s in scale):
                raise ValueError(f"position_scale needs {self.pred_len} positive factors, got {self.position_scale}")
            object.__setattr__(self, "position_scale", scale)

    def to_dict(self) -> dict:
        return asdict(self)


def _masked(x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Zero padded pedestrian slots (mask (B, 1, 1, N)); a no-op without padding."""
    return x if mask is None else x * mask


class MaskedBatchNorm(nn.Module):
    """BatchNorm2d over (B, C, T, N) whose statistics ignore padded pedestrians.

    Parameter and buffer names match ``nn.BatchNorm2d`` so state dicts load.
    """

    def __init__(self, channels: int, momentum: float = 0.1, eps: float = 1e-5):
        super().__init__()
        self.momentum, self.eps = momentum, eps
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))
        self.register_buffer("running_mean", torch.zeros(channels))
        self.register_buffer("running_var", torch.ones(channels))
        self.register_buffer("num_batches_tracked", torch.tensor(0, dtype=torch.long))

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        shape = (1, -1, 1, 1)
        if not self.training:  # plain batch norm: exporters emit one op that fuses into the preceding conv
            return nn.functional.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias,
                                            training=False, eps=self.eps)
        weight = (torch.ones_like(x[:, :1]) if mask is None else mask.to(x.dtype)).expand_as(x[:, :1])
        count = weight.sum().clamp(min=2.0)
        mean = (x * weight).sum(dim=(0, 2, 3)) / count
        var = (((x - mean.view(shape)) ** 2) * weight).sum(dim=(0, 2, 3)) / count
        with torch.no_grad():
            self.num_batches_tracked += 1
            self.running_mean.lerp_(mean, self.momentum)
            self.running_var.lerp_(var * count / (count - 1), self.momentum)
        scale = self.weight * (var + self.eps).rsqrt()
        return (x - mean.view(shape)) * scale.view(shape) + self.bias.view(shape)


class STGCNN(nn.Module):
    """Graph convolution Â·H·W followed by a temporal convolution, with a residual path."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, dropout: float):
        super().__init__()
        self.graph_conv = nn.Conv2d(in_channels, out_channels, kernel_size=1)
        self.bn_in = MaskedBatchNorm(out_channels)
        self.act_in = nn.PReLU()
        self.temporal_conv = nn.Conv2d(
            out_channels, out_channels, kernel_size=(kernel_size, 1), padding=((kernel_size - 1) // 2, 0)
        )
        self.bn_out = MaskedBatchNorm(out_channels)
        self.dropout = nn.Dropout(dropout)
        self.residual_conv = nn.Conv2d(in_channels, out_channels, kernel_size=1)
        self.residual_bn = MaskedBatchNorm(out_channels)
        self.act_out = nn.PReLU()

    def forward(self, x: torch.Tensor, adjacency: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        residual = self.residual_bn(self.residual_conv(x), mask)
        h = torch.einsum("bctw,btvw->bctv", self.graph_conv(x), adjacency)  # h_v = Σ_w Â_vw h_w
        h = self.act_in(self.bn_in(h, mask))
        h = self.dropout(self.bn_out(self.temporal_conv(h), mask))
        return _masked(self.act_out(h + residual), mask)


class TXPCNN(nn.Module):
    """Time-extrapolator: convolutions whose channels are timesteps (T_obs → T_pred), residual, PReLU."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        k = config.kernel_size
        kernel, padding = ((k, 1), ((k - 1) // 2, 0)) if config.equivariant else ((k, k), ((k - 1) // 2,) * 2)
        steps = [config.obs_len] + [config.pred_len] * config.txp_layers
        self.convs = nn.ModuleList(nn.Conv2d(a, b, kernel, padding=padding) for a, b in pairwise(steps))
        self.acts = nn.ModuleList(nn.PReLU() for _ in self.convs)
        self.output = nn.Conv2d(config.pred_len, config.pred_len, kernel, padding=padding)

    def forward(self, u: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        u = _masked(self.acts[0](self.convs[0](u)), mask)
        for conv, act in zip(self.convs[1:], self.acts[1:]):
            u = _masked(act(conv(u)) + u, mask)
        return _masked(self.output(u), mask)


class AttentionalGCNN(nn.Module):
    """Graph (B, 2, T_obs, N) + adjacency → raw outputs (B, T_pred, N, 5).

    One architecture for both heads, as in the paper: only the loss differs. The
    deterministic model's path is its (μx, μy) channels.
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        if config.head not in HEADS:
            raise ValueError(f"unknown head {config.head!r}; choose from {HEADS}")
        if config.layout not in LAYOUTS:
            raise ValueError(f"unknown layout {config.layout!r}; choose from {LAYOUTS}")
        self.stgcnn = STGCNN(2, OUT_CHANNELS, config.kernel_size, config.dropout)
        self.txpcnn = TXPCNN(config)

    def forward(self, nodes: torch.Tensor, adjacency: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """``mask`` (B, N) marks real pedestrians; None means no padding (skips the masking work)."""
        batch, _, _, count = nodes.shape
        mask4 = None if mask is None else mask[:, None, None, :].to(nodes.dtype)
        h = self.stgcnn(nodes, adjacency, mask4)  # (B, C, T_obs, N)
        if self.config.layout == "reference":
            u = self.txpcnn(h.reshape(batch, self.config.obs_len, -1, count), mask4)
            raw = u.reshape(batch, -1, self.config.pred_len, count).permute(0, 2, 3, 1)
        else:
            raw = self.txpcnn(h.transpose(1, 2), mask4).permute(0, 1, 3, 2)  # (B, T_pred, N, C)
        if self.config.velocity_prior:  # the network then predicts the deviation from constant velocity
            raw = torch.cat([raw[..., :2] + nodes[:, :, -1].transpose(1, 2)[:, None], raw[..., 2:]], dim=-1)
        return raw


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
