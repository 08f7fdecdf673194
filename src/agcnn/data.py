"""Trajectory files → fixed-length scenes → padded batches.

A *scene* is every pedestrian present over one window of ``obs_len + pred_len``
consecutive unique frames of one file, exactly as the Social-GAN / Social-STGCNN
loader cuts them (stride 1, pedestrians must be present in every frame of the
window, at least ``min_peds`` of them), so results compare with published tables.
"""

from __future__ import annotations

import hashlib
import math
import operator
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import SupportsIndex

import numpy as np
import torch

SPLITS = ("eth", "hotel", "univ", "zara1", "zara2")
PHASES = ("train", "val", "test")
DATA_ENV = "AGCNN_DATA"
STRICT_FRAMES = False  # load_files' default: the standard windowing (the CLI's --strict-frames sets it)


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


# a decimal number as text files write it: ASCII digits, an optional fraction and exponent; ``float`` alone also takes
# '1_000' and other scripts' digits ('١٢'), which no writer of these files means as a coordinate
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|[+-]?(?:nan|inf|infinity)", re.ASCII | re.IGNORECASE)


EXACT_IDS = 2.0**53  # frame and pedestrian ids are read as float64: integers below this are exact


def parse_number(text: str) -> float:
    """``float(text)`` for a plain ASCII decimal number, spaces around it allowed (or nan/inf, for the caller's
    finiteness check); ValueError for anything else."""
    if _NUMBER.fullmatch(text.strip()) is None:
        raise ValueError(f"not a decimal number: {text!r}")
    return float(text)


COLUMNS = {"frame": "frame", "ped_id": "ped_id", "ped": "ped_id", "id": "ped_id", "track_id": "ped_id",
           "pedestrian": "ped_id", "x": "x", "y": "y", "sample": "sample"}  # header names → columns


def _header(fields: list[str], where: str) -> dict[str, int] | None:
    """Column indices of a header line (None: the line holds numbers); errors on unknown or missing names."""
    def number(text: str) -> bool:
        try:
            parse_number(text)
        except ValueError:
            return False
        return True

    if any(number(f) for f in fields):
        return None
    names = [COLUMNS.get(f.lower()) for f in fields]
    unknown = [f for f, n in zip(fields, names) if n is None]
    if unknown or len(set(names)) != len(names) or not {"frame", "ped_id", "x", "y"} <= set(names):
        raise DataError(f"{where}: header {fields} must name each of frame, ped_id, x, y once (and may add "
                        f"'sample', as agcnn predict writes)" + (f"; unknown {unknown}" if unknown else ""))
    return {name: i for i, name in enumerate(names) if name is not None}


def read_trajectory_file(path: str | os.PathLike) -> np.ndarray:
    """Read a ``frame ped_id x y`` file into a (rows, 4) float64 array.

    Columns are tab/whitespace or comma separated (decided by the first row); ``#`` starts a
    comment; the first row may be a header naming the columns (``frame``, ``ped_id`` or ``ped``/
    ``id``/``track_id``, ``x``, ``y``, optionally ``sample``): with a ``sample`` column, as
    ``agcnn predict`` writes its CSV, only the ``point`` rows are read; a leading UTF-8 byte-order mark is
    skipped. Rejects non-UTF-8 bytes,
    wrong column counts, non-numbers, non-finite values and duplicate (frame, ped_id) rows with a
    ``DataError`` naming the file and line.
    """
    path = Path(path)
    if path.is_dir():
        raise DataError(f"{path}: is a directory, not a trajectory file")
    try:
        lines = path.read_bytes().removeprefix(b"\xef\xbb\xbf").split(b"\n")  # a UTF-8 BOM (Excel, Notepad)
    except OSError as error:
        raise DataError(f"{path}: cannot read: {error.strerror or error}") from None
    rows: list[list[float]] = []
    keys: dict[tuple[float, float], int] = {}
    columns: dict[str, int] | None = None
    comma: bool | None = None
    for lineno, raw in enumerate(lines, start=1):
        where = f"{path}:{lineno}"
        try:
            line = raw.split(b"#", 1)[0].decode("utf-8").strip()  # a comment may hold any bytes
        except UnicodeDecodeError as error:
            raise DataError(f"{where}: not UTF-8 text (byte 0x{raw[error.start]:02x} at column {error.start + 1})") from None
        if not line:
            continue
        if comma is None:
            comma = "," in line
            fields = [f.strip() for f in line.split(",")] if comma else line.split()
            columns = _header(fields, where)
            if columns is not None:
                continue
        fields = [f.strip() for f in line.split(",")] if comma else line.split()
        expected = 4 if columns is None else len(columns)
        if len(fields) != expected:
            names = "frame ped_id x y" if columns is None else " ".join(columns)
            raise DataError(f"{where}: expected {expected} columns '{names}', got {len(fields)}")
        if columns is not None:
            if "sample" in columns and fields[columns["sample"]] != "point":
                continue  # a sampled future of agcnn predict's CSV, not a trajectory row
            fields = [fields[columns[name]] for name in ("frame", "ped_id", "x", "y")]
        try:
            values = [parse_number(v) for v in fields]
        except ValueError:
            raise DataError(f"{where}: not a number in {line!r}") from None
        if not all(math.isfinite(v) for v in values):
            raise DataError(f"{where}: non-finite value in {line!r}")
        if abs(values[0]) >= EXACT_IDS or abs(values[1]) >= EXACT_IDS:  # two such ids could read as one
            raise DataError(f"{where}: frame {fields[0]} or ped_id {fields[1]} is not below 2^53, where float64 "
                            "integers stop being exact; renumber them")
        key = (values[0], values[1])
        if key in keys:
            raise DataError(f"{where}: duplicate row for frame {fields[0]} ped {fields[1]} (first at line {keys[key]})")
        keys[key] = lineno
        rows.append(values)
    if not rows:
        raise DataError(f"{path}: file holds no trajectory rows")
    return np.asarray(rows, dtype=np.float64)


class FrameWarning(UserWarning):
    """A file's frame ids are not evenly spaced: holes, jitter or a change of the frame step."""


def id_rounding(frames: np.ndarray) -> float:
    """How far two float64 gaps between frame ids (F,) may differ by the rounding of the ids alone: Unix-time
    frame ids at 1.7e9 s lie 2.4e-7 s apart, so the gaps of evenly written 0.1 s steps differ by that."""
    return 8 * float(np.spacing(np.abs(frames).max())) if len(frames) else 0.0


def frame_steps(frames: np.ndarray) -> tuple[float, np.ndarray]:
    """The nominal frame step (the most common gap between unique frame ids, its rounding aside) and which gaps
    (F - 1,) equal it."""
    gaps = np.diff(frames)
    if not len(gaps):
        return 1.0, np.ones(0, dtype=bool)
    rounding = id_rounding(frames)
    # each distinct gap counts the gaps within rounding of it: evenly written ids whose gaps differ in the last bits
    # count as one step
    ordered = np.sort(gaps)
    values = np.unique(ordered)
    tolerance = np.maximum(1e-6 * np.abs(values), rounding)
    counts = np.searchsorted(ordered, values + tolerance, "right") - np.searchsorted(ordered, values - tolerance, "left")
    mode = values[counts.argmax()]
    nominal = float(np.median(gaps[np.isclose(gaps, mode, rtol=1e-6, atol=rounding)]))
    return nominal, np.isclose(gaps, nominal, rtol=1e-6, atol=rounding)


def frame_irregularities(frames: np.ndarray, limit: int = 3) -> list[str]:
    """Plain-language notes on uneven unique frame ids (F,): holes (a gap that is a multiple of the
    nominal step), a change of the step (3+ equal gaps of another size in a row) and jittered ids (others)."""
    nominal, regular = frame_steps(frames)
    gaps = np.diff(frames)
    ratio = gaps / nominal
    hole = ~regular & (ratio > 1.5) & np.isclose(ratio, np.round(ratio), rtol=0.0, atol=1e-3)
    odd = ~regular & ~hole
    same_as_next = np.append(np.isclose(gaps[1:], gaps[:-1], rtol=1e-6, atol=id_rounding(frames)), False)
    run = odd & (same_as_next | np.insert(same_as_next[:-1], 0, False))  # part of a run of equal odd gaps
    notes = []
    for kind, where in (("hole", hole), ("jittered frame id", odd & ~run)):
        index = np.nonzero(where)[0]
        if len(index):
            spans = ", ".join(f"{frames[i]:g}-{frames[i + 1]:g}" for i in index[:limit])
            more = f" and {len(index) - limit} more" if len(index) > limit else ""
            notes.append(f"{len(index)} {kind}(s) (frames {spans}{more})")
    continues = run[1:] & same_as_next[:-1]  # gap i + 1 carries on the run of gap i
    for begin in np.nonzero(run & ~np.insert(continues, 0, False))[0][:limit]:
        end = begin
        while end < len(continues) and continues[end]:
            end += 1
        notes.append(f"frame step {gaps[begin]:g} instead of {nominal:g} over frames {frames[begin]:g}-{frames[end + 1]:g}")
    return notes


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
    data: np.ndarray, obs_len: int = 8, pred_len: int = 12, min_peds: int = 2, strict: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cut one file's rows into windows of consecutive unique frames.

    Returns positions (P, T, 2), scene sizes (S,), ped ids (P,), first frame (S,).
    A window starts at every unique frame; a pedestrian belongs to it when it
    has a row in each of its T frames. ``strict``: a window must also step by the
    file's nominal frame step throughout (no hole, jitter or other step inside).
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
    if strict:
        uneven = np.concatenate([[0], np.cumsum(~frame_steps(frames)[1])])
        full &= (uneven[seq_len - 1 :] - uneven[: num_windows]) == 0
    per_window = full.sum(axis=0)
    windows = np.nonzero(per_window >= min_peds)[0]
    ped_of, win_of = np.nonzero(full[:, windows].T)[::-1]  # window-major, ped id order inside
    start_frames = windows[win_of]
    offsets = start_frames[:, None] + np.arange(seq_len)[None, :]
    positions = grid[ped_of[:, None], offsets]
    return positions, per_window[windows], peds[ped_of], frames[windows]


def frame_stride(stride: SupportsIndex) -> int:
    """``stride`` as a positive int (any integer type; not a bool), or a ValueError naming it."""
    try:
        value = operator.index(stride)
    except TypeError:
        value = 0
    if isinstance(stride, bool) or value < 1:
        raise ValueError(f"frame stride must be a positive integer, got {stride!r}")
    return value


def cut_strided(data: np.ndarray, obs_len: int = 8, pred_len: int = 12, min_peds: int = 2, strict: bool = False,
                stride: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``cut_scenes`` over every ``stride``-th unique frame: windows whose steps span ``stride`` annotated frames
    (stride 2 at 2.5 Hz: 0.8 s steps, the same people walking twice as far per step). The windows starting at
    frame index w are those of the sub-sequence of frame indices congruent to w modulo ``stride``; they come
    ordered by first frame."""
    stride = frame_stride(stride)
    if stride == 1:
        return cut_scenes(data, obs_len, pred_len, min_peds, strict)
    frame_idx = np.unique(data[:, 0], return_inverse=True)[1]
    parts = [cut_scenes(data[frame_idx % stride == r], obs_len, pred_len, min_peds, strict) for r in range(stride)]
    sizes = np.concatenate([p[1] for p in parts])
    firsts = np.concatenate([p[3] for p in parts])
    order = np.argsort(firsts, kind="stable")
    starts = np.concatenate([[0], np.cumsum(sizes)])[:-1]
    within = np.arange(sizes.sum()) - np.repeat(np.cumsum(sizes[order]) - sizes[order], sizes[order])
    rows = np.repeat(starts[order], sizes[order]) + within  # each scene's pedestrian rows, scenes in frame order
    return (np.concatenate([p[0] for p in parts])[rows], sizes[order], np.concatenate([p[2] for p in parts])[rows],
            firsts[order])


def load_files(paths: list[Path], obs_len: int = 8, pred_len: int = 12, min_peds: int = 2,
               strict: bool | None = None, stride: int = 1) -> SceneSet:
    """Read and cut several trajectory files into one ``SceneSet``; warns (``FrameWarning``) about uneven
    frame ids. ``strict`` (default ``STRICT_FRAMES``): windows are cut at them (see ``cut_scenes``).
    ``stride``: each step spans that many annotated frames (``cut_strided``; 1: the standard windows)."""
    strict = STRICT_FRAMES if strict is None else strict
    stride = frame_stride(stride)  # checked before any file is read
    chunks, sizes, ids, firsts, files = [], [], [], [], []
    for path in paths:
        data = read_trajectory_file(path)
        notes = frame_irregularities(np.unique(data[:, 0]))
        if notes:
            policy = ("windows are cut there (strict)" if strict
                      else "standard windows span them (agcnn train / evaluate --strict-frames cut there)")
            warnings.warn(f"{path}: uneven frame ids: {'; '.join(notes)}; {policy}", FrameWarning, stacklevel=2)
        positions, scene_sizes, ped_ids, first_frames = cut_strided(data, obs_len, pred_len, min_peds, strict, stride)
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
    """The sorted ``.txt`` files of ``<root>/<split>/<phase>`` (folders named ``*.txt`` are skipped); errors if
    the folder is missing or holds none."""
    folder = Path(root) / split / phase
    if not folder.is_dir():
        present = [p for p in PHASES if (Path(root) / split / p).is_dir()]
        why = ""
        if present:  # which command wrote the others says why this part is missing
            why = f"; {folder.parent} has {', '.join(present)} only"
            if (Path(root) / "agcnn-manifest.json").is_file():  # agcnn label's output folder
                why += (": agcnn label writes a part only when a walk starts in it (its warning named the empty "
                        "part), so label a longer log or several")
            elif (folder.parent / "summary.json").is_file():  # agcnn vehicle-view's dataset
                why += (": agcnn vehicle-view cuts each session 3/5 : 1/5 : 1/5 by time and writes a part only when a "
                        "walk starts in it, so a short session leaves one empty: add sessions or clips")
        raise DataError(f"missing split folder {folder} (expected <data>/<split>/{{train,val,test}}/*.txt){why}")
    files = sorted(p for p in folder.glob("*.txt") if p.is_file())
    if not files:
        raise DataError(f"split folder {folder} holds no .txt files")
    return files


def load_split(
    root: str | os.PathLike, split: str, phase: str, obs_len: int = 8, pred_len: int = 12, min_peds: int = 2,
    strict: bool | None = None, stride: int = 1,
) -> SceneSet:
    """Load ``<root>/<split>/<phase>`` as scenes (steps of ``stride`` annotated frames); an empty result is an error."""
    files = split_files(root, split, phase)
    scenes = load_files(files, obs_len, pred_len, min_peds, strict, stride)
    if len(scenes) == 0:
        span = f"{obs_len + pred_len} frames" + (f" at stride {stride}" if stride > 1 else "")
        raise DataError(f"{Path(root) / split / phase}: no scene with {min_peds}+ pedestrians over {span}")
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
