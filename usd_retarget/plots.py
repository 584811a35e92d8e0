"""Plots of a retargeting run (matplotlib, optional): momentum, momentum error, COM paths, overlay."""

from __future__ import annotations

import os

import numpy as np

from .errors import OutputError

AXES = "XYZ"


def _pyplot():
    try:
        import matplotlib
    except ImportError:  # pragma: no cover - depends on the environment
        raise OutputError("matplotlib is not installed (pip install 'usd-retarget[plots]')") from None
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str) -> str:
    from .writing import atomic_path

    path = os.path.abspath(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    return path


def side_axes(up_index: int, points: np.ndarray) -> tuple[int, int]:
    """(horizontal, vertical) axis indices of a side view: the longest non-up axis, and up."""
    flat = np.asarray(points).reshape(-1, 3)
    ext = flat.max(0) - flat.min(0)
    others = [k for k in range(3) if k != up_index]
    horizontal = max(others, key=lambda k: ext[k])
    return horizontal, up_index


def total_momentum(seconds, goal, initial, optimised, path: str) -> str:
    """Total linear momentum (F, 3) per axis: goal (scaled source), initial and optimised target."""
    plt = _pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for k, ax in enumerate(axes):
        ax.plot(seconds, goal[:, k], "k-", lw=2, label="source (scaled to target mass)")
        ax.plot(seconds, initial[:, k], "g--", lw=1.5, label="initial target (transfer)")
        ax.plot(seconds, optimised[:, k], "b-", lw=1.2, label="optimised target")
        ax.set_ylabel(f"P{AXES[k].lower()} (kg·m/s)")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle("Total linear momentum")
    fig.tight_layout()
    out = _save(fig, path)
    plt.close(fig)
    return out


def segment_momentum_error(seconds, before, after, names, path: str) -> str:
    """Per-segment momentum error magnitude (F, S) before and after optimisation."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5), sharey=True)
    vmax = float(max(np.max(before), np.max(after), 1e-12))
    for ax, data, title in ((axes[0], before, "initial target"), (axes[1], after, "optimised target")):
        im = ax.imshow(np.asarray(data).T, aspect="auto", origin="lower", vmin=0, vmax=vmax,
                       extent=[seconds[0], seconds[-1], -0.5, data.shape[1] - 0.5], cmap="magma")
        ax.set_title(f"|p_goal,i - p_i|, {title}")
        ax.set_xlabel("time (s)")
    axes[0].set_yticks(range(len(names)))
    axes[0].set_yticklabels(names, fontsize=7)
    fig.colorbar(im, ax=axes, label="kg·m/s")
    out = _save(fig, path)
    plt.close(fig)
    return out


def com_trajectories(source_com, initial_com, optimised_com, up_index: int, path: str,
                     names=None) -> str:
    """Segment COM paths from the side: source (left), initial and optimised target (right)."""
    plt = _pyplot()
    h, v = side_axes(up_index, initial_com)
    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    n_seg = initial_com.shape[1]
    cmap = plt.get_cmap("tab20")
    for k in range(source_com.shape[1]):
        axes[0].plot(source_com[:, k, h], source_com[:, k, v], "-", color=cmap(k % 20), lw=1)
    for k in range(n_seg):
        axes[1].plot(initial_com[:, k, h], initial_com[:, k, v], "--", color=cmap(k % 20), lw=1)
        axes[1].plot(optimised_com[:, k, h], optimised_com[:, k, v], "-", color=cmap(k % 20), lw=1.5,
                     label=None if names is None else names[k])
    axes[0].set_title("source segment COMs")
    axes[1].set_title("target segment COMs: dashed initial, solid optimised")
    for ax in axes:
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel(f"{AXES[h]} (m)")
        ax.set_ylabel(f"{AXES[v]} (m)")
        ax.grid(alpha=0.3)
    if names is not None:
        axes[1].legend(fontsize=6, ncol=2, loc="best")
    fig.tight_layout()
    out = _save(fig, path)
    plt.close(fig)
    return out


def overlay(initial_points, optimised_points, triangles, up_index: int, path: str,
            title: str = "") -> str:
    """The paper's Fig. 4 analogue: initial (green) and optimised (grey) target at one frame, side view."""
    plt = _pyplot()
    from matplotlib.collections import PolyCollection

    h, v = side_axes(up_index, initial_points)
    depth = 3 - h - v
    fig, ax = plt.subplots(figsize=(8, 6))
    for pts, color, alpha in ((initial_points, (0.2, 0.75, 0.2), 0.45), (optimised_points, (0.45, 0.45, 0.45), 0.6)):
        tri = np.asarray(pts)[triangles]
        order = np.argsort(tri[:, :, depth].mean(1))
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        shade = 0.35 + 0.65 * np.abs(n[:, depth])
        faces = tri[order][:, :, [h, v]]
        colors = np.clip(np.outer(shade[order], color), 0, 1)
        ax.add_collection(PolyCollection(faces, facecolors=colors, edgecolors="none", alpha=alpha))
    allp = np.concatenate([initial_points, optimised_points])
    ax.set_xlim(allp[:, h].min(), allp[:, h].max())
    ax.set_ylim(allp[:, v].min(), allp[:, v].max())
    ax.set_aspect("equal")
    ax.set_xlabel(f"{AXES[h]}")
    ax.set_ylabel(f"{AXES[v]}")
    ax.set_title(title or "initial target (green) and optimised target (grey)")
    fig.tight_layout()
    out = _save(fig, path)
    plt.close(fig)
    return out


def motion_summary(motion: dict, path: str) -> str:
    """The paper's observation as a figure: COM movement amplitude and speeds of the source, the
    initial and the optimised target (bars), from the report's "motion" figures."""
    plt = _pyplot()
    keys = [("source", "source"), ("initial_target", "initial target"), ("optimised_target", "optimised target")]
    colors = ["0.3", (0.2, 0.7, 0.2), (0.2, 0.35, 0.85)]
    panels = [("amplitude_mean", "mean COM path size (m)"), ("mean_com_speed", "mean segment COM speed (m/s)"),
              ("amplitude_relative_to_height", "path size / body height"),
              ("speed_relative_to_height", "speed / body height (1/s)")]
    fig, axes = plt.subplots(1, len(panels), figsize=(13, 3.6))
    for ax, (field, label) in zip(axes, panels):
        values = [motion[k][field] for k, _ in keys]
        ax.bar(range(3), values, color=colors)
        ax.set_xticks(range(3))
        ax.set_xticklabels([n for _, n in keys], rotation=20, fontsize=8)
        ax.set_title(label, fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    out = _save(fig, path)
    plt.close(fig)
    return out
