"""Command-line interface: ``agcnn {info,download,train,evaluate,predict,...}``."""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

import torch

from . import __version__
from . import data as data_loading
from .checkpoint import DEFAULT_KIND, DEFAULT_MODEL
from .data import DATA_ENV, PHASES, SPLITS, FrameWarning, load_split, resolve_data_root
from .files import OutputError, check_result_file, lies_inside, write_text_atomic
from .model import ModelConfig


class _Parser(argparse.ArgumentParser):
    """Every default in --help; a usage error is one ``agcnn <command>: error: ...`` line."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", argparse.ArgumentDefaultsHelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _add_data(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", default=os.environ.get(DATA_ENV),
                        help=f"ETH/UCY root holding <split>/{{train,val,test}}/; defaults to ${DATA_ENV}")


def _splits(value: str) -> list[str]:
    names = list(SPLITS) if value == "all" else value.split(",")
    unknown = [n for n in names if n not in SPLITS]
    if unknown:
        raise argparse.ArgumentTypeError(
            f"unknown split(s) {unknown}; choose from {SPLITS} or 'all' (the ETH/UCY protocol; a model trained on "
            "another dataset has its test numbers from agcnn train in its final.pt, and agcnn experiment on-vehicle "
            "--dataset scores on-vehicle data)")
    return names


def _datasets(value: str) -> list[str]:
    """``agcnn train --splits``: ETH/UCY names, 'all', or other dataset folders under --data (e.g. what
    ``agcnn label`` wrote: ``labels``, ``labels-2.5hz``)."""
    names = list(SPLITS) if value == "all" else value.split(",")
    bad = [n for n in names if not n or n in (".", "..") or "/" in n or "\\" in n]
    if bad:
        raise argparse.ArgumentTypeError(f"dataset names are folder names under --data, got {bad}")
    return names


def _one_split(value: str) -> list[str]:
    names = _splits(value)
    if len(names) != 1:
        raise argparse.ArgumentTypeError(f"this command takes one split, got {value!r}")
    return names


def _number(kind: type, low: float, high: float = math.inf, low_open: bool = False, high_open: bool = True):
    """An argparse type: a finite ``kind`` between ``low`` and ``high``, each end open or closed."""
    bounds = f"{'(' if low_open else '['}{low:g}, {'∞' if high == math.inf else f'{high:g}'}{')' if high_open else ']'}"

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a{'n integer' if kind is int else ' number'}: {text!r}") from None
        above_low = low < value if low_open else low <= value
        below_high = value < high if high_open else value <= high
        if not (math.isfinite(value) and above_low and below_high):
            raise argparse.ArgumentTypeError(f"must lie in {bounds}, got {text}")
        return value
    return parse


POSITIVE_INT = _number(int, 1)
NONNEGATIVE_INT = _number(int, 0)
POSITIVE = _number(float, 0.0, low_open=True)
NONNEGATIVE = _number(float, 0.0)
PROBABILITY = _number(float, 0.0, 1.0)
PROBABILITY_CLOSED = _number(float, 0.0, 1.0, high_open=False)


def _write_json(results: dict, path: Path) -> None:
    write_text_atomic(path, json.dumps(results, indent=1) + "\n")
    print(f"wrote {path}")


def _cell(value) -> str:
    """A metadata value as table text: numbers to 4 significant digits, lists space-separated."""
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, (list, tuple)):
        return " ".join(_cell(v) for v in value) if value else "–"
    return "–" if value is None else str(value)


def _flatten(meta: dict, prefix: str = "") -> list[tuple[str, str]]:
    rows: list[tuple[str, str]] = []
    for key, value in meta.items():
        if isinstance(value, dict) and value:
            rows.extend(_flatten(value, f"{prefix}{key}."))
        elif isinstance(value, list) and value and all(isinstance(item, dict) for item in value):
            rows.extend(row for i, item in enumerate(value) for row in _flatten(item, f"{prefix}{key}[{i}]."))
        else:
            rows.append((f"{prefix}{key}", _cell(value)))
    return rows


def _print_table(header: list[str], rows: list[list[str]]) -> None:
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    for row in [header, ["-" * w for w in widths], *rows]:
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip())


def cmd_info(args: argparse.Namespace) -> None:
    if args.model:
        from .checkpoint import load_checkpoint, resolve_checkpoint
        from .model import count_parameters

        model, meta = load_checkpoint(args.model)
        first = ("name", "time_step", "weights_sha256", "model_config")  # what a user checks first
        shown = {k: meta[k] for k in first if k in meta}
        shown.update({k: v for k, v in meta.items() if k not in ("model", "optimizer", "generator", "parameters")})
        rows = [("checkpoint", str(resolve_checkpoint(args.model))), ("parameters", str(count_parameters(model))),
                *_flatten(shown)]
        _print_table(["field", "value"], [list(r) for r in rows])
        return
    root = resolve_data_root(args.data)
    print(f"data root {root}  (obs {args.obs_len}, pred {args.pred_len})")
    print(f"{'split':<7}" + "".join(f"{p + ' scenes/peds':>22}" for p in PHASES)
          + "   median step, m (" + "/".join(PHASES) + ")")
    for split in args.splits:
        cells, paces = [], []
        for phase in PHASES:
            scenes = load_split(root, split, phase, args.obs_len, args.pred_len)
            cells.append(f"{len(scenes):>10}/{scenes.num_peds:<11}")
            paces.append(f"{scenes.median_step():.2f}")
        print(f"{split:<7}" + "".join(cells) + "   " + "/".join(paces))


def cmd_models(args: argparse.Namespace) -> None:
    from .checkpoint import PRETRAINED_DIR, load_checkpoint
    from .model import count_parameters

    rows = []
    for path in sorted(PRETRAINED_DIR.glob("*.pt")):
        model, meta = load_checkpoint(path.stem)
        config, test = model.config, meta.get("test", {})
        best = (f"{test['bon_ped_ade']:.2f}/{test['bon_ped_fde']:.2f}" if "bon_ped_ade" in test else "–")
        nll = f"{test['nll']:.2f}" if "nll" in test else "–"
        position_nll = f"{test['position_nll']:.2f}" if "position_nll" in test else "–"
        # a head of position Gaussians is trained on their NLL, whatever train_config.nll_on says
        target = "positions" if config.uncertainty == "positions" else meta.get("train_config", {}).get("nll_on", "steps")
        loss = f"{target} NLL" if config.head == "probabilistic" else "L_cde"
        tail = "–" if config.position_tail is None else "{:.3f}/{:.2f}".format(*config.position_tail)  # ε/k
        rows.append([path.stem, config.head, config.graph_kernel, "equivariant" if config.equivariant else "mixing",
                     loss, config.sampler if config.head == "probabilistic" else "–", tail, f"{config.step_correlation:g}",
                     _cell(meta.get("time_step")), str(count_parameters(model)),
                     f"{test['ade']:.2f}/{test['fde']:.2f}" if "ade" in test else "–", best, nll, position_nll])
    print(f"shipped models in {PRETRAINED_DIR} (test split = the model's split; ADE/FDE in m)")
    _print_table(["model", "head", "graph", "TXP", "loss on", "sampler", "tail ε/k", "step corr", "time step s", "params",
                  "test ADE/FDE", "best-of-20 ADE/FDE", "test step NLL", "test position NLL"], rows)


def cmd_upgrade_checkpoint(args: argparse.Namespace) -> None:
    from .checkpoint import DIGEST_KEY, upgrade_checkpoints

    extra = {} if args.time_step is None else {"time_step": args.time_step}
    for path, blob in zip(args.paths, upgrade_checkpoints(args.paths, **extra), strict=True):
        print(f"{path}: {DIGEST_KEY} {blob[DIGEST_KEY][:16]}…, time_step {_cell(blob.get('time_step'))}")


def _fit_checkpoints(args: argparse.Namespace, accepts: Callable[[ModelConfig], str | None],
                     fit: Callable[..., tuple[dict, str]]) -> None:
    """A post-training fit (network frozen) of every checkpoint in ``args.models`` on its own split: every file,
    its ``train_config.split`` and its data are checked before the first fit (``accepts`` names what a model
    lacks, None: it qualifies); ``fit(model, load)`` returns the record and a line to print, and writes the file."""
    from .checkpoint import CheckpointError, load_checkpoint, resolve_checkpoint
    from .data import SceneSet
    from .files import check_outputs

    torch.set_num_threads(args.threads)
    data_loading.STRICT_FRAMES = args.strict_frames
    if args.in_place == (args.out is not None):
        raise ValueError("give --out DIR (new files) or --in-place (rewrite the checkpoints you trust)")
    root = resolve_data_root(args.data)
    sources = [resolve_checkpoint(name) for name in args.models]
    # a run's final.pt is written as <split>-<name>.pt (its run folder's name): what evaluate --models finds
    outs = sources if args.in_place else [
        Path(args.out) / (f"{source.parent.name}.pt" if source.name == "final.pt" else source.name) for source in sources]
    if len({out.resolve() for out in outs}) < len(outs):
        raise OutputError("two models would write the same file; fit them into separate --out folders")
    if args.in_place:
        for source in sources:
            if source.is_symlink():
                raise OutputError(f"{source} is a symbolic link; refusing to write through it")
    else:
        check_outputs(outs, sources, force=args.force, checkpoints=outs)
    if args.json and any(Path(args.json).resolve() == out.resolve() for out in outs):
        raise OutputError(f"--json {args.json} is one of the fitted checkpoints this command writes")
    loaded = [load_checkpoint(source) for source in sources]  # every file and its data checked before any fit
    scene_sets: dict[tuple, SceneSet] = {}  # each split's data, read once
    data: list[dict[str, SceneSet]] = []  # each model's own split, windows and scene filter, by phase
    for source, (model, blob) in zip(sources, loaded, strict=True):
        lacks = accepts(model.config)
        if lacks is not None:
            raise CheckpointError(f"{source}: {lacks}")
        recipe = blob.get("train_config")
        if not isinstance(recipe, dict) or not isinstance(recipe.get("split"), str):
            raise CheckpointError(f"{source}: no train_config.split: which data it was trained on is unknown")
        split = recipe["split"]
        recorded = blob.get("data_fingerprint")
        recorded = recorded if isinstance(recorded, dict) else {}
        data.append({})
        for phase in ("train", "val", "test"):
            key = (split, phase, model.config.obs_len, model.config.pred_len, recipe.get("min_peds", 2))
            if key not in scene_sets:
                scene_sets[key] = load_split(root, *key)
            data[-1][phase] = scene_sets[key]
            found = scene_sets[key].fingerprint()
            if phase in recorded and recorded[phase] != found:  # other files, or a run on --limit-scenes
                limited = recipe.get("limit_scenes") is not None
                why = (f"it was trained with --limit-scenes {recipe['limit_scenes']} (a smoke test): the fits read "
                       "whole splits" if limited else "fit it on its own data (the same files, and --strict-frames "
                       "as it was trained)")
                raise CheckpointError(f"{source}: trained on other {split} {phase} data than {root} holds "
                                      f"(fingerprint {recorded[phase]}, the data {found}): {why}")
    results = {}
    for source, out, (model, blob), own in zip(sources, outs, loaded, data, strict=True):
        record, line = fit(model, own.__getitem__, source, out)
        results[str(out)] = {"split": blob["train_config"]["split"], **record}
        print(f"{out}: {line}", flush=True)
    if args.json:
        _write_json({"models": results}, Path(args.json))


def cmd_fit_design(args: argparse.Namespace) -> None:
    from .checkpoint import save_calibrated
    from .evaluate import evaluate, fit_sample_design, network_forecaster, with_calibration

    def accepts(config: ModelConfig) -> str | None:
        if not (config.head == "probabilistic" and config.frame == "heading" and config.uncertainty == "positions"):
            return ("a sampling design needs a probabilistic heading-frame model of position Gaussians "
                    "(--variant heading, heading-stgcnn or heading-speed)")
        if config.position_scale is not None:
            return "fit the design before recalibrating the covariances (the model has a position_scale)"
        return None

    def fit(model, load, source, out):
        base = with_calibration(model, sampler="quantized", sample_design=None)  # refits never build on a fit
        design, record = fit_sample_design(base, load("train"), seed=args.seed)
        fitted = with_calibration(base, sampler="design", sample_design=design)
        val, keys = load("val"), ("bon_ped_ade", "bon_ped_fde", "bon_scene_ade", "bon_scene_fde")
        before, after = (evaluate(network_forecaster(m), val, seeds=(0, 1, 2)) for m in (base, fitted))
        record = {"fit": record, "val_quantized": {k: before[k] for k in keys}, "val_design": {k: after[k] for k in keys}}
        save_calibrated(fitted, source, out, design_fit=record, test=evaluate(network_forecaster(fitted), load("test")))
        return record, (f"validation best of 20, the quantized design → the fitted one: per pedestrian "
                        f"{before['bon_ped_ade']:.3f}/{before['bon_ped_fde']:.3f} "
                        f"→ {after['bon_ped_ade']:.3f}/{after['bon_ped_fde']:.3f}, per scene {before['bon_scene_ade']:.3f}/"
                        f"{before['bon_scene_fde']:.3f} → {after['bon_scene_ade']:.3f}/{after['bon_scene_fde']:.3f}")

    _fit_checkpoints(args, accepts, fit)


def cmd_fit_tail(args: argparse.Namespace) -> None:
    from .checkpoint import save_calibrated
    from .evaluate import evaluate, fit_position_tail, network_forecaster, tail_summary, with_calibration

    def accepts(config: ModelConfig) -> str | None:
        if config.head != "probabilistic":
            return "a position tail needs a probabilistic model"
        if config.position_scale is not None:
            return "the model is recalibrated (position_scale): fit the tail on its Gaussians before that"
        return None

    def fit(model, load, source, out):
        base = with_calibration(model, position_tail=None)  # refits never build on a fit
        tail, record = fit_position_tail(base, load("train"), seed=args.seed)
        fitted = with_calibration(base, position_tail=tail)
        val = load("val")
        before, after = (tail_summary(evaluate(network_forecaster(m, num_samples=0), val, seeds=(0,)),
                                      m.config.pred_len) for m in (base, fitted))
        record = {"tail": list(tail), "fit": record, "val_gaussian": before, "val_tail": after}
        save_calibrated(fitted, source, out, tail_fit=record, test=evaluate(network_forecaster(fitted), load("test")))
        return record, (f"tail weight {tail[0]:.3f}, scale {tail[1]:.2f}; validation position NLL "
                        f"{before['position_nll']:.3f} → {after['position_nll']:.3f}, worst 2σ-region coverage "
                        f"{before['coverage_2sigma_worst_gap']:+.1f} → {after['coverage_2sigma_worst_gap']:+.1f} points")

    _fit_checkpoints(args, accepts, fit)


def cmd_download(args: argparse.Namespace) -> None:
    from .download import download_eth_ucy, extract_archive

    out, anchors = Path(args.out), Path(args.anchors) if args.anchors else None
    path = extract_archive(Path(args.archive), out, anchors) if args.archive else download_eth_ucy(out, anchors=anchors)
    print(f"ETH/UCY splits in {path}; use --data {path} or export {DATA_ENV}={path}")
    if anchors is not None:
        print(f"official Social-STGCNN weights in {anchors}: agcnn evaluate --anchors {anchors}; the tests read "
              f"export AGCNN_ANCHORS={anchors}")


DEFAULT_ALPHAS = [0.25, 0.5, 0.75, 1.0]  # the L_cde weights the deterministic head searches unless told
# train's default: PyTorch's own thread count, taken before any command of this process sets another
TORCH_THREADS = torch.get_num_threads()


def cmd_train(args: argparse.Namespace) -> None:
    from .pipeline import train_and_ship

    torch.set_num_threads(TORCH_THREADS if args.threads is None else args.threads)
    data_loading.STRICT_FRAMES = args.strict_frames
    if args.alpha is not None and args.head != "deterministic":
        raise ValueError("--alpha weighs the deterministic head's L_cde; the probabilistic head is trained on its "
                         "NLL (use --head deterministic)")
    if args.ship and args.ship_to:
        raise ValueError("give --ship (the package's pretrained models) or --ship-to DIR, not both")
    root = resolve_data_root(args.data)
    ship = Path(args.ship_to) if args.ship_to else args.ship
    if ship:  # every split's install target, before the first split trains
        from .pipeline import check_ship_target, model_name, ship_target

        for split in args.splits:
            target = ship_target(ship, split, model_name(args.head, args.variant, args.nll_on))
            assert target is not None  # ship is set
            check_ship_target(target)
    for split in args.splits:
        if split not in SPLITS and not (root / split).is_dir():
            raise ValueError(f"no dataset folder {root / split} (the ETH/UCY splits are {', '.join(SPLITS)}; "
                             "another dataset is a folder under --data with train/ val/ test/)")
        if split not in SPLITS and args.time_step is None:
            raise ValueError(f"--time-step is needed for the dataset {split!r}: the seconds per frame of its files "
                             "(0.1 for agcnn label's 10 Hz labels, 0.4 for its -2.5hz ones)")
        train_and_ship(
            root,
            split,
            time_step=args.time_step,
            min_peds=args.min_peds,
            head=args.head,
            variant=args.variant,
            epochs=args.epochs,
            seed=args.seed,
            alphas=DEFAULT_ALPHAS if args.alpha is None else args.alpha,
            alpha_epochs=args.alpha_epochs,
            out_dir=Path(args.out),
            ship=ship,
            resume=not args.no_resume,
            limit_scenes=args.limit_scenes,
            augment=args.augment,
            augment_scale=args.augment_scale,
            augment_noise=args.augment_noise,
            nll_on=args.nll_on,
            fit_correlation=args.fit_step_correlation,
            overrides={"graph_kernel": args.graph_kernel, "normalisation": args.normalisation, "layout": args.layout,
                       "velocity_prior": args.velocity_prior, "width": args.width,
                       "velocity_estimate": args.velocity_estimate, "obs_len": args.obs_len,
                       "pred_len": args.pred_len},
        )


def cmd_evaluate(args: argparse.Namespace) -> None:
    from .report import evaluate_table, format_table

    torch.set_num_threads(args.threads)
    data_loading.STRICT_FRAMES = args.strict_frames
    root = resolve_data_root(args.data)
    results = evaluate_table(
        root,
        args.splits,
        models=args.models,
        anchors=args.anchors,
        seeds=tuple(args.seeds),
        sampler=args.sampler,
        num_samples=args.samples,
        baselines=args.baselines,
        phase=args.phase,
        stride=args.frame_stride,
    )
    if args.phase != "test" or args.frame_stride != 1:  # the tables look like the benchmark's: say they are not
        print(f"scored on the {args.phase} part" + (f", steps of {args.frame_stride} annotated frames"
                                                   if args.frame_stride != 1 else "") + ":\n")
    print(format_table(results))
    if args.anchors is None:  # said, not silent: the table then lacks the official weights' rows
        print("agcnn evaluate: note: no --anchors DIR, so the official Social-STGCNN weights are left out",
              file=sys.stderr)
    if args.json:
        _write_json(results, Path(args.json))


def cmd_predict(args: argparse.Namespace) -> None:
    from .predict import run_predict

    run_predict(args)


def _require(*modules: str) -> None:
    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    if missing:
        raise ImportError(f"needs the Python package(s) {', '.join(missing)}: pip install {' '.join(missing)}")


def cmd_export(args: argparse.Namespace) -> None:
    from .checkpoint import load_checkpoint, resolve_checkpoint
    from .export import export_onnx
    from .files import atomic_output, check_outputs

    _require("onnx")
    out, source = Path(args.out), resolve_checkpoint(args.model)
    check_outputs([out], [source], force=args.force)
    model, meta = load_checkpoint(source)
    with atomic_output(out) as tmp:
        export_onnx(model, tmp, args.samples, time_step=meta.get("time_step"))
    print(f"wrote {out} ({model.config.head}, dynamic number of pedestrians)")


def cmd_benchmark(args: argparse.Namespace) -> None:
    from .benchmarks.latency import format_benchmark, run_benchmark
    from .checkpoint import load_checkpoint

    root = resolve_data_root(args.data)
    if args.training:
        _benchmark_training(Path(args.training), root)
        return
    if args.scaling or args.sparse_accuracy:  # the large-crowd studies (benchmarks/scaling.py), each its own JSON
        _benchmark_scaling(args, root)
        return
    split = args.splits[0]
    models = {name: load_checkpoint(f"{split}-{name}")[0] for name in args.models}
    results = run_benchmark(models, load_split(root, split, "test"), load_split(root, args.throughput_split, "test"),
                            repeats=args.repeats)
    results["split"], results["throughput_split"] = split, args.throughput_split
    print(format_benchmark(results))
    if args.json:
        _write_json(results, Path(args.json))


TRAINING_ARITHMETIC_SPLITS = ("zara1", "eth")  # the split the README times training on, and the largest one


def _benchmark_training(path: Path, root: Path) -> None:
    from .benchmarks.training import format_training_arithmetic, training_arithmetic

    load = os.getloadavg()[0]  # 1-minute: other jobs on the machine
    # one thread (as the latency benchmarks), and the threads `agcnn train` uses by default (TORCH_THREADS)
    runs = [training_arithmetic(root, split, threads=threads) for split in TRAINING_ARITHMETIC_SPLITS
            for threads in sorted({1, TORCH_THREADS})]
    results = {"runs": runs,
               "load_average": {"start": load, "end": os.getloadavg()[0]}, "torch": torch.__version__}
    _write_json(results, path)
    print(format_training_arithmetic(results))


def _benchmark_scaling(args: argparse.Namespace, root: Path) -> None:
    from .benchmarks.scaling import latency_vs_n, plot_latency, sparse_change
    from .checkpoint import DEFAULT_MODEL, load_checkpoint

    if args.sparse_accuracy:
        change = sparse_change(root, phase=args.sparse_phase)
        _write_json(change, Path(args.sparse_accuracy))
        for split, by_k in change["splits"].items():
            print(split, {k: f"{v['mean_m']:.1e} m mean, {v['max_m']:.1e} max" for k, v in by_k.items()})
    if args.scaling:
        scaling = {"model": DEFAULT_MODEL, **latency_vs_n(load_checkpoint(DEFAULT_MODEL)[0])}
        _write_json(scaling, Path(args.scaling))
        plot_latency(scaling, Path(args.scaling).with_suffix(".png"))  # named after the JSON: runs never overwrite
        for row in scaling["rows"]:
            print(f"{row['graph']:>6} {row['backend']:>5} N={row['pedestrians']:>6}: {row['median_ms']:8.2f} ms, "
                  f"peak {row['peak_rss_mib']:.0f} MiB")


def cmd_report(args: argparse.Namespace) -> None:
    from .report import update_readme

    changed, skipped = update_readme(Path(args.readme), Path(args.results))
    for name in changed:
        print(f"updated section {name!r} of {args.readme}")
    for line in skipped:
        print(f"agcnn report: warning: {line}", file=sys.stderr)
    if not changed and not skipped:
        print(f"{args.readme}: every generated section is up to date")
    elif not changed:
        print(f"{args.readme}: no section changed; {len(skipped)} could not be checked (above)")


def cmd_vehicle_view(args: argparse.Namespace) -> None:
    from .onvehicle import build_dataset
    from .vehicle import SensorConfig

    config = SensorConfig(camera_hfov_deg=args.camera_hfov, max_range=args.max_range, dropout=args.dropout,
                          noise_std=args.noise, max_gap=args.max_gap)
    out = Path(args.out)
    if args.citr:
        summary = build_dataset(out, "citr", config, citr=Path(args.citr), seed=args.seed)
        print(f"citr: hidden fractions {json.dumps({k: round(v, 3) for k, v in summary['fractions'].items()})}")
    if args.eth_ucy:
        summary = build_dataset(out, "eth_ucy", config, eth_ucy=Path(args.eth_ucy), seed=args.seed)
        print(f"eth_ucy: hidden fractions {json.dumps({k: round(v, 3) for k, v in summary['fractions'].items()})}")
    if not (args.citr or args.eth_ucy):
        raise ValueError("give --citr and/or --eth-ucy")


def cmd_simulate_log(args: argparse.Namespace) -> None:
    from dataclasses import replace

    from .files import check_output_folder
    from .sensorsim.lidar import LidarConfig
    from .sensorsim.simulate import SimConfig, find_sources, write_logs

    source, out = Path(args.citr or args.eth_ucy), Path(args.out)
    if args.seconds is not None and args.seconds <= 0:
        raise ValueError(f"--seconds must be positive, got {args.seconds}")
    check_output_folder(out, [source], args.force, "simulate-log")  # before reading the data
    config = SimConfig(lidar=LidarConfig(nan_fraction=args.nan_fraction), storage=args.storage, images=args.images)
    if args.min_points is not None:
        config = replace(config, min_points=args.min_points)
    sources = find_sources(Path(args.citr) if args.citr else None, Path(args.eth_ucy) if args.eth_ucy else None,
                           phase=args.phase, clip=args.clip)
    summaries = write_logs(out, sources, config, args.seed, [source], seconds=args.seconds, force=args.force,
                           single=args.clip is not None)
    sweeps = sum(s["sweeps"] for s in summaries)
    per_sweep = sum(s["simulation_seconds_per_sweep"] * s["sweeps"] for s in summaries) / sweeps
    print(f"wrote {out}: {len(summaries)} log(s), {sweeps} sweeps, {per_sweep * 1000:.0f} ms simulation per sweep")


EXPERIMENT_EPOCHS = {"on-vehicle": 150, "on-vehicle-cross": 30, "labelling": 100}  # what the make targets ran
EXPERIMENT_RESULTS = {"on-vehicle": "results/on_vehicle.json", "on-vehicle-cross": "results/on_vehicle_cross.json",
                      "velocity-window": "results/velocity_window.json", "labelling": "results/labelling.json"}


def cmd_experiment(args: argparse.Namespace) -> None:
    torch.set_num_threads(args.threads)
    if args.name == "labelling" and args.seed is not None:
        raise ValueError("experiment labelling trains its on-vehicle models once per --train-seeds seed; "
                         "--seed does not apply")
    args.epochs = args.epochs or EXPERIMENT_EPOCHS.get(args.name)
    args.seed = 0 if args.seed is None else args.seed
    if args.json is None:  # main checked a given --json; the default is checked here, before any work too
        # beside the runs, never over the committed results/ (make's targets name those with --json)
        args.json = str(Path(args.out) / Path(EXPERIMENT_RESULTS[args.name]).name)
        check_result_file(Path(args.json))
    if args.name == "on-vehicle":
        check_result_file(Path(args.json).with_suffix(".png"), "png")
    if args.name == "labelling":
        from .labelling.commands import experiment_labelling

        experiment_labelling(args)
        return
    if args.name == "velocity-window":
        from .report import format_velocity_window, velocity_window_table

        study = velocity_window_table(resolve_data_root(args.data), list(SPLITS))
        print(format_velocity_window(study))
        _write_json(study, Path(args.json))
        return
    if args.name == "on-vehicle-cross":
        from .checkpoint import PRETRAINED_DIR
        from .onvehicle import run_cross_experiment
        from .report import format_cross

        cross = run_cross_experiment(Path(args.data or "data/onvehicle"), args.datasets, Path(args.out),
                                     epochs=args.epochs, seed=args.seed, ship=PRETRAINED_DIR if args.ship else None)
        _write_json(cross, Path(args.json))
        print(format_cross(cross))
        return
    from .onvehicle import run_experiment
    from .report import format_experiment, plot_reliability

    json_path = Path(args.json)
    results = run_experiment(Path(args.data or "data/onvehicle"), args.dataset, Path(args.out), epochs=args.epochs,
                             seed=args.seed)
    print(format_experiment(results))
    _write_json(results, json_path)
    plot_reliability(results, json_path.with_suffix(".png"))
    print(f"wrote {json_path.with_suffix('.png')}")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="agcnn", description="Attentional-GCNN pedestrian trajectory prediction")
    parser.add_argument("--version", action="version", version=__version__)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("info", help="scene/pedestrian counts per split, or a checkpoint's details")
    _add_data(p)
    p.add_argument("--splits", type=_splits, default="all", help="comma list or 'all'")
    p.add_argument("--obs-len", type=POSITIVE_INT, default=8, help="observed frames per scene")
    p.add_argument("--pred-len", type=POSITIVE_INT, default=12, help="predicted frames per scene")
    p.add_argument("--model", help="show this checkpoint (file path or shipped model name, see 'agcnn models') "
                                   "instead of the data")
    p.add_argument("--checkpoint", dest="model", default=argparse.SUPPRESS, help=argparse.SUPPRESS)  # old spelling
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("models", help="the shipped models: config summary and test metrics")
    p.set_defaults(func=cmd_models)

    p = sub.add_parser("upgrade-checkpoint", help="add the weights digest (and a time step) to checkpoints written "
                                                  "before agcnn recorded them; weights unchanged")
    p.add_argument("paths", nargs="+", metavar="FILE", help="checkpoint files you trust (rewritten in place)")
    p.add_argument("--time-step", type=POSITIVE, help="seconds between the model's frames (0.4 for ETH/UCY)")
    p.set_defaults(func=cmd_upgrade_checkpoint)

    for name, what, func in (
            ("fit-design", "fit a heading-frame model's sampling design on its training split (network frozen); "
                           "reports validation before and after", cmd_fit_design),
            ("fit-tail", "fit a probabilistic model's heavy position tail on its training split (network frozen); "
                         "reports validation NLL and coverage before and after", cmd_fit_tail)):
        p = sub.add_parser(name, help=what)
        _add_data(p)
        p.add_argument("models", nargs="+", metavar="MODEL", help="checkpoint files or shipped model names")
        p.add_argument("--out", help="write the fitted checkpoints into this folder (same file names)")
        p.add_argument("--in-place", action="store_true", help="rewrite the given checkpoints instead (files you trust)")
        p.add_argument("--force", action="store_true", help="with --out: overwrite existing files")
        p.add_argument("--seed", type=int, default=0, help="seed of the fit's sample of training pedestrians")
        p.add_argument("--json", help="write every fit and its validation numbers here")
        p.add_argument("--threads", type=POSITIVE_INT, default=1, help="PyTorch CPU threads")
        p.add_argument("--strict-frames", action="store_true",
                       help="cut windows at holes and uneven frame ids, as a model trained with --strict-frames was")
        p.set_defaults(func=func)

    p = sub.add_parser("download", help="fetch the public ETH/UCY splits (needs internet, or --archive)")
    p.add_argument("--out", default="data/eth_ucy", help="folder for <split>/{train,val,test}/*.txt")
    p.add_argument("--archive", help="extract this already downloaded Social-STGCNN zip instead of downloading")
    p.add_argument("--anchors", help="also extract the official Social-STGCNN weights here (<dir>/<split>/val_best.pth)")
    p.set_defaults(func=cmd_download)

    p = sub.add_parser("train", help="train one model per split; keeps the best-on-validation checkpoint")
    _add_data(p)
    p.add_argument("--splits", type=_datasets, default="zara1",
                   help="comma list or 'all': ETH/UCY splits, or any folder under --data with train/ val/ test/ of "
                        "'frame ped_id x y' files (what 'agcnn label' writes: labels, labels-2.5hz)")
    p.add_argument("--obs-len", type=POSITIVE_INT, default=8, help="observed frames per scene (on-vehicle: 4)")
    p.add_argument("--pred-len", type=POSITIVE_INT, default=12, help="predicted frames per scene")
    p.add_argument("--time-step", type=_number(float, 0.0, low_open=True), default=None, metavar="SECONDS",
                   help="seconds per frame of the data, kept in the checkpoint for streaming (None: 0.4 for the "
                        "ETH/UCY splits; needed for other datasets: 0.1 for agcnn label's 10 Hz labels)")
    p.add_argument("--min-peds", type=POSITIVE_INT, default=2,
                   help="scenes with fewer pedestrians are skipped (2: the standard ETH/UCY loader; on-vehicle: 1)")
    p.add_argument("--head", choices=["probabilistic", "deterministic"], default="probabilistic", help="output head")
    p.add_argument("--variant", choices=["agcnn", "equivariant", "stgcnn", "npa-literal", "heading", "heading-stgcnn",
                                         "heading-speed"],
                   default="agcnn",
                   help="agcnn: the paper's model; equivariant: TXP without pedestrian mixing; "
                        "stgcnn: Social-STGCNN kernel; npa-literal: Eq. 2 as printed (ablation); "
                        "heading: own-frame pedestrians, position Gaussians, a joint sampling design fitted after "
                        "training (README); "
                        "heading-stgcnn: the same with the Social-STGCNN kernel; heading-speed: motion in units "
                        "of each walker's own speed")
    p.add_argument("--width", type=_number(int, 5), default=None,
                   help="ST-GCNN channels (None: the variant's; the paper's 5)")
    p.add_argument("--velocity-estimate", choices=["last", "lsq"], default=None,
                   help="velocity of the prior and the heading frame: last displacement or least-squares slope "
                        "(None: the variant's)")
    p.add_argument("--graph-kernel", choices=["npa", "npa-self", "npa-literal", "stgcnn"],
                   help="ablation: the edge kernel (None: the variant's; npa-self: NPA with the pedestrian itself in "
                        "the softmax, so far neighbours weigh nothing)")
    p.add_argument("--normalisation", choices=["symmetric", "laplacian"],
                   help="ablation: graph normalisation (None: the variant's)")
    p.add_argument("--layout", choices=["transpose", "reference"], help="ablation: ST-GCNN → TXP hand-over "
                                                                         "(None: the variant's)")
    p.add_argument("--velocity-prior", action=argparse.BooleanOptionalAction, default=None,
                   help="ablation: add the last displacement to the mean (None: the variant's, on)")
    p.add_argument("--augment", action=argparse.BooleanOptionalAction, default=True,
                   help="random rotation of each training scene (--no-augment is the paper's recipe)")
    p.add_argument("--augment-scale", type=_number(float, 1.0), default=None, metavar="S",
                   help="with --augment, also scale each training scene by a log-uniform factor in [1/S, S]")
    p.add_argument("--augment-noise", type=NONNEGATIVE, default=None, metavar="SIGMA",
                   help="ablation: Gaussian noise of σ SIGMA m on every observed training position, drawn each batch "
                        "(the graph is rebuilt from the noisy positions; the future stays as recorded)")
    p.add_argument("--fit-step-correlation", action=argparse.BooleanOptionalAction, default=True,
                   help="probabilistic head: fit the AR(1) correlation of the steps' sampling noise on validation "
                        "(--no-fit-step-correlation samples independent steps, as Social-STGCNN)")
    p.add_argument("--nll-on", choices=["steps", "positions"], default="steps",
                   help="probabilistic head: NLL of the step displacements (the paper) or of the positions")
    p.add_argument("--epochs", type=POSITIVE_INT, default=None,
                   help="training epochs (None: the variant's recipe, 150 as the paper; heading: 120 probabilistic, "
                        "60 deterministic, with cosine decay)")
    p.add_argument("--seed", type=int, default=0, help="seed of initialisation, batch order and augmentation")
    p.add_argument("--alpha", type=PROBABILITY_CLOSED, nargs="+", default=None,
                   help=f"L_cde α; several values are searched on validation (deterministic head only; default "
                        f"{' '.join(map(str, DEFAULT_ALPHAS))})")
    p.add_argument("--alpha-epochs", type=POSITIVE_INT, default=30, help="epochs of each α-search run")
    p.add_argument("--out", default="runs", help="folder for run directories")
    p.add_argument("--ship", action="store_true", help="copy the final checkpoint into the package's pretrained/")
    p.add_argument("--ship-to", metavar="DIR", help="copy the final checkpoint into DIR as <split>-<name>.pt instead "
                                                     "(e.g. the models of other training seeds, results/seed-models/)")
    p.add_argument("--no-resume", action="store_true", help="start over even if a run directory exists")
    p.add_argument("--limit-scenes", type=POSITIVE_INT, help="use only the first scenes (smoke tests)")
    p.add_argument("--threads", type=POSITIVE_INT,
                   help="PyTorch CPU threads (default: PyTorch's, one per core); a run is reproducible for a given "
                        "seed and thread count, which the checkpoint records")
    p.add_argument("--strict-frames", action="store_true",
                   help="cut windows at holes and uneven frame ids (default: the standard windowing, with a warning)")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("evaluate", help="Table 1: baselines, Social-STGCNN weights and our models on ETH/UCY")
    _add_data(p)
    p.add_argument("--splits", type=_splits, default="all", help="comma list or 'all'")
    p.add_argument("--models", default="pretrained",
                   help="'pretrained' (the shipped models) or a folder of <split>-<name>.pt / <split>-<name>/final.pt")
    p.add_argument("--anchors", help="folder of official Social-STGCNN weights <split>/val_best.pth (None: left "
                                     "out, with a note)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="sampling seeds, metrics averaged")
    p.add_argument("--samples", type=POSITIVE_INT, default=20, help="samples per pedestrian (best-of-N)")
    p.add_argument("--sampler", choices=["mc", "qmc", "quantized"], default=None,
                   help="Monte Carlo, scrambled Sobol or the quantized joint design (None: each model's own, "
                        "e.g. a heading model's fitted design)")
    p.add_argument("--json", help="write the results here")
    p.add_argument("--threads", type=POSITIVE_INT, default=2, help="PyTorch CPU threads")
    p.add_argument("--strict-frames", action="store_true",
                   help="cut windows at holes and uneven frame ids (default: the standard windowing, with a warning)")
    p.add_argument("--baselines", action=argparse.BooleanOptionalAction, default=True,
                   help="also evaluate the physics baselines (--no-baselines: the models only, e.g. other seeds)")
    p.add_argument("--phase", choices=["test", "val"], default="test",
                   help="the split's part to score: val is what model selection sees (ablations); the sampled "
                        "baselines' spreads are fit on val either way")
    p.add_argument("--frame-stride", type=POSITIVE_INT, default=1,
                   help="each step spans this many annotated frames (2: a pace shift, 0.8 s steps at 2.5 Hz; "
                        "the models still forecast 12 steps); 1: the standard benchmark")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("predict", help="forecast a scene (a 4-column file or the built-in demo), write CSV/JSON/PNG")
    p.add_argument("--input", help="'frame ped_id x y' file (None: the built-in demo scene)")
    p.add_argument("--model", default=DEFAULT_MODEL, help="checkpoint file or shipped model name (see 'agcnn models')")
    p.add_argument("--start-frame", type=float,
                   help="observe the T_obs frames from this one (and score against the following ones); "
                        "None: the file's last T_obs frames")
    p.add_argument("--samples", type=POSITIVE_INT, default=20, help="sampled futures per pedestrian")
    p.add_argument("--sampler", choices=["mc", "qmc", "quantized"], default=None,
                   help="Monte Carlo, scrambled Sobol or the quantized joint design (None: each model's own, "
                        "e.g. a heading model's fitted design)")
    p.add_argument("--seed", type=int, default=0, help="sampling seed")
    p.add_argument("--out", default="prediction", help="output prefix: writes PREFIX.csv, PREFIX.json, PREFIX.png")
    p.add_argument("--force", action="store_true", help="overwrite existing outputs (never an input)")
    p.set_defaults(func=cmd_predict)

    p = sub.add_parser("export", help="export a model's positions → trajectories path to ONNX")
    p.add_argument("--format", choices=["onnx"], default="onnx", help="file format")
    p.add_argument("--model", default=DEFAULT_MODEL, help="checkpoint file or shipped model name (see 'agcnn models')")
    p.add_argument("--samples", type=POSITIVE_INT, default=20,
                   help="example sample count (the file takes any; for a design model, a count other than its "
                        "design's points gives a file that reads standard normals in the world frame, as its "
                        "agcnn.interface says)")
    p.add_argument("--out", default="model.onnx", help="ONNX file to write")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("benchmark", help="latency (median/p99) and throughput of the deployment path, one thread")
    _add_data(p)
    p.add_argument("--splits", type=_one_split, default="zara1", help="the split whose shipped models and test "
                                                                     "scenes are timed")
    p.add_argument("--split", dest="splits", type=_one_split, default=argparse.SUPPRESS, help=argparse.SUPPRESS)
    p.add_argument("--models", nargs="+",
                   default=["deterministic", "probabilistic", "equivariant-probabilistic", DEFAULT_KIND],
                   help="shipped models <split>-<name> to time (both heads of the paper, the world-frame equivariant "
                        "model and the deployment default)")
    p.add_argument("--throughput-split", default="univ", choices=SPLITS, help="test split for batched throughput")
    p.add_argument("--repeats", type=POSITIVE_INT, default=500, help="timed calls per measurement")
    p.add_argument("--json", help="write the results here")
    p.add_argument("--scaling", metavar="JSON", help="instead: latency and memory versus N, dense and sparse graph, "
                   "into JSON (results/benchmark_scaling.json) and a plot of the same name (.png)")
    p.add_argument("--sparse-accuracy", metavar="JSON", help="instead: the sparse graph's forecast change against "
                   "the dense one on every split's --sparse-phase scenes, into JSON (results/sparse_graph.json; "
                   "on train: results/sparse_graph_train.json, which chooses k)")
    p.add_argument("--sparse-phase", choices=PHASES, default="test",
                   help="the scenes --sparse-accuracy measures (train chooses k, test reports it)")
    p.add_argument("--training", metavar="JSON", help="instead: what a training epoch of the paper's probabilistic "
                   "model computes (FLOPs) and how fast, on zara1 and eth, into JSON (results/training_arithmetic.json)")
    p.set_defaults(func=cmd_benchmark)

    p = sub.add_parser("vehicle-view", help="simulate on-vehicle sensing of top-down data (CITR, ETH/UCY)")
    p.add_argument("--citr", help="CITR root (<dir>/<scenario>/*_traj_ped_filtered.csv)")
    p.add_argument("--eth-ucy", help="folder of raw ETH/UCY files (e.g. <data>/raw/all_data), synthetic ego path")
    p.add_argument("--out", default="data/onvehicle", help="output folder (must not overlap an input)")
    p.add_argument("--camera-hfov", type=_number(float, 0.0, 180.0, low_open=True, high_open=False),
                   default=70.0, help="each of the three front cameras (deg)")
    p.add_argument("--max-range", type=POSITIVE, default=30.0, help="lidar range, m")
    p.add_argument("--dropout", type=PROBABILITY, default=0.05, help="per-frame miss probability")
    p.add_argument("--noise", type=NONNEGATIVE, default=0.05, help="position noise σ (m)")
    p.add_argument("--max-gap", type=NONNEGATIVE_INT, default=3, help="longest gap (frames) filled by interpolation")
    p.add_argument("--seed", type=int, default=0, help="seed of dropout and noise")
    p.set_defaults(func=cmd_vehicle_view)

    p = sub.add_parser("simulate-log", help="synthetic vehicle logs (ROS 2 bag + ground truth) from real crowds")
    inputs = p.add_mutually_exclusive_group(required=True)
    inputs.add_argument("--citr", help="CITR root (<dir>/<scenario>/*_traj_ped_filtered.csv), golf-cart track")
    inputs.add_argument("--eth-ucy", help="folder of raw ETH/UCY files (e.g. <data>/raw/all_data), synthetic drive")
    p.add_argument("--clip", help="one clip (e.g. front_interaction_01): one log at --out; else one log per clip")
    p.add_argument("--phase", default="all", choices=["all", "train", "val", "test"],
                   help="the part of each recording session, split by time 3/5 : 1/5 : 1/5 as vehicle-view does")
    p.add_argument("--seconds", type=float, help="at most this many seconds per log")
    p.add_argument("--seed", type=int, default=0, help="seed of the world, the sensor noise and the detector")
    p.add_argument("--out", required=True, help="log folder (<out>/bag, <out>/truth) or, without --clip, folder of logs")
    p.add_argument("--force", action="store_true", help="replace an existing --out")
    p.add_argument("--storage", default="sqlite3", choices=["sqlite3", "mcap"], help="rosbag2 storage plugin")
    p.add_argument("--nan-fraction", type=float, default=0.0, help="share of lidar returns written as NaN points")
    p.add_argument("--min-points", type=int, help="lidar points that make a pedestrian visible in the truth (5)")
    p.add_argument("--images", action="store_true",
                   help="also render each camera's image at every sweep (CompressedImage JPEG on the image topic)")
    p.set_defaults(func=cmd_simulate_log)

    p = sub.add_parser("experiment", help="experiments: 'on-vehicle' reproduces Table 3 and the calibration study; "
                                          "'velocity-window' bounds what a constant-velocity-like path reaches on ETH/UCY")
    p.add_argument("name", choices=["on-vehicle", "on-vehicle-cross", "velocity-window", "labelling"],
                   help="which experiment ('labelling': the labelling pipeline against simulated logs' truth; "
                        "--data holds train/, val/, test/ from agcnn simulate-log)")
    p.add_argument("--data", help="on-vehicle: output folder of 'agcnn vehicle-view' (None: data/onvehicle); "
                                  f"velocity-window: the ETH/UCY root (None: ${DATA_ENV})")
    p.add_argument("--dataset", default="citr", help="on-vehicle: dataset folder under --data")
    p.add_argument("--datasets", nargs="+", default=["citr", "eth_ucy"],
                   help="on-vehicle-cross: datasets to train on alone and together, each tested on all: folders "
                        "under --data or paths holding train/ val/ test/ (e.g. what 'agcnn label' wrote)")
    p.add_argument("--ship", action="store_true", help="on-vehicle-cross: write the chosen models trained on all "
                                                        "datasets into the package's pretrained/ (onvehicle-<head>)")
    p.add_argument("--epochs", type=POSITIVE_INT, default=None,
                   help="training epochs of every model (None: on-vehicle 150, on-vehicle-cross 30, labelling 100; "
                        "on-vehicle-cross: of the all-data models, a single dataset's take as many optimiser steps)")
    p.add_argument("--seed", type=int, default=None, help="training seed of every model (None: 0; not labelling)")
    p.add_argument("--train-seeds", type=int, nargs="+", default=[0, 1, 2],
                   help="labelling: training seeds of the on-vehicle models (rows are means over them)")
    p.add_argument("--out", default="runs/on-vehicle", help="folder for the run directories")
    p.add_argument("--json", help="results file (None: <--out>/<experiment>.json, e.g. runs/on-vehicle/on_vehicle.json; "
                                  "make's targets write results/<experiment>.json, which agcnn report reads)")
    p.add_argument("--part", choices=["all", "tracking", "on-vehicle"], default="all",
                   help="labelling: run one part (tracking/classifier/speed, or the on-vehicle model) and update "
                        "its keys of the --json file")
    p.add_argument("--threads", type=POSITIVE_INT, default=1, help="PyTorch CPU threads")
    p.set_defaults(func=cmd_experiment)

    from .labelling.commands import add_label_parser

    add_label_parser(sub)

    p = sub.add_parser("report", help="regenerate the README's result tables from results/*.json")
    p.add_argument("--results", default="results", help="folder of the result files")
    p.add_argument("--readme", default="README.md", help="the README to update")
    p.set_defaults(func=cmd_report)
    for command in sub.choices.values():  # an unknown flag is its command's usage error (``main``)
        command.set_defaults(command_parser=command)
    return parser


def _describe(error: BaseException) -> str:
    """One line for the user: the message, with the exception type where it is not self-explanatory."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    message = " | ".join(lines) or type(error).__name__
    if isinstance(error, ImportError) and "onnx" in message.lower():
        return f"{message} (the ONNX path needs onnx and onnxruntime, agcnn's dependencies: pip install onnx onnxruntime)"
    if isinstance(error, ImportError):
        return message
    if isinstance(error, (ValueError, OSError)):
        return message
    return f"{type(error).__name__}: {message}"


FRAME_WARNINGS_SHOWN = 3  # files with uneven frame ids named one per line; the rest are counted in one line


RESULT_FLAGS = ("json", "scaling", "sparse_accuracy", "training")  # the options that name a JSON results file


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if unknown:  # named by the command that does not take them, with its own --help; before the command: agcnn's
        given = list(sys.argv[1:] if argv is None else argv)
        before = given[: given.index(args.command)] if args.command in given else []
        (parser if any(flag in before for flag in unknown) else args.command_parser).error(
            f"unrecognized arguments: {' '.join(unknown)}")

    uneven = 0  # files whose frame ids have holes: the standard ETH/UCY ones have dozens

    def one_line(message, category, filename, lineno, file=None, line=None) -> None:
        nonlocal uneven
        if int(os.environ.get("WORLD_SIZE", "1")) > 1 and os.environ.get("RANK", "0") != "0":  # as distributed.setup
            return  # the other ranks of a torchrun launch read the same data: rank 0 says it
        if issubclass(category, FrameWarning) and not os.environ.get("AGCNN_DEBUG"):
            uneven += 1
            if uneven > FRAME_WARNINGS_SHOWN:
                return
        print(f"agcnn {args.command}: warning: {message}", file=sys.stderr)

    try:
        data = Path(args.data).expanduser() if getattr(args, "data", None) else None  # empty: no data path given
        for flag in RESULT_FLAGS:  # before any work: a result never replaces another kind of file
            if getattr(args, flag, None):
                result = Path(getattr(args, flag))
                check_result_file(result)
                if data is not None and lies_inside(result, data):
                    raise OutputError(f"--{flag.replace('_', '-')} {result} lies inside --data {data} (a dataset's own "
                                      "files, such as its summary.json, are not results); choose a path outside it")
        if getattr(args, "scaling", None):
            check_result_file(Path(args.scaling).with_suffix(".png"), "png")
        with warnings.catch_warnings():
            warnings.showwarning = one_line  # a warning is one line too, not file:line plus source
            try:
                args.func(args)
            finally:
                if uneven > FRAME_WARNINGS_SHOWN:
                    print(f"agcnn {args.command}: warning: {uneven - FRAME_WARNINGS_SHOWN} more files have "
                          "uneven frame ids, read the same way (AGCNN_DEBUG=1 lists each)", file=sys.stderr)
        sys.stdout.flush()  # a closed pipe shows here, not at interpreter exit
    except BrokenPipeError:  # the reader stopped (`agcnn info | head -1`): stop quietly, as Unix tools do
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except KeyboardInterrupt:
        print(f"agcnn {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as error:  # every failure is one line; AGCNN_DEBUG=1 shows the traceback
        if os.environ.get("AGCNN_DEBUG"):
            raise
        print(f"agcnn {args.command}: error: {_describe(error)}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
