"""The ``agcnn label`` and ``agcnn experiment labelling`` commands (heavy imports stay inside the functions)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .pipeline import LabelConfig


def add_label_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("label", help="automatic labelling: a vehicle's ROS 2 bag → world-frame pedestrian tracks; "
                                     "'label train-classifier LOG...' trains the pedestrian classifier; "
                                     "'label evaluate-image-branch DATA' compares it with and without images",
                       usage="agcnn label BAG --out DIR [options]  (one bag, or a log folder holding bag/)\n"
                             "       agcnn label train-classifier LOG [LOG ...] --out FILE [options]\n"
                             "       agcnn label evaluate-image-branch DATA --out DIR [options]")
    p.add_argument("log", nargs="+", help="a bag directory or a log folder holding bag/; or 'train-classifier' "
                                          "followed by simulated log folders (or folders of them); or "
                                          "'evaluate-image-branch' and a folder holding train/ and test/ logs "
                                          "simulated with --images")
    p.add_argument("--out", required=True, help="output folder (labels); with train-classifier the weights file; "
                                                "with evaluate-image-branch the folder of both classifiers")
    p.add_argument("--topics", help="TOML file of topic names (defaults: the simulated logs' topics)")
    p.add_argument("--classifier", choices=["cnn", "geometric", "none"], default="cnn",
                   help="pedestrian classifier: the 3D CNN, the PCA geometric rule, or keep every cluster")
    p.add_argument("--weights", help="classifier file (default: the shipped one)")
    p.add_argument("--name", default="labels", help="dataset name: <out>/<name>{,-2.5hz}/{train,val,test}/<log>.txt")
    p.add_argument("--max-gap", type=int, default=3, help="longest gap (sweeps) filled by linear interpolation")
    p.add_argument("--min-score", type=float,
                   help="detector confidence below which boxes are dropped (default 0.3; with --detector the "
                        "--detector-score, so one threshold governs)")
    p.add_argument("--detector", metavar="MODEL.onnx",
                   help="a YOLO ONNX export (YOLOv8/YOLO11, YOLOv5 or end-to-end NMS layout) run on each camera's images "
                        "(the topics file's image topic) instead of reading the detections topics")
    p.add_argument("--detector-score", type=float, default=0.25, help="with --detector: score threshold")
    p.add_argument("--detector-iou", type=float, default=0.45, help="with --detector: non-maximum suppression IoU")
    p.add_argument("--person-class", type=int, default=0, help="with --detector: the model's person class index")
    p.add_argument("--detector-layout", choices=["auto", "v8", "v5", "nms"], default="auto",
                   help="with --detector: output layout: v8 (1, 4+C, A), v5 (1, A, 5+C), nms (1, N, 6) x1 y1 x2 y2 "
                        "score class (YOLOv10, Ultralytics nms=True); auto tells v8/v5 apart by shape and refuses "
                        "(1, N, 6)")
    p.add_argument("--bag", action="store_true", help="also write <out>/bag: a copy of the input with /agcnn/tracks")
    p.add_argument("--forecast-model", metavar="MODEL",
                   help="with --bag: also draw each track's forecast by this model (e.g. onvehicle-probabilistic)")
    p.add_argument("--force", action="store_true", help="replace an existing --out (train-classifier: the weights; "
                                                        "evaluate-image-branch: its classifiers and --json)")
    p.add_argument("--epochs", type=int, default=10, help="train-classifier: epochs")
    p.add_argument("--seed", type=int, default=0, help="train-classifier: seed")
    p.add_argument("--held-out", type=float, default=0.2,
                   help="train-classifier: share of the logs (the last ones) kept out of training and scored; "
                        "0: train on every log and score none")
    p.add_argument("--ship", action="store_true", help="train-classifier: also install the weights as the shipped ones")
    p.add_argument("--image-branch", action="store_true",
                   help="train-classifier: add the 2D CNN on each box's image patch (the logs need camera images: "
                        "agcnn simulate-log --images)")
    p.add_argument("--json", help="evaluate-image-branch: results file (None: results/labelling_image_branch.json)")
    p.add_argument("--readme", help="evaluate-image-branch: also fill this README's labelling-image-branch block")
    p.set_defaults(func=cmd_label)


def _bag_dir(path: Path) -> Path:
    return path / "bag" if (path / "bag" / "metadata.yaml").exists() else path


def label_config(args: argparse.Namespace) -> LabelConfig:
    """The labeller's settings from the command line; one score threshold: --min-score, which defaults to
    --detector-score with --detector (the detector's own filter) and to LabelConfig's otherwise."""
    from .pipeline import LabelConfig

    score = args.min_score if args.min_score is not None else args.detector_score if args.detector else None
    return LabelConfig(classifier=args.classifier, max_gap=args.max_gap,
                       **({} if score is None else {"min_score": score}))


def cmd_label(args: argparse.Namespace) -> None:
    import shutil

    import torch

    from ..files import atomic_output, check_outputs
    from .config import load_topics
    from .pipeline import label_bag

    torch.set_num_threads(1)
    config = label_config(args)
    if args.log[0] == "train-classifier":
        from .classifier import SHIPPED
        from .experiment import log_folders, train_from_logs

        logs = []
        for folder in map(Path, args.log[1:]):
            logs += [folder] if (folder / "bag").is_dir() else log_folders(folder)
        if not logs:
            raise ValueError("train-classifier needs simulated log folders (agcnn simulate-log)")
        from .image_branch import first_held_out, train_with_images

        first_held_out(logs, args.held_out)  # refuses a split that scores nothing, before any work
        check_outputs([Path(args.out)], logs, args.force, checkpoints=[Path(args.out)])
        train = train_with_images if args.image_branch else train_from_logs
        with atomic_output(Path(args.out)) as temporary:
            report = train(logs, temporary, config, epochs=args.epochs, seed=args.seed, held_out=args.held_out)
        print(json.dumps(report, indent=1))
        print(f"wrote {args.out}")
        if args.ship:  # atomically, and never through a link at the shipped path
            with atomic_output(SHIPPED) as installing:
                shutil.copyfile(args.out, installing)
            print(f"installed as {SHIPPED}")
        return
    if args.log[0] == "evaluate-image-branch":
        from contextlib import ExitStack

        from .image_branch import MODELS, evaluate, write_results, write_section

        if len(args.log) != 2:
            raise ValueError("evaluate-image-branch takes one folder holding train/ and test/ simulated logs")
        args.json = args.json or "results/labelling_image_branch.json"
        weights = {name: Path(args.out) / f"classifier-{name}.pt" for name in MODELS}
        check_outputs([*weights.values(), Path(args.json)], [Path(args.log[1])], args.force,
                      checkpoints=weights.values())
        with ExitStack() as stack:  # every file replaced only once all of them are written
            staged = {name: stack.enter_context(atomic_output(path)) for name, path in weights.items()}
            results = evaluate(Path(args.log[1]), staged, epochs=args.epochs, seed=args.seed)
            write_results(results, stack.enter_context(atomic_output(Path(args.json))))
        print(json.dumps({k: results[k] for k in ("3d", "3d+2d")}, indent=1))
        print(f"wrote {args.json}")
        if args.readme:
            write_section(Path(args.readme), results)
            print(f"updated {args.readme}")
        return
    from .output import atomic_folder, copy_bag_with_markers, forecast_tracks, track_markers, write_result
    from .pipeline import loss_warnings

    if len(args.log) != 1:
        raise ValueError(f"give one bag (or log folder) to label, got {len(args.log)}: run agcnn label once per bag")
    source = Path(args.log[0])
    bag = _bag_dir(source)
    topics = load_topics(args.topics)
    out = Path(args.out)
    if args.forecast_model and not args.bag:
        raise ValueError("--forecast-model draws into the bag copy: give --bag too")
    detector = None
    if args.detector:
        from .detector import DetectorConfig, OnnxDetector

        detector = OnnxDetector(args.detector, DetectorConfig(score=args.detector_score, iou=args.detector_iou,
                                                              person_class=args.person_class,
                                                              layout=args.detector_layout))
    with atomic_folder(out, [source], args.force) as folder:
        result = label_bag(bag, topics, config, args.weights, detector=detector)
        summary = write_result(folder, source.resolve().name, result, config.rate_hz, args.name)  # `label .` too
        if args.bag:
            forecasts = forecast_tracks(result.rows, config.rate_hz, args.forecast_model) if args.forecast_model else None
            copy_bag_with_markers(bag, folder / "bag", topics.tracks,
                                  track_markers(result.rows, result.first_ns, config.rate_hz, result.world_frame,
                                                forecasts=forecasts, ground=result.ground_height))
    print(f"wrote {out}: {summary['counts']['tracks']} tracks, {summary['counts']['track_points']} points, "
          f"{summary['counts']['rejected']} rejected detections, {summary['sweeps_per_cpu_second']:.1f} sweeps per CPU second")
    for warning in loss_warnings(summary["counts"], len(topics.cameras)):
        print(f"agcnn label: warning: {warning}", file=sys.stderr)
    empty = [phase for phase, rows in summary["phase_rows"].items() if not rows]
    if empty:
        print(f"agcnn label: warning: no walk starts in the {' or '.join(empty)} part of this log (a track stays in "
              "the part where it starts, so no walk is in two parts): label longer or more logs before training on "
              "it", file=sys.stderr)


def experiment_labelling(args: argparse.Namespace) -> None:
    from ..files import write_text_atomic
    from .experiment import run_experiment

    part = getattr(args, "part", "all")
    results = run_experiment(Path(args.data or "data/labelling"), Path(args.out), epochs=args.epochs,
                             seeds=tuple(args.train_seeds), part=part)
    path = Path(args.json)
    if part != "all" and path.exists():  # one part updates its keys of an earlier run's results
        results = {**json.loads(path.read_text()), **results}
    write_text_atomic(path, json.dumps(results, indent=1) + "\n")
    print(f"wrote {path}")
