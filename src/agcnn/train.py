"""Training loop: batches prepared once (``batching.py``), best-on-validation checkpoint, resumable, logged."""

from __future__ import annotations

import json
import math
import time
import warnings
from collections.abc import Iterator
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch
from tqdm import tqdm

from . import __version__, distributed
from .batching import (
    GraphBatch,
    PreparedScenes,
    jittered,
    random_similarities,
    transformed,
    validation_metrics,
    with_graph,
)
from .checkpoint import read_checkpoint, save_atomic
from .data import SceneSet, load_split
from .files import OutputError, run_lock, write_text_atomic, written_by_torch_save
from .losses import (
    NonFiniteLossError,
    cde_loss,
    gaussian_nll_loss,
    gaussian_position_nll_loss,
    position_gaussian_nll_loss,
)
from .model import AttentionalGCNN, ModelConfig, count_parameters

NLL_TARGETS = ("steps", "positions")
OPTIMIZERS = ("sgd", "adam")
SCHEDULES = ("constant", "cosine")


@dataclass
class TrainConfig:
    split: str = "zara1"
    model: ModelConfig = field(default_factory=ModelConfig)
    epochs: int = 150
    batch_size: int = 128
    lr: float | None = None  # default by head: SGD 0.01 (probabilistic), Adam 0.0015 (deterministic)
    optimizer: str | None = None  # "sgd" or "adam"; None: the paper's by head (SGD probabilistic, Adam deterministic)
    schedule: str = "constant"  # learning rate over the epochs: "constant" (the paper) or "cosine" decay to 0
    alpha: float = 0.5  # L_cde weight of the average-displacement term
    nll_on: str = "steps"  # probabilistic head: NLL of the step displacements (the paper) or of the "positions"
    seed: int = 0
    clip_grad: float | None = 10.0
    augment: bool = True  # rotate each training scene by a random angle (not in the paper; see README)
    augment_scale: float | None = None  # with augment: also scale each scene by a log-uniform factor in [1/s, s]
    augment_noise: float | None = None  # Gaussian noise σ (m) on every observed training position, each batch
    limit_scenes: int | None = None  # train/val on the first scenes only (smoke tests)
    min_peds: int = 2  # scenes with fewer pedestrians are skipped (2: the standard ETH/UCY loader)

    def __post_init__(self) -> None:
        if self.nll_on not in NLL_TARGETS:
            raise ValueError(f"nll_on must be one of {NLL_TARGETS}, got {self.nll_on!r}")
        if self.optimizer is not None and self.optimizer not in OPTIMIZERS:
            raise ValueError(f"optimizer must be one of {OPTIMIZERS}, got {self.optimizer!r}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        if not 0.0 <= self.alpha <= 1.0:
            raise ValueError(f"alpha must lie in [0, 1], got {self.alpha}")
        if self.augment_scale is not None and self.augment_scale < 1.0:
            raise ValueError(f"augment_scale must be at least 1 (factors in [1/s, s]), got {self.augment_scale}")
        if self.augment_noise is not None and not 0.0 <= self.augment_noise < math.inf:
            raise ValueError(f"augment_noise is a σ in meters, finite and at least 0, got {self.augment_noise}")
        if self.augment_scale is not None and not self.augment:  # it would be recorded but never applied
            raise ValueError("augment_scale scales the rotated scenes of augment: it needs augment on")
        if self.nll_on != "steps" and self.model.head != "probabilistic":  # L_cde has no NLL
            raise ValueError(f"nll_on={self.nll_on!r} is for the probabilistic head; the {self.model.head} head "
                             "trains on L_cde")
        if not 0 <= self.seed < 2**63:  # torch's generators take a 64-bit seed
            raise ValueError(f"seed must be an integer in [0, 2^63), got {self.seed}")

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


def make_optimizer(config: TrainConfig, model: AttentionalGCNN) -> torch.optim.Optimizer:
    kind = config.optimizer or ("sgd" if config.model.head == "probabilistic" else "adam")
    # fused (on CPU since torch 2.4): one kernel a step for every parameter tensor (Adam 0.14 against 0.66 ms a step
    # as a loop over them); a resumed run keeps the implementation its optimizer state was saved with
    if kind == "sgd":
        return torch.optim.SGD(model.parameters(), lr=config.learning_rate, fused=True)
    return torch.optim.Adam(model.parameters(), lr=config.learning_rate, fused=True)


def epoch_learning_rate(config: TrainConfig, epoch: int) -> float:
    """The learning rate of ``epoch``: a pure function of it, so a resumed run continues the same schedule."""
    if config.schedule == "cosine":
        return 0.5 * config.learning_rate * (1.0 + math.cos(math.pi * epoch / config.epochs))
    return config.learning_rate


def batch_loss(model: torch.nn.Module, batch: GraphBatch, config: TrainConfig) -> torch.Tensor:
    """Training loss of one batch: Gaussian NLL of displacements (or positions), or L_cde on positions
    (as offsets from the last observation: the loss is translation-invariant). ``model`` may be a
    ``DistributedDataParallel`` wrapper: the head comes from ``config.model``."""
    raw = model(batch.nodes, batch.adjacency, batch.network_mask)
    truth_steps = batch.future_steps  # (B, T, N, 2)
    if config.model.head == "probabilistic":
        if config.model.uncertainty == "positions":
            return position_gaussian_nll_loss(raw, truth_steps.cumsum(dim=1), batch.mask)
        if config.nll_on == "positions":
            return gaussian_position_nll_loss(raw, truth_steps.cumsum(dim=1), batch.mask)
        return gaussian_nll_loss(raw, truth_steps, batch.mask)
    return cde_loss(raw[..., :2].cumsum(dim=1), truth_steps.cumsum(dim=1), batch.mask, config.alpha)


def epoch_batches(data: PreparedScenes, config: TrainConfig, generator: torch.Generator,
                  context: distributed.Context) -> Iterator[tuple[GraphBatch, float]]:
    """One epoch's training batches, augmented and with their graphs, for this rank, each with its share of the
    global batch's mean (1 in one process). Every rank draws the whole batch's augmentation from ``generator``
    (one random stream) and takes its shard."""
    mc = config.model
    for scenes in data.epoch_order(config.batch_size, generator):
        similarities = random_similarities(len(scenes), generator, config.augment_scale) if config.augment else None
        noise = None
        if config.augment_noise:  # drawn at the global batch's width; each shard takes its scenes' columns
            width = int(data.sizes[scenes].max())
            noise = config.augment_noise * torch.randn(len(scenes), 2, mc.obs_len, width, generator=generator)
        part = distributed.shard(scenes, context)
        batch = data.batch(scenes[part]).to(context.device)
        if similarities is not None:
            batch = transformed(batch, similarities[part].to(context.device))
        if noise is not None:  # after any scaling: the sensor's noise does not grow with the scene
            batch = jittered(batch, noise[part][..., : batch.mask.shape[1]].to(context.device))
        yield with_graph(batch, mc.graph_kernel, mc.normalisation), len(batch.mask) / len(scenes)


def optimisation_step(network: torch.nn.Module, model: AttentionalGCNN, optimizer: torch.optim.Optimizer,
                      batch: GraphBatch, config: TrainConfig, weight: float = 1.0, where: str = "") -> torch.Tensor:
    """One step on ``batch``: the loss (returned), its gradient scaled by ``weight``, clipping, the optimizer's step.
    ``network`` computes the loss (``model`` or its DDP wrapper); a non-finite loss stops training, named by ``where``."""
    loss = batch_loss(network, batch, config)
    if not torch.isfinite(loss):
        raise NonFiniteLossError(f"{where}: the training loss is {loss.item()}; "
                                 "training stopped (lower --lr, or check the data)")
    optimizer.zero_grad(set_to_none=True)
    (loss * weight).backward()
    if config.clip_grad is not None:
        torch.nn.utils.clip_grad_norm_(model.parameters(), config.clip_grad, foreach=True)
    optimizer.step()
    return loss


def validation_score(model: AttentionalGCNN, batches: list[GraphBatch], nll_on: str = "steps") -> dict[str, float]:
    """Validation metrics; ``score`` (lower is better) is the NLL the model is trained on (probabilistic)
    or ADE + FDE (deterministic)."""
    metrics = validation_metrics(model, batches)
    if model.config.head == "deterministic":
        score = metrics["ade"] + metrics["fde"]
    else:
        score = metrics["position_nll" if nll_on == "positions" or "nll" not in metrics else "nll"]
    return {"score": score, **metrics}


def _logged_epoch(line: str) -> float:
    """The epoch of a log line; infinity for a line cut short by a kill (dropped on resume)."""
    try:
        return json.loads(line)["epoch"]
    except (ValueError, KeyError, TypeError):
        return math.inf


def _changes(written: TrainConfig, config: TrainConfig) -> str:
    """The fields in which ``config`` differs from the ``written`` one, as ``name: old → new``."""
    before, after = written.to_dict(), config.to_dict()
    before.update({f"model.{k}": v for k, v in before.pop("model").items()})
    after.update({f"model.{k}": v for k, v in after.pop("model").items()})
    return ", ".join(f"{name}: {before[name]!r} → {after[name]!r}" for name in after if before[name] != after[name])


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


def check_run_folder(folder: Path, names: tuple[str, ...]) -> None:
    """Refuse, before any training, a run folder that is (or holds) a symbolic link, its target would be written, or
    one holding files of the run's ``names`` (glob patterns) that a training did not write: ``.pt`` files that are not
    checkpoints, a ``log.jsonl`` whose first line is not JSON (a user's folder named as ``--out``)."""
    for entry in (folder, *folder.glob("*")):
        if entry.is_symlink():
            raise OutputError(f"{entry} is a symbolic link; refusing to train into it (choose another --out)")
    for pattern in names:
        for path in folder.glob(pattern):
            if path.is_symlink() or not path.is_file():
                raise OutputError(f"{path} is a symbolic link or not a file; refusing to replace it (choose another --out)")
            if path.suffix == ".pt":
                ours = written_by_torch_save(path)
            else:
                try:
                    first, complete, _ = path.read_text(encoding="utf-8").partition("\n")
                    # a first line cut short by a kill is one resume drops: still this run's log
                    ours = not first or (first.startswith('{"epoch"') if not complete
                                         else isinstance(json.loads(first), dict))
                except (OSError, UnicodeDecodeError, ValueError):
                    ours = False
            if not ours:
                raise OutputError(f"{path} is not a file agcnn train wrote (not a checkpoint / not its JSON log); "
                                  "refusing to replace it (choose another --out)")


def train(config: TrainConfig, data_root: str | Path, out_dir: str | Path, resume: bool = True, progress: bool = True,
          label: str | None = None) -> Path:
    """Train one model; writes ``last.pt`` (resumable), ``best.pt`` and ``log.jsonl`` into ``out_dir``.
    ``label`` names the run on its progress bar (default ``split/head``: runs side by side need more).

    Returns the path of the best checkpoint.
    """
    out_dir = Path(out_dir)
    last_path, best_path, log_path = out_dir / "last.pt", out_dir / "best.pt", out_dir / "log.jsonl"
    mc = config.model
    prepare_start = time.perf_counter()
    train_set, val_set = (
        _subset(load_split(data_root, config.split, phase, mc.obs_len, mc.pred_len, config.min_peds),
                config.limit_scenes)
        for phase in ("train", "val")
    )
    kernel, normalisation = mc.graph_kernel, mc.normalisation
    # NPA is not scale-invariant, and noise moves the distances: the graph is then built per batch
    per_batch_graph = (config.augment and config.augment_scale is not None) or bool(config.augment_noise)
    context = distributed.setup()  # one process, or this rank of a torchrun launch
    # every rank needs a part of every global batch: the smallest of the epoch's near-equal batches too
    smallest = len(train_set) // math.ceil(len(train_set) / config.batch_size) if len(train_set) else 0
    if smallest < context.world_size:
        raise ValueError(f"{len(train_set)} training scene(s) in batches of at most {config.batch_size} give batches "
                         f"of {smallest} scene(s) for {context.world_size} processes: every process needs one of each "
                         "batch; use fewer processes (torchrun --nproc_per_node) or a larger batch size")
    train_data = PreparedScenes(train_set, kernel, normalisation, graph=not per_batch_graph)
    # scenes sorted by size, in batches of at most 1,024 scenes and 2,048 padded slots: each call costs about 2 ms
    # however small, and a batch's few crowded scenes would pad the rest to their width
    val_batches = [b.to(context.device) for b in
                   PreparedScenes(val_set, kernel, normalisation).fixed(batch_size=1024, slots=2048)]
    check_run_folder(out_dir, ("best.pt", "last.pt", "log.jsonl"))  # train replaces them, --no-resume removes two
    out_dir.mkdir(parents=True, exist_ok=True)  # once the data has loaded: a failed load leaves no empty run folder
    prepare_seconds = time.perf_counter() - prepare_start

    with run_lock(out_dir) if context.is_main else nullcontext():  # one training per run folder
        torch.manual_seed(config.seed)
        model = AttentionalGCNN(mc).to(context.device)
        optimizer = make_optimizer(config, model)
        generator = torch.Generator().manual_seed(config.seed)
        start_epoch, best = 0, {"score": math.inf, "epoch": -1}
        threads_used = [torch.get_num_threads()]

        if resume and last_path.exists():
            state = read_checkpoint(last_path)  # weights only: a planted last.pt cannot run code
            written = TrainConfig.from_dict(state["train_config"])  # fields added since take their defaults
            if written != config:
                raise ValueError(f"{last_path} was written with another configuration ({_changes(written, config)}); "
                                 "use a new --out or --no-resume")
            data = {"train": train_set.fingerprint(), "val": val_set.fingerprint()}
            if state.get("data_fingerprint") != data:
                raise ValueError(f"{last_path} was trained on other data (fingerprint {state.get('data_fingerprint')}, "
                                 f"now {data}); use a new --out or --no-resume")
            used = state.get("threads_used") or ([state["threads"]] if state.get("threads") is not None else [])
            if set(used) - {torch.get_num_threads()}:
                warnings.warn(f"{last_path} was trained on {' and '.join(map(str, used))} thread(s) and continues on "
                              f"{torch.get_num_threads()}: the result will differ in rounding from an uninterrupted run "
                              f"(--threads {used[0]} keeps it, if it was not mixed already)", stacklevel=2)
            threads_used = sorted({*used, torch.get_num_threads()})
            model.load_state_dict(state["model"])
            optimizer.load_state_dict(state["optimizer"])
            generator.set_state(state["generator"])
            if "torch_rng" in state:  # dropout draws from torch's own stream: it continues where it stopped
                torch.set_rng_state(state["torch_rng"])
            if "cuda_rng" in state and context.device.type == "cuda":  # this rank's own GPU only
                torch.cuda.set_rng_state(state["cuda_rng"], context.device)
            start_epoch, best = state["epoch"] + 1, state["best"]
            if log_path.exists() and context.is_main:  # a run stopped between its log line and last.pt logged an
                kept = [line for line in log_path.read_text(encoding="utf-8").splitlines()  # epoch it redoes now
                        if _logged_epoch(line) < start_epoch]  # (or half-wrote that line)
                write_text_atomic(log_path, "".join(f"{line}\n" for line in kept))
        elif context.is_main:  # a fresh start: an interrupted one must not leave the old run to be resumed
            last_path.unlink(missing_ok=True)
            log_path.unlink(missing_ok=True)

        base = {
            "train_config": config.to_dict(),
            "model_config": mc.to_dict(),
            "parameters": count_parameters(model),
            "library_version": __version__,
            "data_fingerprint": {"train": train_set.fingerprint(), "val": val_set.fingerprint()},
            "prepare_seconds": prepare_seconds,
            "threads": torch.get_num_threads(),  # the numbers depend on it: reproducible for a seed and thread count
            "threads_used": threads_used,  # every session's count, a resumed run's too
        }
        network = distributed.wrap(model, context)  # DistributedDataParallel under torchrun
        bar = tqdm(range(start_epoch, config.epochs), desc=label or f"{config.split}/{mc.head}",
                   disable=not (progress and context.is_main), initial=start_epoch, total=config.epochs)
        for epoch in bar:
            epoch_start = time.perf_counter()
            model.train()
            for group in optimizer.param_groups:
                group["lr"] = epoch_learning_rate(config, epoch)
            losses = []
            for index, (batch, share) in enumerate(epoch_batches(train_data, config, generator, context)):
                # DDP averages: weighting each rank's loss by its share × the ranks gives the global batch's gradient
                loss = optimisation_step(network, model, optimizer, batch, config, share * context.world_size,
                                         where=f"epoch {epoch}, batch {index}")
                losses.append(loss.detach() * share)
            train_loss = float(distributed.sum_over_ranks(torch.stack(losses), context).mean())
            if not context.is_main:  # rank 0 alone validates and writes
                continue
            val = validation_score(model, val_batches, config.nll_on)
            if val["score"] < best["score"]:
                best = {"epoch": epoch, **val}
                save_atomic({**base, "model": model.state_dict(), "epoch": epoch, "val": val}, best_path)
            record = {"epoch": epoch, "train_loss": train_loss,
                      **{f"val_{k}": v for k, v in val.items()}, "best_epoch": best["epoch"],
                      "seconds": time.perf_counter() - epoch_start, "threads": base["threads"]}
            with open(log_path, "a", encoding="utf-8") as log:
                log.write(json.dumps(record) + "\n")
            rng = {"torch_rng": torch.get_rng_state()}
            if context.device.type == "cuda":  # the GPU this rank trains on (every device's would open each one)
                rng["cuda_rng"] = torch.cuda.get_rng_state(context.device)
            save_atomic({**base, "model": model.state_dict(), "optimizer": optimizer.state_dict(),
                         "generator": generator.get_state(), "epoch": epoch, "best": best, **rng}, last_path)
            bar.set_postfix(loss=f"{record['train_loss']:.3f}", val=f"{val['score']:.3f}", best=best["epoch"])
        distributed.barrier(context)  # every rank sees the finished checkpoints
        return best_path
