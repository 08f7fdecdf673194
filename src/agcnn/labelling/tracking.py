"""DeepSORT-style multi-object tracking on the ground plane of the world frame.

Constant-velocity Kalman filter per track (state x, y, vx, vy), Hungarian assignment
(``scipy.optimize.linear_sum_assignment``) on the Mahalanobis distance with chi-square gating,
blended with a cosine appearance cost when detections carry embeddings. A track is confirmed
after ``n_init`` consecutive hits (its tentative hits are kept: the labeller works offline) and
deleted after ``max_misses`` consecutive misses; a tentative track dies at its first miss.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.stats import chi2

H = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])


@dataclass(frozen=True)
class TrackerConfig:
    acceleration_std: float = 1.5  # m/s², white-noise acceleration of the constant-velocity model
    measurement_std: float = 0.1  # m
    initial_speed_std: float = 1.5  # m/s, velocity uncertainty of a new track
    gate_probability: float = 0.99  # chi-square gate on the 2-dof innovation
    n_init: int = 3
    max_misses: int = 5
    appearance_weight: float = 0.0  # λ in (1 − λ)·d²/gate + λ·cosine distance, when embeddings exist
    appearance_momentum: float = 0.9  # exponential average of a track's embedding

    @property
    def gate(self) -> float:
        return float(chi2.ppf(self.gate_probability, 2))


class Tracker:
    """Feed ``step`` with each sweep's detections in time order; ``rows`` gives the confirmed tracks."""

    def __init__(self, config: TrackerConfig = TrackerConfig()) -> None:
        self.config = config
        self.x = np.zeros((0, 4))
        self.P = np.zeros((0, 4, 4))
        self.ids = np.zeros(0, dtype=np.int64)
        self.hits = np.zeros(0, dtype=np.int64)
        self.misses = np.zeros(0, dtype=np.int64)
        self.confirmed = np.zeros(0, dtype=bool)
        self.embedding: np.ndarray | None = None
        self.time: float | None = None
        self.next_id = 1
        self.history: list[np.ndarray] = []  # (frame, track id, x, y, detection index) per hit
        self.ever_confirmed: set[int] = set()

    def predict(self, dt: float) -> None:
        q = self.config.acceleration_std**2
        F = np.eye(4)
        F[0, 2] = F[1, 3] = dt
        G = np.array([[dt**2 / 2, 0], [0, dt**2 / 2], [dt, 0], [0, dt]])
        self.x = self.x @ F.T
        self.P = F @ self.P @ F.T + q * G @ G.T

    def innovation(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Innovations (T, D, 2) and their covariances (T, 2, 2)."""
        S = self.P[:, :2, :2] + self.config.measurement_std**2 * np.eye(2)
        return z[None, :, :] - self.x[:, None, :2], S

    def cost(self, z: np.ndarray, embeddings: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Assignment cost (T, D) and the gate mask (T, D) of allowed pairs."""
        nu, S = self.innovation(z)
        d2 = np.einsum("tdi,tij,tdj->td", nu, np.linalg.inv(S), nu)
        allowed = d2 <= self.config.gate
        cost = d2 / self.config.gate
        w = self.config.appearance_weight
        if w > 0 and embeddings is not None and self.embedding is not None:
            cosine = 1.0 - _normalise(self.embedding) @ _normalise(embeddings).T
            cost = (1 - w) * cost + w * cosine
        return cost, allowed

    def predicted(self, time: float) -> np.ndarray:
        """Positions (C, 2) of the confirmed tracks predicted to ``time`` (s), without changing the state."""
        dt = 0.0 if self.time is None else time - self.time
        return self.x[self.confirmed, :2] + dt * self.x[self.confirmed, 2:]

    def step(self, frame: int, time: float, z: np.ndarray, embeddings: np.ndarray | None = None,
             birth: np.ndarray | None = None) -> np.ndarray:
        """Associate detections (D, 2) at ``time`` (s); returns the track id given to each detection (0: none).

        Unmatched detections start tentative tracks, except where ``birth`` (D,) is False: those may only
        continue a track (lidar clusters without a camera box)."""
        if self.time is not None:
            self.predict(time - self.time)
        self.time = time
        cost, allowed = self.cost(z, embeddings)
        rows, cols = linear_sum_assignment(np.where(allowed, cost, 1e6)) if cost.size else (np.zeros(0, int),) * 2
        keep = allowed[rows, cols]
        rows, cols = rows[keep], cols[keep]
        self.update(rows, z[cols], None if embeddings is None else embeddings[cols])
        filtered = z.copy()
        filtered[cols] = self.x[rows, :2]
        matched = np.zeros(len(self.ids), dtype=bool)
        matched[rows] = True
        self.misses = np.where(matched, 0, self.misses + 1)
        alive = np.where(self.confirmed, self.misses <= self.config.max_misses, self.misses == 0)
        assigned = np.zeros(len(z), dtype=np.int64)
        assigned[cols] = self.ids[rows]
        self._keep(alive)
        new = np.setdiff1d(np.arange(len(z)), cols)
        if birth is not None:
            new = new[birth[new]]
        assigned[new] = self._birth(z[new], None if embeddings is None else embeddings[new])
        used = assigned > 0
        self.history.append(np.column_stack([np.full(used.sum(), frame), assigned[used], filtered[used],
                                             np.nonzero(used)[0]]))
        self.ever_confirmed.update(self.ids[self.confirmed].tolist())
        return assigned

    def update(self, rows: np.ndarray, z: np.ndarray, embeddings: np.ndarray | None) -> None:
        """Kalman update of the matched tracks ``rows`` with their detections (M, 2)."""
        P = self.P[rows]
        S = P[:, :2, :2] + self.config.measurement_std**2 * np.eye(2)
        K = P[:, :, :2] @ np.linalg.inv(S)  # (M, 4, 2)
        self.x[rows] = self.x[rows] + np.einsum("mij,mj->mi", K, z - self.x[rows, :2])
        self.P[rows] = (np.eye(4) - K @ H) @ P
        self.hits[rows] += 1
        self.confirmed[rows] |= self.hits[rows] >= self.config.n_init
        if embeddings is not None and self.embedding is not None:
            m = self.config.appearance_momentum
            self.embedding[rows] = m * self.embedding[rows] + (1 - m) * embeddings

    def _keep(self, alive: np.ndarray) -> None:
        self.x, self.P, self.ids = self.x[alive], self.P[alive], self.ids[alive]
        self.hits, self.misses, self.confirmed = self.hits[alive], self.misses[alive], self.confirmed[alive]
        if self.embedding is not None:
            self.embedding = self.embedding[alive]

    def _birth(self, z: np.ndarray, embeddings: np.ndarray | None) -> np.ndarray:
        count = len(z)
        ids = np.arange(self.next_id, self.next_id + count)
        self.next_id += count
        P = np.zeros((count, 4, 4))
        P[:, [0, 1], [0, 1]] = self.config.measurement_std**2
        P[:, [2, 3], [2, 3]] = self.config.initial_speed_std**2
        self.x = np.concatenate([self.x, np.column_stack([z, np.zeros((count, 2))])])
        self.P = np.concatenate([self.P, P])
        self.ids = np.concatenate([self.ids, ids])
        self.hits = np.concatenate([self.hits, np.ones(count, dtype=np.int64)])
        self.misses = np.concatenate([self.misses, np.zeros(count, dtype=np.int64)])
        self.confirmed = np.concatenate([self.confirmed, np.full(count, self.config.n_init <= 1)])
        # one appearance row per track once any track has one: a track born without an embedding (or before the
        # first) gets a zero row, which its first matched embedding then sets (the cosine ignores the length)
        if embeddings is None and self.embedding is not None:
            embeddings = np.zeros((count, self.embedding.shape[1]))
        if embeddings is not None:
            before = self.embedding if self.embedding is not None else np.zeros((len(self.ids) - count, embeddings.shape[1]))
            self.embedding = np.concatenate([before, embeddings])
        return ids

    def rows(self) -> np.ndarray:
        """(R, 5) frame, track id, filtered x, y, detection index of every hit of a track that was ever confirmed."""
        if not self.history:
            return np.zeros((0, 5))
        rows = np.concatenate(self.history)
        return rows[np.isin(rows[:, 1], list(self.ever_confirmed))]


def _normalise(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)
