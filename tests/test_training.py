import json
from dataclasses import replace

import pytest
import torch

from agcnn.batching import PreparedScenes, jittered, random_similarities, transformed, validation_metrics, with_graph
from agcnn.checkpoint import load_checkpoint, save_atomic
from agcnn.data import load_split, make_batch
from agcnn.evaluate import evaluate, network_forecaster
from agcnn.forecast import run_network
from agcnn.graph import build_graph
from agcnn.model import AttentionalGCNN, ModelConfig
from agcnn.train import TrainConfig, train


def _config(**kw):
    return TrainConfig(**{"split": "zara1", "epochs": 2, "batch_size": 32, "limit_scenes": 96, **kw})


@pytest.mark.parametrize("dropout", [0.0, 0.2])
def test_training_is_seeded_and_resumable(tmp_path, data_root, dropout):
    """With dropout too, whose masks come from torch's own stream (before: not saved, so a resumed run replayed the
    masks that follow the initialisation, 1.6e-3 off)."""
    model = ModelConfig(dropout=dropout)
    full = train(_config(model=model), data_root, tmp_path / "full", progress=False)
    # interrupted after one epoch, then resumed from last.pt
    train(_config(epochs=1, model=model), data_root, tmp_path / "split", progress=False)
    last = torch.load(tmp_path / "split" / "last.pt", weights_only=False)
    last["train_config"]["epochs"] = 2  # the same run, continued
    save_atomic(last, tmp_path / "split" / "last.pt")
    torch.manual_seed(123)  # whatever the process drew since
    resumed = train(_config(model=model), data_root, tmp_path / "split", progress=False)
    a = torch.load(tmp_path / "full" / "last.pt", weights_only=False)["model"]
    b = torch.load(tmp_path / "split" / "last.pt", weights_only=False)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    log = [json.loads(line) for line in (tmp_path / "split" / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in log] == [0, 1]
    assert full.exists() and resumed.exists()


def test_a_run_stopped_between_its_log_line_and_last_pt_logs_each_epoch_once(tmp_path, data_root, monkeypatch):
    """Killed after epoch 1's log line but before its last.pt: the rerun redoes epoch 1 from epoch 0's last.pt and
    its log holds each epoch once (before: 0, 1, 1, and train_seconds counted epoch 1 twice)."""
    import agcnn.train as training

    saves = {"last": 0}
    real = training.save_atomic

    def stops_at_the_second_last_pt(obj, path):
        if str(path).endswith("last.pt"):
            saves["last"] += 1
            if saves["last"] == 2:
                raise KeyboardInterrupt("killed")
        real(obj, path)

    monkeypatch.setattr(training, "save_atomic", stops_at_the_second_last_pt)
    with pytest.raises(KeyboardInterrupt):
        train(_config(), data_root, tmp_path / "run", progress=False)
    monkeypatch.setattr(training, "save_atomic", real)
    logged = [json.loads(line)["epoch"] for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert logged == [0, 1]  # epoch 1 logged, its last.pt not written
    with open(tmp_path / "run" / "log.jsonl", "a") as log:
        log.write('{"epoch": 2, "train_lo')  # and a line cut short by the kill
    train(_config(), data_root, tmp_path / "run", progress=False)
    logged = [json.loads(line)["epoch"] for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert logged == [0, 1]


def test_a_run_resumed_on_another_thread_count_says_so_and_logs_each_epochs_count(tmp_path, data_root):
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        train(_config(epochs=1), data_root, tmp_path, progress=False)
        last = torch.load(tmp_path / "last.pt", weights_only=False)
        assert last["threads"] == 1
        last["train_config"]["epochs"] = 2  # the same run, continued
        save_atomic(last, tmp_path / "last.pt")
        torch.set_num_threads(2)
        with pytest.warns(UserWarning, match=r"trained on 1 thread\(s\) and continues on 2: .*--threads 1"):
            train(_config(), data_root, tmp_path, progress=False)
    finally:
        torch.set_num_threads(threads)
    log = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [(r["epoch"], r["threads"]) for r in log] == [(0, 1), (1, 2)]
    last = torch.load(tmp_path / "last.pt", weights_only=False)
    assert last["threads_used"] == [1, 2]  # before: "threads" 2 alone, and a third session on 2 threads said nothing
    last["train_config"]["epochs"] = 3
    save_atomic(last, tmp_path / "last.pt")
    try:
        torch.set_num_threads(2)
        with pytest.warns(UserWarning, match=r"trained on 1 and 2 thread\(s\) and continues on 2"):
            train(_config(epochs=3), data_root, tmp_path, progress=False)
    finally:
        torch.set_num_threads(threads)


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


def _positions(batch):  # (B, N, T, 2)
    return batch.positions.permute(0, 3, 2, 1)


def test_augmentation_is_a_per_scene_similarity(data_root):
    scenes = load_split(data_root, "zara1", "test")
    prepared = PreparedScenes(scenes, "npa", "laplacian")
    batch = prepared.batch(torch.arange(40))
    generator = torch.Generator().manual_seed(0)

    def pairwise(positions):  # every distance between any two points of a scene, (B, M, M)
        flat = positions.flatten(1, 2)
        return torch.cdist(flat, flat, compute_mode="donot_use_mm_for_euclid_dist")

    before = pairwise(_positions(batch))
    real = (batch.mask[:, :, None] & torch.ones_like(_positions(batch)[..., 0], dtype=torch.bool)).flatten(1)
    real_pairs = real[:, :, None] & real[:, None, :] & (before > 1e-3)

    rotated = with_graph(transformed(batch, random_similarities(len(batch.mask), generator)), "npa", "laplacian")
    assert torch.allclose(pairwise(_positions(rotated)), before, atol=1e-3)  # rotation only: a rigid motion
    assert not torch.allclose(rotated.positions, batch.positions)
    assert rotated.adjacency is batch.adjacency  # rotation-invariant: kept
    # the kept graph is the one built from the rotated scenes
    rebuilt = build_graph(_positions(rotated)[:, :, :8], rotated.mask, "npa", "laplacian")[1]
    assert torch.allclose(rebuilt, batch.adjacency, atol=1e-5)

    unbuilt = PreparedScenes(scenes, "npa", "laplacian", graph=False).batch(torch.arange(40))
    scaled = with_graph(transformed(unbuilt, random_similarities(len(batch.mask), generator, scale=2.0)), "npa",
                        "laplacian")
    ratio = torch.where(real_pairs, pairwise(_positions(scaled)) / before.clamp(min=1e-3), float("nan"))
    per_scene = ratio.flatten(1).nanmean(1)
    # one factor per scene, within [1/2, 2], and different between scenes
    assert torch.allclose(ratio.flatten(1).nan_to_num(0), (per_scene[:, None] * real_pairs.flatten(1)), atol=1e-3)
    assert ((per_scene >= 0.5 - 1e-4) & (per_scene <= 2.0 + 1e-4)).all()
    assert per_scene.std() > 0.1
    # NPA is not scale-invariant: the graph is built from the scaled scenes
    expected = build_graph(_positions(scaled)[:, :, :8], scaled.mask, "npa", "laplacian")[1]
    assert scaled.adjacency is not None and torch.allclose(scaled.adjacency, expected)
    assert not torch.allclose(scaled.adjacency, batch.adjacency, atol=1e-3)
    assert torch.equal(scaled.mask, batch.mask)


def test_observation_noise_moves_only_the_observed_positions_of_real_pedestrians(data_root):
    scenes = load_split(data_root, "zara1", "test")
    batch = PreparedScenes(scenes, "npa", "laplacian").batch(torch.arange(40))
    noise = 0.05 * torch.randn(len(batch.mask), 2, 8, batch.mask.shape[1], generator=torch.Generator().manual_seed(0))
    noisy = jittered(batch, noise)
    moved = noisy.positions - batch.positions
    real = batch.mask[:, None, None, :].expand_as(moved[:, :, :8])
    assert torch.allclose(moved[:, :, :8][real], noise[real], atol=1e-6)  # the observed steps of real pedestrians
    assert torch.equal(moved[:, :, :8][~real], torch.zeros_like(moved[:, :, :8][~real]))  # padding stays zero
    assert torch.equal(noisy.positions[:, :, 8:], batch.positions[:, :, 8:])  # the future as recorded
    # the targets are the recorded future seen from the noisy last observation
    assert torch.allclose(noisy.future_steps[:, 0], batch.future_steps[:, 0] - noise[:, :, -1].transpose(1, 2)
                          * batch.mask[..., None], atol=1e-6)
    assert noisy.adjacency is None  # the distances moved: the graph is built again, from the noisy positions
    built = with_graph(noisy, "npa", "laplacian")
    expected = build_graph(_positions(noisy)[:, :, :8], batch.mask, "npa", "laplacian")[1]
    assert built.adjacency is not None and torch.equal(built.adjacency, expected)
    assert not torch.allclose(built.adjacency, batch.adjacency, atol=1e-4)
    assert with_graph(batch, "npa", "laplacian") is batch  # a batch with its graph is kept


@pytest.mark.parametrize("kernel", ["npa", "stgcnn"])
def test_prepared_batches_equal_batches_built_from_positions(data_root, kernel):
    scenes = load_split(data_root, "zara1", "val")
    prepared = PreparedScenes(scenes, kernel, "laplacian")
    indices = torch.tensor([5, 300, 17, 120, 599, 42])  # several sizes
    batch = prepared.batch(indices)
    # the batch groups its scenes by size: match each row to its scene by size and steps
    order = indices[torch.argsort(scenes.sizes[indices], stable=True)]
    reference = make_batch(scenes, order)
    nodes, adjacency = build_graph(reference.obs, reference.mask, kernel, "laplacian")
    assert torch.equal(batch.mask, reference.mask)
    assert torch.allclose(batch.nodes, nodes, atol=1e-5)
    assert torch.allclose(batch.adjacency, adjacency, atol=1e-5)
    truth = torch.diff(reference.positions[:, :, 7:], dim=2).transpose(1, 2)
    assert torch.allclose(batch.future_steps, truth, atol=1e-5)


@pytest.mark.parametrize("head", ["probabilistic", "deterministic"])
def test_validation_metrics_match_the_evaluator(data_root, head):
    scenes = load_split(data_root, "zara1", "val")
    torch.manual_seed(3)
    model = AttentionalGCNN(ModelConfig(head=head))
    model.train()
    prepared = PreparedScenes(scenes, "npa", "laplacian")
    for scenes_of_batch in prepared.epoch_order(128, torch.Generator().manual_seed(0))[:3]:  # statistics off init
        batch = prepared.batch(scenes_of_batch)
        model(batch.nodes, batch.adjacency, batch.mask)
    slow = evaluate(network_forecaster(model, num_samples=0), scenes, seeds=(0,))
    for batches in (prepared.fixed(batch_size=256), prepared.fixed(batch_size=1024, slots=2048)):  # as train cuts
        fast = validation_metrics(model, batches)
        assert set(fast) == ({"ade", "fde", "nll", "position_nll"} if head == "probabilistic" else {"ade", "fde"})
        for name, value in fast.items():
            assert value == pytest.approx(slow[name], rel=1e-4, abs=1e-5), name


def test_validation_batches_keep_to_their_slot_budget(data_root):
    scenes = load_split(data_root, "zara1", "val")
    prepared = PreparedScenes(scenes, "npa", "laplacian")
    widest = int(scenes.sizes.max())
    slots = 4 * widest - 1  # at most three scenes of the widest size fit
    batches = prepared.fixed(batch_size=100, slots=slots)
    assert int(sum(batch.mask.sum() for batch in batches)) == int(scenes.sizes.sum())  # every pedestrian once
    shapes = [tuple(batch.mask.shape) for batch in batches]
    assert all(count <= 100 and count * width <= slots for count, width in shapes)
    assert max(width for _, width in shapes) == widest and shapes == sorted(shapes, key=lambda shape: shape[1])
    assert len(batches) > len(prepared.fixed(batch_size=100))
    assert [tuple(b.mask.shape) for b in prepared.fixed(batch_size=100, slots=1)] == [(1, n) for n in
                                                                                      scenes.sizes.sort().values.tolist()]


def test_epochs_cover_every_scene_once_in_near_equal_batches(data_root):
    scenes = _subset_scenes(data_root, 300)
    prepared = PreparedScenes(scenes, "npa", "laplacian")
    generator = torch.Generator().manual_seed(0)
    first = prepared.epoch_order(128, generator)
    assert sorted(len(b) for b in first) == [100, 100, 100]  # ⌈300 / 128⌉ = 3 batches, none a remainder
    assert torch.equal(torch.cat(first).sort().values, torch.arange(300))
    assert all(bool((scenes.sizes[b].diff() >= 0).all()) for b in first)  # sorted by size: ``batch`` keeps the order
    batch = prepared.batch(first[0])
    assert torch.equal(batch.mask.sum(1), scenes.sizes[first[0]])
    assert [b.tolist() for b in prepared.epoch_order(128, generator)] != [b.tolist() for b in first]


def _subset_scenes(data_root, count):
    scenes = load_split(data_root, "zara1", "train")
    end = int(scenes.starts[count])
    return replace(scenes, positions=scenes.positions[:end], starts=scenes.starts[: count + 1],
                   ped_ids=scenes.ped_ids[:end], first_frames=scenes.first_frames[:count],
                   scene_files=scenes.scene_files[:count])


def test_one_training_per_run_folder_and_a_fresh_start_forgets_the_old_run(tmp_path, data_root, monkeypatch):
    import fcntl
    import os

    from agcnn import train as training
    from agcnn.files import OutputError

    run = tmp_path / "run"
    run.mkdir()
    with open(run / "train.lock", "w") as held:  # a live training holds the folder's lock
        held.write(f"4242 {os.uname().nodename}")
        held.flush()
        fcntl.flock(held, fcntl.LOCK_EX)
        with pytest.raises(OutputError, match=r"being trained by another agcnn train \(process 4242 on "):
            train(_config(epochs=1), data_root, run, progress=False)
    (run / "train.lock").write_text("4242 elsewhere")  # left by a killed run, no lock held: taken over
    train(_config(epochs=1), data_root, run, progress=False)
    assert (run / "last.pt").exists() and not (run / "train.lock").exists()

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(training, "optimisation_step", interrupted)  # --no-resume, stopped in its first step
    with pytest.raises(KeyboardInterrupt):
        train(_config(epochs=1), data_root, run, resume=False, progress=False)
    # before: last.pt stayed, so the next plain run resumed the old run, with its log gone
    assert not (run / "last.pt").exists() and not (run / "log.jsonl").exists() and not (run / "train.lock").exists()


def test_train_config_rejects_bad_fields():
    with pytest.raises(ValueError, match="nll_on must be one of"):
        TrainConfig(nll_on="position")
    with pytest.raises(ValueError, match=r"alpha must lie in \[0, 1\]"):
        TrainConfig(alpha=1.5)
    with pytest.raises(ValueError, match="augment_scale must be at least 1"):
        TrainConfig(augment_scale=0.5)
    for bad in (-0.01, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="augment_noise is a σ in meters"):
            TrainConfig(augment_noise=bad)
    with pytest.raises(ValueError, match="augment_scale scales the rotated scenes of augment: it needs augment on"):
        TrainConfig(augment=False, augment_scale=2.0)  # before: recorded, never applied
    with pytest.raises(ValueError, match="nll_on='positions' is for the probabilistic head"):
        TrainConfig(model=ModelConfig(head="deterministic"), nll_on="positions")
    for seed in (-1, 2**64 + 1):  # before: an overflow error after the data had loaded
        with pytest.raises(ValueError, match=r"seed must be an integer in \[0, 2\^63\)"):
            TrainConfig(seed=seed)


def test_a_split_without_validation_fails_before_any_run_folder_exists(tmp_path):
    from conftest import write_rows

    from agcnn.data import DataError

    write_rows(tmp_path / "data" / "zara1" / "train" / "a.txt",
               [(10 * f, p, 0.4 * f, float(p)) for f in range(30) for p in (1, 2)])
    with pytest.raises(DataError, match=r"missing split folder .*zara1/val"):
        train(TrainConfig(split="zara1", epochs=1), tmp_path / "data", tmp_path / "runs" / "main", progress=False)
    assert not (tmp_path / "runs").exists()
    # without a test part, agcnn train (train_and_ship) refuses before its first epoch (before: after every epoch)
    from agcnn.pipeline import train_and_ship

    write_rows(tmp_path / "data" / "zara1" / "val" / "a.txt",
               [(10 * f, p, 0.4 * f, float(p)) for f in range(30) for p in (1, 2)])
    with pytest.raises(DataError, match=r"missing split folder .*zara1/test"):
        train_and_ship(tmp_path / "data", "zara1", epochs=1, out_dir=tmp_path / "runs")
    assert not (tmp_path / "runs").exists()


def test_step_flops_counts_a_convolution_forward_and_backward_by_hand():
    from agcnn.benchmarks.training import _step_flops

    conv = torch.nn.Conv2d(8, 12, (3, 3), padding=1)
    x = torch.randn(4, 8, 5, 7, requires_grad=True)
    forward = 2 * 4 * 12 * 8 * 3 * 3 * 5 * 7  # 2 FLOP per multiply-add, every output of every input channel
    assert _step_flops(lambda: conv(x)) == forward
    # backward: the input's gradient and the weight's gradient, each as much arithmetic as the forward pass
    assert _step_flops(lambda: conv(x).sum().backward()) == 3 * forward


def test_training_arithmetic_counts_the_epoch_it_times(data_root):
    from agcnn.benchmarks.training import training_arithmetic

    result = training_arithmetic(data_root, "univ", epochs=1, repeats=2)
    scenes = load_split(data_root, "univ", "train")
    data = PreparedScenes(scenes, "npa", "symmetric")
    order = data.epoch_order(128, torch.Generator().manual_seed(0))
    assert result["scenes"] == len(scenes) and result["batches"] == len(order)
    # the padded slots of the epoch's batches (B × widest scene each), counted independently of the benchmark
    padded = sum(len(batch) * int(data.sizes[batch].max()) for batch in order)
    assert result["real_slot_share"] == pytest.approx(scenes.num_peds / padded)
    largest = result["largest_step"]
    assert 0 < largest["gflop"] < result["epoch_gflop"]
    assert largest["scenes"] * largest["slots"] == max(len(batch) * int(data.sizes[batch].max()) for batch in order)
    assert result["arithmetic_seconds_per_epoch"] == pytest.approx(result["epoch_gflop"] / largest["gflops"])


def test_the_run_folder_stays_locked_through_the_fits_test_and_final_checkpoint(tmp_path, data_root, monkeypatch):
    """Before, the lock ended with train(): a second run could delete the log while the first tested and wrote
    final.pt (which then recorded 0 s of training)."""
    from agcnn import pipeline

    seen = []
    original = pipeline.evaluate

    def evaluate(*args, **kwargs):  # the test evaluation, after train() has returned
        seen.append((tmp_path / "runs" / "zara1-probabilistic" / "train.lock").exists())
        return original(*args, **kwargs)

    monkeypatch.setattr(pipeline, "evaluate", evaluate)
    final = pipeline.train_and_ship(data_root, "zara1", epochs=1, limit_scenes=32, out_dir=tmp_path / "runs")
    assert seen == [True] and final.exists() and not (final.parent / "train.lock").exists()
