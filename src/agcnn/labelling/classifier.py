"""Pedestrian or not: a small 3D CNN on the cluster's occupancy grid (plus an optional 2D CNN on the image
patch, concatenated before the final layer as in the paper), and the plain geometric rule it is compared with.

A poster board that shows people gets a confident 2D detection, but its lidar points lie on a
plane; a person's front surface is curved and about as tall as a person. The grid is centred
on the cluster and turned so that its x axis points away from the sensor, so a board facing
the vehicle always looks the same.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from ..checkpoint import read_checkpoint, save_atomic
from ..data import DataError

GRID = 16  # voxels per side
HALF_WIDTH = 1.0  # m: the grid spans ±1 m around the cluster centre on the ground plane
HEIGHT = 2.4  # m above the ground
PATCH = (64, 32)  # image patch (height, width) of the 2D branch
SHIPPED = Path(__file__).with_name("classifier.pt")


def voxelise(points: np.ndarray, cluster: np.ndarray, centres: np.ndarray, sensor: np.ndarray) -> torch.Tensor:
    """Occupancy grids (K, 1, G, G, G) of K clusters.

    points (M, 3) base_link, cluster (M,) index 0..K-1 of each point's cluster, centres (K, 2) on the
    ground plane, sensor (2,): the grid's x axis is the direction from the sensor to the centre.
    """
    count = len(centres)
    bearing = np.arctan2(centres[:, 1] - sensor[1], centres[:, 0] - sensor[0])[cluster]
    rel = points[:, :2] - centres[cluster]
    cos, sin = np.cos(bearing), np.sin(bearing)
    local = np.column_stack([cos * rel[:, 0] + sin * rel[:, 1], -sin * rel[:, 0] + cos * rel[:, 1], points[:, 2]])
    scale = np.array([GRID / (2 * HALF_WIDTH), GRID / (2 * HALF_WIDTH), GRID / HEIGHT])
    index = np.floor((local + np.array([HALF_WIDTH, HALF_WIDTH, 0.0])) * scale).astype(np.int64)
    keep = ((index >= 0) & (index < GRID)).all(1)
    flat = ((cluster[keep] * GRID + index[keep, 0]) * GRID + index[keep, 1]) * GRID + index[keep, 2]
    grid = np.zeros(count * GRID**3, dtype=np.float32)
    grid[flat] = 1.0
    return torch.from_numpy(grid.reshape(count, 1, GRID, GRID, GRID))


@dataclass(frozen=True)
class ClassifierConfig:
    image_branch: bool = False  # a 2D CNN on RGB patches (PATCH) when the log has images
    channels: int = 8


class ClusterNet(nn.Module):
    """3D CNN on occupancy grids, optionally with a 2D CNN on image patches; one pedestrian logit."""

    def __init__(self, config: ClassifierConfig = ClassifierConfig()) -> None:
        super().__init__()
        self.config = config
        c = config.channels

        def block(conv: type[nn.Module], pool: type[nn.Module], cin: int, cout: int) -> list[nn.Module]:
            return [conv(cin, cout, 3, padding=1), nn.ReLU(), pool(2)]

        self.voxels = nn.Sequential(*block(nn.Conv3d, nn.MaxPool3d, 1, c), *block(nn.Conv3d, nn.MaxPool3d, c, 2 * c),
                                    nn.Conv3d(2 * c, 4 * c, 3, padding=1), nn.ReLU(), nn.AdaptiveMaxPool3d(1),
                                    nn.Flatten())
        self.image = (nn.Sequential(*block(nn.Conv2d, nn.MaxPool2d, 3, c), *block(nn.Conv2d, nn.MaxPool2d, c, 2 * c),
                                    nn.Conv2d(2 * c, 4 * c, 3, padding=1), nn.ReLU(), nn.AdaptiveMaxPool2d(1),
                                    nn.Flatten()) if config.image_branch else None)
        self.head = nn.Linear(4 * c * (2 if config.image_branch else 1), 1)

    def features(self, voxels: torch.Tensor, patches: torch.Tensor | None = None) -> torch.Tensor:
        """The embedding before the final layer (K, F): both branches concatenated."""
        parts = [self.voxels(voxels)]
        if self.image is not None:
            if patches is None:
                raise ValueError("this classifier has an image branch: give image patches")
            parts.append(self.image(patches))
        return torch.cat(parts, 1)

    def forward(self, voxels: torch.Tensor, patches: torch.Tensor | None = None) -> torch.Tensor:
        return self.head(self.features(voxels, patches))[:, 0]


def train_classifier(voxels: torch.Tensor, labels: torch.Tensor, patches: torch.Tensor | None = None,
                     config: ClassifierConfig = ClassifierConfig(), epochs: int = 30, seed: int = 0,
                     batch_size: int = 128, progress: bool = True, blank: float = 0.1) -> ClusterNet:
    """Fit a ``ClusterNet`` on grids (K, 1, G, G, G) with labels (K,) 1 = pedestrian; classes weighted equally.

    With the image branch, ``patches`` (K, 3, H, W) are float in 0..1 or uint8 (divided by 255 per batch); a
    ``blank`` share of them is zeroed in each batch, so the model also decides on a cluster with no image view
    (the labeller's lidar-only clusters get blank patches)."""
    if config.image_branch != (patches is not None):
        raise ValueError("give image patches exactly when the classifier has an image branch")
    torch.manual_seed(seed)
    model = ClusterNet(config)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    positives = labels.sum().clamp(min=1)
    loss_fn = nn.BCEWithLogitsLoss(pos_weight=(len(labels) - positives) / positives)
    generator = torch.Generator().manual_seed(seed)
    model.train()
    for _ in tqdm(range(epochs), desc="classifier", disable=not progress):
        for batch in torch.randperm(len(labels), generator=generator).split(batch_size):
            flip = torch.rand(1, generator=generator).item() < 0.5  # mirror left/right: no side is special
            grid = voxels[batch].flip(3) if flip else voxels[batch]
            image = None
            if patches is not None:
                image = patches[batch].float() / 255.0 if patches.dtype == torch.uint8 else patches[batch]
                image = (image.flip(3) if flip else image) * (torch.rand(len(batch), 1, 1, 1, generator=generator)
                                                               >= blank)
            loss = loss_fn(model(grid, image), labels[batch].float())
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
    return model.eval()


def pedestrian_probability(model: ClusterNet, voxels: torch.Tensor, patches: torch.Tensor | None = None,
                           batch_size: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """Probabilities (K,) and embeddings (K, F) of K clusters."""
    probs, feats = [], []
    with torch.inference_mode():
        for start in range(0, len(voxels), batch_size):
            part = slice(start, start + batch_size)
            f = model.features(voxels[part], None if patches is None else patches[part])
            probs.append(torch.sigmoid(model.head(f)[:, 0]))
            feats.append(f)
    if not probs:
        return np.zeros(0), np.zeros((0, model.head.in_features), dtype=np.float32)
    return torch.cat(probs).numpy(), torch.cat(feats).numpy()


# --- the geometric rule -----------------------------------------------------------------------------

def shape_features(points: np.ndarray, cluster: np.ndarray, count: int) -> np.ndarray:
    """(K, 3) per cluster: thickness and width (m, square roots of the ground-plane PCA eigenvalues) and height."""
    weights = np.bincount(cluster, minlength=count).astype(float)
    mean = np.stack([np.bincount(cluster, points[:, a], count) for a in range(2)], 1) / weights[:, None]
    d = points[:, :2] - mean[cluster]
    cov = np.stack([np.bincount(cluster, d[:, i] * d[:, j], count) for i, j in ((0, 0), (0, 1), (1, 1))], 1)
    cov = cov / weights[:, None]
    matrices = np.stack([cov[:, [0, 1]], cov[:, [1, 2]]], 1)  # (K, 2, 2)
    eig = np.linalg.eigvalsh(matrices)  # ascending
    height = np.full(count, -np.inf)
    np.maximum.at(height, cluster, points[:, 2])
    return np.column_stack([np.sqrt(np.clip(eig[:, 0], 0, None)), np.sqrt(np.clip(eig[:, 1], 0, None)), height])


@dataclass(frozen=True)
class GeometricRule:
    """A cluster is a pedestrian if it is thick enough (not a board), not too wide and of a person's height."""

    min_thickness: float = 0.04
    max_width: float = 0.5
    min_height: float = 1.0
    max_height: float = 2.2

    def __call__(self, features: np.ndarray) -> np.ndarray:
        thickness, width, height = features.T
        return ((thickness >= self.min_thickness) & (width <= self.max_width)
                & (height >= self.min_height) & (height <= self.max_height))


def fit_geometric_rule(features: np.ndarray, labels: np.ndarray) -> GeometricRule:
    """The thresholds with the best balanced accuracy on training clusters (grid search over two of them)."""
    best, best_score = GeometricRule(), -1.0
    for thickness in np.linspace(0.0, 0.15, 31):
        for width in np.linspace(0.2, 1.5, 27):
            rule = GeometricRule(min_thickness=float(thickness), max_width=float(width))
            keep = rule(features)
            score = keep[labels == 1].mean() + (~keep[labels == 0]).mean()
            if score > best_score:
                best, best_score = rule, score
    return best


# --- shipped weights ---------------------------------------------------------------------------------

def save_classifier(model: ClusterNet, rule: GeometricRule, path: str | os.PathLike, meta: dict) -> None:
    """Weights, configuration, the fitted geometric rule and training metadata in one small file."""
    save_atomic({"config": asdict(model.config), "state_dict": model.state_dict(), "geometric_rule": asdict(rule),
                 **meta}, path)


def load_classifier(path: str | os.PathLike | None = None) -> tuple[ClusterNet, GeometricRule, dict]:
    """The classifier at ``path`` (default: the shipped one)."""
    path = Path(path) if path is not None else SHIPPED
    if not path.exists():
        raise FileNotFoundError(f"{path}: no classifier weights (train them with 'agcnn label train-classifier')")
    blob = read_checkpoint(path)  # weights only: a classifier file cannot run code (issue 9 item 1)
    try:
        model = ClusterNet(ClassifierConfig(**blob["config"]))
        model.load_state_dict(blob["state_dict"])
        rule = GeometricRule(**blob["geometric_rule"])
    except (KeyError, TypeError, RuntimeError) as error:
        raise DataError(f"{path}: not a pedestrian-classifier file ({error})") from None
    return model.eval(), rule, blob
