"""Trajectory files → fixed-length scenes → padded batches.

A *scene* is every pedestrian present over one window of ``obs_len + pred_len``
consecutive unique frames of one file, exactly as the Social-GAN / Social-STGCNN
loader cuts them (stride 1, pedestrians must be present in every frame of the
window, at least ``min_peds`` of them), so results compare with published tables.
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

SPLITS = ("eth", "hotel", "univ", "zara1", "zara2")
PHASES = ("train", "val", "test")
DATA_ENV = "AGCNN_DATA"


class DataError(ValueError):
    """Malformed trajectory data; the message names the file and line."""


def resolve_data_root(data: str | os.PathLike | None) -> Path:
    """Return the ETH/UCY root from ``--data`` or ``$AGCNN_DATA``."""
    root = data if data is not None else os.environ.get(DATA_ENV)
    if not root:
        raise DataError(f"no data path: pass --data or set {DATA_ENV} (see README, 'Data')")
    path = Path(root).expanduser()
    if not path.is_dir():
        raise DataError(f"data path {path} is not a directory")
    return path


def read_trajectory_file(path: str | os.PathLike) -> np.ndarray:
    """Read a ``frame ped_id x y`` file (tab or whitespace separated) into a (rows, 4) float64 array.

    Rejects wrong column counts, non-numbers, non-finite values and duplicate
    (frame, ped_id) rows with an error naming the file and line.
    """
    rows: list[list[float]] = []
    keys: dict[tuple[float, float], int] = {}
    with open(path, encoding="utf-8") as handle:
        for lineno, line in enumerate(handle, start=1):
            fields = line.split()
            if not fields:
                continue
            if len(fields) != 4:
                raise DataError(f"{path}:{lineno}: expected 4 columns 'frame ped_id x y', got {len(fields)}")
            try:
                values = [float(v) for v in fields]
            except ValueError:
                raise DataError(f"{path}:{lineno}: not a number in {line.strip()!r}") from None
            if not all(math.isfinite(v) for v in values):
                raise DataError(f"{path}:{lineno}: non-finite value in {line.strip()!r}")
            key = (values[0], values[1])
            if key in keys:
                raise DataError(
                    f"{path}:{lineno}: duplicate row for frame {fields[0]} ped {fields[1]} (first at line {keys[key]})"
                )
            keys[key] = lineno
            rows.append(values)
    if not rows:
        raise DataError(f"{path}: file holds no trajectory rows")
    return np.asarray(rows, dtype=np.float64)


@dataclass
class SceneSet:
    """All scenes of one collection, pedestrians concatenated.

    ``positions[starts[s]:starts[s+1]]`` are the (N_s, obs_len + pred_len, 2)
    absolute positions (meters) of scene ``s``; pedestrians are ordered by id. They stay
    float64 (world coordinates such as UTM need it); ``make_batch`` re-centres each scene
    before the network sees float32.
    """

    positions: torch.Tensor  # (P, T, 2) float64
    starts: torch.Tensor  # (S + 1,) int64
    ped_ids: torch.Tensor  # (P,) float64
    first_frames: torch.Tensor  # (S,) float64, first frame id of each scene
    scene_files: list[str]  # (S,) file each scene was cut from
    obs_len: int
    pred_len: int

    def __len__(self) -> int:
        return len(self.starts) - 1

    @property
    def num_peds(self) -> int:
        return int(self.starts[-1])

    @property
    def sizes(self) -> torch.Tensor:
        return self.starts[1:] - self.starts[:-1]

    def scene(self, index: int) -> torch.Tensor:
        """Positions (N, T, 2) of one scene."""
        return self.positions[self.starts[index] : self.starts[index + 1]]

    def median_step(self, moving: float = 0.1) -> float:
        """Median length (m) of the per-step displacements longer than ``moving`` meters.

        A walking pace check: at 2.5 Hz people walk about 0.5 m per step; a split far from
        that was probably recorded (or resampled) at another rate.
        """
        steps = torch.linalg.vector_norm(self.positions.diff(dim=1), dim=-1)
        steps = steps[steps > moving]
        return float(steps.median()) if steps.numel() else float("nan")

    def fingerprint(self) -> str:
        """Short content hash, recorded in checkpoints to tie them to their data."""
        digest = hashlib.sha256()
        digest.update(self.positions.float().numpy().tobytes())  # float32 bytes, as checkpoints recorded them
        digest.update(self.starts.numpy().tobytes())
        return digest.hexdigest()[:16]


def cut_scenes(
    data: np.ndarray, obs_len: int = 8, pred_len: int = 12, min_peds: int = 2
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cut one file's rows into windows of consecutive unique frames.

    Returns positions (P, T, 2), scene sizes (S,), ped ids (P,), first frame (S,).
    A window starts at every unique frame; a pedestrian belongs to it when it
    has a row in each of its T frames.
    """
    seq_len = obs_len + pred_len
    frames, frame_idx = np.unique(data[:, 0], return_inverse=True)
    peds, ped_idx = np.unique(data[:, 1], return_inverse=True)
    present = np.zeros((len(peds), len(frames)), dtype=bool)
    present[ped_idx, frame_idx] = True
    grid = np.zeros((len(peds), len(frames), 2))
    grid[ped_idx, frame_idx] = np.round(data[:, 2:4], 4)
    num_windows = len(frames) - seq_len + 1
    if num_windows <= 0:
        return np.zeros((0, seq_len, 2)), np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0)
    # full[p, w]: pedestrian p is present in every frame of window w
    counts = np.concatenate([np.zeros((len(peds), 1), dtype=np.int64), np.cumsum(present, axis=1)], axis=1)
    full = (counts[:, seq_len:] - counts[:, :num_windows]) == seq_len
    per_window = full.sum(axis=0)
    windows = np.nonzero(per_window >= min_peds)[0]
    ped_of, win_of = np.nonzero(full[:, windows].T)[::-1]  # window-major, ped id order inside
    start_frames = windows[win_of]
    offsets = start_frames[:, None] + np.arange(seq_len)[None, :]
    positions = grid[ped_of[:, None], offsets]
    return positions, per_window[windows], peds[ped_of], frames[windows]


def load_files(paths: list[Path], obs_len: int = 8, pred_len: int = 12, min_peds: int = 2) -> SceneSet:
    """Read and cut several trajectory files into one ``SceneSet``."""
    chunks, sizes, ids, firsts, files = [], [], [], [], []
    for path in paths:
        positions, scene_sizes, ped_ids, first_frames = cut_scenes(
            read_trajectory_file(path), obs_len, pred_len, min_peds
        )
        chunks.append(positions)
        sizes.append(scene_sizes)
        ids.append(ped_ids)
        firsts.append(first_frames)
        files.extend([str(path)] * len(scene_sizes))
    seq_len = obs_len + pred_len
    sizes_all = np.concatenate(sizes) if sizes else np.zeros(0, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(sizes_all)]).astype(np.int64)
    return SceneSet(
        positions=torch.from_numpy(np.concatenate(chunks) if chunks else np.zeros((0, seq_len, 2))),
        starts=torch.from_numpy(starts),
        ped_ids=torch.from_numpy(np.concatenate(ids) if ids else np.zeros(0)),
        first_frames=torch.from_numpy(np.concatenate(firsts) if firsts else np.zeros(0)),
        scene_files=files,
        obs_len=obs_len,
        pred_len=pred_len,
    )


def split_files(root: str | os.PathLike, split: str, phase: str) -> list[Path]:
    """The sorted ``.txt`` files of ``<root>/<split>/<phase>``; errors if the folder is missing or empty."""
    folder = Path(root) / split / phase
    if not folder.is_dir():
        raise DataError(f"missing split folder {folder} (expected <data>/<split>/{{train,val,test}}/*.txt)")
    files = sorted(folder.glob("*.txt"))
    if not files:
        raise DataError(f"split folder {folder} holds no .txt files")
    return files


def load_split(
    root: str | os.PathLike, split: str, phase: str, obs_len: int = 8, pred_len: int = 12, min_peds: int = 2
) -> SceneSet:
    """Load ``<root>/<split>/<phase>`` as scenes; an empty result is an error."""
    files = split_files(root, split, phase)
    scenes = load_files(files, obs_len, pred_len, min_peds)
    if len(scenes) == 0:
        raise DataError(
            f"{Path(root) / split / phase}: no scene with {min_peds}+ pedestrians over {obs_len + pred_len} frames"
        )
    return scenes


@dataclass
class Batch:
    """Scenes padded to the largest one: float32 positions (B, N, T, 2) relative to each scene's float64
    ``origin`` (B, 2) (absolute = positions + origin), and mask (B, N)."""

    positions: torch.Tensor
    mask: torch.Tensor
    obs_len: int
    origin: torch.Tensor

    @property
    def obs(self) -> torch.Tensor:
        return self.positions[:, :, : self.obs_len]

    @property
    def future(self) -> torch.Tensor:
        return self.positions[:, :, self.obs_len :]


def make_batch(scenes: SceneSet, indices: torch.Tensor | list[int]) -> Batch:
    """Pad the chosen scenes into one ``Batch`` (vectorised gather, no per-pedestrian loop), each scene
    re-centred in float64 on the centroid of its last observed positions before the cast to float32."""
    indices = torch.as_tensor(indices, dtype=torch.long)
    starts = scenes.starts[indices]
    sizes = scenes.starts[indices + 1] - starts
    width = int(sizes.max())
    slots = torch.arange(width)
    mask = slots[None, :] < sizes[:, None]
    rows = (starts[:, None] + slots[None, :]).clamp(max=max(scenes.num_peds - 1, 0))
    absolute = scenes.positions[rows].double()
    weights = mask.double()[:, :, None]
    origin = (absolute[:, :, scenes.obs_len - 1] * weights).sum(1) / weights.sum(1)  # (B, 2) float64
    positions = torch.where(mask[:, :, None, None], absolute - origin[:, None, None], 0.0).float()
    return Batch(positions=positions, mask=mask, obs_len=scenes.obs_len, origin=origin)


def batch_order(
    scenes: SceneSet, batch_size: int, shuffle: bool, generator: torch.Generator | None = None
) -> list[torch.Tensor]:
    """Split scene indices into batches; scenes of similar size share a batch to keep padding small.

    With ``shuffle`` the scenes are shuffled, sorted by size inside pools of
    ``8 * batch_size`` and the resulting batches shuffled again.
    """
    count = len(scenes)
    order = torch.randperm(count, generator=generator) if shuffle else torch.arange(count)
    pool = 8 * batch_size
    sizes = scenes.sizes
    batches: list[torch.Tensor] = []
    for begin in range(0, count, pool):
        chunk = order[begin : begin + pool]
        chunk = chunk[torch.argsort(sizes[chunk], stable=True)]
        batches.extend(chunk.split(batch_size))
    if shuffle:
        batches = [batches[i] for i in torch.randperm(len(batches), generator=generator)]
    return batches
