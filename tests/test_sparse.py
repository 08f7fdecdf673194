import math
import time

import pytest
import torch

from agcnn.graph import (
    SPARSE_ABOVE,
    SPARSE_NEIGHBOURS,
    aggregate,
    build_graph,
    build_sparse_graph,
    graph_neighbours,
    sparse_threshold,
)
from agcnn.model import AttentionalGCNN, ModelConfig


def _scenes(batch: int, count: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    positions = (torch.randn(batch, count, 8, 2, generator=generator) * 0.3).cumsum(2) + \
        torch.rand(batch, count, 1, 2, generator=generator) * 10
    mask = torch.ones(batch, count, dtype=torch.bool)
    mask[1, count - 3:] = False  # a padded scene
    mask[2, 1:] = False  # a pedestrian alone
    return positions, mask


@pytest.mark.parametrize("kernel", ["npa", "npa-self"])
@pytest.mark.parametrize("normalisation", ["symmetric", "laplacian"])
def test_sparse_equals_dense_when_every_neighbour_is_kept(normalisation, kernel):
    positions, mask = _scenes(3, 9)
    nodes, dense = build_graph(positions, mask, kernel, normalisation)
    sparse_nodes, sparse = build_sparse_graph(positions, mask, 8, kernel, normalisation)  # k = N - 1
    assert torch.equal(nodes, sparse_nodes)
    features = torch.randn(3, 5, 8, 9)
    assert torch.allclose(aggregate(features, sparse), aggregate(features, dense), atol=1e-6)
    torch.manual_seed(0)
    model = AttentionalGCNN(ModelConfig(normalisation=normalisation, graph_kernel=kernel)).eval()
    with torch.no_grad():
        assert torch.allclose(model(nodes, sparse, mask), model(nodes, dense, mask), atol=1e-5)


def test_sparse_keeps_the_k_nearest_with_npa_weights_among_them():
    # three pedestrians standing on a line at x = 0, 1 and 10: with k = 1 each keeps only its nearest
    positions = torch.tensor([0.0, 1.0, 10.0])[None, :, None, None].expand(1, 3, 8, 1)
    positions = torch.cat([positions, torch.zeros_like(positions)], dim=-1)
    _, sparse = build_sparse_graph(positions, None, 1, "npa", "symmetric")
    assert sparse.neighbour[0, :, 0].tolist() == [1, 0, 1]  # the same neighbours at every step
    # one neighbour: NPA weight 1, degree 2 for all, so Â = (A + I) / 2
    assert torch.allclose(sparse.weight[0, :, 0], torch.full((3, 8), 0.5))  # (N, T) of the one slot
    assert torch.allclose(sparse.self_weight[0], torch.full((3, 8), 0.5))
    # the dense graph gives pedestrian 0 the far one too: weight e^-10 / (e^-1 + e^-10) of its row
    dense = build_graph(positions, None, "npa", "symmetric")[1][0, 0]
    assert dense[0, 2] == pytest.approx(0.5 * math.exp(-10) / (math.exp(-1) + math.exp(-10)), rel=1e-4)


def test_a_sparse_graph_of_no_neighbours_keeps_only_the_self_loops():
    positions, mask = _scenes(3, 9)
    _, sparse = build_sparse_graph(positions, mask, 0, "npa", "symmetric")
    assert sparse.neighbour.shape == (3, 9, 0) and sparse.weight.shape == (3, 9, 0, 8)
    assert torch.equal(sparse.self_weight, mask[..., None].float().expand(3, 9, 8))  # Â = I on real nodes
    features = torch.randn(3, 5, 8, 9)
    assert torch.equal(aggregate(features, sparse), features * mask[:, None, None, :])


def test_run_network_switches_to_the_sparse_graph_above_the_threshold():
    assert graph_neighbours(SPARSE_ABOVE, "npa") is None
    assert graph_neighbours(SPARSE_ABOVE + 1, "npa") == SPARSE_NEIGHBOURS
    assert graph_neighbours(10_000, "stgcnn") is None  # its 1/|Δv| weights do not fall with distance
    with sparse_threshold(0):
        assert graph_neighbours(2, "npa") == SPARSE_NEIGHBOURS
    with sparse_threshold(None):
        assert graph_neighbours(10_000, "npa") is None
    assert graph_neighbours(SPARSE_ABOVE + 1, "npa") == SPARSE_NEIGHBOURS  # restored
    with pytest.raises(ValueError, match="needs an NPA kernel"):
        build_sparse_graph(torch.zeros(1, 3, 8, 2), None, 2, "stgcnn")


def test_sparse_cost_grows_linearly():
    torch.set_num_threads(1)
    model = AttentionalGCNN(ModelConfig(equivariant=True)).eval()

    def seconds(count: int) -> float:
        side = math.sqrt(count / 0.25)  # constant density
        positions = torch.rand(1, count, 1, 2) * side + torch.randn(1, count, 8, 2).cumsum(2) * 0.2
        best = math.inf
        for _ in range(3):
            start = time.process_time()
            with torch.inference_mode():
                model(*build_sparse_graph(positions, None, 8, "npa", "laplacian"))
            best = min(best, time.process_time() - start)
        return best

    seconds(500)  # warm-up
    small, large = seconds(2000), seconds(8000)
    assert large / small < 8  # 4× the pedestrians: linear 4×, the dense graph's quadratic cost 16×


def test_sparse_graph_trains_with_finite_gradients_where_pedestrians_coincide():
    # two pedestrians on one spot, and a lone one padded: distance 0 on real and on unused slots
    positions = torch.zeros(2, 3, 8, 2)
    positions[0, 2] = 1.0
    positions[0, :, :, 0] += torch.arange(8) * 0.4  # walking, so the displacements are not all zero
    positions.requires_grad_(True)
    mask = torch.tensor([[True, True, True], [True, False, False]])
    nodes, sparse = build_sparse_graph(positions, mask, 2, "npa", "symmetric")
    # the edge weights are data (computed in place, no gradient); the positions keep theirs through the nodes
    assert not sparse.weight.requires_grad and not sparse.self_weight.requires_grad
    assert torch.isfinite(sparse.weight).all() and torch.isfinite(sparse.self_weight).all()
    torch.manual_seed(0)
    model = AttentionalGCNN(ModelConfig(equivariant=True, normalisation="symmetric"))
    model(nodes, sparse, mask).square().sum().backward()
    assert positions.grad is not None and torch.isfinite(positions.grad).all() and positions.grad.abs().sum() > 0
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


def test_nearest_candidates_never_list_a_pedestrian_as_its_own_neighbour_when_others_coincide():
    """Ten pedestrians on one spot (the k-d tree returns them in any order, itself not always first) and two far
    away: each keeps k others, never itself, each once; the far pair keep each other."""
    from agcnn.graph import nearest_candidates

    positions = torch.zeros(1, 12, 8, 2)
    positions[0, 10:, :, 0] = torch.tensor([50.0, 51.0])[:, None]
    index, valid = nearest_candidates(positions, None, 3)
    assert valid.all()
    for row, near in enumerate(index[0].tolist()):
        assert row not in near and len(set(near)) == 3
        assert set(near) <= (set(range(10)) if row < 10 else set(range(12)))
    assert 11 in index[0, 10].tolist() and 10 in index[0, 11].tolist()


def test_the_default_k_is_the_smallest_the_training_scenes_accept():
    """k is chosen on training scenes, never on test: the smallest k whose mean μ-path change is within 1e-3 m
    on every split; the committed selection gives the shipped default."""
    import json

    from conftest import REPO

    from agcnn.benchmarks.scaling import choose_neighbours
    from agcnn.graph import SPARSE_NEIGHBOURS

    change = {"neighbours": [4, 8, 16], "splits": {"a": {"4": {"mean_m": 2e-3}, "8": {"mean_m": 5e-4}, "16": {"mean_m": 0}},
                                                   "b": {"4": {"mean_m": 1e-4}, "8": {"mean_m": 1e-3}, "16": {"mean_m": 0}}}}
    assert choose_neighbours(change) == 8  # 4 misses on split a; 8 is within the tolerance on both
    assert choose_neighbours(change, tolerance=1e-4) == 16
    selection = json.loads((REPO / "results" / "sparse_graph_train.json").read_text())
    assert selection["phase"] == "train" and choose_neighbours(selection) == SPARSE_NEIGHBOURS
