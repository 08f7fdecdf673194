"""Command-line interface: ``agcnn {info,download,train,evaluate,predict,...}``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from . import __version__
from . import data as data_loading
from .checkpoint import DEFAULT_MODEL
from .data import DATA_ENV, PHASES, SPLITS, DataError, load_split, resolve_data_root


def _add_data(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", help=f"ETH/UCY root holding <split>/{{train,val,test}}/ (default: ${DATA_ENV})")


def _splits(value: str) -> list[str]:
    names = list(SPLITS) if value == "all" else value.split(",")
    unknown = [n for n in names if n not in SPLITS]
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown split(s) {unknown}; choose from {SPLITS} or 'all'")
    return names


def _write_json(results: dict, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results, indent=1) + "\n")
    print(f"wrote {path}")


def cmd_info(args: argparse.Namespace) -> None:
    if args.checkpoint:
        from .checkpoint import load_checkpoint
        from .model import count_parameters

        model, meta = load_checkpoint(args.checkpoint)
        print(f"{'checkpoint':<20} {args.checkpoint}")
        print(f"{'parameters':<20} {count_parameters(model)}")
        for key in ("model_config", "train_config", "epoch", "val", "test", "alpha_search", "step_correlation_fit",
                    "data_fingerprint", "seed", "train_seconds", "library_version"):
            if key in meta:
                print(f"{key:<20} {json.dumps(meta[key])}")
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


def cmd_download(args: argparse.Namespace) -> None:
    from .download import download_eth_ucy

    path = download_eth_ucy(Path(args.out))
    print(f"ETH/UCY splits in {path}; use --data {path} or export {DATA_ENV}={path}")


def cmd_train(args: argparse.Namespace) -> None:
    from .pipeline import train_and_ship

    torch.set_num_threads(args.threads)
    data_loading.STRICT_FRAMES = args.strict_frames
    root = resolve_data_root(args.data)
    for split in args.splits:
        train_and_ship(
            root,
            split,
            head=args.head,
            variant=args.variant,
            epochs=args.epochs,
            seed=args.seed,
            alphas=args.alpha,
            alpha_epochs=args.alpha_epochs,
            out_dir=Path(args.out),
            ship=args.ship,
            resume=not args.no_resume,
            limit_scenes=args.limit_scenes,
            augment=args.augment,
            augment_scale=args.augment_scale,
            nll_on=args.nll_on,
            fit_correlation=args.fit_step_correlation,
            overrides={"normalisation": args.normalisation, "layout": args.layout,
                       "velocity_prior": args.velocity_prior},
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
    )
    print(format_table(results))
    if args.json:
        _write_json(results, Path(args.json))


def cmd_predict(args: argparse.Namespace) -> None:
    from .predict import run_predict

    run_predict(args)


def cmd_export(args: argparse.Namespace) -> None:
    from .checkpoint import load_checkpoint
    from .export import export_onnx

    model, _ = load_checkpoint(args.model)
    path = export_onnx(model, args.out, args.samples)
    print(f"wrote {path} ({model.config.head}, dynamic number of pedestrians)")


def cmd_benchmark(args: argparse.Namespace) -> None:
    from .benchmark import format_benchmark, run_benchmark
    from .checkpoint import load_checkpoint

    root = resolve_data_root(args.data)
    models = {name: load_checkpoint(f"{args.split}-{name}")[0] for name in args.models}
    results = run_benchmark(models, load_split(root, args.split, "test"), load_split(root, args.throughput_split, "test"),
                            repeats=args.repeats)
    results["split"], results["throughput_split"] = args.split, args.throughput_split
    print(format_benchmark(results))
    if args.json:
        _write_json(results, Path(args.json))


def cmd_report(args: argparse.Namespace) -> None:
    from .report import update_readme

    for name in update_readme(Path(args.readme), Path(args.results)):
        print(f"updated section {name!r} of {args.readme}")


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

    from .sensorsim.lidar import LidarConfig
    from .sensorsim.simulate import SimConfig, find_sources, write_logs

    source = Path(args.citr or args.eth_ucy)
    config = SimConfig(lidar=LidarConfig(nan_fraction=args.nan_fraction), storage=args.storage)
    if args.min_points is not None:
        config = replace(config, min_points=args.min_points)
    sources = find_sources(Path(args.citr) if args.citr else None, Path(args.eth_ucy) if args.eth_ucy else None,
                           phase=args.phase, clip=args.clip)
    if args.seconds is not None and args.seconds <= 0:
        raise ValueError(f"--seconds must be positive, got {args.seconds}")
    out = Path(args.out)
    summaries = write_logs(out, sources, config, args.seed, [source], seconds=args.seconds, force=args.force,
                           single=args.clip is not None)
    sweeps = sum(s["sweeps"] for s in summaries)
    per_sweep = sum(s["simulation_seconds_per_sweep"] * s["sweeps"] for s in summaries) / sweeps
    print(f"wrote {out}: {len(summaries)} log(s), {sweeps} sweeps, {per_sweep * 1000:.0f} ms simulation per sweep")


def cmd_experiment(args: argparse.Namespace) -> None:
    torch.set_num_threads(args.threads)
    if args.name == "velocity-window":
        from .report import format_velocity_window, velocity_window_table

        study = velocity_window_table(resolve_data_root(args.data), list(SPLITS))
        print(format_velocity_window(study))
        _write_json(study, Path(args.json or "results/velocity_window.json"))
        return
    from .onvehicle import run_experiment
    from .report import format_experiment, plot_reliability

    json_path = Path(args.json or "results/on_vehicle.json")
    results = run_experiment(Path(args.data or "data/onvehicle"), args.dataset, Path(args.out), epochs=args.epochs,
                             seed=args.seed)
    print(format_experiment(results))
    _write_json(results, json_path)
    plot_reliability(results, json_path.with_suffix(".png"))
    print(f"wrote {json_path.with_suffix('.png')}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="agcnn", description="Attentional-GCNN pedestrian trajectory prediction")
    parser.add_argument("--version", action="version", version=__version__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("info", help="scene/pedestrian counts per split, or a checkpoint's details")
    _add_data(p)
    p.add_argument("--splits", type=_splits, default=list(SPLITS), help="comma list or 'all'")
    p.add_argument("--obs-len", type=int, default=8)
    p.add_argument("--pred-len", type=int, default=12)
    p.add_argument("--checkpoint", help="checkpoint file or shipped model name (e.g. zara1-probabilistic)")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("download", help="fetch the public ETH/UCY splits (needs internet)")
    p.add_argument("--out", default="data/eth_ucy")
    p.set_defaults(func=cmd_download)

    p = sub.add_parser("train", help="train one model per split; keeps the best-on-validation checkpoint")
    _add_data(p)
    p.add_argument("--splits", type=_splits, default=["zara1"], help="comma list or 'all'")
    p.add_argument("--head", choices=["probabilistic", "deterministic"], default="probabilistic")
    p.add_argument("--variant", choices=["agcnn", "equivariant", "stgcnn", "npa-literal"], default="agcnn",
                   help="agcnn: the paper's model; equivariant: TXP without pedestrian mixing; "
                        "stgcnn: Social-STGCNN kernel; npa-literal: Eq. 2 as printed (ablation)")
    p.add_argument("--normalisation", choices=["symmetric", "laplacian"], help="ablation: graph normalisation")
    p.add_argument("--layout", choices=["transpose", "reference"], help="ablation: ST-GCNN → TXP hand-over")
    p.add_argument("--velocity-prior", action=argparse.BooleanOptionalAction, default=None,
                   help="ablation: add the last displacement to the mean (default: on for the deterministic head)")
    p.add_argument("--augment", action=argparse.BooleanOptionalAction, default=True,
                   help="random rotation of each training scene (default on; --no-augment is the paper's recipe)")
    p.add_argument("--augment-scale", type=float, default=None, metavar="S",
                   help="with --augment, also scale each training scene by a log-uniform factor in [1/S, S]")
    p.add_argument("--fit-step-correlation", action=argparse.BooleanOptionalAction, default=True,
                   help="probabilistic head: fit the AR(1) correlation of the steps' sampling noise on validation "
                        "(default on; --no-fit-step-correlation samples independent steps, as Social-STGCNN)")
    p.add_argument("--nll-on", choices=["steps", "positions"], default="steps",
                   help="probabilistic head: NLL of the step displacements (the paper) or of the positions")
    p.add_argument("--epochs", type=int, default=150)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--alpha", type=float, nargs="+", default=[0.25, 0.5, 0.75, 1.0],
                   help="L_cde α; several values are searched on validation (deterministic head)")
    p.add_argument("--alpha-epochs", type=int, default=30, help="epochs of each α-search run")
    p.add_argument("--out", default="runs", help="folder for run directories")
    p.add_argument("--ship", action="store_true", help="copy the final checkpoint into the package's pretrained/")
    p.add_argument("--no-resume", action="store_true", help="start over even if a run directory exists")
    p.add_argument("--limit-scenes", type=int, help="use only the first scenes (smoke tests)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--strict-frames", action="store_true",
                   help="cut windows at holes and uneven frame ids (default: the standard windowing, with a warning)")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("evaluate", help="Table 1: baselines, Social-STGCNN weights and our models on ETH/UCY")
    _add_data(p)
    p.add_argument("--splits", type=_splits, default=list(SPLITS))
    p.add_argument("--models", default="pretrained", help="'pretrained' (shipped) or a folder of <split>-<name>.pt")
    p.add_argument("--anchors", help="folder of official Social-STGCNN weights <split>/val_best.pth")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--samples", type=int, default=20)
    p.add_argument("--sampler", choices=["mc", "qmc"], default="mc")
    p.add_argument("--json", help="write the results here")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--strict-frames", action="store_true",
                   help="cut windows at holes and uneven frame ids (default: the standard windowing, with a warning)")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("predict", help="forecast a scene (a 4-column file or the built-in demo), write CSV/JSON/PNG")
    p.add_argument("--input", help="'frame ped_id x y' file; default: the built-in demo scene")
    p.add_argument("--model", default=DEFAULT_MODEL, help="checkpoint file or shipped model name")
    p.add_argument("--start-frame", type=float,
                   help="observe the T_obs frames from this one (and score against the following ones); "
                        "default: the file's last T_obs frames")
    p.add_argument("--samples", type=int, default=20)
    p.add_argument("--sampler", choices=["mc", "qmc"], default="mc")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="prediction", help="output prefix: writes PREFIX.csv, PREFIX.json, PREFIX.png")
    p.set_defaults(func=cmd_predict)

    p = sub.add_parser("export", help="export a model's positions → trajectories path to ONNX")
    p.add_argument("--format", choices=["onnx"], default="onnx")
    p.add_argument("--model", default=DEFAULT_MODEL, help="checkpoint file or shipped model name")
    p.add_argument("--samples", type=int, default=20, help="example sample count (the file takes any)")
    p.add_argument("--out", default="model.onnx")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("benchmark", help="latency (median/p99) and throughput of the deployment path, one thread")
    _add_data(p)
    p.add_argument("--split", default="zara1", help="shipped models and test scenes to time")
    p.add_argument("--models", nargs="+", default=["deterministic", "probabilistic", "equivariant-probabilistic"],
                   help="shipped models <split>-<name> to time (default: both heads and the deployment default)")
    p.add_argument("--throughput-split", default="univ", help="test split for batched throughput")
    p.add_argument("--repeats", type=int, default=500)
    p.add_argument("--json", help="write the results here")
    p.set_defaults(func=cmd_benchmark)

    p = sub.add_parser("vehicle-view", help="simulate on-vehicle sensing of top-down data (CITR, ETH/UCY)")
    p.add_argument("--citr", help="CITR root (<dir>/<scenario>/*_traj_ped_filtered.csv)")
    p.add_argument("--eth-ucy", help="folder of raw ETH/UCY files (e.g. <data>/raw/all_data), synthetic ego path")
    p.add_argument("--out", default="data/onvehicle")
    p.add_argument("--camera-hfov", type=float, default=70.0, help="each of the three front cameras (deg)")
    p.add_argument("--max-range", type=float, default=30.0, help="m")
    p.add_argument("--dropout", type=float, default=0.05, help="per-frame miss probability")
    p.add_argument("--noise", type=float, default=0.05, help="position noise σ (m)")
    p.add_argument("--max-gap", type=int, default=3, help="longest gap (frames) filled by interpolation")
    p.add_argument("--seed", type=int, default=0)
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
    p.set_defaults(func=cmd_simulate_log)

    p = sub.add_parser("experiment", help="experiments: 'on-vehicle' reproduces Table 3 and the calibration study; "
                                          "'velocity-window' bounds what a constant-velocity-like path reaches on ETH/UCY")
    p.add_argument("name", choices=["on-vehicle", "velocity-window"])
    p.add_argument("--data", help="on-vehicle: output folder of 'agcnn vehicle-view' (default data/onvehicle); "
                                  f"velocity-window: the ETH/UCY root (default ${DATA_ENV})")
    p.add_argument("--dataset", default="citr")
    p.add_argument("--epochs", type=int, default=150)
    p.add_argument("--seed", type=int, default=0, help="training seed of every model")
    p.add_argument("--out", default="runs/on-vehicle")
    p.add_argument("--json", help="default results/on_vehicle.json or results/velocity_window.json")
    p.add_argument("--threads", type=int, default=1)
    p.set_defaults(func=cmd_experiment)

    p = sub.add_parser("report", help="regenerate the README's result tables from results/*.json")
    p.add_argument("--results", default="results")
    p.add_argument("--readme", default="README.md")
    p.set_defaults(func=cmd_report)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except (DataError, FileNotFoundError, ValueError) as error:
        print(f"agcnn {args.command}: error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
