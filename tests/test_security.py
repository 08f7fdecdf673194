"""Untrusted checkpoints: no code runs on load, names cannot be hijacked, weights and config are verified."""

import ast
import math
import os
import re

import pytest
import torch
from conftest import REPO, write_rows

from agcnn.checkpoint import (
    DEFAULT_MODEL,
    PRETRAINED_DIR,
    CheckpointError,
    load_checkpoint,
    read_checkpoint,
    resolve_checkpoint,
    save_atomic,
    upgrade_checkpoint,
    weights_digest,
)
from agcnn.cli import main
from agcnn.data import SPLITS
from agcnn.model import AttentionalGCNN, ModelConfig
from agcnn.predictor import Predictor


class Payload:
    """Unpickling this calls open(marker, "w"): the file appears only if pickle code runs."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.fixture
def evil(tmp_path):
    """A checkpoint-shaped file whose unpickling would create ``marker``; returns (path, marker)."""
    marker = tmp_path / "PWNED"
    model = AttentionalGCNN(ModelConfig())
    path = tmp_path / "evil.pt"
    torch.save({"model_config": model.config.to_dict(), "model": model.state_dict(), "extra": Payload(marker)}, path)
    return path, marker


def _one_error_line(capsys, command: str) -> str:
    """The one error line on stderr; anything else there must be a one-line warning of the same command."""
    err = capsys.readouterr().err.strip().splitlines()
    errors = [line for line in err if not line.startswith(f"agcnn {command}: warning: ")]
    assert len(errors) == 1 and errors[0].startswith(f"agcnn {command}: error: "), err
    return errors[0]


def test_the_payload_really_runs_under_plain_pickle(evil):
    path, marker = evil  # the test's premise: a weights_only=False load would execute it
    torch.load(path, weights_only=False)
    assert marker.exists()


def test_python_api_refuses_a_malicious_checkpoint(evil):
    path, marker = evil
    with pytest.raises(CheckpointError, match="refused: it holds Python objects"):
        Predictor.from_checkpoint(path)
    with pytest.raises(CheckpointError, match="refused"):
        load_checkpoint(path)
    assert not marker.exists()


@pytest.mark.parametrize("command", [
    ["info", "--model", "{evil}"],
    ["info", "--checkpoint", "{evil}"],  # the old spelling, kept as a hidden alias
    ["predict", "--model", "{evil}", "--out", "{tmp}/pred"],
    ["export", "--model", "{evil}", "--out", "{tmp}/m.onnx"],
])
def test_cli_refuses_a_malicious_checkpoint(evil, tmp_path, capsys, command):
    path, marker = evil
    argv = [a.format(evil=path, tmp=tmp_path) for a in command]
    assert main(argv) == 2
    assert "refused" in _one_error_line(capsys, command[0])
    assert not marker.exists() and not list(tmp_path.glob("pred*")) and not (tmp_path / "m.onnx").exists()


def test_evaluate_refuses_a_malicious_model_in_the_folder(evil, tmp_path, data_root, capsys):
    path, marker = evil
    models = tmp_path / "models"
    models.mkdir()
    os.replace(path, models / "zara1-probabilistic.pt")
    assert main(["evaluate", "--data", str(data_root), "--splits", "zara1", "--models", str(models), "--seeds", "0"]) == 2
    assert "refused" in _one_error_line(capsys, "evaluate")
    assert not marker.exists()


def test_train_resume_refuses_a_planted_last_pt(evil, tmp_path, data_root, capsys):
    path, marker = evil
    run = tmp_path / "runs" / "zara1-probabilistic" / "main"
    run.mkdir(parents=True)
    os.replace(path, run / "last.pt")
    assert main(["train", "--data", str(data_root), "--splits", "zara1", "--epochs", "1", "--limit-scenes", "8",
                 "--out", str(tmp_path / "runs")]) == 2
    assert "last.pt: refused" in _one_error_line(capsys, "train")
    assert not marker.exists()


def test_torch_load_is_called_once_in_the_package_weights_only():
    calls = []
    for path in sorted((REPO / "src").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and ast.unparse(node.func) == "torch.load":
                calls.append((path.relative_to(REPO / "src").as_posix(), node.lineno,
                              {k.arg: ast.unparse(k.value) for k in node.keywords}.get("weights_only")))
    assert [(file, weights_only) for file, _, weights_only in calls] == [("agcnn/checkpoint.py", "True")], \
        f"every load must go through agcnn.checkpoint.read_checkpoint: {calls}"


def test_shipped_models_load_weights_only_with_digest_and_time_step():
    names = sorted(p.stem for p in PRETRAINED_DIR.glob("*.pt"))
    eth_ucy = [n for n in names if n.split("-")[0] in SPLITS]
    kinds = ("probabilistic", "deterministic", "equivariant-probabilistic", "equivariant-deterministic",
             "stgcnn-probabilistic", "equivariant-probabilistic-position-nll")
    assert {f"{split}-{kind}" for split in SPLITS for kind in kinds} <= set(eth_ucy)  # the 30 migrated ones
    for name in names:
        blob = torch.load(PRETRAINED_DIR / f"{name}.pt", map_location="cpu", weights_only=True)
        assert blob["weights_sha256"] == weights_digest(blob["model"])
        assert blob["time_step"] == (0.4 if name in eth_ucy else 0.1)  # ETH/UCY at 2.5 Hz, on-vehicle at 10 Hz
        load_checkpoint(name)


def test_a_file_in_the_working_directory_cannot_replace_a_shipped_model(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    impostor = AttentionalGCNN(ModelConfig(head="deterministic"))
    save_atomic({"model_config": impostor.config.to_dict(), "model": impostor.state_dict()}, tmp_path / DEFAULT_MODEL)
    assert resolve_checkpoint(DEFAULT_MODEL) == PRETRAINED_DIR / f"{DEFAULT_MODEL}.pt"
    assert load_checkpoint(DEFAULT_MODEL)[0].config.head == "probabilistic"
    assert resolve_checkpoint(f"./{DEFAULT_MODEL}").resolve() == tmp_path / DEFAULT_MODEL  # a path must look like one
    for name in ("..", "x..y", "-rf", "zara1 probabilistic", "no-such-model"):
        with pytest.raises(FileNotFoundError, match="no shipped model named"):
            resolve_checkpoint(name)
    with pytest.raises(FileNotFoundError, match="no checkpoint file"):  # '../../x' is a path, and not a file
        resolve_checkpoint("../../pretrained/zara1-probabilistic")


def _saved(tmp_path, name="m.pt", **config):
    model = AttentionalGCNN(ModelConfig())
    path = tmp_path / name
    save_atomic({"model_config": {**model.config.to_dict(), **config}, "model": model.state_dict()}, path)
    return path


def test_modified_weights_or_a_missing_digest_are_refused(tmp_path):
    path = _saved(tmp_path)
    blob = torch.load(path, weights_only=True)
    blob["model"]["txpcnn.output.bias"][0] += 1e-3  # one weight changed, digest kept
    torch.save(blob, path)
    with pytest.raises(CheckpointError, match="do not match their weights_sha256"):
        load_checkpoint(path)

    del blob["weights_sha256"]  # an old checkpoint: refused until the user vouches for it
    torch.save(blob, path)
    with pytest.raises(CheckpointError, match="upgrade-checkpoint"):
        load_checkpoint(path)
    assert main(["upgrade-checkpoint", str(path), "--time-step", "0.1"]) == 0
    model, meta = load_checkpoint(path)
    assert meta["time_step"] == 0.1
    assert main(["upgrade-checkpoint", str(path), "--time-step", "0.1"]) == 0  # the same value again: a no-op
    with pytest.raises(CheckpointError, match=r"already records time_step 0\.1; upgrade-checkpoint only adds"):
        upgrade_checkpoint(path, time_step=0.4)  # before: silently replaced, and every forecast mistimed
    assert load_checkpoint(path)[1]["time_step"] == 0.1
    fresh = tmp_path / "fresh.pt"  # lacks a time step: would take 0.4, but the other file is refused first
    blob_fresh = read_checkpoint(path)
    del blob_fresh["time_step"]
    torch.save(blob_fresh, fresh)
    before = fresh.read_bytes()
    assert main(["upgrade-checkpoint", str(fresh), str(path), "--time-step", "0.4"]) == 2
    assert fresh.read_bytes() == before  # every file is checked before the first is rewritten
    assert torch.equal(model.state_dict()["txpcnn.output.bias"], blob["model"]["txpcnn.output.bias"])
    with pytest.raises(CheckpointError, match="do not match"):  # upgrading never launders a tampered file
        tampered = read_checkpoint(path)
        tampered["model"]["txpcnn.output.bias"][0] += 1.0
        torch.save(tampered, path)
        upgrade_checkpoint(path)


@pytest.mark.parametrize("field, value, message", [
    ("step_correlation", 1.0, r"step_correlation must be a number in \[0, 1\)"),
    ("step_correlation", -0.1, "step_correlation"),
    ("step_correlation", math.nan, "step_correlation"),
    ("step_correlation", "0.5", "step_correlation"),
    ("position_scale", [1.0] * 11, "position_scale needs 12"),
    ("position_scale", [1.0] * 11 + [math.nan], "position_scale"),
    ("position_scale", [1.0] * 11 + [math.inf], "position_scale"),
    ("position_scale", ["a"] * 12, "position_scale must be a list of numbers"),
    ("cholesky_jitter", 0.1, r"unknown field\(s\) \['cholesky_jitter'\]"),
    # each of these had failed deep inside torch (TypeError), loaded as something else, or failed at the first forecast
    ("obs_len", "8", "obs_len must be an integer from 2"),
    ("obs_len", 8.0, "obs_len must be an integer"),
    ("pred_len", True, "pred_len must be an integer"),
    ("kernel_size", 4, "kernel_size must be odd"),
    ("txp_layers", 10**12, "txp_layers must be an integer from 1 to 1000"),
    ("dropout", "x", r"dropout must be a number in \[0, 1\)"),
    ("velocity_prior", "no", "velocity_prior must be true or false"),
    ("equivariant", 1, "equivariant must be true or false"),
    ("graph_kernel", "bogus", "graph_kernel must be one of"),
    ("normalisation", "bogus", "normalisation must be one of"),
])
def test_a_bad_config_is_refused_naming_the_field(tmp_path, field, value, message):
    path = _saved(tmp_path, **{field: value})
    with pytest.raises(CheckpointError, match=message):
        load_checkpoint(path)


def test_weights_of_the_wrong_shape_are_one_clear_error(tmp_path, capsys):
    path = _saved(tmp_path, obs_len=6)
    with pytest.raises(CheckpointError, match="weights do not fit its model_config"):
        load_checkpoint(path)
    assert main(["info", "--model", str(path)]) == 2
    assert "size mismatch" in _one_error_line(capsys, "info")


def test_malformed_fields_are_one_clear_error_naming_file_and_field(tmp_path, capsys):
    """Weights that are not named dense CPU tensors, config keys that are not names, a time step that is not a
    number: each one line naming the file and the field (before, AttributeError or TypeError from deep inside)."""
    blob = torch.load(PRETRAINED_DIR / f"{DEFAULT_MODEL}.pt", weights_only=True)
    weights = blob["model"]
    cases = {
        "text.pt": ({**blob, "model": {**weights, "extra": "a string"}}, "'model' entry 'extra' is a str"),
        "int_key.pt": ({**blob, "model": {**weights, 3: next(iter(weights.values()))}}, "'model' has a key 3"),
        "meta.pt": ({**blob, "model": {**weights, "m": torch.zeros(2, device="meta")}},
                    "'model' entry 'm' is a torch.strided tensor on meta"),
        "sparse.pt": ({**blob, "model": {**weights, "s": torch.eye(2).to_sparse()}},
                      "'model' entry 's' is a torch.sparse_coo tensor"),
        "config_keys.pt": ({**blob, "model_config": {1: 2, "zz": 3}}, "model_config has field names that are not"),
        "time_step.pt": ({**blob, "time_step": "fast"}, "time_step must be a positive finite number of seconds"),
        "time_step_zero.pt": ({**blob, "time_step": 0.0}, "time_step must be a positive finite number"),
    }
    for name, (content, says) in cases.items():
        torch.save(content, tmp_path / name)
        with pytest.raises(CheckpointError, match=re.escape(f"{tmp_path / name}: {says}")):
            load_checkpoint(tmp_path / name)
        assert main(["info", "--model", str(tmp_path / name)]) == 2
        assert says in _one_error_line(capsys, "info")


def test_truncated_and_non_checkpoint_files_are_one_clear_error(tmp_path, capsys):
    source = (PRETRAINED_DIR / f"{DEFAULT_MODEL}.pt").read_bytes()
    for name, payload in (("cut.pt", source[: len(source) // 2]), ("empty.pt", b""), ("text.pt", b"hello")):
        (tmp_path / name).write_bytes(payload)
        assert main(["predict", "--model", str(tmp_path / name), "--out", str(tmp_path / "p")]) == 2
        assert f"{name}: not a readable checkpoint" in _one_error_line(capsys, "predict")


def test_resume_refuses_other_data(tmp_path):
    from agcnn.train import TrainConfig, train

    def write_split(shift: float) -> None:
        for phase in ("train", "val"):
            write_rows(tmp_path / "data" / "zara1" / phase / "a.txt",
                       [(10 * f, p, 0.4 * f + shift, p) for f in range(30) for p in (1, 2, 3)])

    config = TrainConfig(split="zara1", epochs=1, batch_size=4)
    write_split(0.0)
    train(config, tmp_path / "data", tmp_path / "run", progress=False)
    write_split(0.5)  # the same file names, other positions
    with pytest.raises(ValueError, match=r"last\.pt was trained on other data"):
        train(config, tmp_path / "data", tmp_path / "run", progress=False)
    write_split(0.0)
    longer = TrainConfig(split="zara1", epochs=2, batch_size=4, model=ModelConfig(width=8))
    with pytest.raises(ValueError, match=r"another configuration \(epochs: 1 → 2, model\.width: 5 → 8\); use a new"):
        train(longer, tmp_path / "data", tmp_path / "run", progress=False)


def test_calibrated_and_upgraded_checkpoints_record_the_time_step(tmp_path):
    from agcnn.checkpoint import save_calibrated
    from agcnn.evaluate import with_calibration

    source = _saved(tmp_path, "best.pt")
    model, _ = load_checkpoint(source)
    save_calibrated(with_calibration(model, step_correlation=0.5), source, tmp_path / "recalibrated.pt", time_step=0.1)
    calibrated, meta = load_checkpoint(tmp_path / "recalibrated.pt")
    assert meta["time_step"] == 0.1 and calibrated.config.step_correlation == 0.5
    assert meta["weights_sha256"] == weights_digest(model.state_dict())  # the same weights
    assert upgrade_checkpoint(source, time_step=0.1)["time_step"] == 0.1


def test_a_file_that_is_no_checkpoint_is_not_called_unsafe(tmp_path, capsys):
    for name, payload in (("scene.txt", b"0 1 2.5 3.0\n"), ("model.onnx", b"\x08\x07\x12\x04test")):
        (tmp_path / name).write_bytes(payload)
        with pytest.raises(CheckpointError, match=r"not a readable checkpoint \(not written by torch\.save"):
            load_checkpoint(tmp_path / name)
        assert main(["info", "--model", str(tmp_path / name)]) == 2
        line = _one_error_line(capsys, "info")
        assert f"{name}: not a readable checkpoint" in line and "run code" not in line


def test_info_prints_metadata_lists_that_mix_dicts_and_numbers(tmp_path, capsys):
    blob = read_checkpoint(PRETRAINED_DIR / f"{DEFAULT_MODEL}.pt")
    save_atomic({**blob, "history": [{"epoch": 1}, 2], "runs": [{"seed": 0}, {"seed": 1}]}, tmp_path / "meta.pt")
    assert main(["info", "--model", str(tmp_path / "meta.pt")]) == 0  # before: AttributeError: 'int' ... 'items'
    out = capsys.readouterr().out
    assert re.search(r"^history +\{'epoch': 1\} 2$", out, re.M) and re.search(r"^runs\[1\]\.seed +1$", out, re.M)
