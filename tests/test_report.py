import json
import re
import shutil

import pytest
from conftest import REPO

from agcnn.report import format_table, update_readme

SECTIONS = ("table1", "tail", "pace_tail", "permutation", "calibration", "qmc", "velocity_window", "deploy",
            "onvehicle", "onvehicle_eth_ucy", "onvehicle_seeds", "onvehicle_cross", "training", "validation", "seeds",
            "scaling", "labelling", "design", "single_path_ablations",
            "scaling_allocator", "training_arithmetic", "labelling-image-branch")


def _committed_results(tmp_path):
    """A copy of the committed results and a README of every generated section, each stale."""
    results = tmp_path / "results"
    results.mkdir()
    for path in (REPO / "results").glob("*.json"):
        shutil.copy(path, results)
    readme = tmp_path / "README.md"
    readme.write_text("".join(f"# {name}\n<!-- BEGIN {name} -->\nstale\n<!-- END {name} -->\n" for name in SECTIONS))
    return results, readme


def test_readme_sections_are_generated_from_the_committed_results(tmp_path):
    results, readme = _committed_results(tmp_path)
    changed, skipped = update_readme(readme, results)
    assert set(changed) == set(SECTIONS) and skipped == []
    text = readme.read_text()
    assert "stale" not in text
    table = json.loads((results / "eth_ucy.json").read_text())
    assert format_table(table) in text
    official = table["average"]["social-stgcnn-official"]
    assert f"| {official['bon_ped_ade']:.2f}/{official['bon_ped_fde']:.2f} |" in text
    assert (results / "eth_ucy_calibration.png").stat().st_size > 10_000
    assert (results / "on_vehicle.png").stat().st_size > 10_000


def test_readme_without_markers_is_an_error(tmp_path):
    results = tmp_path / "results"
    results.mkdir()
    shutil.copy(REPO / "results" / "benchmark.json", results)
    readme = tmp_path / "README.md"
    readme.write_text("# no generated sections here\n")
    with pytest.raises(ValueError, match=re.escape("README.md has no section markers <!-- BEGIN deploy -->")):
        update_readme(readme, results)
    readme.write_text("<!-- END deploy -->\n<!-- BEGIN deploy -->\n")
    with pytest.raises(ValueError, match=re.escape("README.md: <!-- END deploy --> comes before <!-- BEGIN deploy -->")):
        update_readme(readme, results)


def test_report_names_missing_results_and_refuses_a_file_copied_over_another(tmp_path):
    """A section whose file is missing is named, not passed over as up to date; a results file whose protocol is not
    what its name says (validation copied over test, one seed's file over another's, one stride's over the other)
    is refused naming the file and field; a model evaluated for some seeds only is refused, not dropped."""
    results, readme = _committed_results(tmp_path)
    with pytest.raises(ValueError, match="is not a folder of results"):
        update_readme(readme, tmp_path / "missing")
    (results / "eth_ucy_seed2.json").unlink()
    changed, skipped = update_readme(readme, results)
    assert "seeds" not in changed
    assert skipped == [f"section 'seeds' left as it was: {results.as_posix()}/eth_ucy_seed2.json missing"]
    for source, target, message in (
            ("eth_ucy_val.json", "eth_ucy.json", "phase is 'val', but a file of this name holds 'test'"),
            ("on_vehicle.json", "on_vehicle_seed1.json", "seed is 0, but a file of this name holds 1"),
            ("on_vehicle_eth_ucy.json", "on_vehicle_seed2.json", "dataset is 'eth_ucy', but a file of this name holds 'citr'"),
            ("ablation_pace_shift_stride1_val.json", "ablation_pace_shift_stride2_val.json", "frame_stride is 1, but")):
        shutil.copy(results / source, tmp_path / "kept.json")
        kept = (results / target).read_text()
        shutil.copy(results / source, results / target)
        before = readme.read_text()
        with pytest.raises(ValueError, match=f"{target}: {message}"):
            update_readme(readme, results)
        assert readme.read_text() == before
        (results / target).write_text(kept)
    shutil.copy(REPO / "results" / "eth_ucy_seed2.json", results)
    one_short = json.loads((results / "eth_ucy_seed2.json").read_text())
    del one_short["average"]["heading-deterministic"]
    (results / "eth_ucy_seed2.json").write_text(json.dumps(one_short))
    with pytest.raises(ValueError, match="'heading-deterministic' is in seed run\\(s\\) \\[0, 1\\] but not in \\[2\\]"):
        update_readme(readme, results)


def test_seed_check_counts_the_steps_within_five_points():
    from agcnn.report import format_seed_check

    coverage = {f"coverage_2sigma@{t}": c for t, c in enumerate((0.865, 0.92, 0.80, 0.83), start=1)}
    results = {"seed": 3, "pred_len": 4, "rows": {
        "probabilistic": {"ade": 0.3, "fde": 0.5, "position_nll": -0.25, **coverage},
        "deterministic": {"ade": 0.2, "fde": 0.4}}}
    rows = format_seed_check(results).splitlines()[2:]
    assert rows == ["| 3 | Ours, probabilistic | 0.30/0.50 | -0.25 | 80–92 | 2/4 |",
                    "| 3 | Ours, deterministic | 0.20/0.40 | – | – | – |"]


def test_velocity_window_study_selects_on_validation_and_agrees_with_the_evaluator(data_root):
    from agcnn.data import load_split
    from agcnn.evaluate import baseline_forecaster, evaluate
    from agcnn.report import format_velocity_window, velocity_window_table

    study = velocity_window_table(data_root, ["hotel"], windows=(1, 3, 7))
    hotel = study["splits"]["hotel"]
    test = load_split(data_root, "hotel", "test")
    cv = evaluate(baseline_forecaster("cv", 12), test, seeds=(0,))
    assert hotel["test"]["1"] == pytest.approx({"ade": cv["ade"], "fde": cv["fde"]})
    score = {phase: {k: v["ade"] + v["fde"] for k, v in hotel[phase].items()} for phase in ("val", "test")}
    assert str(hotel["window"]["chosen on validation"]) == min(score["val"], key=score["val"].get)
    assert str(hotel["window"]["best on test"]) == min(score["test"], key=score["test"].get)
    # what the README says of hotel: validation, from the other recordings, wants the last step; hotel test a smoother one
    assert (hotel["window"]["chosen on validation"], hotel["window"]["best on test"]) == (1, 7)
    assert study["average"]["best on test"] == hotel["test"]["7"]
    rows = format_velocity_window(study).splitlines()
    assert rows[-1] == f"| best k on each test split (oracle) | {hotel['test']['7']['ade']:.2f}/{hotel['test']['7']['fde']:.2f}" \
                       f" (k = 7) | {hotel['test']['7']['ade']:.2f}/{hotel['test']['7']['fde']:.2f} |"


def test_design_table_averages_splits_per_seed_and_gives_the_change():
    from agcnn.report import format_design

    def record(before: float, after: float) -> dict:
        keys = ("bon_ped_ade", "bon_ped_fde", "bon_scene_ade", "bon_scene_fde")
        return {"val_quantized": dict.fromkeys(keys, before), "val_design": dict.fromkeys(keys, after)}

    fit = {"models": {"p/eth-heading-probabilistic.pt": record(0.2, 0.1), "p/zara1-heading-probabilistic.pt":
                      record(0.4, 0.3), "r/seed1/eth-heading-probabilistic.pt": record(1.0, 1.1)}}
    rows = format_design(fit).splitlines()[2:]
    assert rows[0].startswith("| `heading-probabilistic`, training seed0 (2 splits) |")
    assert "0.300/0.300 → 0.200/0.200 (-33.3 %)" in rows[0]  # means over the splits, then ADE + FDE's change
    assert "1.000/1.000 → 1.100/1.100 (+10.0 %)" in rows[1] and "seed1 (1 splits)" in rows[1]


def test_tail_table_averages_nll_and_keeps_the_worst_coverage_gap_with_its_sign():
    from agcnn.report import format_tail

    def record(tail, nll, gap, tail_nll, tail_gap) -> dict:
        return {"tail": tail, "val_gaussian": {"position_nll": nll, "coverage_2sigma_worst_gap": gap},
                "val_tail": {"position_nll": tail_nll, "coverage_2sigma_worst_gap": tail_gap}}

    fit = {"models": {"p/eth-heading-probabilistic.pt": record([0.03, 3.4], 0.2, 3.6, 0.0, 4.6),
                      "p/zara1-heading-probabilistic.pt": record([0.04, 3.1], 0.4, -5.0, 0.2, 1.0),
                      "r/seed1/eth-heading-probabilistic.pt": record([0.05, 2.5], 1.0, 1.0, 0.5, -2.0)}}
    rows = format_tail(fit).splitlines()[2:]
    assert rows[0] == "| `heading-probabilistic`, training seed0 (2 splits) | 0.030–0.040 | 3.10–3.40 | " \
                      "0.300 → 0.100 | -5.0 → +4.6 |"
    assert rows[1].startswith("| `heading-probabilistic`, training seed1 (1 splits) | 0.050–0.050 |")


def test_pace_tail_table_averages_splits_per_stride_and_keeps_the_worst_gap():
    from agcnn.report import format_pace_tail

    def run(nll: float, scene: float, coverage: list[float], other: list[float]) -> dict:
        def row(nll: float, coverage: list[float]) -> dict:
            return {"position_nll": nll, "bon_scene_ade": scene / 2, "bon_scene_fde": scene / 2,
                    **{f"coverage_2sigma@{t}": c for t, c in enumerate(coverage, start=1)}}
        return {"protocol": {"pred_len": 2}, "splits": {"a": {"heading-probabilistic": row(nll, coverage)},
                                                        "b": {"heading-probabilistic": row(nll + 2, other)}}}

    lines = format_pace_tail(run(1.0, 2.0, [0.8647, 0.90], [0.8647, 0.95]), run(3.0, 4.0, [0.5, 0.5], [0.5, 0.5]),
                             run(0.0, 2.0, [0.8647, 0.80], [0.86, 0.87]), run(1.0, 4.0, [0.5, 0.5], [0.5, 0.5])
                             ).splitlines()[2:]
    # NLL: mean of splits a (x) and b (x + 2); the gap is stride 1's, signed, the largest over splits and steps
    # (split b's +8.5 in the first row, split a's −6.5 in the second)
    assert lines == ["| `heading-probabilistic`, Gaussian | 2.000, 2.000 | 4.000, 4.000 | 3.000, 3.000 | +8.5 |",
                     "| `heading-probabilistic`, fitted tail | 1.000, 2.000 | 2.000, 4.000 | 1.500, 3.000 | -6.5 |"]


def test_single_path_ablation_table_gives_the_change_and_applies_the_one_percent_rule():
    from agcnn.report import SINGLE_PATH_ABLATIONS, SPLIT_LABELS, format_single_path_ablations

    def results(ade: float, fde: float) -> dict:  # every split the same, so the average is (ade, fde)
        row = {"ade": ade, "fde": fde}
        return {"average": {"heading-deterministic": row},
                "splits": {s: {"heading-deterministic": row} for s in SPLIT_LABELS}}

    velocity_window = {"splits": {s: {"val": {"1": {"ade": 0.5, "fde": 1.1}}} for s in SPLIT_LABELS}}
    # shipped ADE + FDE 1.5; the five ablations: 0.99 × (1 % lower: adopted), 0.995 ×, 1.0 ×, 1.1 ×, 0.9996 ×
    ablations = [results(0.495, 0.99), results(0.4975, 0.995), results(0.5, 1.0), results(0.55, 1.1),
                 results(0.4998, 0.9996)]
    just_under = format_single_path_ablations(velocity_window, results(0.5, 1.0), results(0.496, 0.9905),
                                              *ablations[1:]).splitlines()[4]
    assert just_under.endswith("| no |") and "| -0.90 % |" in just_under
    assert len(ablations) == len(SINGLE_PATH_ABLATIONS)
    lines = format_single_path_ablations(velocity_window, results(0.5, 1.0), *ablations).splitlines()[2:]
    assert lines[0] == "| Constant velocity | 0.500/1.100 | +6.67 % | " + "1.100 | " * 5 + "– |"
    assert lines[1].endswith("| 0.500/1.000 | +0.00 % | " + "1.000 | " * 5 + "– |")
    verdicts = [line.rsplit("|", 2)[1].strip() for line in lines[2:]]
    assert verdicts == ["yes", "no", "no", "no", "no"]
    assert "| -1.00 % |" in lines[2] and "| -0.50 % |" in lines[3] and "| +10.00 % |" in lines[5]
    assert "| -0.04 % |" in lines[6]


def test_allocator_comparison_pairs_the_rows_from_a_thousand_pedestrians_and_names_each_allocator():
    from agcnn.benchmarks.scaling import format_allocator_comparison

    def study(ms: float, environment: dict) -> dict:
        rows = [{"graph": graph, "backend": backend, "pedestrians": n, "cpu_median_ms": ms * n / 1000,
                 "peak_rss_mib": 300 + n / 100}
                for graph, backend, sizes in (("sparse", "torch", (300, 1000, 10000)), ("dense", "onnx", (1000,)))
                for n in sizes]
        return {"rows": rows, "allocator_environment": environment}

    tuned = study(5.0, {"MALLOC_MMAP_THRESHOLD_": "268435456"})
    lines = format_allocator_comparison(study(10.0, {}), tuned).splitlines()
    assert lines[0] == "| from N = 1,000: CPU ms (process peak RSS so far, MiB) | glibc's defaults | " \
                       "`MALLOC_MMAP_THRESHOLD_=268435456` |"
    assert lines[2:] == ["| sparse graph, PyTorch, N = 1,000 | 10.0 (310) | 5.0 (310) |",  # N = 300 left out
                         "| sparse graph, PyTorch, N = 10,000 | 100.0 (400) | 50.0 (400) |",
                         "| dense graph, ONNX Runtime, N = 1,000 | 10.0 (310) | 5.0 (310) |"]
    tuned["rows"] = tuned["rows"][:2]  # a row the tuned run lacks is left out, not invented
    assert len(format_allocator_comparison(study(10.0, {}), tuned).splitlines()) == 3


def test_the_independent_steps_row_drops_a_tail_fitted_for_the_correlated_steps(tmp_path, data_root):
    import torch

    from agcnn.checkpoint import save_atomic
    from agcnn.data import load_split
    from agcnn.evaluate import evaluate, network_forecaster, with_calibration
    from agcnn.model import AttentionalGCNN, ModelConfig
    from agcnn.report import evaluate_table

    torch.manual_seed(0)
    model = AttentionalGCNN(ModelConfig(equivariant=True, step_correlation=0.8, position_tail=(0.05, 3.0))).eval()
    save_atomic({"model_config": model.config.to_dict(), "model": model.state_dict()}, tmp_path / "zara1-both.pt")
    table = evaluate_table(data_root, ["zara1"], models=tmp_path, seeds=(0,), baselines=False, phase="val")
    rows, scenes = table["splits"]["zara1"], load_split(data_root, "zara1", "val")
    plain = with_calibration(model, step_correlation=0.0, position_tail=None)
    assert rows["both-independent"]["position_nll"] == pytest.approx(
        evaluate(network_forecaster(plain, num_samples=0), scenes, (0,))["position_nll"])
    assert rows["both"]["position_nll"] == pytest.approx(  # the model's own row keeps its tail
        evaluate(network_forecaster(model, num_samples=0), scenes, (0,))["position_nll"])


def test_a_malformed_results_file_is_one_error_naming_it_and_the_readme_stays(tmp_path):
    results = tmp_path / "results"
    results.mkdir()
    good = json.loads((REPO / "results" / "eth_ucy.json").read_text())
    readme = tmp_path / "README.md"
    readme.write_text("# table1\n<!-- BEGIN table1 -->\nstale\n<!-- END table1 -->\n")
    no_average = {k: v for k, v in good.items() if k != "average"}
    wrong_type = json.loads(json.dumps(good))
    wrong_type["average"]["cv"]["ade"] = "abc"
    for payload, message in (('{"splits": {', r"eth_ucy\.json: not a JSON results file"),
                             ("[1, 2]", r"eth_ucy\.json: a results file holds a JSON object, this one a list"),
                             (json.dumps(no_average), r"section 'table1' from .*eth_ucy\.json: KeyError: 'average'"),
                             (json.dumps(wrong_type), r"section 'table1' from .*eth_ucy\.json: ValueError")):
        (results / "eth_ucy.json").write_text(payload)
        with pytest.raises(ValueError, match=message):
            update_readme(readme, results)
        assert "stale" in readme.read_text()
    for path in (REPO / "results").glob("*.json"):  # every section, from the committed files
        shutil.copy(path, results)
    readme.write_text("".join(f"# {name}\n<!-- BEGIN {name} -->\nstale\n<!-- END {name} -->\n" for name in SECTIONS))
    assert set(update_readme(readme, results)[0]) == set(SECTIONS)
    assert update_readme(readme, results) == ([], [])  # nothing changed the second time: nothing reported


def test_models_folder_rows_any_name_refuses_ambiguity_and_other_windows_and_says_what_it_skipped(tmp_path, capsys):
    """A model's row appears under any name (before: a name outside ``LABELS`` was evaluated but printed nowhere);
    a fitted <split>-<name>.pt beside the run folder it came from is ambiguous; a model of other windows, a run
    without final.pt and a file of no split are named, not dropped or crashed on."""
    import torch

    from agcnn.checkpoint import save_atomic
    from agcnn.model import AttentionalGCNN, ModelConfig
    from agcnn.report import _model_files, _split_model, _warn_strays

    results = {"splits": {"zara1": {"seed1-probabilistic": {"ade": 0.5, "fde": 1.0, "bon_ped_ade": 0.3,
                                                             "bon_ped_fde": 0.6, "bon_scene_ade": 0.4,
                                                             "bon_scene_fde": 0.8, "position_nll": 1.2}}},
               "protocol": {"samples": 20}}
    results["average"] = results["splits"]["zara1"]
    table = format_table(results)
    assert table.count("| seed1-probabilistic | 0.50/1.00 |") == 1 and "| seed1-probabilistic | 0.30/0.60 |" in table

    def save(path, **config):
        path.parent.mkdir(parents=True, exist_ok=True)
        model = AttentionalGCNN(ModelConfig(**config))
        save_atomic({"model_config": model.config.to_dict(), "model": model.state_dict()}, path)
        return path

    torch.manual_seed(0)
    save(tmp_path / "zara1-probabilistic" / "final.pt")
    (tmp_path / "zara1-unfinished" / "main").mkdir(parents=True)
    save(tmp_path / "zara1_typo.pt")
    save(tmp_path / "onvehicle-deterministic.pt")  # another kind of model: not meant for zara1, not named
    with pytest.warns(UserWarning, match=r"zara1-unfinished: no final\.pt"):
        assert set(_model_files(tmp_path, "zara1")) == {"probabilistic"}
    with pytest.warns(UserWarning, match=r"--models .*: zara1_typo\.pt match no <split>-<name>\.pt"):
        _warn_strays(tmp_path, ["zara1"])
    save(tmp_path / "zara1-probabilistic.pt")  # as fit-tail --out writes beside the run
    with pytest.raises(FileNotFoundError, match=r"both .*zara1-probabilistic\.pt and .*final\.pt are zara1-probabilistic"):
        _model_files(tmp_path, "zara1")
    short = save(tmp_path / "other" / "zara1-short.pt", obs_len=4)
    with pytest.raises(ValueError, match=r"zara1-short\.pt: observes 4 and predicts 12 steps; this benchmark's"):
        _split_model(short, "zara1")  # before: a RuntimeError about conv channels, no file named


def test_train_seconds_count_this_trainings_runs_only(tmp_path):
    from agcnn.pipeline import _logged_seconds

    for run, seconds in (("main", [1.0, 2.0]), ("alpha-0.5", [4.0]), ("alpha-0.25", [8.0])):
        (tmp_path / run).mkdir()
        (tmp_path / run / "log.jsonl").write_text("".join(json.dumps({"epoch": e, "seconds": s}) + "\n"
                                                          for e, s in enumerate(seconds)))
    assert _logged_seconds([tmp_path / "main", tmp_path / "alpha-0.5"]) == 7.0  # an earlier search's trial left out
