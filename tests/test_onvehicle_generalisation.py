"""On-vehicle models trained on several datasets: the combined data, the cross-dataset table, the shipped models."""

import numpy as np
import pytest
import torch
from conftest import write_rows

from agcnn.checkpoint import PRETRAINED_DIR, load_checkpoint, read_checkpoint
from agcnn.data import DataError, load_split
from agcnn.files import OutputError
from agcnn.forecast import point_forecast, run_network
from agcnn.onvehicle import (
    ALL,
    CROSS_HEADS,
    OBS_LEN,
    PRED_LEN,
    SHIPPED,
    combined_dataset,
    dataset_folders,
    run_cross_experiment,
)
from agcnn.report import format_cross


def _walkers(folder, speeds, frames=40, noise=0.0, seed=0):
    """One clip per phase: pedestrians walking straight lines at ``speeds`` (m per 0.1 s frame)."""
    rng = np.random.default_rng(seed)
    for phase in ("train", "val", "test"):
        rows = [(f, p, round(0.3 * p + s * f * np.cos(p) + noise * rng.normal(), 4),
                 round(s * f * np.sin(p) + noise * rng.normal(), 4))
                for f in range(frames) for p, s in enumerate(speeds, start=1)]
        write_rows(folder / phase / "clip.txt", rows)
    return folder


@pytest.fixture
def two_datasets(tmp_path):
    root = tmp_path / "onvehicle"
    _walkers(root / "slow", [0.08, 0.1, 0.12])
    _walkers(root / "fast", [0.15, 0.2], noise=0.02, seed=1)
    return root


def test_combined_dataset_links_every_file_of_every_dataset(two_datasets, tmp_path):
    folders = dataset_folders(two_datasets, ["slow", str(two_datasets / "fast")])  # a name or a path
    assert list(folders) == ["slow", "fast"]
    combined = combined_dataset(folders, tmp_path / "runs" / ALL)
    assert sorted(p.name for p in (combined / "train").iterdir()) == ["fast--clip.txt", "slow--clip.txt"]
    for phase in ("train", "val", "test"):
        parts = [len(load_split(two_datasets, name, phase, OBS_LEN, PRED_LEN, min_peds=1)) for name in folders]
        assert len(load_split(combined.parent, combined.name, phase, OBS_LEN, PRED_LEN, min_peds=1)) == sum(parts)
        assert parts == [40 - OBS_LEN - PRED_LEN + 1] * 2  # one scene per window start
    assert combined_dataset(folders, combined) == combined  # rebuilt in place: its own links only
    (combined / "val" / "notes.txt").write_text("mine")
    with pytest.raises(OutputError, match=r"notes\.txt"):
        combined_dataset(folders, combined)


def test_dataset_folders_name_what_is_wrong(two_datasets):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        dataset_folders(two_datasets, ["slow", "nowhere"])
    with pytest.raises(ValueError, match="taken"):
        dataset_folders(two_datasets, ["slow", str(two_datasets / "slow")])
    for path in (two_datasets / "fast" / "val").iterdir():
        path.unlink()
    with pytest.raises(DataError, match="fast/val"):
        dataset_folders(two_datasets, ["fast"])


def test_cross_experiment_table_selection_and_shipped_models(two_datasets, tmp_path):
    torch.set_num_threads(1)
    results = run_cross_experiment(two_datasets, ["slow", "fast"], tmp_path / "runs", epochs=1, seeds=(0,),
                                   settings=("no-prior", "lsq-heading"), limit_scenes=6, ship=tmp_path / "shipped")
    assert results["sources"] == {"slow": ["slow"], "fast": ["fast"], ALL: ["slow", "fast"]}
    cells = {(r["method"], r["trained_on"]) for r in results["rows"]}
    learned = {(m, s) for m in ("cv-sampled", "cv-spread", *CROSS_HEADS) for s in ("slow", "fast", ALL)}
    assert cells == {("linear", None), ("cv", None)} | learned
    assert all(set(r["tests"]) == {"slow", "fast"} for r in results["rows"])
    linear = next(r for r in results["rows"] if r["method"] == "linear")["tests"]
    assert linear["slow"]["ade"] < 1e-3  # noise-free straight walkers (4-decimal files): exact
    assert linear["fast"]["ade"] > 0.005
    for head, by_source in results["selection"].items():
        assert list(by_source) == ["slow", "fast", ALL]
        for source, selection in by_source.items():  # each source chooses on its own validation split
            assert set(selection["candidates"]) == {"no-prior", "lsq-heading"}  # both trained and scored
            assert selection["eligible"] == ["lsq-heading"]  # no velocity prior is never chosen
            assert selection["trained_on"] == source and selection["chosen"] == "lsq-heading"
            seen = {"slow", "fast"} if source == ALL else {source}
            assert set(selection["candidates"]["lsq-heading"]["per_dataset"]) == seen
            row = next(r for r in results["rows"] if r["method"] == head and r["trained_on"] == source)
            assert row["setting"] == selection["chosen"]
        model, blob = load_checkpoint(tmp_path / "shipped" / f"{SHIPPED[head]}.pt")
        assert blob["time_step"] == 0.1 and blob["datasets"] == ["slow", "fast"] and model.config.head == head
        assert blob["train_config"]["split"] == ALL and blob["selection"]["chosen"] == by_source[ALL]["chosen"]
        assert (head == "probabilistic") == (model.config.position_scale is not None)  # rescaled on validation
    point, sampled, chosen = (block.splitlines()[2:] for block in format_cross(results).split("\n\n"))
    assert len(point) == 2 + 2 * 3 and point[0].startswith("| Linear | – | ") and point[0].count("(+0 %)") == 2
    assert len(sampled) == 3 * 3 and all(line.count("NLL") == 2 for line in sampled if "Ours" in line)
    assert len(chosen) == 2 and sum(line.count("(chosen)") for line in chosen) == 2 * 3  # per head and source
    assert "(not eligible)" in next(line for line in chosen if line.startswith("| no-prior |"))
    assert "(not eligible)" not in next(line for line in chosen if line.startswith("| lsq-heading |"))


def test_cross_experiment_needs_an_eligible_setting(two_datasets, tmp_path):
    with pytest.raises(ValueError, match="none of the settings"):
        run_cross_experiment(two_datasets, ["slow"], tmp_path / "runs", settings=("no-prior",))
    with pytest.raises(ValueError, match=r"unknown on-vehicle settings \['lsq-headnig'\]"):
        run_cross_experiment(two_datasets, ["slow"], tmp_path / "runs", settings=("lsq", "lsq-headnig"))
    with pytest.raises(ValueError, match=r"unknown on-vehicle settings \['last'\]"):
        run_cross_experiment(two_datasets, ["slow"], tmp_path / "runs", eligible=("last",))


@pytest.mark.parametrize("head", list(SHIPPED))
def test_shipped_onvehicle_models_use_the_least_squares_prior(head):
    """With the network's output zeroed, a shipped model's path is the least-squares velocity from the last
    observation (hand-computed slope of noisy observations), in whatever frame the model works."""
    path = PRETRAINED_DIR / f"{SHIPPED[head]}.pt"
    blob = read_checkpoint(path)
    assert path.stat().st_size < 100_000 and blob["time_step"] == 0.1
    assert set(blob["datasets"]) >= {"citr", "eth_ucy"}
    model, _ = load_checkpoint(SHIPPED[head])
    assert model.config.velocity_prior and model.config.velocity_estimate == "lsq"
    torch.nn.init.zeros_(model.txpcnn.output.weight)
    torch.nn.init.zeros_(model.txpcnn.output.bias)
    if model.readout is not None:
        torch.nn.init.zeros_(model.readout.weight)
        torch.nn.init.zeros_(model.readout.bias)
    rng = np.random.default_rng(0)
    t = np.arange(OBS_LEN)
    obs = np.stack([np.stack([0.1 * t + 1.0, -0.05 * t], -1), np.stack([0.02 * t, 0.12 * t + 3.0], -1)])
    obs = obs + rng.normal(0, 0.03, obs.shape)  # (N, T_obs, 2): two walkers with 10 Hz sensor noise
    slope = np.stack([np.polyfit(t, obs[n, :, axis], 1)[0] for n in range(2) for axis in range(2)]).reshape(2, 2)
    expected = obs[:, -1][None] + np.arange(1, PRED_LEN + 1)[:, None, None] * slope[None]  # (T_pred, N, 2)
    observed = torch.tensor(obs, dtype=torch.float32)[None]
    with torch.no_grad():
        path = point_forecast(run_network(model, observed, None), observed)[0]
    np.testing.assert_allclose(path.numpy(), expected, atol=1e-4)


def test_table3_experiment_on_labels_leaves_out_the_full_view_model_before_training(two_datasets, tmp_path, capsys):
    from agcnn.onvehicle import EXPERIMENT_MODELS, run_experiment

    result = run_experiment(two_datasets, "slow", tmp_path / "runs", epochs=1, seeds=(0,))  # no slow-full folder
    assert capsys.readouterr().out.startswith(f"no {two_datasets / 'slow-full'} (every pedestrian")
    trained = {name for name, (source, *_) in EXPERIMENT_MODELS.items() if source == "visible"}
    assert "probabilistic-full-view" not in result["rows"] and trained <= set(result["rows"])
    assert not (tmp_path / "runs" / "probabilistic-full-view").exists()
