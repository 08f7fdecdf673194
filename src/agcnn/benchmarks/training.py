"""``agcnn benchmark --training``: what a training epoch computes (FLOPs of its convolutions and products) and how
fast this machine computes it, on 1 and all threads: the recipe's own steps, without validation and checkpoints."""

from __future__ import annotations

import functools
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode
from tqdm import tqdm

from .. import distributed
from ..batching import GraphBatch, PreparedScenes
from ..data import load_split
from ..model import AttentionalGCNN, count_parameters
from ..pipeline import model_config
from ..train import TrainConfig, epoch_batches, make_optimizer, optimisation_step
from .latency import time_call


def _step_flops(step: Callable[[], object]) -> int:
    """Floating-point operations of one call of ``step``, as torch's ``FlopCounterMode`` counts them: the
    convolutions and matrix products, forward and backward (element-wise work is not counted)."""
    counter = FlopCounterMode(display=False)
    with counter:
        step()
    return int(counter.get_total_flops())


def training_arithmetic(data_root: Path, split: str = "zara1", head: str = "probabilistic", variant: str = "agcnn",
                        epochs: int = 5, repeats: int = 20, threads: int = 1) -> dict:
    """What one training epoch of ``split`` computes and how fast this machine computes it, on ``threads`` threads.

    The recipe's training steps (augmentation, graphs, forward, backward, clipping, optimizer; no validation or
    checkpoints): the FLOPs of every step of one epoch, the padded share of its pedestrian slots, the median time
    of ``epochs`` epochs, and the rate of the epoch's largest step repeated ``repeats`` times, where the fixed cost
    of a step is spread over the most arithmetic: the rate this machine runs the arithmetic itself at. The epoch's
    FLOPs at that rate are what any loop of the same arithmetic takes, however little it spends per step."""
    torch.set_num_threads(threads)
    config = TrainConfig(split=split, model=model_config(head, variant))
    mc = config.model
    data = PreparedScenes(load_split(data_root, split, "train", mc.obs_len, mc.pred_len, config.min_peds),
                          mc.graph_kernel, mc.normalisation)
    torch.manual_seed(config.seed)
    model = AttentionalGCNN(mc).train()
    optimizer = make_optimizer(config, model)
    generator = torch.Generator().manual_seed(config.seed)
    context = distributed.Context()  # one process

    def step(batch: GraphBatch) -> torch.Tensor:
        return optimisation_step(model, model, optimizer, batch, config)

    batches = list(epoch_batches(data, config, generator, context))
    flops = [_step_flops(functools.partial(step, batch)) for batch, _ in batches]
    real = sum(int(batch.mask.sum()) for batch, _ in batches)
    slots = sum(batch.mask.numel() for batch, _ in batches)
    seconds = []
    for _ in tqdm(range(epochs), desc=f"training epochs of {split}/{head}"):
        start = time.perf_counter()
        for batch, _ in epoch_batches(data, config, generator, context):
            step(batch)
        seconds.append(time.perf_counter() - start)
    largest = int(np.argmax(flops))
    largest_seconds = time_call(functools.partial(step, batches[largest][0]), repeats, warmup=3)["median_ms"] / 1e3
    epoch_flops, epoch_seconds = sum(flops), statistics.median(seconds)
    peak_rate = flops[largest] / largest_seconds
    return {
        "split": split, "head": head, "variant": variant, "threads": threads, "parameters": count_parameters(model),
        "scenes": len(data), "batches": len(batches), "batch_size": config.batch_size,
        "real_slot_share": real / slots, "epoch_gflop": epoch_flops / 1e9, "epoch_seconds": epoch_seconds,
        "epoch_seconds_runs": seconds, "achieved_gflops": epoch_flops / epoch_seconds / 1e9,
        "largest_step": {"scenes": int(batches[largest][0].mask.shape[0]),
                         "slots": int(batches[largest][0].mask.shape[1]), "gflop": flops[largest] / 1e9,
                         "seconds": largest_seconds, "gflops": peak_rate / 1e9},
        "arithmetic_seconds_per_epoch": epoch_flops / peak_rate,
        "load_average": os.getloadavg()[0],
    }


def format_training_arithmetic(results: dict, epochs: int = 150) -> str:
    """Markdown table: per run, the epoch's arithmetic, its time and rate, and ``epochs`` epochs at both rates."""
    rows = [f"| training steps | threads | FLOP per epoch (convolutions and products, forward and backward) | "
            "real share of the padded slots | training steps of one epoch | rate | largest step repeated | "
            f"{epochs} epochs at the epoch's rate | {epochs} epochs at the largest step's rate |",
            "|---|---|---|---|---|---|---|---|---|"]
    for run in results["runs"]:
        big = run["largest_step"]
        rows.append(f"| `{run['split']}` {run['head']} ({run['variant']}, {run['batches']} batches of "
                    f"{run['batch_size']}) | {run['threads']} | {run['epoch_gflop']:.2f} G | "
                    f"{100 * run['real_slot_share']:.0f} % | "
                    f"{1e3 * run['epoch_seconds']:.0f} ms | {run['achieved_gflops']:.1f} GFLOP/s | "
                    f"{big['scenes']} scenes × {big['slots']} slots: {big['gflops']:.1f} GFLOP/s | "
                    f"{epochs * run['epoch_seconds']:.0f} s | {epochs * run['arithmetic_seconds_per_epoch']:.0f} s |")
    load = results["load_average"]
    rows.append(f"\nPyTorch {results['torch']}; 1-minute load average of the machine: {load['start']:.2f} at the start, "
                f"{load['end']:.2f} at the end.")
    return "\n".join(rows)
