"""Occupancy grids, the geometric rule and the shipped 3D CNN on held-out simulated clusters."""

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from agcnn.labelling.classifier import (
    GRID,
    ClassifierConfig,
    ClusterNet,
    GeometricRule,
    load_classifier,
    pedestrian_probability,
    shape_features,
    train_classifier,
    voxelise,
)

CITR = Path(os.environ.get("AGCNN_CITR", "/work/shared/datasets/citr"))


def board(rng: np.random.Generator, centre, count: int = 300) -> np.ndarray:
    """A flat 1 m x 2 m board facing the sensor at the origin (its plane is perpendicular to the x axis)."""
    return np.column_stack([np.full(count, centre[0]) + rng.normal(0, 0.01, count),
                            centre[1] + rng.uniform(-0.5, 0.5, count), rng.uniform(0.2, 2.0, count)])


def person(rng: np.random.Generator, centre, count: int = 300) -> np.ndarray:
    """The near half of a 0.25 m body cylinder, 1.75 m tall."""
    angle = rng.uniform(np.pi / 2, 3 * np.pi / 2, count)
    return np.column_stack([centre[0] + 0.25 * np.cos(angle), centre[1] + 0.25 * np.sin(angle),
                            rng.uniform(0.2, 1.75, count)])


def test_voxel_grid_is_centred_and_turned_towards_the_sensor():
    # one point 0.5 m behind the centre (away from the sensor) at 1.2 m height, seen along +y
    points = np.array([[0.0, 10.5, 1.2]])
    grid = voxelise(points, np.zeros(1, dtype=int), np.array([[0.0, 10.0]]), np.zeros(2))
    assert grid.shape == (1, 1, GRID, GRID, GRID) and grid.sum() == 1
    expected = (int((0.5 + 1.0) / 2.0 * GRID), GRID // 2, int(1.2 / 2.4 * GRID))
    assert tuple(torch.nonzero(grid[0, 0])[0].tolist()) == expected
    # a point outside the grid is dropped
    assert voxelise(np.array([[0.0, 12.0, 1.0]]), np.zeros(1, dtype=int), np.array([[0.0, 10.0]]), np.zeros(2)).sum() == 0


def test_geometric_rule_separates_a_board_from_a_person():
    rng = np.random.default_rng(0)
    points = np.concatenate([board(rng, (8.0, 0.0)), person(rng, (8.0, 3.0))])
    features = shape_features(points, np.repeat([0, 1], 300), 2)
    assert features[0, 0] < 0.02 and features[1, 0] > 0.05  # thickness
    np.testing.assert_allclose(features[:, 2], [2.0, 1.75], atol=0.01)  # height
    assert GeometricRule()(features).tolist() == [False, True]


def test_cnn_learns_boards_from_people_and_has_an_image_branch():
    rng = np.random.default_rng(1)
    clouds = [board(rng, (rng.uniform(5, 20), rng.uniform(-2, 2)), 150) if k % 2 else
              person(rng, (rng.uniform(5, 20), rng.uniform(-2, 2)), 150) for k in range(60)]
    centres = np.stack([np.median(c[:, :2], 0) for c in clouds])
    voxels = voxelise(np.concatenate(clouds), np.repeat(np.arange(60), 150), centres, np.zeros(2))
    labels = torch.tensor([1 - k % 2 for k in range(60)])
    model = train_classifier(voxels[:40], labels[:40], epochs=8, batch_size=8, progress=False)
    probability, embeddings = pedestrian_probability(model, voxels[40:])
    assert ((probability >= 0.5) == labels[40:].numpy().astype(bool)).mean() >= 0.9
    assert embeddings.shape == (20, model.head.in_features)
    both = ClusterNet(ClassifierConfig(image_branch=True))
    assert both(voxels[:3], torch.zeros(3, 3, 64, 32)).shape == (3,)
    with pytest.raises(ValueError, match="image patches"):
        both(voxels[:3])


@pytest.mark.skipif(not CITR.is_dir(), reason="needs the CITR data (AGCNN_CITR)")
def test_shipped_cnn_is_far_above_chance_on_held_out_simulated_clusters(tmp_path):
    """A log simulated with a seed the shipped classifier never saw: its clusters labelled by the simulator."""
    from agcnn.labelling.experiment import cluster_set
    from agcnn.labelling.pipeline import LabelConfig
    from agcnn.sensorsim.simulate import SimConfig, find_sources, simulate_log

    source = find_sources(CITR, None, clip="front_interaction_02")[0]
    simulate_log(source, tmp_path / "log", SimConfig(), seed=12345, seconds=2.0, progress=False)
    data = cluster_set([tmp_path / "log"], LabelConfig(), progress=False)
    assert (data.label == 1).sum() >= 20 and (data.label == 0).sum() >= 5, np.bincount(data.label)
    model, _, _ = load_classifier()
    probability, _ = pedestrian_probability(model, data.voxels)
    keep = probability >= 0.5
    assert keep[data.label == 1].mean() >= 0.9 and (~keep[data.label == 0]).mean() >= 0.9
