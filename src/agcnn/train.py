"""Training loop: padded batches of scenes, best-on-validation checkpoint, resumable, logged."""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch
from tqdm import tqdm

from . import __version__
from .checkpoint import read_checkpoint, save_atomic
from .data import Batch, SceneSet, batch_order, load_split, make_batch
from .evaluate import evaluate, network_forecaster
from .forecast import point_forecast, run_network
from .losses import NonFiniteLossError, cde_loss, gaussian_nll_loss, gaussian_position_nll_loss
from .model import AttentionalGCNN, ModelConfig, count_parameters

NLL_TARGETS = ("steps", "positions")


@dataclass
class TrainConfig:
    split: str = "zara1"
    model: ModelConfig = field(default_factory=ModelConfig)
    epochs: int = 150
    batch_size: int = 128
    lr: float | None = None  # default by head: SGD 0.01 (probabilistic), Adam 0.0015 (deterministic)
    alpha: float = 0.5  # L_cde weight of the average-displacement term
    nll_on: str = "steps"  # probabilistic head: NLL of the step displacements (the paper) or of the "positions"
    seed: int = 0
    clip_grad: float | None = 10.0
    augment: bool = True  # rotate each training scene by a random angle (not in the paper; see README)
    augment_scale: float | None = None  # with augment: also scale each scene by a log-uniform factor in [1/s, s]
    limit_scenes: int | None = None  # train/val on the first scenes only (smoke tests)
    min_peds: int = 2  # scenes with fewer pedestrians are skipped (2: the standard ETH/UCY loader)

    def __post_init__(self) -> None:
        if self.nll_on not in NLL_TARGETS:
            raise ValueError(f"nll_on must be one of {NLL_TARGETS}, got {self.nll_on!r}")
        if not 0.0 <= self.alpha <= 1.0:
            raise ValueError(f"alpha must lie in [0, 1], got {self.alpha}")
        if self.augment_scale is not None and self.augment_scale < 1.0:
            raise ValueError(f"augment_scale must be at least 1 (factors in [1/s, s]), got {self.augment_scale}")

    @property
    def learning_rate(self) -> float:
        if self.lr is not None:
            return self.lr
        return 0.01 if self.model.head == "probabilistic" else 0.0015

    def to_dict(self) -> dict:
        out = asdict(self)
        out["learning_rate"] = self.learning_rate
        return out

    @classmethod
    def from_dict(cls, data: dict) -> TrainConfig:
        data = {k: v for k, v in data.items() if k != "learning_rate"}
        return cls(**{**data, "model": ModelConfig(**data["model"])})


def _optimizer(config: TrainConfig, model: AttentionalGCNN) -> torch.optim.Optimizer:
    if config.model.head == "probabilistic":
        return torch.optim.SGD(model.parameters(), lr=config.learning_rate)
    return torch.optim.Adam(model.parameters(), lr=config.learning_rate)


def random_similarity(batch: Batch, generator: torch.Generator, scale: float | None = None) -> Batch:
    """Rotate every scene of the batch about the origin by its own uniform random angle and, if ``scale``
    is given, scale it by a log-uniform factor in [1/scale, scale] (faster and slower walkers, wider and
    tighter crowds)."""
    count = batch.positions.shape[0]
    angle = torch.rand(count, generator=generator) * (2 * math.pi)
    factor = torch.ones(count)
    if scale is not None:
        factor = torch.exp((2 * torch.rand(count, generator=generator) - 1) * math.log(scale))
    cos, sin = angle.cos() * factor, angle.sin() * factor
    rotation = torch.stack([torch.stack([cos, -sin], -1), torch.stack([sin, cos], -1)], -2)  # (B, 2, 2)
    positions = torch.einsum("bij,bntj->bnti", rotation, batch.positions)
    return replace(batch, positions=positions)


def batch_loss(model: AttentionalGCNN, batch: Batch, config: TrainConfig) -> torch.Tensor:
    """Training loss of one batch: Gaussian NLL of displacements (or positions), or L_cde on positions."""
    raw = run_network(model, batch.obs, batch.mask)
    truth = batch.future.transpose(1, 2)  # (B, T, N, 2)
    if model.config.head == "probabilistic":
        pred_len = model.config.pred_len
        truth_steps = torch.diff(batch.positions[:, :, -pred_len - 1 :], dim=2).transpose(1, 2)
        if config.nll_on == "positions":
            return gaussian_position_nll_loss(raw, truth_steps.cumsum(dim=1), batch.mask)
        return gaussian_nll_loss(raw, truth_steps, batch.mask)
    return cde_loss(point_forecast(raw, batch.obs), truth, batch.mask, config.alpha)


def validation_score(model: AttentionalGCNN, scenes: SceneSet, nll_on: str = "steps") -> dict[str, float]:
    """Validation metrics; ``score`` (lower is better) is the NLL the model is trained on (probabilistic)
    or ADE + FDE (deterministic)."""
    metrics = evaluate(network_forecaster(model, num_samples=0), scenes, seeds=(0,), batch_size=512)
    if model.config.head == "deterministic":
        score = metrics["ade"] + metrics["fde"]
    else:
        score = metrics["position_nll" if nll_on == "positions" else "nll"]
    return {"score": score, **{k: metrics[k] for k in ("ade", "fde", "nll", "position_nll") if k in metrics}}


def _subset(scenes: SceneSet, count: int | None) -> SceneSet:
    if count is None or count >= len(scenes):
        return scenes
    end = int(scenes.starts[count])
    return replace(
        scenes,
        positions=scenes.positions[:end],
        starts=scenes.starts[: count + 1],
        ped_ids=scenes.ped_ids[:end],
        first_frames=scenes.first_frames[:count],
        scene_files=scenes.scene_files[:count],
    )


def train(config: TrainConfig, data_root: str | Path, out_dir: str | Path, resume: bool = True, progress: bool = True) -> Path:
    """Train one model; writes ``last.pt`` (resumable), ``best.pt`` and ``log.jsonl`` into ``out_dir``.

    Returns the path of the best checkpoint.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    last_path, best_path, log_path = out_dir / "last.pt", out_dir / "best.pt", out_dir / "log.jsonl"
    mc = config.model
    prepare_start = time.perf_counter()
    train_set, val_set = (
        _subset(load_split(data_root, config.split, phase, mc.obs_len, mc.pred_len, config.min_peds),
                config.limit_scenes)
        for phase in ("train", "val")
    )
    prepare_seconds = time.perf_counter() - prepare_start

    torch.manual_seed(config.seed)
    model = AttentionalGCNN(mc)
    optimizer = _optimizer(config, model)
    generator = torch.Generator().manual_seed(config.seed)
    start_epoch, best = 0, {"score": math.inf, "epoch": -1}

    if resume and last_path.exists():
        state = read_checkpoint(last_path)  # weights only: a planted last.pt cannot run code
        if TrainConfig.from_dict(state["train_config"]) != config:  # fields added since take their defaults
            raise ValueError(f"{last_path} was written with another configuration; use a new --out or --no-resume")
        data = {"train": train_set.fingerprint(), "val": val_set.fingerprint()}
        if state.get("data_fingerprint") != data:
            raise ValueError(f"{last_path} was trained on other data (fingerprint {state.get('data_fingerprint')}, "
                             f"now {data}); use a new --out or --no-resume")
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        generator.set_state(state["generator"])
        start_epoch, best = state["epoch"] + 1, state["best"]
    elif log_path.exists():
        log_path.unlink()

    base = {
        "train_config": config.to_dict(),
        "model_config": mc.to_dict(),
        "parameters": count_parameters(model),
        "library_version": __version__,
        "data_fingerprint": {"train": train_set.fingerprint(), "val": val_set.fingerprint()},
        "prepare_seconds": prepare_seconds,
    }
    bar = tqdm(range(start_epoch, config.epochs), desc=f"{config.split}/{mc.head}", disable=not progress,
               initial=start_epoch, total=config.epochs)
    for epoch in bar:
        epoch_start = time.perf_counter()
        model.train()
        total, batches = 0.0, 0
        for index, indices in enumerate(batch_order(train_set, config.batch_size, shuffle=True, generator=generator)):
            batch = make_batch(train_set, indices)
            if config.augment:
                batch = random_similarity(batch, generator, config.augment_scale)
            loss = batch_loss(model, batch, config)
            if not torch.isfinite(loss):
                raise NonFiniteLossError(f"epoch {epoch}, batch {index}: the training loss is {loss.item()}; "
                                         "training stopped (lower --lr, or check the data)")
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if config.clip_grad is not None:
                torch.nn.utils.clip_grad_norm_(model.parameters(), config.clip_grad)
            optimizer.step()
            total, batches = total + loss.item(), batches + 1
        val = validation_score(model, val_set, config.nll_on)
        if val["score"] < best["score"]:
            best = {"epoch": epoch, **val}
            save_atomic({**base, "model": model.state_dict(), "epoch": epoch, "val": val}, best_path)
        record = {"epoch": epoch, "train_loss": total / batches, **{f"val_{k}": v for k, v in val.items()},
                  "best_epoch": best["epoch"], "seconds": time.perf_counter() - epoch_start}
        with open(log_path, "a", encoding="utf-8") as log:
            log.write(json.dumps(record) + "\n")
        save_atomic({**base, "model": model.state_dict(), "optimizer": optimizer.state_dict(),
                     "generator": generator.get_state(), "epoch": epoch, "best": best}, last_path)
        bar.set_postfix(loss=f"{record['train_loss']:.3f}", val=f"{val['score']:.3f}", best=best["epoch"])
    return best_path
