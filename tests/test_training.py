import json

import pytest
import torch

from agcnn.checkpoint import load_checkpoint, save_atomic
from agcnn.data import load_split, make_batch
from agcnn.forecast import run_network
from agcnn.model import ModelConfig
from agcnn.train import TrainConfig, random_similarity, train


def _config(**kw):
    return TrainConfig(**{"split": "zara1", "epochs": 2, "batch_size": 32, "limit_scenes": 96, **kw})


def test_training_is_seeded_and_resumable(tmp_path, data_root):
    full = train(_config(), data_root, tmp_path / "full", progress=False)
    # interrupted after one epoch, then resumed from last.pt
    train(_config(epochs=1), data_root, tmp_path / "split", progress=False)
    last = torch.load(tmp_path / "split" / "last.pt", weights_only=False)
    last["train_config"]["epochs"] = 2  # the same run, continued
    save_atomic(last, tmp_path / "split" / "last.pt")
    resumed = train(_config(), data_root, tmp_path / "split", progress=False)
    a = torch.load(tmp_path / "full" / "last.pt", weights_only=False)["model"]
    b = torch.load(tmp_path / "split" / "last.pt", weights_only=False)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    log = [json.loads(line) for line in (tmp_path / "split" / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in log] == [0, 1]
    assert full.exists() and resumed.exists()


def test_checkpoint_round_trip_gives_identical_outputs(tmp_path, data_root):
    best = train(_config(model=ModelConfig(head="deterministic"), epochs=1), data_root, tmp_path, progress=False)
    model, meta = load_checkpoint(best)
    assert meta["model_config"]["head"] == "deterministic"
    scenes = load_split(data_root, "zara1", "test")
    batch = make_batch(scenes, [0, 1, 2])
    copy = tmp_path / "copy.pt"
    save_atomic({**meta, "model": model.state_dict()}, copy)
    again, _ = load_checkpoint(copy)
    with torch.no_grad():
        assert torch.equal(run_network(model, batch.obs, batch.mask), run_network(again, batch.obs, batch.mask))
    assert not list(tmp_path.glob("*.tmp"))


def test_augmentation_is_a_per_scene_similarity(data_root):
    scenes = load_split(data_root, "zara1", "test")
    batch = make_batch(scenes, list(range(16)))
    generator = torch.Generator().manual_seed(0)

    def pairwise(positions):  # every distance between any two points of a scene, (B, M, M)
        flat = positions.flatten(1, 2)
        return torch.cdist(flat, flat, compute_mode="donot_use_mm_for_euclid_dist")

    before = pairwise(batch.positions)
    real = (batch.mask[:, :, None] & torch.ones_like(batch.positions[..., 0], dtype=torch.bool)).flatten(1)
    real_pairs = real[:, :, None] & real[:, None, :] & (before > 1e-3)

    rotated = random_similarity(batch, generator)
    assert torch.allclose(pairwise(rotated.positions), before, atol=1e-3)  # rotation only: a rigid motion
    assert not torch.allclose(rotated.positions, batch.positions)

    scaled = random_similarity(batch, generator, scale=2.0)
    ratio = torch.where(real_pairs, pairwise(scaled.positions) / before.clamp(min=1e-3), float("nan"))
    per_scene = ratio.flatten(1).nanmean(1)
    # one factor per scene, within [1/2, 2], and different between scenes
    assert torch.allclose(ratio.flatten(1).nan_to_num(0), (per_scene[:, None] * real_pairs.flatten(1)), atol=1e-3)
    assert ((per_scene >= 0.5 - 1e-4) & (per_scene <= 2.0 + 1e-4)).all()
    assert per_scene.std() > 0.1
    assert torch.equal(scaled.mask, batch.mask) and scaled.obs_len == batch.obs_len


def test_train_config_rejects_bad_fields():
    with pytest.raises(ValueError, match="nll_on must be one of"):
        TrainConfig(nll_on="position")
    with pytest.raises(ValueError, match=r"alpha must lie in \[0, 1\]"):
        TrainConfig(alpha=1.5)
    with pytest.raises(ValueError, match="augment_scale must be at least 1"):
        TrainConfig(augment_scale=0.5)
