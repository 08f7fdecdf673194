"""Attentional-GCNN: one ST-GCNN layer embeds the scene graph, TXP-CNN extrapolates in time.

Tensors are batched scenes padded to N pedestrians: features (B, C, T, N), adjacency
(B, T, N, N) and a (B, N) mask. Padded slots are re-zeroed wherever a layer could mix
them into a real one, and batch norm takes its statistics over real pedestrians only,
so a scene gives the same output alone or inside a padded batch. A batch without
padding passes no mask and skips that work.

Parameter names and shapes follow the Social-STGCNN reference so its published
weights load (see ``anchors.py``). Between the stages TXP-CNN needs time as its
channel axis. The paper describes a transpose, (B, C, T, N) → (B, T, C, N), which
is our default; the reference code instead *reshapes* the memory (a ``view``),
which scrambles features and timesteps. ``layout="reference"`` reproduces that,
for the official weights.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from itertools import pairwise

import torch
from torch import nn

from .gaussian import SAMPLERS
from .graph import KERNELS, NORMALISATIONS, SparseAdjacency, aggregate, row_sums

Adjacency = torch.Tensor | SparseAdjacency  # dense (B, T, N, N) or sparse neighbour edges (graph.py)

HEADS = ("probabilistic", "deterministic")
LAYOUTS = ("transpose", "reference")
FRAMES = ("world", "heading")
UNCERTAINTIES = ("steps", "positions")
VELOCITY_ESTIMATES = ("last", "lsq")
INTEGER_LIMIT = 1000  # the largest step count or layer count a config may hold (a file's 10**12 would allocate)
TAIL_SCALE_LIMIT = 1e3  # the widest heavy tail a config may hold (fitted ones are about 3)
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
    # "heading": every pedestrian's inputs and outputs in its own frame, x along its observed velocity, so the
    # network learns deviations from walking straight on, not absolute directions (not in the paper)
    frame: str = "world"
    # velocity behind the prior and the heading frame: the "last" displacement, or the least-squares slope
    # of the observed positions ("lsq": robust to sensor noise at high rates)
    velocity_estimate: str = "last"
    # probabilistic head: Gaussians of each step's displacement ("steps", the paper) or of each predicted
    # position ("positions": samples move along one latent shared by the steps, so the marginals the NLL fits
    # are exactly the samples')
    uncertainty: str = "steps"
    width: int = OUT_CHANNELS  # ST-GCNN channels; above 5 a linear map per step and pedestrian gives the 5 outputs
    # with frame "heading": also measure each pedestrian's motion in units of its own speed (at least speed_floor
    # meters per step), so means and spreads scale with the walking pace: a crowd walking twice as fast gets twice
    # the forecast (exactly so for a lone walker); None: meters
    speed_floor: float | None = None
    sampler: str = "mc"  # probabilistic head: how its samples are drawn unless the caller says (gaussian.SAMPLERS)
    # probabilistic head: AR(1) correlation of the sampling noise across steps, fit on validation after
    # training (gaussian.correlate_steps; 0: independent steps, as Social-STGCNN samples); not a weight
    step_correlation: float = 0.0
    # probabilistic head: per-step factors (T_pred,) of the position covariances, fit on validation
    # (evaluate.coverage_scales: post-hoc recalibration); samples spread by their square root. None: 1
    position_scale: tuple[float, ...] | None = None
    # with sampler "design": the K (x, y) points of a sampling design fitted after training on the training split
    # (evaluate.fit_sample_design), read in each pedestrian's own heading frame (frame "heading", uncertainty
    # "positions" only); sample k is the same manoeuvre for every pedestrian of a scene. Not a weight
    sample_design: tuple[tuple[float, float], ...] | None = None
    # probabilistic head: (weight ε, scale k) of a heavy tail fitted after training on the training split
    # (evaluate.fit_position_tail): each position's density is (1 − ε) N(μ, Σ) + ε N(μ, k² Σ), its probability
    # regions (coverage) the mixture's; μ, Σ and the samples are unchanged. None: the Gaussian alone. Not a weight
    position_tail: tuple[float, float] | None = None

    def __post_init__(self):
        for name, choices in (("head", HEADS), ("layout", LAYOUTS), ("frame", FRAMES),
                              ("velocity_estimate", VELOCITY_ESTIMATES), ("uncertainty", UNCERTAINTIES),
                              ("sampler", SAMPLERS), ("graph_kernel", KERNELS), ("normalisation", NORMALISATIONS)):
            if getattr(self, name) not in choices:
                raise ValueError(f"{name} must be one of {choices}, got {getattr(self, name)!r}")
        # a checkpoint's config comes from a file: "8", 8.0 or True would fail deep inside torch, or read as true
        for name, low in (("obs_len", 2), ("pred_len", 1), ("kernel_size", 1), ("txp_layers", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= INTEGER_LIMIT:
                raise ValueError(f"{name} must be an integer from {low} to {INTEGER_LIMIT}, got {value!r}")
        if self.kernel_size % 2 == 0:  # "same" padding needs an odd kernel
            raise ValueError(f"kernel_size must be odd, got {self.kernel_size}")
        for name in ("equivariant", "velocity_prior"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if isinstance(self.dropout, bool) or not isinstance(self.dropout, (int, float)) or not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be a number in [0, 1), got {self.dropout!r}")
        if self.speed_floor is not None and (self.frame != "heading" or not 0 < self.speed_floor < math.inf):
            raise ValueError(f"speed_floor needs frame 'heading' and a positive number, got {self.speed_floor!r}")
        if isinstance(self.width, bool) or not isinstance(self.width, int) or self.width < OUT_CHANNELS:
            raise ValueError(f"width must be an integer of at least {OUT_CHANNELS}, got {self.width!r}")
        # a checkpoint's config comes from a file: a bad field must fail here, naming it, not in a Cholesky later
        if isinstance(self.step_correlation, bool) or not isinstance(self.step_correlation, (int, float)) \
                or not 0.0 <= self.step_correlation < 1.0:  # also false for NaN
            raise ValueError(f"step_correlation must be a number in [0, 1), got {self.step_correlation!r}")
        if self.position_scale is not None:
            try:
                scale = tuple(float(s) for s in self.position_scale)  # a checkpoint's JSON-like dict holds a list
            except (TypeError, ValueError):
                raise ValueError(f"position_scale must be a list of numbers, got {self.position_scale!r}") from None
            if len(scale) != self.pred_len or not all(0 < s < math.inf for s in scale):
                raise ValueError(f"position_scale needs {self.pred_len} positive finite factors, got {self.position_scale}")
            object.__setattr__(self, "position_scale", scale)
        if self.sample_design is not None:
            try:  # a checkpoint's dict holds lists
                design = tuple((float(x), float(y)) for x, y in self.sample_design)
            except (TypeError, ValueError):
                raise ValueError(f"sample_design must be a list of (x, y) points, got {self.sample_design!r}") from None
            if not design or not all(math.isfinite(v) for point in design for v in point):
                raise ValueError(f"sample_design needs one or more finite (x, y) points, got {self.sample_design!r}")
            if self.frame != "heading" or self.uncertainty != "positions":
                raise ValueError("sample_design needs frame 'heading' and uncertainty 'positions'")
            object.__setattr__(self, "sample_design", design)
        if self.position_tail is not None:
            try:  # a checkpoint's dict holds a list
                weight, scale = (float(v) for v in self.position_tail)
            except (TypeError, ValueError):
                raise ValueError(f"position_tail must be (weight, scale), got {self.position_tail!r}") from None
            if not (0.0 < weight < 1.0 and 1.0 < scale <= TAIL_SCALE_LIMIT):
                raise ValueError(f"position_tail needs a weight in (0, 1) and a scale in (1, {TAIL_SCALE_LIMIT:g}], "
                                 f"got {self.position_tail!r}")
            if self.head != "probabilistic":
                raise ValueError("position_tail describes a probabilistic head's density")
            object.__setattr__(self, "position_tail", (weight, scale))
        if self.sampler == "design" and self.sample_design is None:
            raise ValueError("sampler 'design' needs a fitted sample_design (agcnn fit-design)")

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
        self.running_mean: torch.Tensor
        self.running_var: torch.Tensor
        self.num_batches_tracked: torch.Tensor

    shared_over_processes = False  # ``distributed.SyncMaskedBatchNorm``: the statistics span every rank

    def reduce(self, total: torch.Tensor) -> torch.Tensor:
        """The sum of ``total`` over every process whose pedestrians share these statistics: this one alone
        (``distributed.SyncMaskedBatchNorm`` sums over the ranks)."""
        return total

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        shape = (1, -1, 1, 1)
        # evaluation: plain batch norm (exporters emit one op that fuses into the preceding conv); training without
        # padding in one process: torch's fused kernel, the same statistics as the masked sums below
        if not self.training or (mask is None and not self.shared_over_processes):
            if self.training:
                self.num_batches_tracked += 1
            return nn.functional.batch_norm(x, self.running_mean, self.running_var, self.weight, self.bias,
                                            training=self.training, momentum=self.momentum, eps=self.eps)
        weight = (torch.ones_like(x[:, :1]) if mask is None else mask.to(x.dtype)).expand_as(x[:, :1])
        sums = self.reduce(torch.cat([weight.sum().view(1), (x * weight).sum(dim=(0, 2, 3))]))
        count = sums[0].clamp(min=2.0)
        mean = sums[1:] / count
        var = self.reduce((((x - mean.view(shape)) ** 2) * weight).sum(dim=(0, 2, 3))) / count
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

    def forward(self, x: torch.Tensor, adjacency: Adjacency, mask: torch.Tensor | None) -> torch.Tensor:
        residual = self.residual_bn(self.residual_conv(x), mask)
        # Â (X W + b) = (Â X) W + (Â 1) b: the graph aggregates the input channels (2: the displacements), not the
        # C outputs of the 1×1 graph convolution (C/2 times less gathering on a sparse graph, fewer multiply-adds)
        weight, bias = self.graph_conv.weight, self.graph_conv.bias
        assert bias is not None  # built with one
        h = nn.functional.conv2d(aggregate(x, adjacency), weight) + bias[:, None, None] * row_sums(adjacency)[:, None]
        h = self.act_in(self.bn_in(h, mask))
        h = self.dropout(self.bn_out(self.temporal_conv(h), mask))
        out = _masked(self.act_out(h + residual), mask)
        if self.training:  # time innermost: TXP-CNN's input (time as channels) is then channels-last, 2× faster
            out = out.transpose(2, 3).contiguous().transpose(2, 3)
        return out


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
        self.mixes_pedestrians = not config.equivariant  # (k, k) kernels reach the neighbouring pedestrian slots

    def forward(self, u: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        # (k, 1) kernels keep every pedestrian slot to itself: padding cannot reach a real slot, so only the output
        # needs re-zeroing
        inner = mask if self.mixes_pedestrians else None
        u = _masked(self.acts[0](self.convs[0](u)), inner)
        for conv, act in zip(self.convs[1:], self.acts[1:]):
            u = _masked(act(conv(u)) + u, inner)
        return _masked(self.output(u), mask)


def observed_velocity(nodes: torch.Tensor, estimate: str = "last") -> torch.Tensor:
    """Per-step velocity (B, N, 2) from the node displacements (B, 2, T_obs, N): the last one, or the
    least-squares slope of the observed positions (``lsq``)."""
    steps = nodes.permute(0, 3, 2, 1)  # (B, N, T, 2)
    if estimate == "last":
        return steps[:, :, -1]
    positions = steps.cumsum(dim=2)  # relative to the first observation; the first node is zero
    t = torch.arange(steps.shape[2], dtype=nodes.dtype, device=nodes.device)
    t = t - t.mean()
    return (positions * t[:, None]).sum(dim=2) / (t * t).sum()


HEADING_MIN_SPEED = 1e-4  # meters per step: slower, a walker stands still and its frame is the world's


def heading(velocity: torch.Tensor, min_speed: float = HEADING_MIN_SPEED) -> tuple[torch.Tensor, torch.Tensor]:
    """Cosine and sine (B, N) of each pedestrian's direction of travel; (1, 0), the world axes, when it stands still."""
    speed = velocity.norm(dim=-1, keepdim=True)
    unit = torch.where(speed > min_speed, velocity / speed.clamp(min=min_speed), velocity.new_tensor([1.0, 0.0]))
    return unit[..., 0], unit[..., 1]


def rotate(xy: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate (..., 2) vectors by the angles whose cosine and sine broadcast against xy[..., 0]:
    cos · (x, y) + sin · (−y, x), the same numbers as (cos x − sin y, sin x + cos y) in five ONNX nodes, not 13;
    contiguous, whatever the layout of ``xy`` (the kernels after it then round as they did on a stacked result)."""
    return (cos[..., None] * xy + sin[..., None] * (xy.flip(-1) * xy.new_tensor([-1.0, 1.0]))).contiguous()


def gaussian_to_world(raw: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Raw Gaussians (B, T, N, 5) given in each pedestrian's heading frame → the world frame.

    The mean rotates; the covariance becomes R Σ Rᵀ, written back as (log σx, log σy, atanh ρ), which
    describes any positive-definite 2 × 2 matrix. ``cos``/``sin`` (B, N): the frame's direction.
    """
    c, s = cos[:, None], sin[:, None]
    mean = rotate(raw[..., :2], c, s)
    sx, sy = raw[..., 2].exp(), raw[..., 3].exp()
    a, b, d = sx * sx, torch.tanh(raw[..., 4]) * sx * sy, sy * sy
    world_a = c * c * a - 2 * c * s * b + s * s * d
    world_d = s * s * a + 2 * c * s * b + c * c * d
    world_b = c * s * (a - d) + (c * c - s * s) * b
    return covariance_to_raw(mean, torch.stack([world_a, world_d], dim=-1), world_b, raw_log_det(raw))


def raw_log_det(raw: torch.Tensor) -> torch.Tensor:
    """log det Σ (...) of raw Gaussians (..., 5): 2 log σx + 2 log σy + log(1 − ρ²), the last as −2 log cosh(atanh ρ)
    without cancellation as |ρ| → 1 (a rotation keeps it)."""
    r = raw[..., 4].abs()
    return 2 * (raw[..., 2] + raw[..., 3]) - 2 * (r + nn.functional.softplus(-2 * r) - math.log(2.0))


def covariance_to_raw(mean: torch.Tensor, variances: torch.Tensor, covariance: torch.Tensor,
                      log_det: torch.Tensor | None = None) -> torch.Tensor:
    """Raw Gaussians (..., 5) of means (..., 2), variances (..., 2) and covariances (...) of x and y. With the
    matrix's ``log_det`` (...), a correlation beyond ±0.5 is read from it (1 − ρ² = det / (σx² σy²)): the ρ of the
    entries alone is clamped to ±(1 − 1e-6), which widens a nearly degenerate Gaussian (axes 1000 : 1 and more)."""
    log_sigma = 0.5 * variances.clamp(min=1e-30).log()
    rho = (covariance * torch.exp(-log_sigma.sum(dim=-1))).clamp(-1 + 1e-6, 1 - 1e-6)
    atanh_rho = 0.5 * torch.log((1 + rho) / (1 - rho))  # atanh, written out: the ONNX exporter has no atanh
    if log_det is not None:
        log_one_minus = (log_det - 2 * log_sigma.sum(dim=-1)).clamp(max=math.log(0.75))  # |ρ| ≥ 0.5 where used
        size = (1 - log_one_minus.exp()).sqrt()  # |ρ|
        exact = torch.sign(covariance) * (torch.log(1 + size) - 0.5 * log_one_minus)  # atanh |ρ|, signed
        atanh_rho = torch.where(rho.abs() > 0.5, exact, atanh_rho)
    return torch.cat([mean, log_sigma, atanh_rho[..., None]], dim=-1)


class AttentionalGCNN(nn.Module):
    """Graph (B, 2, T_obs, N) + adjacency → raw outputs (B, T_pred, N, 5), world frame.

    One architecture for both heads, as in the paper: only the loss differs. The
    deterministic model's path is its (μx, μy) channels.
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        self.stgcnn = STGCNN(2, config.width, config.kernel_size, config.dropout)
        self.txpcnn = TXPCNN(config)
        self.readout = nn.Linear(config.width, OUT_CHANNELS) if config.width != OUT_CHANNELS else None
        if config.uncertainty == "positions":  # position spread grows with the horizon: start the net there
            self.register_buffer("horizon_log", torch.arange(1, config.pred_len + 1).log()[:, None, None],
                                 persistent=False)

    def forward(self, nodes: torch.Tensor, adjacency: Adjacency, mask: torch.Tensor | None = None) -> torch.Tensor:
        """``mask`` (B, N) marks real pedestrians; None means no padding (skips the masking work)."""
        return self.to_world(*self.forward_in_frame(nodes, adjacency, mask), mask)

    def to_world(self, raw: torch.Tensor, frame: tuple[torch.Tensor, torch.Tensor] | None,
                 mask: torch.Tensor | None = None) -> torch.Tensor:
        """``forward_in_frame``'s outputs (B, T_pred, N, 5) in the world frame."""
        if frame is None:
            return raw
        cos, sin = frame
        if self.config.head == "deterministic":  # only the path is trained: rotate it, leave the rest
            return torch.cat([rotate(raw[..., :2], cos[:, None], sin[:, None]), raw[..., 2:]], dim=-1)
        raw = gaussian_to_world(raw, cos, sin)
        if mask is not None and self.config.uncertainty == "positions":
            raw = raw * mask[:, None, :, None].to(raw.dtype)
        return raw

    def forward_in_frame(self, nodes: torch.Tensor, adjacency: Adjacency, mask: torch.Tensor | None = None
                         ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor] | None]:
        """The raw outputs in the model's own frame and that frame: for ``frame="heading"`` each pedestrian's
        (cos, sin) (B, N) of its heading, the outputs in it (what ``forward`` rotates to the world; padded slots
        are not zeroed here, ``to_world`` does it); else the world-frame outputs and None. Samples read in the
        heading frame need no round trip through the world."""
        config = self.config
        batch, _, _, count = nodes.shape
        mask4 = None if mask is None else mask[:, None, None, :].to(nodes.dtype)
        velocity = observed_velocity(nodes, config.velocity_estimate)  # (B, N, 2)
        unit = None  # meters per model unit, (B, N), with speed_floor
        if config.frame == "heading":
            cos, sin = heading(velocity)
            nodes = rotate(nodes.permute(0, 2, 3, 1), cos[:, None], -sin[:, None]).permute(0, 3, 1, 2)
            speed = velocity.norm(dim=-1)
            # the velocity in the frame: (speed, 0) along the heading; a walker standing still keeps the world axes
            # (``heading``), and so its velocity as it is (not its speed along +x, the wrong way for (−v, 0))
            velocity = torch.where((speed > HEADING_MIN_SPEED)[..., None],
                                   torch.stack([speed, torch.zeros_like(speed)], dim=-1), velocity)
            if config.speed_floor is not None:
                unit = speed.clamp(min=config.speed_floor)
                nodes, velocity = nodes / unit[:, None, None], velocity / unit[..., None]
        h = self.stgcnn(nodes, adjacency, mask4)  # (B, C, T_obs, N)
        if config.layout == "reference":
            u = self.txpcnn(h.reshape(batch, config.obs_len, -1, count), mask4)
            raw = u.reshape(batch, -1, config.pred_len, count).permute(0, 2, 3, 1)
        else:
            raw = self.txpcnn(h.transpose(1, 2), mask4).permute(0, 1, 3, 2)  # (B, T_pred, N, C)
        if self.readout is not None:
            raw = self.readout(raw)
        mean, spread = raw[..., :2], raw[..., 2:]
        if config.velocity_prior:  # the network then predicts the deviation from constant velocity
            mean = mean + velocity[:, None]
        if config.uncertainty == "positions":
            spread = torch.cat([spread[..., :2] + self.horizon_log, spread[..., 2:]], dim=-1)
        if unit is not None:  # back to meters: means and standard deviations scale, correlations do not
            mean = mean * unit[:, None, :, None]
            spread = torch.cat([spread[..., :2] + unit.log()[:, None, :, None], spread[..., 2:]], dim=-1)
        raw = torch.cat([mean, spread], dim=-1)
        if config.frame == "heading":
            return raw, (cos, sin)
        if mask is not None and config.uncertainty == "positions":
            raw = raw * mask[:, None, :, None].to(raw.dtype)
        return raw, None


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
