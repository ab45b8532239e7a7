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
    point, normal: (F, 3) entry point and unit outward normal (camera frame); material;
    along: arc length along the chain; across: signed offset across the tube in radii.
    """

    pix: Array
    alpha: Array
    depth: Array
    point: Array
    normal: Array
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


def rasterize_capsules(K: Intrinsics, T_cam_world: Array, caps: Capsules, surface_depth: Array) -> Fragments | None:
    """Per-pixel winning capsule fragments in front of ``surface_depth`` ((H, W), NaN = empty)."""
    if len(caps) == 0:
        return None
    Rm, tv = T_cam_world[:3, :3], T_cam_world[:3, 3]
    q0 = caps.p0 @ Rm.T + tv
    q1 = caps.p1 @ Rm.T + tv
    keep = (q0[:, 2] > 0.01) & (q1[:, 2] > 0.01)
    if not np.any(keep):
        return None
    caps = Capsules(*(getattr(caps, f)[keep] for f in Capsules.__dataclass_fields__))
    q0, q1 = q0[keep], q1[keep]
    q0, q1, caps = _split_long(q0, q1, caps, K)
    tan0 = caps.t0 @ Rm.T
    tan1 = caps.t1 @ Rm.T
    fx, fy, cx, cy = K.fx, K.fy, K.cx, K.cy
    W, H = K.width, K.height

    # --- the projected outline of each capsule, row by row (a 2D stadium, slightly padded).
    u0, v0 = fx * q0[:, 0] / q0[:, 2] + cx, fy * q0[:, 1] / q0[:, 2] + cy
    u1, v1 = fx * q1[:, 0] / q1[:, 2] + cx, fy * q1[:, 1] / q1[:, 2] + cy
    R = fx * caps.radius / np.minimum(q0[:, 2], q1[:, 2]) * 1.08 + 1.0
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
    c_lo = np.clip(np.ceil(left), 0, W).astype(int)
    c_hi = np.clip(np.floor(right) + 1, 0, W).astype(int)
    n = np.maximum(c_hi - c_lo, 0)
    total = int(n.sum())
    if total == 0:
        return None
    span = np.repeat(np.arange(len(n)), n)
    px = c_lo[span] + np.arange(total) - np.repeat(np.cumsum(n) - n, n)
    py = y[span].astype(int)
    seg = ci[span]

    # --- exact closest approach of the ray t*(dx, dy, 1) and the axis a + s*e, s in [0, 1].
    dxr = (px - cx) / fx
    dyr = (py - cy) / fy
    a = q0[seg]
    e = (q1 - q0)[seg]
    dd = dxr * dxr + dyr * dyr + 1.0
    de = dxr * e[:, 0] + dyr * e[:, 1] + e[:, 2]
    ee = np.einsum("ij,ij->i", e, e)
    da = dxr * a[:, 0] + dyr * a[:, 1] + a[:, 2]
    ea = np.einsum("ij,ij->i", e, a)
    den = dd * ee - de * de
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(den > 1e-18 * dd * ee, (de * da - dd * ea) / den, 0.0)
    s = np.clip(s, 0.0, 1.0)
    t = (da + s * de) / dd
    ox = t * dxr - (a[:, 0] + s * e[:, 0])
    oy = t * dyr - (a[:, 1] + s * e[:, 1])
    oz = t - (a[:, 2] + s * e[:, 2])
    dist = np.sqrt(ox * ox + oy * oy + oz * oz)
    r = caps.radius[seg]
    alpha = np.clip((r - dist) * fx / t + 0.5, 0.0, 1.0)
    pix = py * W + px
    live = alpha > 0.0
    live &= ~(surface_depth.reshape(-1)[pix] <= t - r)  # cheap occlusion pre-test
    if not np.any(live):
        return None
    seg, pix, dxr, dyr, s, t, dist, r, alpha, a, e, dd, de, ee = (
        v[live] for v in (seg, pix, dxr, dyr, s, t, dist, r, alpha, a, e, dd, de, ee)
    )
    off = np.stack([ox[live], oy[live], oz[live]], axis=1)

    # --- entry depth: back off through the bulge (cylinder inside, sphere at a free cap).
    inside = np.clip(r * r - dist * dist, 0.0, None)
    interior = (s > 0.0) & (s < 1.0)
    perp2 = np.where(interior, dd - de * de / np.maximum(ee, 1e-30), dd)
    t_hit = t - np.sqrt(inside / np.maximum(perp2, 0.04 * dd))
    surf = surface_depth.reshape(-1)[pix]
    visible = ~(surf <= t_hit)
    if not np.any(visible):
        return None

    # --- per pixel: nearest solid fragment, else the strongest fringe.
    sel = np.nonzero(visible)[0]
    solid = alpha[sel] >= 0.5
    key = pix[sel] * 16.0 + np.where(solid, t_hit[sel], 10.0 - alpha[sel])
    order = sel[np.argsort(key, kind="stable")]
    ps = pix[order]
    first = np.ones(len(ps), bool)
    first[1:] = ps[1:] != ps[:-1]
    w = order[first]

    sw, aw, ew, ew2, tw = seg[w], a[w], e[w], ee[w], t_hit[w]
    hit = np.stack([tw * dxr[w], tw * dyr[w], tw], axis=1)
    rel = hit - aw
    s_raw = np.einsum("ij,ij->i", rel, ew) / np.maximum(ew2, 1e-30)
    s_c = np.clip(s_raw, 0.0, 1.0)
    tangent = (1 - s_c)[:, None] * tan0[sw] + s_c[:, None] * tan1[sw]
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    radial = rel - s_c[:, None] * ew
    normal = radial - np.einsum("ij,ij->i", radial, tangent)[:, None] * tangent
    free_end = ((s_raw < 0) & caps.cap0[sw]) | ((s_raw > 1) & caps.cap1[sw])
    normal[free_end] = radial[free_end]
    nl = np.linalg.norm(normal, axis=1)
    degenerate = nl < 1e-12
    normal = normal / np.where(degenerate, 1.0, nl)[:, None]
    normal[degenerate] = -hit[degenerate] / np.linalg.norm(hit[degenerate], axis=1, keepdims=True)

    # Signed offset across the tube (for the braid pattern), in radii.
    ray = np.stack([dxr[w], dyr[w], np.ones(len(w))], axis=1)
    side = np.cross(ew, ray)
    side /= np.maximum(np.linalg.norm(side, axis=1, keepdims=True), 1e-12)
    across = np.einsum("ij,ij->i", off[w], side) / r[w]
    return Fragments(
        pix=pix[w],
        alpha=alpha[w],
        depth=tw,
        point=hit,
        normal=normal,
        material=caps.material[sw],
        along=caps.s0[sw] + s[w] * np.sqrt(ew2),
        across=across,
    )
