import math

import numpy as np
import pytest
import torch

from agcnn.graph import build_graph, displacements, edge_weights, normalise


def _scene(points):
    """(N, 2) positions at one step → (1, N, 1, 2) observed positions and an all-true mask."""
    pos = torch.tensor(points, dtype=torch.float32)[None, :, None, :]
    return pos, torch.ones(1, pos.shape[1], dtype=torch.bool)


def test_npa_hand_computed():
    # pedestrian 0 at the origin, 1 at distance 1, 2 at distance 3 (and 2 from 1... no: (3,0) -> 2 from 1)
    pos, mask = _scene([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0]])
    a = edge_weights(pos, mask, "npa")[0, 0]
    e1, e3 = math.exp(-1), math.exp(-3)
    assert a[0].tolist() == pytest.approx([0.0, e1 / (e1 + e3), e3 / (e1 + e3)], abs=1e-6)
    e2 = math.exp(-2)
    assert a[1].tolist() == pytest.approx([e1 / (e1 + e2), 0.0, e2 / (e1 + e2)], abs=1e-6)
    assert a[0, 1] > a[0, 2]  # the closer neighbour gets more attention
    literal = edge_weights(pos, mask, "npa-literal")[0, 0]
    assert literal[0, 2] > literal[0, 1]  # Eq. 2 as printed does the opposite
    assert literal[0].tolist() == pytest.approx([0.0, math.e / (math.e + math.e**3), math.e**3 / (math.e + math.e**3)], abs=1e-6)


def test_npa_self_hand_computed_and_a_far_neighbour_is_as_good_as_none():
    pos, mask = _scene([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0]])
    a = edge_weights(pos, mask, "npa-self")[0, 0]
    e1, e2, e3 = math.exp(-1), math.exp(-2), math.exp(-3)
    assert a[0].tolist() == pytest.approx([0.0, e1 / (1 + e1 + e3), e3 / (1 + e1 + e3)], abs=1e-6)
    assert a[1].tolist() == pytest.approx([e1 / (1 + e1 + e2), 0.0, e2 / (1 + e1 + e2)], abs=1e-6)
    # under npa one neighbour weighs 1 at 3 m and at 100 m; under npa-self its weight falls with the distance, and at
    # 100 m the walker's normalised graph row is the lone walker's
    for kernel, at_3, at_100 in (("npa", 1.0, 1.0), ("npa-self", math.exp(-3) / (1 + math.exp(-3)), 0.0)):
        weights = [edge_weights(*_scene([[0.0, 0.0], [d, 0.0]]), kernel)[0, 0, 0, 1].item() for d in (3.0, 100.0)]
        assert weights == pytest.approx([at_3, at_100], abs=1e-7), kernel
    for normalisation in ("symmetric", "laplacian"):
        far = normalise(edge_weights(*_scene([[0.0, 0.0], [100.0, 0.0]]), "npa-self"), None, normalisation)[0, 0]
        alone = normalise(edge_weights(*_scene([[0.0, 0.0]]), "npa-self"), None, normalisation)[0, 0]
        assert far[0, 0].item() == pytest.approx(alone[0, 0].item(), abs=1e-7) and abs(far[0, 1].item()) < 1e-30


def test_symmetric_normalisation_hand_computed():
    a = torch.tensor([[[[0.0, 1.0, 0.0], [1.0, 0.0, 3.0], [0.0, 3.0, 0.0]]]])
    mask = torch.ones(1, 3, dtype=torch.bool)
    got = normalise(a, mask, "symmetric")[0, 0]
    d = np.array([2.0, 5.0, 4.0])
    full = np.array([[1, 1, 0], [1, 1, 3], [0, 3, 1]], dtype=float)
    expected = full / np.sqrt(d[:, None] * d[None, :])
    assert np.allclose(got.numpy(), expected, atol=1e-6)
    lap = normalise(a, mask, "laplacian")[0, 0]
    assert np.allclose(lap.numpy(), np.eye(3) - expected, atol=1e-6)


def test_npa_graph_is_half_identity_plus_half_attention():
    pos, mask = _scene([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0]])
    _, adj = build_graph(pos, mask, "npa")
    a = edge_weights(pos, mask, "npa")[0, 0]
    # every NPA row sums to 1, so D̃ = 2 and Â = (A + I) / 2
    assert torch.allclose(adj[0, 0], (a + torch.eye(3)) / 2, atol=1e-6)


def test_edge_cases_are_finite_and_documented():
    single, mask1 = _scene([[2.0, 2.0]])
    for kernel in ("npa", "npa-literal", "stgcnn"):
        _, adj = build_graph(single, mask1, kernel)
        assert adj.tolist() == [[[[1.0]]]]
    coincident, mask2 = _scene([[1.0, 1.0], [1.0, 1.0], [4.0, 5.0]])
    a = edge_weights(coincident, mask2, "npa")[0, 0]
    assert torch.isfinite(a).all()
    assert a[0, 1] == pytest.approx(1 / (1 + math.exp(-5)), abs=1e-6)
    # padded slot: zero rows and columns, real part unchanged
    padded = torch.cat([coincident, torch.full((1, 1, 1, 2), 99.0)], dim=1)
    mask_p = torch.tensor([[True, True, True, False]])
    for kernel in ("npa", "stgcnn"):
        _, adj_p = build_graph(padded, mask_p, kernel)
        _, adj = build_graph(coincident, mask2, kernel)
        assert torch.isfinite(adj_p).all()
        assert (adj_p[0, 0, 3] == 0).all() and (adj_p[0, 0, :, 3] == 0).all()
        assert torch.allclose(adj_p[0, 0, :3, :3], adj[0, 0])


def _reference_stgcnn(vel):
    """Loop implementation of the Social-STGCNN reference graph for one step."""
    n = len(vel)
    a = np.eye(n)
    for h in range(n):
        for k in range(h + 1, n):
            norm = math.hypot(*(vel[h] - vel[k]))
            a[h, k] = a[k, h] = 0.0 if norm == 0 else 1.0 / norm
    d = a.sum(1)
    return np.eye(n) - a / np.sqrt(d[:, None] * d[None, :])


def test_stgcnn_kernel_matches_reference_loops():
    gen = torch.Generator().manual_seed(3)
    pos = torch.randn(1, 5, 4, 2, generator=gen).cumsum(2)
    pos[0, 3] = pos[0, 2] + 1.0  # same displacements as ped 2: zero edge
    mask = torch.ones(1, 5, dtype=torch.bool)
    nodes, adj = build_graph(pos, mask, "stgcnn", "laplacian")
    vel = displacements(pos)[0].numpy()  # (N, T, 2)
    for t in range(4):
        assert np.allclose(adj[0, t].numpy(), _reference_stgcnn(vel[:, t]), atol=1e-5)
    assert torch.allclose(nodes[0].permute(1, 2, 0), displacements(pos)[0].transpose(0, 1))
    assert (nodes[0, :, 0] == 0).all()  # first observed step has zero displacement


def test_graph_is_vectorised_over_batch_and_time():
    gen = torch.Generator().manual_seed(0)
    pos = torch.randn(3, 6, 8, 2, generator=gen)
    mask = torch.tensor([[True] * 6, [True] * 4 + [False] * 2, [True] * 1 + [False] * 5])
    _, adj = build_graph(pos, mask, "npa")
    for b in range(3):
        n = int(mask[b].sum())
        _, single = build_graph(pos[b : b + 1, :n], mask[b : b + 1, :n], "npa")
        assert torch.allclose(adj[b, :, :n, :n], single[0], atol=1e-6)
