"""Figures: a scene's observed paths, truth, and the forecast (a path or samples with density contours)."""

from __future__ import annotations

import os
import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from scipy.stats import gaussian_kde

from .files import atomic_output
from .gaussian import region_probability


def save_figure(fig, path: str | os.PathLike, **options) -> None:
    """``fig.savefig`` through a temporary file renamed over ``path``: never written through a link, a hard link's
    other name keeps its file, and a failed write leaves the old plot."""
    with atomic_output(Path(path)) as tmp:
        fig.savefig(tmp, **options)


def plot_scene(
    observed: np.ndarray,
    path: str | os.PathLike,
    point: np.ndarray | None = None,
    samples: np.ndarray | None = None,
    truth: np.ndarray | None = None,
    title: str = "",
) -> None:
    """Save a PNG. observed (N, T_obs, 2); point / truth (N, T_pred, 2); samples (K, N, T_pred, 2)."""
    fig, ax = plt.subplots(figsize=(7, 6))
    colours = plt.cm.tab10(np.arange(len(observed)) % 10)
    for i, colour in enumerate(colours):
        ax.plot(observed[i, :, 0], observed[i, :, 1], "-o", color=colour, ms=3, lw=2,
                label="observed" if i == 0 else None)
        start = observed[i, -1:]
        if truth is not None:
            gt = np.concatenate([start, truth[i]])
            ax.plot(gt[:, 0], gt[:, 1], "--", color="k", lw=1.2, label="ground truth" if i == 0 else None)
        if samples is not None:
            ends = samples[:, i]  # (K, T, 2)
            for k in range(len(ends)):
                ax.plot(*np.concatenate([start, ends[k]]).T, color=colour, lw=0.5, alpha=0.35)
            _density(ax, ends.reshape(-1, 2), colour)
        if point is not None:
            ax.plot(*np.concatenate([start, point[i]]).T, "-", color=colour, lw=2.2, alpha=0.9,
                    label="prediction" if i == 0 else None)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(textwrap.fill(title, 70), fontsize=10)  # a model name and its scores: wrapped, not cut off
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=120, bbox_inches="tight")
    plt.close(fig)


def _density(ax, points: np.ndarray, colour) -> None:
    """Kernel-density contours of sampled positions, as in the paper's figures."""
    if len(points) < 5 or np.linalg.matrix_rank(points - points.mean(0)) < 2:
        return
    kde = gaussian_kde(points.T)
    lo, hi = points.min(0) - 0.5, points.max(0) + 0.5
    gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], 80), np.linspace(lo[1], hi[1], 80))
    density = kde(np.vstack([gx.ravel(), gy.ravel()])).reshape(gx.shape)
    ax.contour(gx, gy, density, levels=4, colors=[colour], linewidths=0.8, alpha=0.8)


def reliability_plot(curves: dict[str, dict], pred_len: int, path: str | os.PathLike, title: str,
                     step_label: str = "prediction step") -> None:
    """Empirical coverage of the 1σ and 2σ position regions per step (``coverage_{k}sigma@{t}`` of each
    metrics dict in ``curves``, keyed by label, with its ``_ci`` band if present) against the nominal
    39.3 % and 86.5 %."""
    steps = np.arange(1, pred_len + 1)
    fig, ax = plt.subplots(figsize=(6.5, 5.2))
    for level, style in ((1, "--"), (2, "-")):
        ax.axhline(region_probability(level), color="grey", lw=0.8, ls=style)
        for index, (label, metrics) in enumerate(curves.items()):
            ax.plot(steps, [metrics[f"coverage_{level}sigma@{t}"] for t in steps], style, color=f"C{index}",
                    marker="o", ms=3, label=label if level == 2 else None)
            if f"coverage_{level}sigma@1_ci" in metrics:  # bootstrap interval
                lo, hi = np.array([metrics[f"coverage_{level}sigma@{t}_ci"] for t in steps]).T
                ax.fill_between(steps, lo, hi, color=f"C{index}", alpha=0.12, lw=0)
    ax.set_xlabel(step_label)
    ax.set_ylabel("empirical coverage")
    ax.set_ylim(0, 1)
    ax.set_title(f"{title}\nsolid: 2σ region, dashed: 1σ region", fontsize=10)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=1)
    save_figure(fig, path, dpi=120, bbox_inches="tight")
    plt.close(fig)
