"""Plots of a retargeting run (matplotlib, optional): momentum, momentum error, COM paths, overlay."""

from __future__ import annotations

import os

import numpy as np

from . import preview
from ..errors import OutputError
from ..usd.files import atomic_path

AXES = "XYZ"


def _pyplot():
    try:
        return preview._pyplot()[0]
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise OutputError(str(exc)) from None


def _save(fig, path: str) -> str:
    path = os.path.abspath(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    return path


def _side(up_index: int, points: np.ndarray) -> tuple[int, int, int]:
    """(horizontal, vertical, depth) axes of the side view (preview.view_axes)."""
    return preview.view_axes(points, AXES[up_index])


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
    axes[-1].set_xlabel("time (s)")
    fig.suptitle("Total linear momentum")
    # one legend for the three panels, below them, where it covers no curve
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=3, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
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
                     names=None, travel=None, source_names=None, target_to_source=None) -> str:
    """Segment COM paths from the side: source (left), initial and optimised target (right).

    names, source_names: the target's and the source's segment names (the segmentations' names),
    shown in each panel's legend; target_to_source (S_t,) the matched source segment of each target
    segment (-1: none): a source segment takes the colour of the target segment matched to it
    (grey when none is). travel: (source, initial, optimised) travel paths (F, 3) each, drawn as
    thick grey lines."""
    plt = _pyplot()
    h, v, _ = _side(up_index, initial_com)
    fig, axes = plt.subplots(1, 2, figsize=(12, 6.2))
    n_seg, n_src = initial_com.shape[1], source_com.shape[1]
    cmap = plt.get_cmap("tab20")
    src_color = {j: cmap(j % 20) for j in range(n_src)} if target_to_source is None else {}
    if target_to_source is not None:
        for i, j in enumerate(np.asarray(target_to_source)):
            if j >= 0 and int(j) not in src_color:
                src_color[int(j)] = cmap(i % 20)
    for j in range(n_src):
        axes[0].plot(source_com[:, j, h], source_com[:, j, v], "-", color=src_color.get(j, "0.6"), lw=1,
                     label=None if source_names is None else source_names[j])
    for k in range(n_seg):
        axes[1].plot(initial_com[:, k, h], initial_com[:, k, v], "--", color=cmap(k % 20), lw=1)
        axes[1].plot(optimised_com[:, k, h], optimised_com[:, k, v], "-", color=cmap(k % 20), lw=1.5,
                     label=None if names is None else names[k])
    if travel is not None:
        src_t, ini_t, opt_t = travel
        axes[0].plot(src_t[:, h], src_t[:, v], "-", color="0.5", lw=3, alpha=0.6, label="travel")
        axes[1].plot(ini_t[:, h], ini_t[:, v], "--", color="0.5", lw=3, alpha=0.6, label="travel, initial")
        axes[1].plot(opt_t[:, h], opt_t[:, v], "-", color="0.3", lw=3, alpha=0.6, label="travel, optimised")
    axes[0].set_title("source segment COMs" + ("" if target_to_source is None else
                                               " (coloured as their target match)"))
    axes[1].set_title("target segment COMs: dashed initial, solid optimised")
    for ax in axes:
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel(f"{AXES[h]} (m)")
        ax.set_ylabel(f"{AXES[v]} (m)")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:  # below the panel, where it covers no path
            ax.legend(fontsize=7, ncol=4, loc="upper center", bbox_to_anchor=(0.5, -0.12), frameon=False)
    fig.tight_layout()
    out = _save(fig, path)
    plt.close(fig)
    return out


def overlay(initial_points, optimised_points, triangles, up_index: int, path: str,
            title: str = "") -> str:
    """The paper's Fig. 4 analogue: initial (green) and optimised (grey) target at one frame, side view."""
    plt = _pyplot()
    from matplotlib.collections import PolyCollection

    axes = _side(up_index, initial_points)
    h, v = axes[0], axes[1]
    light = preview.side_light(axes)
    fig, ax = plt.subplots(figsize=(8, 6))
    for pts, color, alpha in ((initial_points, (0.2, 0.75, 0.2), 0.45), (optimised_points, (0.45, 0.45, 0.45), 0.6)):
        polys, colors = preview.shaded_polygons(np.asarray(pts), triangles, axes, color, light)
        ax.add_collection(PolyCollection(polys, facecolors=np.clip(colors, 0, 1), edgecolors="none", alpha=alpha))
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


def contact_timeline(time_codes, contact, names, flight, path: str, title: str = "Contact timeline") -> str:
    """A gait diagram: one lane per segment that touches the ground, named by the segmentation's
    names, a brown bar where it is in contact (contact (F, S) bool), flight frames (flight (F,)
    bool) shaded blue; the legend says which of the two the clip has."""
    plt = _pyplot()
    from matplotlib.patches import Patch

    contact = np.asarray(contact, dtype=bool)
    flight = np.asarray(flight, dtype=bool)
    lanes = [k for k in range(contact.shape[1]) if contact[:, k].any()]
    fig, ax = plt.subplots(figsize=(10, 0.5 * max(len(lanes), 1) + 1.8))
    t = np.asarray(time_codes, dtype=np.float64)
    step = float(np.median(np.diff(t))) if t.size > 1 else 1.0
    for row, k in enumerate(lanes):
        on = np.flatnonzero(contact[:, k])
        ax.broken_barh([(t[i] - step / 2, step) for i in on], (row - 0.35, 0.7), color="tab:brown")
    for i in np.flatnonzero(flight):
        ax.axvspan(t[i] - step / 2, t[i] + step / 2, color="tab:blue", alpha=0.12, lw=0)
    ax.set_yticks(range(len(lanes)))
    ax.set_yticklabels([names[k] for k in lanes])
    ax.set_ylim(-0.6, max(len(lanes), 1) - 0.4)
    ax.set_xlim(t[0] - step, t[-1] + step)
    ax.set_xlabel("time code")
    ax.set_ylabel("segment")
    n_flight = int(flight.sum())
    handles = [Patch(color="tab:brown", label="in contact with the ground")]
    if n_flight:
        handles.append(Patch(color="tab:blue", alpha=0.12, label=f"flight ({n_flight} frames)"))
    else:
        handles.append(Patch(facecolor="none", edgecolor="none", label="no flight frames"))
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8, frameon=False)
    ax.set_title(title)
    fig.tight_layout()
    out = _save(fig, path)
    plt.close(fig)
    return out


def flight_height(seconds, body_com_before, body_com_after, flight, up_index: int, path: str,
                  gravity: float = 9.80665) -> str:
    """The body COM height (m) before and after, with in each flight phase the free-fall parabola
    through the optimised COM's first and last flight frames."""
    plt = _pyplot()
    t = np.asarray(seconds, dtype=np.float64)
    flight = np.asarray(flight, dtype=bool)
    fig, ax = plt.subplots(figsize=(10, 4))
    ax.plot(t, body_com_before[:, up_index], "g--", lw=1.3, label="initial target")
    ax.plot(t, body_com_after[:, up_index], "b-", lw=1.3, label="optimised target")
    edges = np.flatnonzero(np.diff(np.concatenate([[0], flight.astype(int), [0]])))
    labelled = False
    for a, b in zip(edges[::2], edges[1::2] - 1):
        if b <= a:
            continue
        ts = np.linspace(t[a], t[b], 30)
        y0, y1 = body_com_after[a, up_index], body_com_after[b, up_index]
        span = t[b] - t[a]
        v0 = (y1 - y0) / span + 0.5 * gravity * span         # the parabola through both ends
        ax.plot(ts, y0 + v0 * (ts - t[a]) - 0.5 * gravity * (ts - t[a]) ** 2, "r:", lw=2,
                label=None if labelled else "free fall through the flight's ends")
        ax.axvspan(t[a], t[b], color="tab:blue", alpha=0.1, lw=0,
                   label=None if labelled else "flight")
        labelled = True
    ax.set_xlabel("time (s)")
    ax.set_ylabel("body COM height (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0), frameon=False)
    ax.set_title("Body COM in flight against free fall")
    fig.tight_layout()
    out = _save(fig, path)
    plt.close(fig)
    return out
