import argparse
import json
import re
import shutil
import subprocess
import sys
import urllib.error

import numpy as np
import pytest
import torch
from conftest import write_rows

from agcnn.checkpoint import resolve_checkpoint
from agcnn.cli import TORCH_THREADS, build_parser, main


def test_train_evaluate_predict_end_to_end(tmp_path, data_root, capsys):
    runs, ship = tmp_path / "runs", tmp_path / "ship"
    ship.mkdir()
    earlier = ship / "zara1-deterministic.pt"  # an earlier model of that name: --ship-to replaces it
    shutil.copyfile(resolve_checkpoint("zara1-deterministic"), earlier)
    assert main(["train", "--data", str(data_root), "--splits", "zara1", "--head", "deterministic", "--epochs", "2",
                 "--alpha", "0.5", "1.0", "--alpha-epochs", "1", "--limit-scenes", "64", "--out", str(runs),
                 "--threads", "1", "--ship-to", str(ship)]) == 0
    final = runs / "zara1-deterministic" / "final.pt"
    assert final.exists() and earlier.read_bytes() == final.read_bytes()
    meta = torch.load(final, weights_only=True)
    assert meta["time_step"] == 0.4 and len(meta["weights_sha256"]) == 64  # what streaming and loading rely on
    assert meta["threads"] == 1  # the numbers depend on it: a rerun needs the same count
    printed = capsys.readouterr()  # runs side by side (make pretrained) print and draw bars that name their model
    assert re.search(r"^zara1/deterministic: α=0\.5: val ADE/FDE \d", printed.out, re.M)
    assert "zara1/deterministic α=1:" in printed.err and "zara1/deterministic:" in printed.err
    assert main(["info", "--model", str(final)]) == 0
    out = capsys.readouterr().out
    assert re.search(r"^parameters +7563$", out, re.M) and re.search(r"^time_step +0\.4$", out, re.M)
    assert re.search(r"^alpha_search\[1\]\.alpha +1$", out, re.M)  # the α search is recorded, one row per field
    assert "{" not in out  # a table, not JSON

    table = tmp_path / "table.json"
    assert main(["evaluate", "--data", str(data_root), "--splits", "zara1", "--models", str(runs),
                 "--seeds", "0", "--json", str(table)]) == 0
    results = json.loads(table.read_text())
    rows = results["splits"]["zara1"]
    assert {"linear", "cv", "cv-sampled", "deterministic"} <= set(rows)
    assert rows["cv"]["ade"] == pytest.approx(0.43, abs=0.01)  # constant velocity on zara1
    assert "| Ours, deterministic |" in capsys.readouterr().out
    before = final.read_bytes()  # --json over the checkpoint just evaluated: refused before any work
    assert main(["evaluate", "--data", str(data_root), "--splits", "zara1", "--models", str(runs),
                 "--seeds", "0", "--json", str(final)]) == 2
    assert "is not a JSON file (an earlier result); refusing to replace it" in capsys.readouterr().err
    assert final.read_bytes() == before

    # 8 observed + 12 future frames for pedestrians 1 and 2; pedestrian 3 leaves after frame 150: it is
    # forecast, and said to be unscored, and the others are scored
    rows_in = [(10 * f, p, 0.4 * f, p + 0.01 * f) for f in range(20) for p in (1, 2, 3) if p != 3 or f <= 15]
    scene = write_rows(tmp_path / "scene.txt", rows_in)
    prefix = tmp_path / "pred"
    capsys.readouterr()
    assert main(["predict", "--input", str(scene), "--start-frame", "0", "--model", str(final),
                 "--out", str(prefix)]) == 0
    assert "not scored (not in all 12 forecast frames): pedestrian(s) 3" in capsys.readouterr().out
    summary = json.loads(prefix.with_suffix(".json").read_text())
    assert summary["ped_ids"] == [1.0, 2.0, 3.0] and len(summary["point"][0]) == 12
    assert summary["scored_ped_ids"] == [1.0, 2.0] and summary["unscored_ped_ids"] == [3.0]
    assert summary["frames"][0] == 80.0
    f = np.arange(8, 20)
    truth = np.stack([np.stack([0.4 * f, p + 0.01 * f], 1) for p in (1, 2)])  # (2, 12, 2)
    errors = np.linalg.norm(np.asarray(summary["point"])[:2] - truth, axis=-1)
    assert summary["ade"] == pytest.approx(errors.mean()) and summary["fde"] == pytest.approx(errors[:, -1].mean())
    assert prefix.with_suffix(".png").stat().st_size > 10_000
    assert prefix.with_suffix(".csv").read_text().startswith("frame,ped_id,x,y,sample")


def test_predict_demo_with_shipped_model_or_clear_error(tmp_path, capsys):
    code = main(["predict", "--model", "no-such-model", "--out", str(tmp_path / "x")])
    assert code == 2
    line = _one_error_line(capsys, "predict")
    assert "no shipped model named 'no-such-model'" in line and "'agcnn models' lists all" in line
    assert main(["info", "--model", "zara1-heading-probabilistc"]) == 2  # a typo gets the names it is near
    line = _one_error_line(capsys, "info")
    assert "did you mean zara1-heading-probabilistic" in line and "eth-probabilistic" not in line


def test_bad_data_is_reported_not_raised(tmp_path, capsys):
    write_rows(tmp_path / "zara1" / "train" / "a.txt", [(0, 1, 0.0, "oops")])
    assert main(["info", "--data", str(tmp_path), "--splits", "zara1"]) == 2
    assert "a.txt:1: not a number" in _one_error_line(capsys, "info")


def test_export_onnx_cli_runs_with_any_number_of_pedestrians(tmp_path, data_root):
    import numpy as np
    import torch

    from agcnn.checkpoint import save_atomic
    from agcnn.export import OnnxForecaster
    from agcnn.model import AttentionalGCNN, ModelConfig

    model = AttentionalGCNN(ModelConfig())
    ckpt = tmp_path / "m.pt"
    save_atomic({"model_config": model.config.to_dict(), "model": model.state_dict()}, ckpt)
    out = tmp_path / "m.onnx"
    assert main(["export", "--format", "onnx", "--model", str(ckpt), "--out", str(out)]) == 0
    session = OnnxForecaster(out)
    for n in (1, 2, 9):
        path, samples, raw = session.run(np.zeros((n, 8, 2), np.float32), np.zeros((5, 12, n, 2), np.float32))
        assert path.shape == (n, 12, 2) and samples.shape == (5, n, 12, 2) and raw.shape == (12, n, 5)
        assert np.isfinite(samples).all()
        assert torch.allclose(torch.from_numpy(samples[0]), torch.from_numpy(path), atol=1e-5)  # zero noise = mean


def test_velocity_window_experiment_writes_the_study(tmp_path, data_root, capsys):
    from conftest import REPO

    out = tmp_path / "velocity_window.json"
    assert main(["experiment", "velocity-window", "--data", str(data_root), "--json", str(out)]) == 0
    study = json.loads(out.read_text())
    assert "| k chosen on validation |" in capsys.readouterr().out
    # window 1 is the constant-velocity baseline of Table 1 (the committed results)
    table_cv = json.loads((REPO / "results" / "eth_ucy.json").read_text())["average"]["cv"]
    assert study["average"]["window 1"] == pytest.approx({"ade": table_cv["ade"], "fde": table_cv["fde"]})
    # the README's reading: validation picks the last step on every split; only the test oracle does better
    assert {s: r["window"]["chosen on validation"] for s, r in study["splits"].items()} == dict.fromkeys(study["splits"], 1)
    assert study["average"]["best on test"]["fde"] < study["average"]["window 1"]["fde"]


def _one_error_line(capsys, command: str) -> str:
    """The one error line on stderr; anything else there must be a one-line warning of the same command."""
    err = capsys.readouterr().err.strip().splitlines()
    errors = [line for line in err if not line.startswith(f"agcnn {command}: warning: ")]
    assert len(errors) == 1 and errors[0].startswith(f"agcnn {command}: error: "), err
    return errors[0]


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    action = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def test_help_shows_every_default():
    for name, parser in _subparsers().items():
        text = "".join(parser.format_help().split())  # help is wrapped, also at hyphens
        for action in parser._actions:
            if action.help == argparse.SUPPRESS or action.default == argparse.SUPPRESS or not action.option_strings:
                continue
            if isinstance(action, argparse._HelpAction):
                continue
            assert action.help, f"agcnn {name} {action.option_strings[0]} has no help"
            assert "".join(action.help.split()) + "(default:" in text, (name, action.option_strings)


def test_one_name_for_one_thing():
    for name, parser in _subparsers().items():
        options = {o for a in parser._actions if a.help != argparse.SUPPRESS for o in a.option_strings}
        assert "--checkpoint" not in options and "--split" not in options, name
    assert {n for n, p in _subparsers().items() if "--model" in p._option_string_actions} >= {"info", "predict", "export"}


@pytest.mark.parametrize("argv, fragment", [
    (["predict", "--samples", "-3"], "argument --samples: must lie in [1, ∞), got -3"),
    (["evaluate", "--samples", "0"], "argument --samples: must lie in [1, ∞)"),
    (["evaluate", "--frame-stride", "0"], "argument --frame-stride: must lie in [1, ∞)"),
    (["evaluate", "--frame-stride", "2.5"], "argument --frame-stride: not an integer: '2.5'"),
    (["train", "--epochs", "two"], "argument --epochs: not an integer: 'two'"),
    (["vehicle-view", "--dropout", "1.5"], "argument --dropout: must lie in [0, 1)"),
    (["benchmark", "--splits", "zara1,eth"], "this command takes one split"),
])
def test_bad_arguments_are_one_line(capsys, argv, fragment):
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    assert fragment in _one_error_line(capsys, argv[0])


def test_evaluate_with_a_missing_models_folder_fails(tmp_path, data_root, capsys):
    for folder in (tmp_path / "missing", tmp_path):  # absent, or holding no model of the split
        assert main(["evaluate", "--data", str(data_root), "--splits", "zara1", "--models", str(folder),
                     "--seeds", "0", "--json", str(tmp_path / "t.json")]) == 2
        assert f"--models {folder}" in _one_error_line(capsys, "evaluate")
    assert not (tmp_path / "t.json").exists()


def test_evaluate_refuses_a_model_of_another_split(tmp_path, data_root, capsys):
    import shutil

    from agcnn.checkpoint import PRETRAINED_DIR

    shutil.copy(PRETRAINED_DIR / "zara1-probabilistic.pt", tmp_path / "eth-probabilistic.pt")  # zara1's holds eth
    assert main(["evaluate", "--data", str(data_root), "--splits", "eth", "--models", str(tmp_path), "--no-baselines",
                 "--seeds", "0", "--json", str(tmp_path / "t.json")]) == 2
    line = _one_error_line(capsys, "evaluate")
    assert "eth-probabilistic.pt: trained on the zara1 split, scored here as eth" in line and "leak" in line
    assert not (tmp_path / "t.json").exists()


def test_download_offline_is_one_line(tmp_path, monkeypatch, capsys):
    def offline(*args, **kwargs):
        raise urllib.error.URLError("[Errno -3] Temporary failure in name resolution")

    monkeypatch.setattr("urllib.request.urlopen", offline)
    assert main(["download", "--out", str(tmp_path / "d")]) == 2
    line = _one_error_line(capsys, "download")
    assert "Temporary failure in name resolution" in line and "--archive" in line
    assert not (tmp_path / "d").exists()


def test_export_without_onnx_is_one_line(tmp_path, monkeypatch, capsys):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "onnx" else real(name, *a))
    assert main(["export", "--out", str(tmp_path / "m.onnx")]) == 2
    assert "pip install onnx" in _one_error_line(capsys, "export")


@pytest.mark.parametrize("argv", [["models"], ["info", "--model", "zara1-probabilistic"]])
def test_a_closed_pipe_ends_quietly(argv):
    process = subprocess.Popen([sys.executable, "-m", "agcnn.cli", *argv], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE)
    process.stdout.close()  # the reader is gone before anything is printed, as `agcnn info | head -0`
    _, err = process.communicate(timeout=120)
    assert process.returncode == 141 and err.decode() == ""


def test_models_lists_every_shipped_model_with_test_metrics(capsys):
    from agcnn.checkpoint import PRETRAINED_DIR, load_checkpoint

    assert main(["models"]) == 0
    lines = capsys.readouterr().out.splitlines()
    rows = {line.split()[0]: line.split() for line in lines[3:]}
    assert set(rows) == {p.stem for p in PRETRAINED_DIR.glob("*.pt")}
    meta = load_checkpoint("zara1-probabilistic")[1]
    row = rows["zara1-probabilistic"]
    assert row[1:3] == ["probabilistic", "npa"] and f"{meta['test']['ade']:.2f}/{meta['test']['fde']:.2f}" in row
    assert f"{meta['test']['bon_ped_ade']:.2f}/{meta['test']['bon_ped_fde']:.2f}" in row and "0.4" in row
    heading, meta = rows["zara1-heading-probabilistic"], load_checkpoint("zara1-heading-probabilistic")[1]
    assert heading[4:7] == ["positions", "NLL", "design"]  # trained on position NLL, samples its fitted design
    assert heading[7] == "{:.3f}/{:.2f}".format(*load_checkpoint("zara1-heading-probabilistic")[0].config.position_tail)
    assert rows["zara1-equivariant-probabilistic"][7] == "–"  # no tail
    assert heading[-1] == f"{meta['test']['position_nll']:.2f}"


def test_train_on_a_labelled_dataset_folder_keeps_its_frame_rate_and_lengths(tmp_path, capsys):
    """What ``agcnn label`` writes (``DIR/labels/{train,val,test}``, 10 Hz) trains with ``agcnn train``: the
    checkpoint records the data's time step and the on-vehicle lengths; without --time-step it is refused."""
    data = tmp_path / "out"
    for phase in ("train", "val", "test"):  # a lone walker at 1.2 m/s, 30 frames at 10 Hz
        write_rows(data / "labels" / phase / "log.txt", [(f, 7, 0.12 * f, 1.0) for f in range(30)])
    runs = tmp_path / "runs"
    args = ["train", "--data", str(data), "--splits", "labels", "--obs-len", "4", "--pred-len", "12",
            "--min-peds", "1", "--epochs", "1", "--out", str(runs)]
    assert main(args) == 2
    assert "--time-step is needed for the dataset 'labels'" in capsys.readouterr().err
    assert main([*args, "--time-step", "0.1"]) == 0
    meta = torch.load(runs / "labels-probabilistic" / "final.pt", weights_only=True)
    assert meta["time_step"] == 0.1 and meta["train_config"]["min_peds"] == 1
    assert (meta["model_config"]["obs_len"], meta["model_config"]["pred_len"]) == (4, 12)
    with pytest.raises(SystemExit) as exit_:  # a path, not a folder name under --data
        main(["train", "--data", str(data), "--splits", "../labels", "--time-step", "0.1"])
    assert exit_.value.code == 2 and "folder names under --data" in capsys.readouterr().err


def test_evaluate_on_the_validation_split_scores_what_selection_sees(tmp_path, data_root):
    """``--phase val``: the same numbers as evaluating the model on the validation scenes directly."""
    from agcnn.checkpoint import load_checkpoint
    from agcnn.data import load_split
    from agcnn.evaluate import evaluate, network_forecaster

    runs = tmp_path / "runs"
    torch.set_num_threads(TORCH_THREADS + 1)  # what an earlier command of this process may have left
    assert main(["train", "--data", str(data_root), "--splits", "zara1", "--head", "deterministic", "--epochs", "1",
                 "--alpha", "0.5", "--limit-scenes", "32", "--out", str(runs)]) == 0
    assert torch.load(runs / "zara1-deterministic" / "final.pt", weights_only=True)["threads"] == TORCH_THREADS
    table = tmp_path / "val.json"
    assert main(["evaluate", "--data", str(data_root), "--splits", "zara1", "--models", str(runs), "--seeds", "0",
                 "--no-baselines", "--phase", "val", "--json", str(table)]) == 0
    results = json.loads(table.read_text())
    model, _ = load_checkpoint(runs / "zara1-deterministic" / "final.pt")
    direct = evaluate(network_forecaster(model), load_split(data_root, "zara1", "val"), seeds=(0,))
    assert results["protocol"]["phase"] == "val"
    assert results["splits"]["zara1"]["deterministic"]["ade"] == pytest.approx(direct["ade"], rel=1e-9)
    assert results["splits"]["zara1"]["deterministic"]["ade"] != pytest.approx(
        evaluate(network_forecaster(model), load_split(data_root, "zara1", "test"), seeds=(0,))["ade"], rel=1e-3)


def test_experiment_flags_that_do_not_apply_are_refused(tmp_path, capsys):
    assert main(["experiment", "labelling", "--data", str(tmp_path), "--seed", "3"]) == 2
    assert "--train-seeds" in capsys.readouterr().err
    assert main(["train", "--data", str(tmp_path), "--splits", "zara", "--time-step", "0.4"]) == 2
    err = capsys.readouterr().err
    assert "no dataset folder" in err and "zara1" in err  # a typo of an ETH/UCY name, not a request for --time-step
    assert main(["train", "--data", str(tmp_path), "--splits", "zara1", "--alpha", "0.3", "0.7"]) == 2  # was ignored
    assert "--alpha weighs the deterministic head's L_cde" in capsys.readouterr().err


def _one_split_folder(folder):
    """A split whose train, val and test phases hold the same four walkers, for the post-training fit commands."""
    from conftest import write_rows

    rows = [(f * 10, p, 0.4 * f * (1 + 0.1 * p), 0.5 * p + 0.02 * (f % 3)) for f in range(30) for p in range(4)]
    for phase in ("train", "val", "test"):
        write_rows(folder / phase / "a.txt", rows)


def test_fit_design_writes_a_design_model_and_refuses_to_overwrite(tmp_path, capsys):
    import torch

    from agcnn.checkpoint import load_checkpoint, save_atomic
    from agcnn.model import AttentionalGCNN, ModelConfig

    _one_split_folder(tmp_path / "data" / "s")
    model = AttentionalGCNN(ModelConfig(equivariant=True, frame="heading", uncertainty="positions", sampler="quantized",
                                        width=8)).eval()
    source = tmp_path / "s-heading-probabilistic.pt"
    save_atomic({"model_config": model.config.to_dict(), "model": model.state_dict(),
                 "train_config": {"split": "s", "min_peds": 2}}, source)
    argv = ["fit-design", str(source), "--data", str(tmp_path / "data"), "--out", str(tmp_path / "out"),
            "--json", str(tmp_path / "fit.json")]
    assert main(argv) == 0
    fitted, blob = load_checkpoint(tmp_path / "out" / source.name)
    assert fitted.config.sampler == "design" and len(fitted.config.sample_design) == 20
    assert blob["design_fit"]["fit"]["train_bon_ped_ade_after"] <= blob["design_fit"]["fit"]["train_bon_ped_ade_before"]
    assert torch.equal(fitted.state_dict()["txpcnn.output.weight"], model.state_dict()["txpcnn.output.weight"])
    capsys.readouterr()
    assert main(argv) == 2 and "exists; pass --force" in _one_error_line(capsys, "fit-design")
    assert main([*argv[:-2], "--in-place"]) == 2 and "--in-place" in _one_error_line(capsys, "fit-design")
    twin = tmp_path / "seed1" / source.name  # a seed copy of the same name: one --out would hold both
    twin.parent.mkdir()
    twin.write_bytes(source.read_bytes())
    assert main(["fit-design", str(source), str(twin), "--data", str(tmp_path / "data"), "--out",
                 str(tmp_path / "out2")]) == 2
    assert "same file" in _one_error_line(capsys, "fit-design")
    bare = tmp_path / "bare.pt"  # no train_config: refused before any fit, naming the file
    save_atomic({"model_config": model.config.to_dict(), "model": model.state_dict()}, bare)
    assert main(["fit-design", str(source), str(bare), "--data", str(tmp_path / "data"), "--in-place"]) == 2
    assert f"{bare}: no train_config.split" in _one_error_line(capsys, "fit-design")
    assert load_checkpoint(source)[0].config.sampler == "quantized"  # the first file was not rewritten either
    link = tmp_path / "link.pt"
    link.symlink_to(source)
    assert main(["fit-design", str(link), "--data", str(tmp_path / "data"), "--in-place"]) == 2
    assert "symbolic link" in _one_error_line(capsys, "fit-design")
    run = tmp_path / "runs" / "s-heading-probabilistic" / "final.pt"  # a run's checkpoint: named after its run folder
    run.parent.mkdir(parents=True)
    run.write_bytes(source.read_bytes())
    assert main(["fit-design", str(run), "--data", str(tmp_path / "data"), "--out", str(tmp_path / "out3")]) == 0
    assert "the quantized design → the fitted one" in capsys.readouterr().out
    assert [p.name for p in (tmp_path / "out3").iterdir()] == ["s-heading-probabilistic.pt"]  # what --models finds
    smoke = tmp_path / "smoke.pt"  # a --limit-scenes run: its fingerprints are of part of the split; said so
    save_atomic({"model_config": model.config.to_dict(), "model": model.state_dict(),
                 "train_config": {"split": "s", "min_peds": 2, "limit_scenes": 8},
                 "data_fingerprint": {"train": "0123456789abcdef"}}, smoke)
    assert main(["fit-design", str(smoke), "--data", str(tmp_path / "data"), "--out", str(tmp_path / "out4")]) == 2
    assert "it was trained with --limit-scenes 8 (a smoke test): the fits read whole splits" in _one_error_line(
        capsys, "fit-design")


def test_fit_tail_writes_a_tailed_model_and_refuses_what_has_no_density(tmp_path, capsys):

    from agcnn.checkpoint import load_checkpoint, save_atomic
    from agcnn.model import AttentionalGCNN, ModelConfig

    _one_split_folder(tmp_path / "data" / "s")
    model = AttentionalGCNN(ModelConfig(equivariant=True)).eval()
    source = tmp_path / "s-equivariant-probabilistic.pt"
    save_atomic({"model_config": model.config.to_dict(), "model": model.state_dict(),
                 "train_config": {"split": "s", "min_peds": 2}}, source)
    argv = ["fit-tail", str(source), "--data", str(tmp_path / "data"), "--out", str(tmp_path / "out"),
            "--json", str(tmp_path / "tail.json")]
    assert main(argv) == 0
    fitted, blob = load_checkpoint(tmp_path / "out" / source.name)
    weight, scale = fitted.config.position_tail
    assert 0 < weight < 1 < scale and blob["tail_fit"]["tail"] == [weight, scale]
    record = json.loads((tmp_path / "tail.json").read_text())["models"][str(tmp_path / "out" / source.name)]
    assert record["tail"] == [weight, scale] and record["split"] == "s"
    assert set(record["val_tail"]) == {"position_nll", "coverage_2sigma_worst_gap"}
    # the files of the three phases are the same here: the test result stored is the tailed model's
    assert blob["test"]["position_nll"] == pytest.approx(record["val_tail"]["position_nll"])
    assert blob["test"]["position_nll"] != pytest.approx(record["val_gaussian"]["position_nll"])
    assert load_checkpoint(source)[0].config.position_tail is None  # --out leaves the source alone
    capsys.readouterr()
    assert main(argv) == 2 and "exists; pass --force" in _one_error_line(capsys, "fit-tail")
    deterministic = tmp_path / "s-deterministic.pt"
    det = AttentionalGCNN(ModelConfig(head="deterministic")).eval()
    save_atomic({"model_config": det.config.to_dict(), "model": det.state_dict(),
                 "train_config": {"split": "s"}}, deterministic)
    assert main(["fit-tail", str(deterministic), "--data", str(tmp_path / "data"), "--in-place"]) == 2
    assert f"{deterministic}: a position tail needs a probabilistic model" in _one_error_line(capsys, "fit-tail")


def test_label_takes_one_bag_and_its_usage_says_so(tmp_path, capsys):
    assert main(["label", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "out")]) == 2
    assert "give one bag (or log folder) to label, got 2: run agcnn label once per bag" in _one_error_line(capsys, "label")
    with pytest.raises(SystemExit):
        main(["label", "--help"])
    assert capsys.readouterr().out.startswith("usage: agcnn label BAG --out DIR [options]")
    assert not (tmp_path / "out").exists()


def test_post_training_fits_check_the_data_and_every_model_before_writing(tmp_path, capsys):
    """fit-tail and fit-design fit a model only on the data it was trained on (its recorded fingerprints), refuse a
    design for a recalibrated model up front, and never let --json replace a checkpoint they write."""
    from agcnn.checkpoint import load_checkpoint, save_atomic
    from agcnn.data import load_split
    from agcnn.model import AttentionalGCNN, ModelConfig

    _one_split_folder(tmp_path / "data" / "s")
    config = ModelConfig(equivariant=True, frame="heading", uncertainty="positions", sampler="quantized", width=8)
    model = AttentionalGCNN(config).eval()
    train_print = load_split(tmp_path / "data", "s", "train").fingerprint()

    def checkpoint(name, fingerprint, **fields):
        path = tmp_path / name
        blob_config = {**model.config.to_dict(), **fields}
        save_atomic({"model_config": blob_config, "model": model.state_dict(),
                     "train_config": {"split": "s", "min_peds": 2}, "data_fingerprint": fingerprint}, path)
        return path

    other = checkpoint("s-other.pt", {"train": "0123456789abcdef"})  # trained on other files (or --limit-scenes)
    out = tmp_path / "out"
    assert main(["fit-tail", str(other), "--data", str(tmp_path / "data"), "--out", str(out)]) == 2
    message = _one_error_line(capsys, "fit-tail")
    assert f"{other}: trained on other s train data" in message and "0123456789abcdef" in message
    assert train_print in message and not out.exists()

    own = checkpoint("s-own.pt", {"train": train_print})
    scaled = checkpoint("s-scaled.pt", {"train": train_print}, position_scale=[1.5] * 12)
    assert main(["fit-design", str(own), str(scaled), "--data", str(tmp_path / "data"), "--out", str(out)]) == 2
    assert f"{scaled}: fit the design before recalibrating" in _one_error_line(capsys, "fit-design")
    assert not out.exists()  # refused before the first model's fit, not after it
    assert main(["fit-tail", str(own), "--data", str(tmp_path / "data"), "--out", str(out),
                 "--json", str(out / own.name)]) == 2
    assert "is one of the fitted checkpoints" in _one_error_line(capsys, "fit-tail")
    assert main(["fit-tail", str(own), "--data", str(tmp_path / "data"), "--out", str(out)]) == 0
    assert load_checkpoint(out / own.name)[1]["data_fingerprint"]["train"] == train_print


def test_an_experiment_without_json_writes_beside_its_runs_not_over_the_committed_results(tmp_path, data_root,
                                                                                         monkeypatch):
    monkeypatch.chdir(tmp_path)  # a results/ here would be what the default once replaced
    assert main(["experiment", "velocity-window", "--data", str(data_root), "--out", "runs/vw"]) == 0
    written = json.loads((tmp_path / "runs" / "vw" / "velocity_window.json").read_text())
    assert set(written["splits"]) == {"eth", "hotel", "univ", "zara1", "zara2"}
    assert not (tmp_path / "results").exists()


def test_predict_keeps_large_ids_exact_names_the_pedestrians_it_drops_and_times_by_the_window(tmp_path, capsys):
    """Unix-time frames and 7-digit track ids were written with 6 digits (ids 1234567 and 1234568 became one); a
    pedestrian missing from one observed frame vanished without a word; the forecast frames followed the whole
    file's median step, not the observed window's."""
    from agcnn.data import read_trajectory_file

    start = 1_700_000_000
    rows = [(start + 10 * f, p, 0.4 * f, float(p % 10)) for f in range(20) for p in (1234567, 1234568, 9)
            if not (p == 9 and f == 3)]
    scene = write_rows(tmp_path / "ids.txt", rows)
    assert main(["predict", "--input", str(scene), "--start-frame", str(start), "--samples", "2",
                 "--out", str(tmp_path / "ids")]) == 0
    assert "not forecast (missing from some of the 8 observed frames): pedestrian(s) 9" in capsys.readouterr().out
    summary = json.loads((tmp_path / "ids.json").read_text())
    assert summary["ped_ids"] == [1234567, 1234568] and summary["unforecast_ped_ids"] == [9]
    assert summary["frames"][:2] == [start + 80, start + 90]
    assert f"{start + 80},1234567," in (tmp_path / "ids.csv").read_text()
    back = read_trajectory_file(tmp_path / "ids.csv")  # agcnn predict's own CSV reads back: its point rows
    assert set(back[:, 1]) == {1234567, 1234568} and len(back) == 24

    # observed frames 0..50 at 10, then 90 and 130: the model reads 8 equal steps; said, and the forecast frames
    # follow the window's median gap (10), not the file's
    frames = [10 * f for f in range(6)] + [90, 130] + [130 + 40 * f for f in range(1, 13)]
    uneven = write_rows(tmp_path / "uneven.txt", [(fr, p, 0.4 * i, float(p)) for i, fr in enumerate(frames)
                                                  for p in (1, 2)])
    assert main(["predict", "--input", str(uneven), "--start-frame", "0", "--out", str(tmp_path / "uneven")]) == 0
    err = capsys.readouterr().err
    assert "the observed frames 0..130 are not evenly spaced (gaps 10, 10, 10, 10, 10, 40, 40)" in err
    assert json.loads((tmp_path / "uneven.json").read_text())["frames"][0] == 140

    # 10 Hz Unix-time frames written to 0.1 s: evenly spaced, though float64 rounds their gaps at 1.7e9 s
    unix = write_rows(tmp_path / "unix.txt", [(1_700_000_000 + 0.1 * f, p, 0.1 * f, float(p)) for f in range(20)
                                               for p in (1, 2)])
    assert main(["predict", "--input", str(unix), "--model", "onvehicle-probabilistic",
                 "--start-frame", "1700000000", "--out", str(tmp_path / "unix")]) == 0
    assert "not evenly spaced" not in capsys.readouterr().err


def test_predict_scores_each_forecast_frame_against_that_frame_not_the_next_one(tmp_path, capsys):
    # frame 100 is missing from the log: its truth is unknown, not frame 110's positions read one step early
    rows = [(10 * f, p, 0.4 * f, p + 0.01 * f) for f in range(21) for p in (1, 2) if f != 10]
    scene = write_rows(tmp_path / "drop.txt", rows)
    prefix = tmp_path / "drop"
    assert main(["predict", "--input", str(scene), "--start-frame", "0", "--model", "zara1-deterministic",
                 "--out", str(prefix)]) == 0
    out, err = capsys.readouterr()
    assert "drop.txt: the forecast frame(s) 100 are not in the file: their truth is unknown" in err
    assert "not scored (not in all 12 forecast frames): pedestrian(s) 1, 2" in out
    summary = json.loads(prefix.with_suffix(".json").read_text())
    assert summary["frames"][:3] == [80.0, 90.0, 100.0]
    assert summary["scored_ped_ids"] == [] and summary["unscored_ped_ids"] == [1.0, 2.0]
    whole = write_rows(tmp_path / "whole.txt", [(10 * f, p, 0.4 * f, p + 0.01 * f) for f in range(21) for p in (1, 2)])
    assert main(["predict", "--input", str(whole), "--start-frame", "0", "--model", "zara1-deterministic",
                 "--out", str(tmp_path / "whole")]) == 0
    summary = json.loads((tmp_path / "whole.json").read_text())
    f = np.arange(8, 20)
    truth = np.stack([np.stack([0.4 * f, p + 0.01 * f], 1) for p in (1, 2)])  # each frame's own row
    errors = np.linalg.norm(np.asarray(summary["point"]) - truth, axis=-1)
    assert summary["scored_ped_ids"] == [1.0, 2.0] and summary["ade"] == pytest.approx(errors.mean())
    # a jittered clock (ids within 2 of the 10-step grid) is still each frame's own row, the nearest within half a step
    jitter = [0, 0, 0, 0, 0, 0, 0, 0, 1, -2, 2, 0, -1, 1, 2, -2, 0, 1, -1, 2]
    jittered = write_rows(tmp_path / "jitter.txt", [(10 * f + jitter[f], p, 0.4 * f, p + 0.01 * f) for f in range(20)
                                                     for p in (1, 2)])
    assert main(["predict", "--input", str(jittered), "--start-frame", "0", "--model", "zara1-deterministic",
                 "--out", str(tmp_path / "jitter")]) == 0
    summary = json.loads((tmp_path / "jitter.json").read_text())
    assert summary["scored_ped_ids"] == [1.0, 2.0] and summary["ade"] == pytest.approx(errors.mean())
    capsys.readouterr()


def test_easy_mistakes_name_the_command_and_what_the_path_is(tmp_path, capsys):
    with pytest.raises(SystemExit):  # a mistyped flag: before, "agcnn: error: ... (see agcnn --help)"
        main(["train", "--epocs", "2"])
    assert "agcnn train: error: unrecognized arguments: --epocs 2 (see agcnn train --help)" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # before the command it is agcnn's own flag
        main(["--bogus", "info"])
    assert "agcnn: error: unrecognized arguments: --bogus (see agcnn --help)" in capsys.readouterr().err
    run = tmp_path / "zara1-probabilistic"
    run.mkdir()
    shutil.copy(resolve_checkpoint("zara1-probabilistic"), run / "final.pt")
    assert main(["export", "--model", str(run), "--out", str(tmp_path / "x.onnx")]) == 2
    assert "is a folder, not a checkpoint file (a run folder: pass its final.pt)" in _one_error_line(capsys, "export")
    assert main(["evaluate", "--data", str(tmp_path), "--splits", "zara1", "--models", str(run / "final.pt")]) == 2
    assert "is a file; --models takes a folder" in _one_error_line(capsys, "evaluate")
    (tmp_path / "logs").mkdir()
    (tmp_path / "logs" / "index.json").write_text("{}")
    assert main(["label", str(tmp_path / "logs"), "--out", str(tmp_path / "labels")]) == 2
    assert "a folder of logs (its index.json lists them), not one log" in _one_error_line(capsys, "label")
