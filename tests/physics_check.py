"""An outside measure of a retarget's physics, independent of the package's own COM rule.

The whole-body COM of every frame comes from the divergence theorem on the mesh's own
triangles, as they are (no caps, no voxels, no segments). Velocities come from central
differences (periodic for a loop), not B-splines. The goal is the velocity-matched source:
M_t · V_source(t), the same goal `run` uses. Tests and benchmarks both call this.

Momenta are measured about each body's travel path (its mean velocity: for a loop, the drift
that makes the last frame run on into the first; else the least-squares line), as `run`
reports them: a travelling shot's steady travel is not part of the paper's J.
"""

from __future__ import annotations

import numpy as np


def solid_com(points: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Volume (F,) and centre of volume (F, 3) of each frame's surface, tetrahedra from the
    frame's vertex mean."""
    p = np.asarray(points, dtype=np.float64)
    o = p.mean(axis=1, keepdims=True)
    q = p - o
    a, b, c = (q[:, triangles[:, k]] for k in range(3))
    vol = np.einsum("fti,fti->ft", a, np.cross(b, c)) / 6.0
    com = np.einsum("ft,fti->fi", vol, a + b + c) / 4.0 / vol.sum(axis=1)[:, None]
    return np.abs(vol.sum(axis=1)), com + o[:, 0]


def travel_velocity(x: np.ndarray, seconds: np.ndarray, periodic: bool) -> np.ndarray:
    """Mean velocity (3,) of a path x (F, 3): a loop's drift (the mean shift between repeats of
    a cycle held more than once, else the closing step taken as the mean of the first and last
    steps), else the slope of the least-squares line."""
    t = np.asarray(seconds, np.float64)
    if periodic:
        dt = float(np.median(np.diff(t)))
        f = len(x)
        step = np.sqrt((np.diff(x, axis=0) ** 2).sum(axis=1).mean())
        for n in (f // q for q in range(f // 6, 1, -1) if f % q == 0):   # a cycle held more than once
            d = x[n:] - x[:-n]
            if np.sqrt(((d - d.mean(axis=0)) ** 2).sum(axis=1).mean()) <= 0.05 * step:
                return d.mean(axis=0) / (n * dt)
        return (x[-1] - x[0] + 0.5 * ((x[-1] - x[-2]) + (x[1] - x[0]))) / (t[-1] - t[0] + dt)
    return np.polyfit(t, x, 1)[0]


def central_velocity(x: np.ndarray, seconds: np.ndarray, periodic: bool, drift=None) -> np.ndarray:
    """d/dt of x (F, 3) by central differences; periodic wraps the last frame onto the first
    (after removing a steady drift (3,), which is added back)."""
    dt = float(np.median(np.diff(seconds)))
    if periodic:
        d = np.zeros(3) if drift is None else np.asarray(drift, np.float64)
        y = x - (np.asarray(seconds) - seconds[0])[:, None] * d
        return (np.roll(y, -1, axis=0) - np.roll(y, 1, axis=0)) / (2.0 * dt) + d
    return np.gradient(x, seconds, axis=0)


def step_velocity(x: np.ndarray, seconds: np.ndarray, periodic: bool, drift=None) -> np.ndarray:
    """(x(t+1) − x(t)) / Δt of x (F, 3), each step's mean velocity: (F, 3) periodic (the closing
    step after removing a steady drift (3,), added back), else (F − 1, 3).

    Central differences and a spline's velocities at the frames are both blind to an alternation
    from frame to frame (x(t+1) − x(t−1) cancels it); a step sees every frequency, so a result
    cannot hide momentum from this figure between its frames."""
    t = np.asarray(seconds, np.float64)
    if periodic:
        dt = float(np.median(np.diff(t)))
        d = np.zeros(3) if drift is None else np.asarray(drift, np.float64)
        y = x - (t - t[0])[:, None] * d
        return (np.roll(y, -1, axis=0) - y) / dt + d
    return np.diff(x, axis=0) / np.diff(t)[:, None]


def read_world_points(path: str):
    """(points (F, V, 3) metres, triangles (T, 3), seconds (F,)) of a stage's animated mesh,
    through plain pxr calls (UsdGeom.XformCache for the transform), not the package's reader."""
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(path))
    mesh = next(UsdGeom.Mesh(p) for p in stage.Traverse()
                if p.IsA(UsdGeom.Mesh) and UsdGeom.Mesh(p).GetPointsAttr().GetNumTimeSamples() > 1
                and UsdGeom.Imageable(p).ComputePurpose() != UsdGeom.Tokens.guide)
    attr = mesh.GetPointsAttr()
    times = [t for t in attr.GetTimeSamples()
             if stage.GetStartTimeCode() - 1e-9 <= t <= stage.GetEndTimeCode() + 1e-9]
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get())
    idx = np.asarray(mesh.GetFaceVertexIndicesAttr().Get())
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    tri = np.concatenate([np.stack([idx[starts[counts > k]], idx[starts[counts > k] + k - 1],
                                    idx[starts[counts > k] + k]], axis=1) for k in range(2, counts.max())])
    pts = []
    for t in times:
        m = np.asarray(UsdGeom.XformCache(t).GetLocalToWorldTransform(mesh.GetPrim()))
        local = np.asarray(attr.Get(t), dtype=np.float64)
        pts.append(local @ m[:3, :3] + m[3, :3])
    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    return np.asarray(pts) * mpu, tri, np.asarray(times) / stage.GetTimeCodesPerSecond()


def momentum_error(source: str, target: str, periodic: bool, density: float = 1000.0, *, froude: float = 1.0,
                   retime_target: bool = False) -> dict:
    """RMS over frames of |M_t (V_target(t) − T_target) − M_t (V_source(t) − T_source)| (kg·m/s)
    measured on the files, T each body's travel velocity, with the source's RMS momentum about
    its travel M_s |V_source − T_source| for scale; also both travels (m/s). V by central
    differences ("error_rms"), and by each frame step ("step_error_rms", step_velocity: it sees
    motion from frame to frame that central differences cancel).

    froude: k of a Froude retiming (issue 26): the goal is M_t V_source k instead, the target's
    frame t' = k t of the source's t; retime_target: the target file is on the source's timeline
    (an initial target), measured as if played k times slower."""
    sp_, st, s_sec = read_world_points(source)
    tp, tt, t_sec = read_world_points(target)
    if retime_target:
        t_sec = t_sec[0] + froude * (t_sec - t_sec[0])
    vs, cs = solid_com(sp_, st)
    vt, ct = solid_com(tp, tt)
    ms, mt = density * vs[0], density * vt[0]
    ts, tt_ = travel_velocity(cs, s_sec, periodic), travel_velocity(ct, t_sec, periodic)
    v_src = (central_velocity(cs, s_sec, periodic, ts) - ts) * froude
    v_tgt = central_velocity(ct, t_sec, periodic, tt_) - tt_
    err = mt * (v_tgt - v_src)
    step = mt * ((step_velocity(ct, t_sec, periodic, tt_) - tt_)
                 - (step_velocity(cs, s_sec, periodic, ts) - ts) * froude)
    return {"error_rms": float(np.sqrt((err ** 2).sum(axis=1).mean())),
            "step_error_rms": float(np.sqrt((step ** 2).sum(axis=1).mean())),
            "source_rms": float(ms * np.sqrt((v_src ** 2).sum(axis=1).mean())),
            "seconds": t_sec,
            "target_mass": float(mt), "source_mass": float(ms), "com": ct,
            "source_travel": ts, "target_travel": tt_}


def solid_angular_momentum(points: np.ndarray, triangles: np.ndarray, seconds: np.ndarray, periodic: bool,
                           density: float = 1000.0) -> np.ndarray:
    """The solid's angular momentum about its COM (F, 3) kg·m²/s, from the mesh alone.

    Every triangle makes a tetrahedron with the frame's solid COM c. Inside it the velocity is
    taken linear between its corners: the vertices' central-difference velocities (periodic for a
    loop, its drift removed across the seam) and c's. For a linear field the integral is exact:
    ∫ (x − c) × v dV = V/20 [(Σ r_i) × (Σ_all v_j) + Σ r_i × v_i], r_i = x_i − c over the three
    surface corners (the apex is c). No segments, no rigid fits, no B-splines."""
    p = np.asarray(points, dtype=np.float64)
    _, c = solid_com(p, triangles)
    drift = travel_velocity(c, seconds, periodic)
    dt = float(np.median(np.diff(seconds)))
    if periodic:
        y = p - (np.asarray(seconds) - seconds[0])[:, None, None] * drift
        v = (np.roll(y, -1, axis=0) - np.roll(y, 1, axis=0)) / (2.0 * dt) + drift
    else:
        v = np.gradient(p, seconds, axis=0)
    vc = central_velocity(c, seconds, periodic, drift)
    r = [p[:, triangles[:, k]] - c[:, None] for k in range(3)]
    w = [v[:, triangles[:, k]] for k in range(3)]
    vol = np.einsum("fti,fti->ft", r[0], np.cross(r[1], r[2])) / 6.0
    total_v = w[0] + w[1] + w[2] + vc[:, None]
    inner = np.cross(r[0] + r[1] + r[2], total_v) + sum(np.cross(a, b) for a, b in zip(r, w))
    return density * np.einsum("ft,fti->fi", vol, inner) / 20.0


def _height(points: np.ndarray, path: str) -> float:
    from pxr import Usd, UsdGeom

    up = {"X": 0, "Y": 1, "Z": 2}[UsdGeom.GetStageUpAxis(Usd.Stage.Open(str(path)))]
    y = points[:, :, up]
    return float((y.max(axis=1) - y.min(axis=1)).mean())


def angular_momentum_error(source: str, target: str, periodic: bool, density: float = 1000.0, *,
                           froude: float | None = None, retime_target: bool = False) -> dict:
    """RMS over frames of |L_target(t) − L_goal(t)| (kg·m²/s) measured on the files, with the goal
    the source's angular momentum about its COM scaled by dynamic similarity at unchanged timing:
    L_goal = L_source (M_t / M_s)(H_t / H_s)², H each body's mean extent along the stage's up axis.
    froude: k of a Froude retiming (issue 26): L_goal = L_source (M_t / M_s) k³ at t' = k t
    (retime_target as for momentum_error)."""
    sp_, st, s_sec = read_world_points(source)
    tp, tt, t_sec = read_world_points(target)
    if retime_target:
        t_sec = t_sec[0] + froude * (t_sec - t_sec[0])
    ls = solid_angular_momentum(sp_, st, s_sec, periodic, density)
    lt = solid_angular_momentum(tp, tt, t_sec, periodic, density)
    ms, mt = density * solid_com(sp_[:1], st)[0][0], density * solid_com(tp[:1], tt)[0][0]
    scale = froude ** 3 if froude is not None else (_height(tp, target) / _height(sp_, source)) ** 2
    goal = ls * (mt / ms) * scale
    return {"error_rms": float(np.sqrt(((lt - goal) ** 2).sum(axis=1).mean())),
            "goal_rms": float(np.sqrt((goal ** 2).sum(axis=1).mean()))}


def outside_figures_of_files(initial: str, output: str, tolerance: float = 0.02) -> dict:
    """ground.outside figures of the initial target file and of an output file, both against the
    initial file's ground (ground_of on its animation, the whole body one segment: its height,
    belt and flight frames), each frame's body COM from solid_com on the file's own triangles.
    Returns {"tolerance_m", "ground": {"height_m", "belt_velocity_m_s", "flight_frames"},
    "initial", "after"}."""
    from usd_retarget.ground.outside import outside_figures
    from usd_retarget.motion.loops import co_moving_loop
    from usd_retarget.pipeline.stages import ground_of
    from usd_retarget.usd.reading import read_animation

    first = read_animation(initial)
    g = ground_of(first)
    mpu = first.meters_per_unit
    y = np.asarray(first.points_m[:, :, first.up_index], dtype=np.float64)
    height = float((y.max(axis=1) - y.min(axis=1)).mean())

    def of(anim):
        p = np.asarray(anim.points_m, dtype=np.float64)
        loops, drifting = co_moving_loop(anim.points, anim.seconds)
        return outside_figures(p, anim.seconds, g.up, g.height * mpu, g.belt * mpu, height, flight=g.flight,
                               body_com=solid_com(p, anim.triangles)[1], periodic=loops, drifting=drifting,
                               tolerance=tolerance)

    return {"tolerance_m": tolerance * height,
            "ground": {"height_m": float(g.height * mpu), "belt_velocity_m_s": (g.belt * mpu).tolist(),
                       "flight_frames": int(g.flight.sum())},
            "initial": of(first), "after": of(read_animation(output))}



def height_period(points: np.ndarray, triangles: np.ndarray, seconds: np.ndarray, up: int = 1) -> float:
    """The period (s) of a looping clip's solid body COM height: the lag, up to half the clip, at
    which its circular autocorrelation peaks after first going negative, refined by a parabola."""
    h = solid_com(points, triangles)[1][:, up]
    h = h - h.mean()
    f = h.size
    ac = np.array([float(np.dot(h, np.roll(h, -lag))) for lag in range(f)])
    first = int(np.flatnonzero(ac < 0)[0])
    lag = first + int(np.argmax(ac[first: f // 2 + 1]))
    a, b, c = ac[lag - 1], ac[lag], ac[(lag + 1) % f]
    shift = 0.5 * (a - c) / (a - 2 * b + c) if (a - 2 * b + c) < 0 else 0.0
    return float((lag + shift) * np.median(np.diff(seconds)))


def planting_correction(initial: str, cap_mm: float) -> dict:
    """How far the initial target's feet are from plantable by the body alone: each frame's lowest
    vertex against the file's own ground (ground_of, as outside_figures_of_files), moved by the one
    constant offset that needs the least further per-frame correction for every frame to be at or
    above the ground and every stance frame (not in flight) at most cap_mm above it. What is
    left must come per frame, from the legs or the body. Returns {"offset_mm", "largest_mm",
    "rms_mm", "frames_over_5mm", "frames"}."""
    from usd_retarget.pipeline.stages import ground_of
    from usd_retarget.usd.reading import read_animation

    anim = read_animation(initial)
    g = ground_of(anim)
    p = np.asarray(anim.points_m[:, :, anim.up_index], dtype=np.float64)
    return planting_of_lows((p.min(axis=1) - g.height * anim.meters_per_unit) * 1e3,
                            ~np.asarray(g.flight, dtype=bool), cap_mm)


def planting_of_lows(low: np.ndarray, stance: np.ndarray, cap_mm: float) -> dict:
    """planting_correction's figures from each frame's lowest height over the ground (F,) mm and its
    stance frames (F,) bool."""
    from usd_retarget.ground.planting import best_offset

    low = np.asarray(low, dtype=np.float64)
    stance = np.asarray(stance, dtype=bool)

    def need(offset):
        h = low + offset
        return np.where(stance, np.maximum(np.maximum(0.0, -h), h - cap_mm), np.maximum(0.0, -h))

    offset = best_offset(low, stance, cap_mm)                 # ground.planting's: the same closed form
    left = need(offset)
    return {"offset_mm": float(offset), "largest_mm": float(left.max()), "rms_mm": float(np.sqrt((left ** 2).mean())),
            "frames_over_5mm": int((left > 5.0).sum()), "frames": int(low.size)}

