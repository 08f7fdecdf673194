import json
import os
import socket
from dataclasses import replace

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from agcnn.distributed import Context, SyncMaskedBatchNorm, shard
from agcnn.train import TrainConfig, train

CONFIG = TrainConfig(split="zara1", epochs=2, batch_size=32, limit_scenes=64)


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _worker(rank: int, world_size: int, port: int, data_root: str, out_dir: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), LOCAL_RANK=str(rank),
                      WORLD_SIZE=str(world_size))
    torch.set_num_threads(1)
    try:
        train(CONFIG, data_root, out_dir, progress=False)
    finally:
        dist.destroy_process_group()


def test_two_processes_train_the_same_model_as_one(tmp_path, data_root):
    train(CONFIG, data_root, tmp_path / "one", progress=False)
    mp.spawn(_worker, args=(2, _free_port(), str(data_root), str(tmp_path / "two")), nprocs=2)
    one = torch.load(tmp_path / "one" / "last.pt", weights_only=False)
    two = torch.load(tmp_path / "two" / "last.pt", weights_only=False)
    assert one["model"].keys() == two["model"].keys()
    for name, value in one["model"].items():  # weights and the batch-norm running statistics
        assert torch.allclose(value.double(), two["model"][name].double(), rtol=0, atol=1e-5), name
    log_one, log_two = ([json.loads(line) for line in (tmp_path / run / "log.jsonl").read_text().splitlines()]
                        for run in ("one", "two"))
    assert [r["epoch"] for r in log_two] == [0, 1]  # rank 0 alone logs: each epoch once
    for a, b in zip(log_one, log_two, strict=True):
        assert abs(a["train_loss"] - b["train_loss"]) < 1e-5 and abs(a["val_score"] - b["val_score"]) < 1e-5


def test_shards_cover_a_batch_once():
    indices = torch.arange(7)
    parts = [indices[shard(indices, Context(rank, 3))] for rank in range(3)]
    assert [len(p) for p in parts] == [2, 3, 2]
    assert torch.equal(torch.cat(parts), indices)


def test_synchronised_batch_norm_shares_its_statistics_without_padding_too():
    """A rank whose shard has no padding (mask None) must still sum its statistics over the ranks, not take the
    one-process fused kernel."""
    class Counting(SyncMaskedBatchNorm):
        calls = 0

        def reduce(self, total: torch.Tensor) -> torch.Tensor:
            Counting.calls += 1
            return total

    Counting(3).train()(torch.randn(2, 3, 4, 5), None)
    assert Counting.calls == 2  # the count and sums, then the squared deviations


def test_fewer_training_scenes_than_processes_is_refused(tmp_path, data_root, monkeypatch):
    """Each rank trains on a part of every global batch: a run with fewer scenes than ranks is refused up front,
    not left to crash one rank inside a batch while the others wait."""
    import pytest

    import agcnn.train

    monkeypatch.setattr(agcnn.train.distributed, "setup", lambda: Context(rank=0, world_size=4))
    config = TrainConfig(split="zara1", epochs=1, limit_scenes=3)
    with pytest.raises(ValueError, match="3 training scene\\(s\\) in batches of at most 128 give batches of 3 "
                                         "scene\\(s\\) for 4 processes"):
        train(config, data_root, tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()
    # enough scenes, but batches of 5 and 4 (9 in batches of at most 5) for 5 processes: before, one rank got an
    # empty shard of the 4 and crashed inside the batch
    monkeypatch.setattr(agcnn.train.distributed, "setup", lambda: Context(rank=0, world_size=5))
    with pytest.raises(ValueError, match=r"give batches of 4 scene\(s\) for 5 processes.*larger batch size"):
        train(replace(config, limit_scenes=9, batch_size=5), data_root, tmp_path / "run", progress=False)
