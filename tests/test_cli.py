import json

import pytest
from conftest import write_rows

from agcnn.cli import main


def test_train_evaluate_predict_end_to_end(tmp_path, data_root, capsys):
    runs = tmp_path / "runs"
    assert main(["train", "--data", str(data_root), "--splits", "zara1", "--head", "deterministic", "--epochs", "2",
                 "--alpha", "0.5", "1.0", "--alpha-epochs", "1", "--limit-scenes", "64", "--out", str(runs)]) == 0
    final = runs / "zara1-deterministic" / "final.pt"
    assert final.exists()
    assert main(["info", "--checkpoint", str(final)]) == 0
    out = capsys.readouterr().out
    assert "parameters           7563" in out
    assert "alpha_search         [" in out  # the α search is recorded

    table = tmp_path / "table.json"
    assert main(["evaluate", "--data", str(data_root), "--splits", "zara1", "--models", str(runs),
                 "--seeds", "0", "--json", str(table)]) == 0
    results = json.loads(table.read_text())
    rows = results["splits"]["zara1"]
    assert {"linear", "cv", "cv-sampled", "deterministic"} <= set(rows)
    assert rows["cv"]["ade"] == pytest.approx(0.43, abs=0.01)  # constant velocity on zara1
    assert "| Ours, deterministic |" in capsys.readouterr().out

    # a file with 8 observed + 12 future frames: prediction is scored against the truth
    rows_in = [(10 * f, p, 0.4 * f, p + 0.01 * f) for f in range(20) for p in (1, 2, 3)]
    scene = write_rows(tmp_path / "scene.txt", rows_in)
    prefix = tmp_path / "pred"
    assert main(["predict", "--input", str(scene), "--start-frame", "0", "--model", str(final),
                 "--out", str(prefix)]) == 0
    summary = json.loads(prefix.with_suffix(".json").read_text())
    assert summary["ped_ids"] == [1.0, 2.0, 3.0] and len(summary["point"][0]) == 12
    assert summary["frames"][0] == 80.0 and "fde" in summary
    assert prefix.with_suffix(".png").stat().st_size > 10_000
    assert prefix.with_suffix(".csv").read_text().startswith("frame,ped_id,x,y,sample")


def test_predict_demo_with_shipped_model_or_clear_error(tmp_path, capsys):
    code = main(["predict", "--model", "no-such-model", "--out", str(tmp_path / "x")])
    assert code == 2
    assert "no shipped model of that name" in capsys.readouterr().err


def test_bad_data_is_reported_not_raised(tmp_path, capsys):
    write_rows(tmp_path / "zara1" / "train" / "a.txt", [(0, 1, 0.0, "oops")])
    assert main(["info", "--data", str(tmp_path), "--splits", "zara1"]) == 2
    assert "a.txt:1: not a number" in capsys.readouterr().err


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
