"""Anti-aliased capsule impostors: how the renderer draws thin tubes (needle, thread, jaws).

A tube is a chain of capsules (segment + radius). For one camera, each capsule is projected;
the pixels within its projected outline (found row by row, so no bounding-box waste) get the
exact closest approach between the pixel ray and the capsule axis. That distance gives the
anti-aliased coverage (over the pixel footprint at that depth), the depth of the entry point
(closest-approach depth minus the tube's radial bulge along the ray) and the surface normal.
Normals use tangents interpolated along the chain, so a polyline shades as a smooth tube.
Per pixel, the nearest solid fragment (coverage >= 0.5) wins, which is also the depth and
label ground truth; a pixel that only sees tube fringes keeps the strongest fringe.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.camera import Intrinsics
from core.geometry import Array


@dataclass(frozen=True)
class Capsules:
    """M capsules in the world frame.

    p0, p1: (M, 3) axis ends; radius, material, s0 (arc length of p0 along its chain): (M,);
    t0, t1: (M, 3) unit chain tangents at p0 and p1; cap0, cap1: (M,) whether p0 / p1 is a
    free end (rounded cap) rather than a joint with the next capsule.
    """

    p0: Array
    p1: Array
    radius: Array
    material: Array
    s0: Array
    t0: Array
    t1: Array
    cap0: Array
    cap1: Array

    def __len__(self) -> int:
        return len(self.radius)


def polyline_capsules(points: Array, radius: float, material: int) -> Capsules:
    """A smooth tube along an (N, 3) polyline (N >= 2)."""
    p = np.asarray(points, dtype=float)
    seg = np.diff(p, axis=0)
    length = np.linalg.norm(seg, axis=1)
    keep = length > 1e-9
    p0, p1, seg, length = p[:-1][keep], p[1:][keep], seg[keep], length[keep]
    m = len(length)
    direction = seg / length[:, None] if m else seg
    vertex_t = np.vstack([direction[:1], direction[:-1] + direction[1:], direction[-1:]]) if m else seg
    norm = np.linalg.norm(vertex_t, axis=1, keepdims=True)
    vertex_t = np.where(norm > 1e-9, vertex_t / np.maximum(norm, 1e-12), np.vstack([direction, direction[-1:]]) if m else vertex_t)
    cap0 = np.zeros(m, bool)
    cap1 = np.zeros(m, bool)
    if m:
        cap0[0] = cap1[-1] = True
    return Capsules(
        p0=p0,
        p1=p1,
        radius=np.full(m, float(radius)),
        material=np.full(m, int(material)),
        s0=np.concatenate([[0.0], np.cumsum(length)[:-1]]) if m else np.zeros(0),
        t0=vertex_t[:-1] if m else np.zeros((0, 3)),
        t1=vertex_t[1:] if m else np.zeros((0, 3)),
        cap0=cap0,
        cap1=cap1,
    )


def single_capsules(parts: list[tuple[Array, Array, float]], material: int) -> Capsules:
    """Independent capsules ``(p0, p1, radius)``, each with two rounded ends."""
    p0 = np.array([p[0] for p in parts], dtype=float).reshape(-1, 3)
    p1 = np.array([p[1] for p in parts], dtype=float).reshape(-1, 3)
    d = p1 - p0
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    m = len(parts)
    return Capsules(
        p0, p1, np.array([p[2] for p in parts], float), np.full(m, int(material)), np.zeros(m),
        d, d.copy(), np.ones(m, bool), np.ones(m, bool),
    )


def concat_capsules(items: list[Capsules]) -> Capsules:
    if not items:
        e = np.zeros((0, 3))
        z = np.zeros(0)
        return Capsules(e, e, z, z.astype(int), z, e, e, z.astype(bool), z.astype(bool))
    return Capsules(*(np.concatenate([getattr(c, f) for c in items]) for f in Capsules.__dataclass_fields__))


@dataclass(frozen=True)
class Fragments:
    """The winning tube fragment of each covered pixel, in one camera's frame.

    pix: (F,) flat pixel index; alpha: coverage in [0, 1]; depth: Z of the entry point;
    point, normal, tangent: (F, 3) entry point, unit outward normal and unit tube direction
    (camera frame); material;
    along: arc length along the chain; across: signed offset across the tube in radii.
    """

    pix: Array
    alpha: Array
    depth: Array
    point: Array
    normal: Array
    tangent: Array
    material: Array
    along: Array
    across: Array


def _interval(a: Array, b: Array, lo: Array, hi: Array) -> tuple[Array, Array]:
    """x range where lo <= a*x + b <= hi (empty as lo > hi; all x when a == 0 and b fits)."""
    flat = np.abs(a) < 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        x1 = (lo - b) / a
        x2 = (hi - b) / a
    left = np.where(flat, np.where((b >= lo) & (b <= hi), -np.inf, np.inf), np.minimum(x1, x2))
    right = np.where(flat, np.where((b >= lo) & (b <= hi), np.inf, -np.inf), np.maximum(x1, x2))
    return left, right


def _split_long(q0: Array, q1: Array, caps: Capsules, K: Intrinsics) -> tuple:
    """Split capsules whose projection is long, so the projected outline stays accurate."""
    z = np.minimum(q0[:, 2], q1[:, 2])
    u0, v0 = K.fx * q0[:, 0] / q0[:, 2], K.fy * q0[:, 1] / q0[:, 2]
    u1, v1 = K.fx * q1[:, 0] / q1[:, 2], K.fy * q1[:, 1] / q1[:, 2]
    r_px = K.fx * caps.radius / z
    k = np.maximum(np.ceil(np.hypot(u1 - u0, v1 - v0) / np.maximum(6.0 * r_px, 40.0)), 1).astype(int)
    if not np.any(k > 1):
        return q0, q1, caps
    idx = np.repeat(np.arange(len(k)), k)
    j = np.arange(len(idx)) - np.repeat(np.cumsum(k) - k, k)
    f0 = (j / k[idx])[:, None]
    f1 = ((j + 1) / k[idx])[:, None]
    e = q1 - q0
    length = np.linalg.norm(caps.p1 - caps.p0, axis=1)
    t0, t1 = caps.t0[idx], caps.t1[idx]
    sub = Capsules(
        p0=caps.p0[idx],  # world ends are unused after this point
        p1=caps.p1[idx],
        radius=caps.radius[idx],
        material=caps.material[idx],
        s0=caps.s0[idx] + f0[:, 0] * length[idx],
        t0=(1 - f0) * t0 + f0 * t1,
        t1=(1 - f1) * t0 + f1 * t1,
        cap0=caps.cap0[idx] & (j == 0),
        cap1=caps.cap1[idx] & (j == k[idx] - 1),
    )
    return q0[idx] + f0 * e[idx], q0[idx] + f1 * e[idx], sub


def _outline_spans(u0, v0, u1, v1, R, W: int, H: int):
    """Pixels inside each capsule's projected outline (a 2D stadium of radius R, in px).

    Returns (capsule index, column, row) per pixel, found row by row analytically.
    """
    r_lo = np.clip(np.floor(np.minimum(v0, v1) - R), 0, H).astype(int)
    r_hi = np.clip(np.ceil(np.maximum(v0, v1) + R) + 1, 0, H).astype(int)
    nrows = np.maximum(r_hi - r_lo, 0)
    ci = np.repeat(np.arange(len(nrows)), nrows)
    if len(ci) == 0:
        return None
    y = (r_lo[ci] + np.arange(len(ci)) - np.repeat(np.cumsum(nrows) - nrows, nrows)).astype(float)
    a0u, a0v, a1u, a1v, Rc = u0[ci], v0[ci], u1[ci], v1[ci], R[ci]
    Du, Dv = a1u - a0u, a1v - a0v
    Ln = np.hypot(Du, Dv)
    ok = Ln > 1e-9
    Du = np.where(ok, Du / np.where(ok, Ln, 1.0), 1.0)
    Dv = np.where(ok, Dv / np.where(ok, Ln, 1.0), 0.0)
    # band: |N . (p - a0)| <= R and 0 <= D . (p - a0) <= L, with N = (-Dv, Du)
    l1, h1 = _interval(-Dv, Du * (y - a0v) + Dv * a0u, -Rc, Rc)
    l2, h2 = _interval(Du, Dv * (y - a0v) - Du * a0u, np.zeros_like(Ln), Ln)
    left, right = np.maximum(l1, l2), np.minimum(h1, h2)
    for cu, cv in ((a0u, a0v), (a1u, a1v)):
        h2d = Rc * Rc - (y - cv) ** 2
        half = np.sqrt(np.maximum(h2d, 0.0))
        has = h2d >= 0
        band_empty = left > right
        left = np.where(has, np.where(band_empty, cu - half, np.minimum(left, cu - half)), left)
        right = np.where(has, np.where(band_empty, cu + half, np.maximum(right, cu + half)), right)
    c_lo = np.clip(np.ceil(left), 0, W).astype(np.int32)
    c_hi = np.clip(np.floor(right) + 1, 0, W).astype(np.int32)
    n = np.maximum(c_hi - c_lo, 0)
    total = int(n.sum())
    if total == 0:
        return None
    span = np.repeat(np.arange(len(n), dtype=np.int32), n)
    px = c_lo[span] + (np.arange(total, dtype=np.int32) - np.repeat((np.cumsum(n) - n).astype(np.int32), n))
    py = y.astype(np.int32)[span]
    return ci.astype(np.int32)[span], px, py


def rasterize_capsules(K: Intrinsics, T_cam_world: Array, caps: Capsules, surface_depth: Array) -> Fragments | None:
    """Per-pixel winning capsule fragments in front of ``surface_depth`` ((H, W), NaN = empty).

    Per-pixel arithmetic is float32 on a unit-axis parametrisation (well conditioned: errors
    of ~1e-7 m against a pixel footprint of ~2e-4 m).
    """
    if len(caps) == 0:
        return None
    Rm, tv = T_cam_world[:3, :3], T_cam_world[:3, 3]
    q0 = caps.p0 @ Rm.T + tv
    q1 = caps.p1 @ Rm.T + tv
    # Clip at a near plane (a tool passing beside the camera), drop what is wholly behind it.
    near = 0.01
    keep = (q0[:, 2] > near) | (q1[:, 2] > near)
    if not np.any(keep):
        return None
    caps = Capsules(*(getattr(caps, f)[keep] for f in Capsules.__dataclass_fields__))
    q0, q1 = q0[keep], q1[keep]
    for a, b in ((q0, q1), (q1, q0)):
        cut = a[:, 2] < near
        if np.any(cut):
            f = (near - a[cut, 2]) / (b[cut, 2] - a[cut, 2])
            a[cut] = a[cut] + f[:, None] * (b[cut] - a[cut])
    q0, q1, caps = _split_long(q0, q1, caps, K)
    fx, fy, cx, cy = K.fx, K.fy, K.cx, K.cy
    W, H = K.width, K.height

    u0, v0 = fx * q0[:, 0] / q0[:, 2] + cx, fy * q0[:, 1] / q0[:, 2] + cy
    u1, v1 = fx * q1[:, 0] / q1[:, 2] + cx, fy * q1[:, 1] / q1[:, 2] + cy
    # Projected radius at the nearest end (conservative), plus the anti-aliasing fringe.
    R = fx * caps.radius / np.minimum(q0[:, 2], q1[:, 2]) * 1.01 + 0.75
    spans = _outline_spans(u0, v0, u1, v1, R, W, H)
    if spans is None:
        return None
    seg, px, py = spans

    # Per capsule: start a, unit axis e_hat, length; float32 from here on. (np.take and
    # arithmetic masks rather than fancy indexing and np.where: several times faster.)
    f4 = np.float32
    take = np.take
    e = q1 - q0
    length = np.linalg.norm(e, axis=1)
    e_hat = np.where(length[:, None] > 1e-12, e / np.maximum(length, 1e-12)[:, None], [0.0, 0.0, 1.0])
    Ax, Ay, Az = (take(q0[:, i].astype(f4), seg) for i in range(3))
    Ex, Ey, Ez = (take(e_hat[:, i].astype(f4), seg) for i in range(3))
    EA = take(np.einsum("ij,ij->i", e_hat, q0).astype(f4), seg)
    Lg = take(length.astype(f4), seg)
    r = take(caps.radius.astype(f4), seg)
    dxr = take(((np.arange(W) - cx) / fx).astype(f4), px)
    dyr = take(((np.arange(H) - cy) / fy).astype(f4), py)

    # Closest approach of the ray t*(dx, dy, 1) and the axis a + s*e_hat, s in [0, length]
    # (s = 0 when the ray runs along the axis).
    b = dxr * Ex + dyr * Ey + Ez
    dd = dxr * dxr + dyr * dyr + f4(1.0)
    da = dxr * Ax + dyr * Ay + Az
    den = dd - b * b
    s = (b * da - dd * EA) / np.maximum(den, f4(1e-30)) * (den > f4(1e-6) * dd)
    np.clip(s, f4(0.0), Lg, out=s)
    t = (da + s * b) / dd
    ox = t * dxr - (Ax + s * Ex)
    oy = t * dyr - (Ay + s * Ey)
    oz = t - (Az + s * Ez)
    dist2 = ox * ox + oy * oy + oz * oz
    alpha = np.clip((r - np.sqrt(dist2)) * (f4(fx) / t) + f4(0.5), f4(0.0), f4(1.0))

    # Entry depth: back off through the bulge (cylinder inside, sphere at a free cap).
    inside = np.maximum(r * r - dist2, f4(0.0))
    interior = (s > 0.0) & (s < Lg)
    perp2 = dd + interior * (den - dd)
    t_hit = t - np.sqrt(inside / np.maximum(perp2, f4(0.04) * dd))
    pix = py * W + px
    surf = take(surface_depth.reshape(-1), pix)
    sel = np.nonzero((alpha > 0.0) & ~(surf <= t_hit))[0]
    if len(sel) == 0:
        return None

    # Per pixel: the nearest solid fragment, else the strongest fringe.
    a_sel = take(alpha, sel)
    solid = a_sel >= 0.5
    score = solid * take(t_hit, sel) + (~solid) * (f4(10.0) - a_sel)
    key = take(pix, sel).astype(np.float64) * 16.0 + score
    order = take(sel, np.argsort(key, kind="stable"))
    ps = take(pix, order)
    first = np.ones(len(ps), bool)
    first[1:] = ps[1:] != ps[:-1]
    w = order[first]

    # Winners only: the entry point, the smooth-tube normal, braid coordinates.
    sw = take(seg, w)
    tw = take(t_hit, w)
    dxw, dyw = take(dxr, w), take(dyr, w)
    hx, hy, hz = tw * dxw, tw * dyw, tw
    ex, ey, ez, lw = take(Ex, w), take(Ey, w), take(Ez, w), take(Lg, w)
    rx, ry, rz = hx - take(Ax, w), hy - take(Ay, w), hz - take(Az, w)
    s_raw = rx * ex + ry * ey + rz * ez
    s_c = np.clip(s_raw, f4(0.0), lw)
    # Tube direction: the capsule axis, or for chains (needle, thread) the chain tangent
    # interpolated along the capsule, so a polyline shades as a smooth tube.
    tx, ty, tz = ex.copy(), ey.copy(), ez.copy()
    chain = np.nonzero(take(~(caps.cap0 & caps.cap1), sw))[0]
    if len(chain):
        cs = take(sw, chain)
        frac = take(s_c, chain) / np.maximum(take(lw, chain), f4(1e-12))
        T0, T1 = (caps.t0 @ Rm.T).astype(f4), (caps.t1 @ Rm.T).astype(f4)
        g = [take(T0[:, i], cs) + frac * (take(T1[:, i], cs) - take(T0[:, i], cs)) for i in range(3)]
        inv_g = f4(1.0) / np.maximum(np.sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2]), f4(1e-12))
        tx[chain], ty[chain], tz[chain] = g[0] * inv_g, g[1] * inv_g, g[2] * inv_g
    nx, ny, nz = rx - s_c * ex, ry - s_c * ey, rz - s_c * ez  # radial offset from the axis
    free_end = ((s_raw < 0) & take(caps.cap0, sw)) | ((s_raw > lw) & take(caps.cap1, sw))
    along_t = (nx * tx + ny * ty + nz * tz) * ~free_end
    nx -= along_t * tx
    ny -= along_t * ty
    nz -= along_t * tz
    nl = np.sqrt(nx * nx + ny * ny + nz * nz)
    degenerate = nl < f4(1e-9)
    inv = f4(1.0) / np.maximum(nl, f4(1e-9))
    normal = np.stack([nx * inv, ny * inv, nz * inv], axis=1)
    if np.any(degenerate):
        normal[degenerate] = [0.0, 0.0, -1.0]
    # Signed offset across the tube (braid pattern): off . (e_hat x ray) / |e_hat x ray| / r.
    sx, sy, sz = ey - ez * dyw, ez * dxw - ex, ex * dyw - ey * dxw
    sn = np.sqrt(sx * sx + sy * sy + sz * sz)
    across = (take(ox, w) * sx + take(oy, w) * sy + take(oz, w) * sz) / (np.maximum(sn, f4(1e-12)) * take(r, w))
    return Fragments(
        pix=take(pix, w),
        alpha=take(alpha, w),
        depth=tw,
        point=np.stack([hx, hy, hz], axis=1),
        normal=normal,
        tangent=np.stack([tx, ty, tz], axis=1),
        material=take(caps.material, sw),
        along=take(caps.s0.astype(f4), sw) + take(s, w),
        across=across,
    )
