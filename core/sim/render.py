"""Stereo renderer of the simulated suturing scene: analytic, numpy/OpenCV only.

* The pad (a finite rectangle, top at z = 0) is the image of its texture under the plane's
  homography, with the (view-independent) lighting and the ridge's shadow baked into the
  texture; the wound ridge (a box on the pad) is ray cast per pixel in its bounding box,
  anti-aliased on its outline. Textures live on the surfaces (``core.sim.texture``), so both
  views see the same colour at the same 3D point. The cut is a dark slit along the ridge top.
* Thin structures (needle wire, thread, gripper jaws and shafts) are capsules rasterised as
  impostors (``core.sim.raster``): exact ray-capsule closest approach per covered pixel, which
  gives anti-aliased coverage, depth and the surface normal. Everything shares one z-buffer
  with the phantom, and that z-buffer is the ground truth (depth and labels are what was
  drawn). The tubes cast soft shadows on the pad.
* Shading: ambient + Lambert from a point light; Blinn-Phong on the grippers and thread,
  Kajiya-Kay glints on the needle wire (bright and saturated, strength = specularity). The
  phantom is Lambertian, so the two views agree photometrically.
* ``render_clean`` gives the noise-free images (float32 grey levels) and the truth;
  ``add_sensor_noise`` adds Gaussian noise and quantises, so a static scene seen many times
  costs one render; ``render_stereo`` does both without building the clean images. The
  phantom layer is cached per rig, phantom and light, because during a simulated suture
  only the needle, thread and grippers move.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from core.camera import Intrinsics, StereoRig
from core.geometry import Array
from core.sim.raster import Capsules, Fragments, concat_capsules, polyline_capsules, rasterize_capsules, single_capsules
from core.sim.scene import Label, Scene
from core.sim.texture import TEXEL_M, tissue_textures
from core.sim.truth import (
    NeedleTruth,
    PlanTruth,
    WoundTruth,
    ground_truth_plan,
    needle_truth,
    wound_truth,
)
from core.sim.world import gripper_capsules

__all__ = [
    "FrameTruth",
    "CleanPair",
    "RenderedPair",
    "NeedleTruth",
    "WoundTruth",
    "PlanTruth",
    "render_clean",
    "render_inputs",
    "add_sensor_noise",
    "render_stereo",
]

BACKGROUND_RGB = np.array([28.0, 32.0, 38.0], np.float32)
SLIT_FACTOR = np.array([0.22, 0.10, 0.10], np.float32)
AMBIENT = 0.28
DIFFUSE = 0.78


@dataclass(frozen=True)
class FrameTruth:
    """Ground truth of one stereo frame (left camera frame, metres).

    ``depth_left`` is (H, W) float32 Z, NaN where nothing is hit; ``labels_*`` are (H, W)
    uint8 :class:`~core.sim.scene.Label` ids.
    """

    depth_left: Array
    labels_left: Array
    labels_right: Array
    needle: NeedleTruth | None
    wound: WoundTruth
    plan: PlanTruth


@dataclass(frozen=True)
class CleanPair:
    """Noise-free images, (H, W, 3) float32 RGB grey levels in [0, 255], and the truth."""

    left: Array
    right: Array
    truth: FrameTruth
    sensor_sigma: float


@dataclass(frozen=True)
class RenderedPair:
    """What the stereo camera delivers: (H, W, 3) uint8 RGB images, plus the truth."""

    left: Array
    right: Array
    truth: FrameTruth


# ----------------------------------------------------------------------------- materials
# id: (base RGB, diffuse weight, specular weight, shininess)
_NEEDLE, _THREAD, _GRIPPER = 0, 1, 2
_MAT_RGB = np.array([[150.0, 152.0, 158.0], [45.0, 160.0, 60.0], [62.0, 64.0, 68.0]])
_MAT_KD = np.array([0.55, 0.85, 0.6])
_MAT_SHININESS = np.array([90.0, 12.0, 25.0])
_MAT_LABEL = np.array([Label.NEEDLE, Label.THREAD, Label.GRIPPER], np.uint8)
_BRAID_PITCH_M = 0.0008
_NEEDLE_SHARPNESS = 400.0  # Kajiya-Kay exponent along the wire (glint length)
_NEEDLE_SPREAD = 6.0  # exponent across the wire (glint width)


def _specular_weights(specularity: float) -> Array:
    return np.array([900.0 * specularity, 18.0, 120.0])


# ----------------------------------------------------------------------------- cameras
@lru_cache(maxsize=8)
def _pixel_rays(K: Intrinsics) -> tuple[Array, Array]:
    """Per-column x/z and per-row y/z of the camera rays (rays are (dx, dy, 1))."""
    dx = ((np.arange(K.width) - K.cx) / K.fx).astype(np.float32)
    dy = ((np.arange(K.height) - K.cy) / K.fy).astype(np.float32)
    dx.flags.writeable = False
    dy.flags.writeable = False
    return dx, dy


@dataclass(frozen=True)
class _Layer:
    """One camera's phantom render: colour (H, W, 3) float32, depth Z (H, W), labels."""

    colour: Array
    depth: Array
    labels: Array


def _ridge_box(scene: Scene) -> tuple[Array, Array]:
    w = scene.wound
    return (
        np.array([-w.width_m / 2, -w.length_m / 2, 0.0]),
        np.array([w.width_m / 2, w.length_m / 2, w.height_m]),
    )


@lru_cache(maxsize=4)
def _lit_pad_texture(
    seed: int,
    pad_size_m: tuple[float, float],
    ridge_extent_m: tuple[float, float],
    ridge_lo: tuple[float, float, float],
    ridge_hi: tuple[float, float, float],
    light: tuple[float, float, float],
    intensity: float,
) -> Array:
    """The pad texture with its (static, view-independent) lighting baked in: float32 RGB.

    Lambert from the point light, and the ridge's shadow (the box's silhouette seen from the
    light, projected onto the pad, with a soft edge).
    """
    pad_tex, _ = tissue_textures(seed, pad_size_m, ridge_extent_m)
    h, w = pad_tex.shape[:2]
    hx, hy = pad_size_m[0] / 2.0, pad_size_m[1] / 2.0
    x = (np.arange(w, dtype=np.float32) * TEXEL_M - hx)[None, :]
    y = (np.arange(h, dtype=np.float32) * TEXEL_M - hy)[:, None]
    lx, ly, lz = (np.float32(v) for v in light)
    lam = lz / np.sqrt((lx - x) ** 2 + (ly - y) ** 2 + lz * lz)
    lit = np.ones((h, w), np.float32)
    lo, hi = np.array(ridge_lo), np.array(ridge_hi)
    if lz > hi[2]:
        corners = np.array([[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for c in (lo[2], hi[2])])
        L = np.array(light)
        k = L[2] / (L[2] - corners[:, 2])
        shadow = L[None, :2] + (corners[:, :2] - L[None, :2]) * k[:, None]
        poly = np.round(((shadow + [hx, hy]) / TEXEL_M) * 16).astype(np.int32)
        hull = cv2.convexHull(poly)
        # Soft-edged shadow, blurred only around its bounding box.
        bx0, by0 = np.maximum(hull.reshape(-1, 2).min(axis=0) // 16 - 12, 0)
        bx1, by1 = np.minimum(hull.reshape(-1, 2).max(axis=0) // 16 + 13, [w, h])
        if bx1 > bx0 and by1 > by0:
            mask = np.zeros((by1 - by0, bx1 - bx0), np.uint8)
            cv2.fillConvexPoly(mask, hull - np.array([bx0, by0]) * 16, 255, lineType=cv2.LINE_AA, shift=4)
            mask = cv2.GaussianBlur(mask, (0, 0), 2.5)
            lit[by0:by1, bx0:bx1] -= mask.astype(np.float32) / 255.0
    shade = np.float32(intensity) * (np.float32(AMBIENT) + np.float32(DIFFUSE) * lam * lit)
    out = np.minimum(cv2.multiply(pad_tex.astype(np.float32), cv2.merge([shade, shade, shade])), 255.0)
    out.flags.writeable = False
    return out


def _pad_homography(K: Intrinsics, T_world_cam: Array, scene: Scene) -> Array:
    """3x3 map from pad texel (column, row) to image pixel: the plane z = 0 seen by a camera."""
    hx, hy = scene.pad_size_m[0] / 2.0, scene.pad_size_m[1] / 2.0
    Rt, o = T_world_cam[:3, :3].T, T_world_cam[:3, 3]
    H_img_world = K.K @ np.column_stack([Rt[:, 0], Rt[:, 1], -Rt @ o])
    return H_img_world @ np.array([[TEXEL_M, 0.0, -hx], [0.0, TEXEL_M, -hy], [0.0, 0.0, 1.0]])


def _phantom_layer(K: Intrinsics, T_world_cam: Array, scene: Scene) -> _Layer:
    """Render the pad (a homography of its lit texture) and ray cast the ridge, one camera."""
    H, W = K.height, K.width
    ap = scene.appearance
    light = np.asarray(ap.light_position_m, dtype=float)
    hx, hy = scene.pad_size_m[0] / 2.0, scene.pad_size_m[1] / 2.0
    wound = scene.wound
    ridge_extent = (wound.length_m + 2 * wound.height_m, 2 * wound.height_m + wound.width_m)
    lo, hi = _ridge_box(scene)
    pad_lit = _lit_pad_texture(
        ap.texture_seed, tuple(scene.pad_size_m), ridge_extent, tuple(lo), tuple(hi),
        tuple(float(v) for v in light), float(ap.light_intensity),
    )
    _, ridge_tex = tissue_textures(ap.texture_seed, tuple(scene.pad_size_m), ridge_extent)

    R, o = T_world_cam[:3, :3], T_world_cam[:3, 3]
    Rt = R.T
    M = _pad_homography(K, T_world_cam, scene)
    colour = cv2.warpPerspective(
        pad_lit, M, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
        borderValue=tuple(float(v) for v in BACKGROUND_RGB),
    )
    # Labels and a NaN-outside depth mask: the pad's image outline (a convex quadrilateral
    # when all its corners are in front of the camera), else its warped footprint.
    corners = np.array([[-hx, -hy, 0.0], [hx, -hy, 0.0], [hx, hy, 0.0], [-hx, hy, 0.0]])
    pc = (corners - o) @ R
    if np.all(pc[:, 2] > 1e-6):
        uv = K.project(pc)
        poly = np.round(uv * 16).astype(np.int32)
        labels = np.zeros((H, W), np.uint8)
        cv2.fillConvexPoly(labels, poly, int(Label.PAD), lineType=cv2.LINE_8, shift=4)
        nan_out = np.full((H, W), np.nan, np.float32)
        cv2.fillConvexPoly(nan_out, poly, 1.0, lineType=cv2.LINE_8, shift=4)
    else:
        inside = np.zeros(pad_lit.shape[:2], np.uint8)
        inside[:-1, :-1] = Label.PAD
        labels = cv2.warpPerspective(inside, M, (W, H), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
        nan_out = np.where(inside > 0, np.float32(1.0), np.float32(np.nan)).astype(np.float32)
        nan_out = cv2.warpPerspective(
            nan_out, M, (W, H), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan")
        )
    # 1/Z is affine in the normalised ray (dx, dy): Z * (n_c . (dx, dy, 1)) = -o_z.
    dx, dy = _pixel_rays(K)
    n_c = Rt[:, 2]
    a, b, c = (np.float32(-n_c[i] / o[2]) for i in range(3))
    inv_z = a * dx[None, :] + b * dy[:, None] + c
    if min(a * dx[j] + b * dy[i] + c for i in (0, -1) for j in (0, -1)) <= 0:
        # The horizon is in view: the homography also maps points behind the camera.
        behind = inv_z <= 0
        colour[behind] = BACKGROUND_RGB
        labels[behind] = Label.BACKGROUND
        nan_out[behind] = np.nan
        inv_z[behind] = 1.0
    depth = (1.0 / inv_z) * nan_out

    _ridge_into(K, T_world_cam, scene, ridge_tex, light, ap.light_intensity, colour, depth, labels)
    for a in (colour, depth, labels):
        a.flags.writeable = False
    return _Layer(colour, depth, labels)


def _ridge_hits(o: Array, d: list[Array], lo: Array, hi: Array) -> tuple[Array, Array, Array, Array]:
    """Slab test of rays o + t*d (d: three (N,) components) against the ridge box.

    Returns (hit mask, t, entry axis, outward normal sign along that axis), all (N,).
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        tmins, tmaxs = [], []
        for i in range(3):
            ta = (lo[i] - o[i]) / d[i]
            tb = (hi[i] - o[i]) / d[i]
            tmins.append(np.minimum(ta, tb))
            tmaxs.append(np.maximum(ta, tb))
    tmin = np.stack(tmins)
    tnear = np.nanmax(tmin, axis=0)
    tfar = np.nanmin(np.stack(tmaxs), axis=0)
    hit = (tnear <= tfar) & (tnear > 0)
    axis = np.argmax(np.where(np.isnan(tmin), -np.inf, tmin), axis=0)
    # The outward normal's sign is opposite the ray's direction along the entry axis.
    sign = -np.sign(np.choose(axis, d))
    return hit, tnear, axis, sign


def _ridge_colour(
    P: Array, t: Array, ax: Array, sign: Array, scene: Scene, ridge_tex: Array, light: Array, intensity: float, fx: float
) -> tuple[Array, Array]:
    """(N, 3) colour and (N,) labels of ridge surface points P (N, 3) on faces (ax, sign)."""
    wound = scene.wound
    Wd, Hd, Ld = wound.width_m, wound.height_m, wound.length_m
    n = np.zeros_like(P)
    n[np.arange(len(P)), ax] = sign
    x, y, z = P[:, 0], P[:, 1], P[:, 2]
    # Unfolded surface coordinates (u along the ridge, v around its cross-section).
    u_c = y.copy()
    v_c = np.where(ax == 2, Hd + x + Wd / 2, np.where(sign < 0, z, Hd + Wd + (Hd - z)))
    ends = ax == 1
    u_c[ends] = np.where(sign[ends] < 0, -Ld / 2 - (Hd - z[ends]), Ld / 2 + (Hd - z[ends]))
    v_c[ends] = Hd + x[ends] + Wd / 2
    # cv2.remap needs maps narrower than SHRT_MAX: lay the N lookups out in rows of 4096.
    n_px = len(u_c)
    rows = -(-n_px // 4096)
    map_x = np.zeros(rows * 4096, np.float32)
    map_y = np.zeros(rows * 4096, np.float32)
    map_x[:n_px] = (u_c + Ld / 2 + Hd) / TEXEL_M
    map_y[:n_px] = v_c / TEXEL_M
    tex = cv2.remap(ridge_tex, map_x.reshape(rows, 4096), map_y.reshape(rows, 4096),
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    tex = tex.reshape(rows * 4096, -1)[:n_px]
    to_light = light[None, :] - P
    lam = np.maximum(np.sum(n * to_light, axis=1) / np.linalg.norm(to_light, axis=1), 0.0)
    shade = intensity * (AMBIENT + DIFFUSE * lam)
    col = np.minimum(tex.astype(np.float64) * shade[:, None], 255.0)
    lab = np.full(len(P), Label.WOUND_SURFACE, np.uint8)
    # The slit: a dark band |x| < slit/2 on the top face, anti-aliased over the pixel footprint.
    footprint = t / fx
    cover = np.clip((wound.slit_width_m / 2 - np.abs(x)) / footprint + 0.5, 0.0, 1.0) * (ax == 2)
    col *= 1.0 - cover[:, None] * (1.0 - SLIT_FACTOR[None, :])
    lab[cover >= 0.5] = Label.WOUND_CENTER
    return col, lab


def _ridge_into(
    K: Intrinsics,
    T_world_cam: Array,
    scene: Scene,
    ridge_tex: Array,
    light: Array,
    intensity: float,
    colour: Array,
    depth: Array,
    labels: Array,
) -> None:
    """Ray cast the ridge box inside its image bounding box, in place.

    Depth and labels come from the pixel centre; pixels on the ridge's outline or on an edge
    between two faces are anti-aliased by averaging 2x2 sub-pixel samples.
    """
    lo, hi = _ridge_box(scene)
    corners = np.array([[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for c in (lo[2], hi[2])])
    T_cam_world = np.linalg.inv(T_world_cam)
    pc = corners @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    if np.any(pc[:, 2] <= 1e-3):
        box = (0, K.width, 0, K.height)
    else:
        u, v = K.project(pc).T
        box = (
            max(int(np.floor(u.min())) - 1, 0),
            min(int(np.ceil(u.max())) + 2, K.width),
            max(int(np.floor(v.min())) - 1, 0),
            min(int(np.ceil(v.max())) + 2, K.height),
        )
    u0, u1, v0, v1 = box
    if u0 >= u1 or v0 >= v1:
        return
    o = T_world_cam[:3, 3]
    R = T_world_cam[:3, :3]

    def rays(du: Array, dv: Array) -> list[Array]:
        """World directions (camera z = 1) of pixels at (column, row) du, dv."""
        ddx = (du - K.cx) / K.fx
        ddy = (dv - K.cy) / K.fy
        return [R[i, 0] * ddx + R[i, 1] * ddy + R[i, 2] for i in range(3)]

    cols_g, rows_g = np.meshgrid(np.arange(u0, u1, dtype=float), np.arange(v0, v1, dtype=float))
    d = rays(cols_g.ravel(), rows_g.ravel())
    hit, t, ax, sign = _ridge_hits(o, d, lo, hi)
    pad_depth = depth[v0:v1, u0:u1].ravel()
    hit &= ~(pad_depth < t)
    if not np.any(hit):
        return
    idx = np.nonzero(hit)[0]
    P = np.stack([o[i] + t[idx] * d[i][idx] for i in range(3)], axis=1)
    col, lab = _ridge_colour(P, t[idx], ax[idx], sign[idx], scene, ridge_tex, light, intensity, K.fx)

    # Outline and face-edge pixels: average 2x2 sub-pixel samples (a miss shows the pad).
    face = np.full(len(hit), -1, int)
    face[idx] = ax[idx] * 2 + (sign[idx] > 0)
    g = face.reshape(v1 - v0, u1 - u0)
    edge = np.zeros_like(g, bool)
    edge[:, 1:] |= g[:, 1:] != g[:, :-1]
    edge[:, :-1] |= g[:, 1:] != g[:, :-1]
    edge[1:, :] |= g[1:, :] != g[:-1, :]
    edge[:-1, :] |= g[1:, :] != g[:-1, :]
    e_idx = np.nonzero(edge.ravel())[0]
    under = colour[v0:v1, u0:u1].reshape(-1, 3)
    centre = under.astype(np.float64)
    centre[idx] = col
    if len(e_idx):
        acc = np.zeros((len(e_idx), 3))
        eu, ev = cols_g.ravel()[e_idx], rows_g.ravel()[e_idx]
        for su, sv in ((-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)):
            ds = rays(eu + su, ev + sv)
            h, ts, axs, sg = _ridge_hits(o, ds, lo, hi)
            h &= ~(pad_depth[e_idx] < ts)
            sample = under[e_idx].astype(np.float64)
            k = np.nonzero(h)[0]
            if len(k):
                Ps = np.stack([o[i] + ts[k] * ds[i][k] for i in range(3)], axis=1)
                sample[k] = _ridge_colour(Ps, ts[k], axs[k], sg[k], scene, ridge_tex, light, intensity, K.fx)[0]
            acc += sample
        centre[e_idx] = acc / 4.0
    colour[v0:v1, u0:u1] = centre.reshape(v1 - v0, u1 - u0, 3)
    sub_depth = depth[v0:v1, u0:u1].reshape(-1)
    sub_labels = labels[v0:v1, u0:u1].reshape(-1)
    sub_depth[idx] = t[idx]
    sub_labels[idx] = lab
    depth[v0:v1, u0:u1] = sub_depth.reshape(v1 - v0, u1 - u0)
    labels[v0:v1, u0:u1] = sub_labels.reshape(v1 - v0, u1 - u0)


def _layer_key(K: Intrinsics, T_world_cam: Array, scene: Scene) -> tuple:
    a = scene.appearance
    return (
        K,
        T_world_cam.tobytes(),
        scene.wound,
        tuple(scene.pad_size_m),
        a.light_intensity,
        tuple(a.light_position_m),
        a.texture_seed,
    )


class _LayerInputs:
    """What a phantom layer is made from, hashed and compared by ``_layer_key`` only."""

    __slots__ = ("key", "K", "T_world_cam", "scene")

    def __init__(self, K: Intrinsics, T_world_cam: Array, scene: Scene) -> None:
        self.key = _layer_key(K, T_world_cam, scene)
        self.K, self.T_world_cam, self.scene = K, T_world_cam.copy(), scene

    def __hash__(self) -> int:
        return hash(self.key)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _LayerInputs) and self.key == other.key


@lru_cache(maxsize=4)
def _layer_for(inputs: _LayerInputs) -> _Layer:
    return _phantom_layer(inputs.K, inputs.T_world_cam, inputs.scene)


def _cached_layer(K: Intrinsics, T_world_cam: Array, scene: Scene) -> _Layer:
    """The phantom layer, memoised: it depends only on the rig, phantom and light.

    ``lru_cache`` keeps this safe when the console's view and the controller render from two
    threads at once (a plain dict's evict-then-insert could raise in one of them)."""
    return _layer_for(_LayerInputs(K, T_world_cam, scene))


# ----------------------------------------------------------------------------- tubes
def _scene_capsules(scene: Scene) -> Capsules:
    """Needle, thread, finished stitches and grippers as capsules (world frame)."""
    parts: list[Capsules] = []
    if scene.needle is not None:
        parts.append(polyline_capsules(scene.needle.points_world(65), scene.needle.wire_diameter_m / 2, _NEEDLE))
    diameter = scene.thread.diameter_m if scene.thread is not None else 0.0005
    if scene.thread is not None and len(scene.thread.points_world) >= 2:
        parts.append(polyline_capsules(scene.thread.points_world, diameter / 2, _THREAD))
    for stitch in scene.stitches:
        if len(stitch) >= 2:
            parts.append(polyline_capsules(stitch, diameter / 2, _THREAD))
    for g in scene.grippers:
        parts.append(single_capsules(gripper_capsules(g), _GRIPPER))
    return concat_capsules(parts)


def _shade_tubes(frag: Fragments, T_cam_world: Array, scene: Scene) -> Array:
    """(F, 3) float32 RGB of tube fragments: ambient + Lambert + Blinn-Phong, braided thread.

    Written per component: numpy is several times slower on (F, 3) arrays with broadcasting.
    """
    f4 = np.float32
    ap = scene.appearance
    light = (T_cam_world[:3, :3] @ np.asarray(ap.light_position_m, float) + T_cam_world[:3, 3]).astype(f4)
    px, py, pz = (np.ascontiguousarray(frag.point[:, i]) for i in range(3))
    nx, ny, nz = (np.ascontiguousarray(frag.normal[:, i]) for i in range(3))
    m = frag.material
    lx, ly, lz = light[0] - px, light[1] - py, light[2] - pz
    il = f4(1.0) / np.sqrt(lx * lx + ly * ly + lz * lz)
    lx *= il
    ly *= il
    lz *= il
    iv = f4(-1.0) / np.sqrt(px * px + py * py + pz * pz)
    hx, hy, hz = lx + px * iv, ly + py * iv, lz + pz * iv
    ih = f4(1.0) / np.maximum(np.sqrt(hx * hx + hy * hy + hz * hz), f4(1e-12))
    hx *= ih
    hy *= ih
    hz *= ih
    lam = np.maximum(nx * lx + ny * ly + nz * lz, f4(0.0))
    spec = np.maximum(nx * hx + ny * hy + nz * hz, f4(0.0)) ** np.take(_MAT_SHININESS.astype(f4), m)
    # The needle wire is a thin polished fibre: Kajiya-Kay highlights (sharp along the wire,
    # spread across it), which on a curved wire make a few bright glints, not a streak.
    wire = np.nonzero(m == _NEEDLE)[0]
    if len(wire):
        tx, ty, tz = (np.take(frag.tangent[:, i], wire) for i in range(3))
        wx, wy, wz = np.take(hx, wire), np.take(hy, wire), np.take(hz, wire)
        th = tx * wx + ty * wy + tz * wz
        along = np.maximum(f4(1.0) - th * th, f4(0.0)) ** f4(_NEEDLE_SHARPNESS / 2)
        qx, qy, qz = wx - th * tx, wy - th * ty, wz - th * tz
        iq = f4(1.0) / np.maximum(np.sqrt(qx * qx + qy * qy + qz * qz), f4(1e-9))
        cos_q = (np.take(nx, wire) * qx + np.take(ny, wire) * qy + np.take(nz, wire) * qz) * iq
        spec[wire] = along * np.maximum(cos_q, f4(0.0)) ** f4(_NEEDLE_SPREAD)
    I = f4(ap.light_intensity)
    diffuse = I * (f4(AMBIENT) + np.take(_MAT_KD.astype(f4), m) * lam)
    thread = np.nonzero(m == _THREAD)[0]
    if len(thread):
        phase = f4(2 * np.pi / _BRAID_PITCH_M) * np.take(frag.along, thread) + f4(2.5) * np.take(frag.across, thread)
        diffuse[thread] *= f4(0.78) + f4(0.22) * np.cos(phase)
    highlight = I * np.take(_specular_weights(ap.needle_specularity).astype(f4), m) * spec
    rgb = np.empty((len(m), 3), f4)
    for i in range(3):
        rgb[:, i] = np.minimum(np.take(_MAT_RGB[:, i].astype(f4), m) * diffuse + highlight, f4(255.0))
    return rgb


@dataclass(frozen=True)
class _Shadow:
    """The tubes' shadow on one horizontal surface z = z0 (the pad, or the ridge top).

    ``mask`` (h, w) uint8: texel (c, r) is centred on world (x0 + c*step, y0 + r*step, z0);
    it darkens pixels labelled one of ``labels`` by up to ``strength`` (the share of their
    light that comes directly from the lamp).
    """

    mask: Array
    x0: float
    y0: float
    step: float
    z0: float
    strength: float
    labels: tuple[int, ...]


_SHADOW_STEP_M = 2 * TEXEL_M  # 0.4 mm: shadows are soft anyway


def _plane_shadow(
    scene: Scene, caps: Capsules, z0: float, bounds: tuple[float, float, float, float], labels: tuple[int, ...]
) -> _Shadow | None:
    """Project the capsules above z = z0 from the point light onto that plane, within
    ``bounds`` = (x_min, x_max, y_min, y_max), and draw them soft-edged."""
    if len(caps) == 0:
        return None
    L = np.asarray(scene.appearance.light_position_m, dtype=float)
    p0, p1 = caps.p0.copy(), caps.p1.copy()
    top = np.maximum(p0[:, 2], p1[:, 2])
    keep = (top > z0 + 1e-5) & (np.maximum(p0[:, 2], p1[:, 2]) < L[2] - 1e-3)
    if not np.any(keep):
        return None
    p0, p1, radius = p0[keep], p1[keep], caps.radius[keep]
    for a, b in ((p0, p1), (p1, p0)):  # clip the part below the surface (inside the tissue)
        cut = a[:, 2] < z0
        if np.any(cut):
            f = (z0 - a[cut, 2]) / (b[cut, 2] - a[cut, 2])
            a[cut] = a[cut] + f[:, None] * (b[cut] - a[cut])
    step = _SHADOW_STEP_M
    x_min, x_max, y_min, y_max = bounds

    def onto(P: Array) -> tuple[Array, Array]:
        k = (L[2] - z0) / (L[2] - P[:, 2])  # magnification from the light
        xy = L[None, :2] + (P[:, :2] - L[None, :2]) * k[:, None]
        return (xy - [x_min, y_min]) / step, k

    a, ka = onto(p0)
    b, kb = onto(p1)
    width = 2.0 * radius * np.maximum(ka, kb) / step
    full = (int(np.ceil((x_max - x_min) / step)), int(np.ceil((y_max - y_min) / step)))
    margin = 4
    lo = np.floor(np.minimum(a, b).min(axis=0) - width.max() - margin).astype(int)
    hi = np.ceil(np.maximum(a, b).max(axis=0) + width.max() + margin).astype(int)
    c0, r0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
    c1, r1 = min(int(hi[0]), full[0]), min(int(hi[1]), full[1])
    if c1 <= c0 or r1 <= r0:
        return None
    mask = np.zeros((r1 - r0, c1 - c0), np.uint8)
    a16 = np.round((a - [c0, r0]) * 16).astype(np.int64)
    b16 = np.round((b - [c0, r0]) * 16).astype(np.int64)
    ok = np.all(np.abs(a16) < 2**28, axis=1) & np.all(np.abs(b16) < 2**28, axis=1)
    thick = np.maximum(np.round(width), 1).astype(int)
    for (pu, pv), (qu, qv), th in zip(a16[ok].tolist(), b16[ok].tolist(), thick[ok].tolist()):
        cv2.line(mask, (pu, pv), (qu, qv), 255, th, cv2.LINE_AA, 4)
    if not mask.any():
        return None
    mask = cv2.GaussianBlur(mask, (0, 0), 0.8)
    centre = np.array([x_min + (c0 + c1) / 2 * step, y_min + (r0 + r1) / 2 * step, z0])
    lam = (L[2] - z0) / np.linalg.norm(L - centre)
    strength = DIFFUSE * lam / (AMBIENT + DIFFUSE * lam)
    return _Shadow(mask, x_min + c0 * step, y_min + r0 * step, step, z0, float(strength), labels)


def _tube_shadows(scene: Scene, caps: Capsules) -> list[_Shadow]:
    """The tubes' shadows on the pad and on the ridge top."""
    hx, hy = scene.pad_size_m[0] / 2.0, scene.pad_size_m[1] / 2.0
    w = scene.wound
    pad = _plane_shadow(scene, caps, 0.0, (-hx, hx, -hy, hy), (int(Label.PAD),))
    top = _plane_shadow(
        scene, caps, w.height_m, (-w.width_m / 2, w.width_m / 2, -w.length_m / 2, w.length_m / 2),
        (int(Label.WOUND_SURFACE), int(Label.WOUND_CENTER)),
    )
    return [s for s in (pad, top) if s is not None]


def _shadow_edits(
    K: Intrinsics, T_world_cam: Array, shadow: _Shadow, base: _Layer
) -> tuple[Array, Array] | None:
    """(pixels, darkened RGB) of the shadow's surface pixels in one camera."""
    Rt, o = T_world_cam[:3, :3].T, T_world_cam[:3, 3]
    H_img_plane = K.K @ np.column_stack([Rt[:, 0], Rt[:, 1], Rt[:, 2] * shadow.z0 - Rt @ o])
    M = H_img_plane @ np.array([[shadow.step, 0, shadow.x0], [0, shadow.step, shadow.y0], [0, 0, 1.0]])
    h, w = shadow.mask.shape
    corners = np.array([[-0.5, -0.5, 1], [w, -0.5, 1], [-0.5, h, 1], [w, h, 1]], float) @ M.T
    if np.any(corners[:, 2] <= 0):
        return None
    uv = corners[:, :2] / corners[:, 2:]
    u0, v0 = np.maximum(np.floor(uv.min(axis=0)).astype(int), 0)
    u1 = min(int(np.ceil(uv[:, 0].max())) + 1, K.width)
    v1 = min(int(np.ceil(uv[:, 1].max())) + 1, K.height)
    if u1 <= u0 or v1 <= v0:
        return None
    M_box = np.array([[1.0, 0, -u0], [0, 1.0, -v0], [0, 0, 1.0]]) @ M
    m = cv2.warpPerspective(shadow.mask, M_box, (u1 - u0, v1 - v0), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    rows, cols = np.nonzero(m)
    darkness = np.take(m.reshape(-1), rows * m.shape[1] + cols)
    pix = (rows + v0) * K.width + (cols + u0)
    on = np.nonzero(np.isin(np.take(base.labels.reshape(-1), pix), shadow.labels))[0]
    if len(on) == 0:
        return None
    pix = np.take(pix, on)
    factor = 1.0 - np.float32(shadow.strength / 255.0) * np.take(darkness, on).astype(np.float32)
    vals = np.take(base.colour.reshape(-1, 3), pix, axis=0)
    for c in range(3):
        vals[:, c] *= factor
    return pix, vals


def _put_rows(image: Array, pix: Array, rows: Array) -> None:
    """image.reshape(-1, 3)[pix] = rows, through a void view of one pixel (much faster)."""
    void = np.dtype((np.void, 3 * image.itemsize))
    src = np.ascontiguousarray(rows, image.dtype)
    image.reshape(-1, 3).view(void).reshape(-1)[pix] = src.view(void).reshape(-1)


@dataclass(frozen=True)
class _View:
    """One camera's frame as the cached phantom plus sparse edits (shadow and tubes):
    ``rgb`` (E, 3) float32 are the clean colours at the (E,) unique pixels ``pix``."""

    base: Array
    pix: Array
    rgb: Array
    depth: Array
    labels: Array

    def colour(self) -> Array:
        out = self.base.copy()
        _put_rows(out, self.pix, self.rgb)
        return out


# ----------------------------------------------------------------------------- public API
def _render_camera(
    K: Intrinsics,
    T_world_cam: Array,
    scene: Scene,
    caps: Capsules,
    shadows: list[_Shadow],
    want_depth: bool,
) -> _View:
    """One camera's frame: the cached phantom, the tubes' shadow on it, then the tubes
    composited by z-buffer; labels and (if wanted) depth are full copies."""
    base = _cached_layer(K, T_world_cam, scene)
    depth = base.depth.copy() if want_depth else base.depth
    labels = base.labels.copy()
    edits = [e for e in (_shadow_edits(K, T_world_cam, sh, base) for sh in shadows) if e is not None]
    pix_s = np.concatenate([np.zeros(0, np.int64)] + [e[0] for e in edits])
    val_s = np.concatenate([np.zeros((0, 3), np.float32)] + [e[1] for e in edits])
    if len(edits) > 1:  # the surfaces are disjoint; keep the pixels sorted
        order = np.argsort(pix_s, kind="stable")
        pix_s, val_s = pix_s[order], val_s[order]
    T_cam_world = np.linalg.inv(T_world_cam)
    frag = rasterize_capsules(K, T_cam_world, caps, base.depth)
    if frag is None:
        return _View(base.colour, pix_s, val_s, depth, labels)
    pix_t = frag.pix.astype(np.int64)  # sorted: fragments are resolved per pixel in order
    rgb = _shade_tubes(frag, T_cam_world, scene)
    under = np.take(base.colour.reshape(-1, 3), pix_t, axis=0)
    if len(pix_s):
        # Tube pixels over the shadow blend with the shadowed colour.
        j = np.minimum(np.searchsorted(pix_s, pix_t), len(pix_s) - 1)
        over = np.nonzero(np.take(pix_s, j) == pix_t)[0]
        under[over] = np.take(val_s, np.take(j, over), axis=0)
        k = np.minimum(np.searchsorted(pix_t, pix_s), len(pix_t) - 1)
        only_shadow = np.nonzero(np.take(pix_t, k) != pix_s)[0]
        pix_s, val_s = np.take(pix_s, only_shadow), np.take(val_s, only_shadow, axis=0)
    for c in range(3):
        under[:, c] += frag.alpha * (rgb[:, c] - under[:, c])
    solid = np.nonzero(frag.alpha >= 0.5)[0]
    sp = np.take(pix_t, solid)
    if want_depth:
        depth.reshape(-1)[sp] = np.take(frag.depth, solid)
    labels.reshape(-1)[sp] = np.take(_MAT_LABEL, np.take(frag.material, solid))
    return _View(base.colour, np.concatenate([pix_s, pix_t]), np.concatenate([val_s, under]), depth, labels)


def _render_views(rig: StereoRig, scene: Scene, n_sutures: int) -> tuple[_View, _View, FrameTruth]:
    K = rig.intrinsics
    caps = _scene_capsules(scene)
    shadows = _tube_shadows(scene, caps)
    left = _render_camera(K, rig.T_world_left, scene, caps, shadows, want_depth=True)
    right = _render_camera(K, rig.T_world_right, scene, caps, shadows, want_depth=False)
    T_lw = rig.T_left_world
    truth = FrameTruth(
        depth_left=left.depth,
        labels_left=left.labels,
        labels_right=right.labels,
        needle=None if scene.needle is None else needle_truth(scene.needle, T_lw),
        wound=wound_truth(scene.wound, T_lw),
        plan=ground_truth_plan(scene.wound, n_sutures, T_lw),
    )
    return left, right, truth


def _fingerprint(v: object) -> object:
    """A comparable value that is equal exactly when ``v``'s data is (arrays by their bytes,
    dataclasses field by field, so a new field is covered without being named here)."""
    if isinstance(v, np.ndarray):
        return ("array", v.dtype.str, v.shape, v.tobytes())
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return (type(v).__qualname__,) + tuple(_fingerprint(getattr(v, f.name)) for f in dataclasses.fields(v))
    if isinstance(v, (tuple, list)):
        return (type(v).__name__,) + tuple(_fingerprint(x) for x in v)
    return v


def render_inputs(rig: StereoRig, scene: Scene, n_sutures: int = 6) -> object:
    """Everything :func:`render_clean`'s output is a function of, as one comparable value:
    equal values give identical renders (a camera that sees nothing move can reuse one)."""
    return _fingerprint((rig, scene, int(n_sutures)))


def render_clean(rig: StereoRig, scene: Scene, n_sutures: int = 6) -> CleanPair:
    """Noise-free stereo images of ``scene`` and the frame's ground truth."""
    left, right, truth = _render_views(rig, scene, n_sutures)
    return CleanPair(left.colour(), right.colour(), truth, scene.appearance.sensor_sigma)


@lru_cache(maxsize=16)
def _gaussian_table(sigma: float) -> Array:
    """256 equiprobable quantiles of N(0, sigma^2), rescaled to standard deviation sigma."""
    from statistics import NormalDist

    q = np.array([NormalDist().inv_cdf((k + 0.5) / 256.0) for k in range(256)])
    table = (sigma * q / q.std()).astype(np.float32).reshape(256, 1)
    table.flags.writeable = False
    return table


def _noise(shape: tuple[int, ...], sigma: float, rng: np.random.Generator) -> Array:
    """Gaussian noise image: one random byte per sample through the inverse normal CDF.

    The bytes are the generator's raw 64-bit output (``random_raw``), 4x faster than
    ``Generator.bytes`` and still fully determined by ``rng``.
    """
    n = int(np.prod(shape))
    raw = rng.bit_generator.random_raw(-(-n // 8))
    idx = raw.view(np.uint8)[:n].reshape(shape)
    return cv2.LUT(idx, _gaussian_table(sigma))


def _check_sigma(sigma: float) -> float:
    s = float(sigma)
    if not np.isfinite(s) or s < 0:
        raise ValueError(f"sensor noise sigma must be finite and >= 0, got {s}")
    return s


def add_sensor_noise(clean: CleanPair, sigma: float, rng: np.random.Generator) -> RenderedPair:
    """Gaussian sensor noise of ``sigma`` grey levels (e.g. ``clean.sensor_sigma``), then uint8.

    Each sample is one random byte from ``rng`` mapped through the inverse normal CDF
    (256 equiprobable levels, tails at +-2.7 sigma): ~10x faster than drawing normals, and
    deterministic by ``rng``.
    """
    s = _check_sigma(sigma)
    out = []
    for img in (clean.left, clean.right):
        noise = _noise(img.shape, s, rng) if s > 0 else np.zeros_like(img)
        out.append(cv2.add(img, noise, dtype=cv2.CV_8U))
    return RenderedPair(out[0], out[1], clean.truth)


def _noisy_view(view: _View, sigma: float, rng: np.random.Generator) -> Array:
    """uint8 image of a view with noise, without materialising its clean colour image: the
    cached phantom plus noise, then the edited pixels redone (the same numbers as
    ``add_sensor_noise`` on the clean image)."""
    noise = _noise(view.base.shape, sigma, rng) if sigma > 0 else np.zeros_like(view.base)
    out = cv2.add(view.base, noise, dtype=cv2.CV_8U)
    if len(view.pix):
        edited = view.rgb + np.take(noise.reshape(-1, 3), view.pix, axis=0)
        _put_rows(out, view.pix, np.clip(np.rint(edited), 0, 255).astype(np.uint8))
    return out


def render_stereo(rig: StereoRig, scene: Scene, rng: np.random.Generator, n_sutures: int = 6) -> RenderedPair:
    """The stereo pair the camera would deliver (noisy uint8 RGB) and its ground truth.

    Equal to ``add_sensor_noise(render_clean(rig, scene, n), scene's sigma, rng)``, but
    faster: the clean images are never built in full.
    """
    left, right, truth = _render_views(rig, scene, n_sutures)
    s = _check_sigma(scene.appearance.sensor_sigma)
    return RenderedPair(_noisy_view(left, s, rng), _noisy_view(right, s, rng), truth)
