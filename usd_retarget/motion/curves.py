"""Centre-of-mass curves: each segment's COM through the frames, its velocity, acceleration and momentum, and the body's."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .loops import Travel, co_moving_loop, is_looping, travel_of
from .splines import SplineBasis

__all__ = ["ComCurves", "derivatives", "curves_from_com", "com_curves", "COM_METHODS", "DEFAULT_COM_METHOD"]


#: how segment COMs are measured in each frame (com_curves' method=; usd_retarget.com): "carried"
#: is the physical-truth rule, "voxel" voxelises every frame, "rigid" carries the first-frame
#: COMs by rigid fits alone
COM_METHODS = ("carried", "voxel", "rigid")
DEFAULT_COM_METHOD = "carried"


@dataclass(frozen=True)
class ComCurves:
    """Centre-of-mass trajectories of the segments and the body, with B-spline derivatives.

    com, velocity, acceleration, momentum: (F, S, 3) in m, m/s, m/s², kg·m/s
    body_com, body_velocity, body_acceleration, body_momentum: (F, 3), same units
    masses: (S,) kg; seconds: (F,) s; periodic: whether the splines were periodic
    method: how the COMs were measured (a COM_METHODS entry, or "given")
    closure: (F, 3) m, the per-frame shift the voxel rule adds to every segment so that the
        mass-weighted mean equals the solid's COM (usd_retarget.com); None for other methods
    travel: the body's travel path (Travel, m/s); a loop that drifts is differentiated in its
        co-moving frame (spline of x − travel, plus the travel velocity)
    """

    com: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    momentum: np.ndarray
    body_com: np.ndarray
    body_velocity: np.ndarray
    body_acceleration: np.ndarray
    body_momentum: np.ndarray
    masses: np.ndarray
    seconds: np.ndarray
    periodic: bool
    method: str = "given"
    closure: np.ndarray | None = None
    travel: Travel | None = None

    @property
    def speed(self) -> np.ndarray:
        """Segment COM speeds (F, S), m/s."""
        return np.linalg.norm(self.velocity, axis=-1)

    @property
    def body_speed(self) -> np.ndarray:
        """Body COM speed (F,), m/s."""
        return np.linalg.norm(self.body_velocity, axis=-1)


def derivatives(x: np.ndarray, seconds: np.ndarray, periodic: bool,
                travel: Travel | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and acceleration at the frames of the cubic B-spline through x (F, ...); with a
    travel, of the periodic spline through x − travel (the co-moving frame), plus its velocity."""
    x = np.asarray(x, dtype=np.float64)
    if travel is not None and periodic and np.any(travel.velocity != 0):
        shift = travel.offset().reshape((x.shape[0],) + (1,) * (x.ndim - 2) + (3,))
        v, a = derivatives(x - shift, seconds, True)
        return v + travel.velocity, a
    basis = SplineBasis.of(seconds, periodic)
    c = basis.coefficients(x).reshape(x.shape[0], -1)
    return (np.asarray(basis.B1 @ c).reshape(x.shape), np.asarray(basis.B2 @ c).reshape(x.shape))


def curves_from_com(com: np.ndarray, masses: np.ndarray, seconds: np.ndarray, periodic: bool,
                    method: str = "given", closure: np.ndarray | None = None,
                    drifting: bool = False) -> ComCurves:
    """ComCurves from given segment COM positions com (F, S, 3) m and masses (S,) kg.

    drifting: the clip loops only in its co-moving frame (co_moving_loop): velocities are taken
    there. The travel is travel_of the body COM either way."""
    com = np.asarray(com, dtype=np.float64)
    m = np.asarray(masses, dtype=np.float64).reshape(-1)
    t = np.asarray(seconds, dtype=np.float64).reshape(-1)
    if com.ndim != 3 or com.shape[0] != t.size or com.shape[1] != m.size or com.shape[2] != 3:
        raise ValueError(f"com {com.shape} does not match seconds {t.shape} and masses {m.shape}")
    total = float(m.sum())
    w = m / total if total > 0 else np.full(m.size, 1.0 / max(m.size, 1))
    body = np.einsum("s,fsi->fi", w, com)
    travel = travel_of(body, t, bool(periodic), drifting)
    vel, acc = derivatives(com, t, bool(periodic), travel)
    body_v = np.einsum("s,fsi->fi", w, vel)          # the spline is linear: same as D @ body
    body_a = np.einsum("s,fsi->fi", w, acc)
    momentum = m[None, :, None] * vel
    return ComCurves(com=com, velocity=vel, acceleration=acc, momentum=momentum, body_com=body,
                     body_velocity=body_v, body_acceleration=body_a,
                     body_momentum=momentum.sum(axis=1), masses=m, seconds=t,
                     periodic=bool(periodic), method=method, closure=closure, travel=travel)


def com_curves(points: np.ndarray, triangles: np.ndarray, triangle_labels: np.ndarray, mass_model,
               seconds: np.ndarray, periodic: bool | None = None, loop_tol: float = 2.0,
               reference: np.ndarray | None = None, method: str = DEFAULT_COM_METHOD,
               cubes=None) -> ComCurves:
    """Segment and body COM curves, velocities, accelerations and linear momenta.

    points: (F, V, 3) float32 or float64 metres (read a block of frames at a time in float64);
    triangles: (T, 3) int (or a Topology); triangle_labels: (T,) int; mass_model: a mass.MassModel from the first frame (its masses,
    voxel size, closed surface and coms); seconds: (F,) float64 frame times
    method (usd_retarget.com has the rules):
      "carried" (default): the physical-truth rule. The body COM is the solid's, by the
          divergence theorem in every frame. Each segment's is the mean of the mass step's
          cubes, carried with the segment's rigid fit and its vertices' non-rigid residuals.
          A per-frame shift common to all segments makes their mass-weighted mean the body COM.
      "voxel": like "carried", but each frame is voxelised anew and its cubes are given to the
          nearest segment (the cut moves with the pose; a reference, not a material partition).
      "rigid": each segment's first-frame voxel COM is carried through every frame by the
          segment's rigid fit alone (rigid.fit_groups of its vertices, reference -> frame);
          exact for rigid segments only, and the body COM is the segments' weighted mean.
    reference: (V, 3) the pose the mass model was computed in, when it is not points[0] (e.g.
    an edited animation measured against its original first frame).
    cubes: for "carried", a com.CarriedCubes already made from mass_model and reference (it is
    made here when None; pass it when measuring many edits of one animation).
    Velocities and accelerations come from the cubic B-spline through the frames
    (SplineBasis). periodic None -> co_moving_loop(points, seconds, loop_tol): a travelling cycle
    loops once its drift is removed, and is then differentiated in its co-moving frame.
    """
    p = np.asarray(points)                                   # float32 or float64, never copied whole
    if p.ndim != 3 or p.shape[2] != 3:
        raise ValueError(f"points must have shape (F, V, 3), got {p.shape}")
    if method not in COM_METHODS:
        raise ValueError(f"com_curves: unknown method {method!r}; choose one of {COM_METHODS}")
    tri = getattr(triangles, "triangles", triangles)
    tri = np.asarray(tri, dtype=np.int64)
    masses = np.asarray(mass_model.masses, dtype=np.float64)
    drifting = False
    if periodic is None:
        periodic, drifting = co_moving_loop(p, seconds, loop_tol)
    elif periodic:
        drifting = not is_looping(p, loop_tol)
    if method in ("carried", "voxel"):
        from ..geometry.com import (
            body_triangles,
            carried_cubes,
            carried_segment_coms,
            volume_coms,
            voxel_segment_coms,
        )
        from ..geometry.rigid import vertex_labels_from_triangles

        closed = body_triangles(tri, mass_model.exact, p.shape[1])
        if method == "voxel":
            seg_com, _ = voxel_segment_coms(p, tri, triangle_labels, masses.size, mass_model.voxel_size, closed)
        else:
            if cubes is None:
                ref = np.asarray(p[0] if reference is None else reference, dtype=np.float64)
                cubes = carried_cubes(mass_model, ref, vertex_labels_from_triangles(tri, triangle_labels, p.shape[1]))
            seg_com = carried_segment_coms(p, cubes)
        measured = volume_coms(p, seg_com, masses, closed)
        return curves_from_com(measured.com, masses, seconds, bool(periodic), method, measured.closure, drifting)
    from ..geometry.rigid import fit_groups, vertex_labels_from_triangles

    coms0 = np.asarray(mass_model.coms, dtype=np.float64)
    groups = masses.size
    vlab = vertex_labels_from_triangles(tri, triangle_labels, p.shape[1])
    ref = np.asarray(p[0] if reference is None else reference, dtype=np.float64)
    fits = fit_groups(ref, p, vlab, groups=groups, residuals=False)
    com = fits.transform_points(coms0)                            # (F, S, 3)
    empty = np.bincount(vlab, minlength=groups) == 0
    if np.any(empty):                                             # no vertex: keep it still
        com[:, empty] = coms0[empty]
    return curves_from_com(com, masses, seconds, bool(periodic), method, drifting=drifting)
