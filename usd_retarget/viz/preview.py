"""Contact-sheet PNGs of a source and a target animation: shaded orthographic side views with matplotlib."""

from __future__ import annotations

import pathlib

import numpy as np

from ..errors import OutputError
from ..usd.files import atomic_path

_AXES = {"X": 0, "Y": 1, "Z": 2}


def _pyplot():
    """Import matplotlib with the Agg backend, or raise a clear error."""
    try:
        import matplotlib
        matplotlib.use("Agg", force=True)
        import matplotlib.pyplot as plt
        from matplotlib.collections import PolyCollection
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("previews need matplotlib: pip install matplotlib, or the plots extra: pip install '.[plots]' in a checkout "
                          f"(or pip install matplotlib) [{exc}]") from None
    return plt, PolyCollection


def view_axes(points: np.ndarray, up_axis: str = "Y") -> tuple[int, int, int]:
    """(horizontal, vertical, depth) axis indices of a side view of points (..., V, 3).

    Vertical is the up axis; horizontal is the longer of the two other extents (the body
    length of an animal), depth the remaining one (the view looks along it).
    """
    up = _AXES[up_axis.upper()]
    others = [a for a in range(3) if a != up]
    flat = np.asarray(points).reshape(-1, 3)
    extent = np.ptp(flat[:, others], axis=0)
    horizontal = others[int(np.argmax(extent))]
    depth = others[int(np.argmin(extent))] if extent[0] != extent[1] else others[1 - others.index(horizontal)]
    return horizontal, up, depth


def side_light(axes) -> np.ndarray:
    """A unit light direction for a side view (view_axes): toward the viewer, from above-front."""
    light = np.zeros(3)
    light[axes[2]] = np.sign(np.linalg.det(np.eye(3)[list(axes)]))    # toward the viewer
    light[axes[1]] = 0.6
    light[axes[0]] = -0.3
    return light / np.linalg.norm(light)


def shaded_polygons(points: np.ndarray, triangles: np.ndarray, axes, color, light):
    """2-D polygons (n, 3, 2) and RGB face colours (n, 3) of front-facing triangles, far to near."""
    h, v, d = axes
    p = points[triangles]                                        # (T, 3, 3)
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    # screen right x screen up points at the viewer: e_h x e_v = sign * e_d
    sign = np.sign(np.linalg.det(np.eye(3)[[h, v, d]]))
    front = sign * n[:, d] > 0
    depth = -sign * p[:, :, d].mean(axis=1)                      # larger = farther away
    order = np.flatnonzero(front)[np.argsort(-depth[front], kind="stable")]
    lambert = np.clip(n[order] @ light, 0.0, 1.0)
    shade = 0.25 + 0.75 * lambert
    return p[order][:, :, [h, v]], np.asarray(color)[None, :] * shade[:, None]


def contact_sheet(source_points: np.ndarray, source_triangles: np.ndarray,
                  target_points: np.ndarray, target_triangles: np.ndarray, path,
                  frames=None, up_axis: str = "Y", labels=("source", "target"),
                  frame_labels=None, panel_size: float = 3.0, dpi: int = 110) -> pathlib.Path:
    """Write a PNG: chosen frames side by side, source row above, target row below.

    source_points: (F, Vs, 3) float64, source_triangles: (Ts, 3) int
    target_points: (F, Vt, 3) float64, target_triangles: (Tt, 3) int
    frames: frame indices to show (default: up to 5 evenly spaced)
    up_axis: "X", "Y" or "Z"; views are orthographic, from the side (see view_axes)
    frame_labels: one caption per shown frame (default "frame i")
    Each row keeps one scale and one window for all its frames, so motion is visible.
    The file is written to a temporary name and moved into place (os.replace).
    """
    plt, PolyCollection = _pyplot()
    src = np.asarray(source_points, dtype=np.float64)
    tgt = np.asarray(target_points, dtype=np.float64)
    if src.ndim == 2:
        src = src[None]
    if tgt.ndim == 2:
        tgt = tgt[None]
    n_frames = min(len(src), len(tgt))
    if frames is None:
        frames = np.unique(np.linspace(0, n_frames - 1, min(5, n_frames)).round().astype(int))
    frames = [int(f) for f in frames]
    if not frames or min(frames) < 0 or max(frames) >= n_frames:
        raise ValueError(f"frames must be indices in [0, {n_frames - 1}], not {frames}")
    if frame_labels is None:
        frame_labels = [f"frame {f}" for f in frames]
    path = pathlib.Path(path)

    axes = view_axes(src[frames], up_axis)
    light = side_light(axes)

    fig, grid = plt.subplots(2, len(frames), figsize=(panel_size * 1.4 * len(frames), panel_size * 2),
                             squeeze=False, dpi=dpi)
    rows = ((src, np.asarray(source_triangles, dtype=np.int64), (0.80, 0.62, 0.42)),
            (tgt, np.asarray(target_triangles, dtype=np.int64), (0.55, 0.68, 0.85)))
    for r, (pts, tri, color) in enumerate(rows):
        sel = pts[frames]
        lo = sel[:, :, [axes[0], axes[1]]].min(axis=(0, 1))
        hi = sel[:, :, [axes[0], axes[1]]].max(axis=(0, 1))
        pad = 0.04 * (hi - lo).max()
        for c, f in enumerate(frames):
            ax = grid[r, c]
            polys, colors = shaded_polygons(pts[f], tri, axes, color, light)
            ax.add_collection(PolyCollection(polys, facecolors=colors, edgecolors="none",
                                             antialiased=False))
            ax.set_xlim(lo[0] - pad, hi[0] + pad)
            ax.set_ylim(lo[1] - pad, hi[1] + pad)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(frame_labels[c], fontsize=9)
            if c == 0:
                ax.set_ylabel(labels[r], fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with atomic_path(str(path.resolve())) as tmp:
            fig.savefig(tmp, format="png")
    except OSError as exc:
        raise OutputError(f"cannot write preview ({exc.strerror or exc})", path=path) from None
    finally:
        plt.close(fig)
    return path


__all__ = ["contact_sheet", "view_axes", "side_light", "shaded_polygons"]
