"""One image: the object placed on its background's table, ray-marched, lit and shaded, seen
through the colour camera and the Kinect-like depth sensor, with its grasp rectangles.

Determinism: every image draws from ``np.random.default_rng([seed, image_id])`` (backgrounds and
objects from their own keyed streams), so an image's bytes do not depend on which process renders it.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from .colours import blue_yellow
from .config import PoseConfig, TwinConfig
from .families import make_object
from .geometry import H, W, smooth_noise, spread, unit
from .rects import grasp_rectangles
from .scene import background_scene
from .sensor import colour_camera, discontinuities, inpaint_rows, kinect_depth, normals, projector_shadow, window_depth
from .shapes import ObjectSpec

_TWIN = TwinConfig()


def near_extent(obj: ObjectSpec, phi: float) -> float:
    """How far (m) the object's footprint (``ObjectSpec.footprint``) reaches from its centre toward
    the camera (-Y) at yaw ``phi``: the largest ``-(sin(phi) a + cos(phi) b)``, as :func:`render_object`
    puts local (a, b) at world offset ``(cos(phi) a - sin(phi) b, sin(phi) a + cos(phi) b)``; 0 for an
    empty footprint."""
    ab = obj.footprint
    if not len(ab):
        return 0.0
    return float(max(0.0, -(math.sin(phi) * ab[:, 0] + math.cos(phi) * ab[:, 1]).min()))


def object_pose(scene: dict, obj: ObjectSpec, rng, cfg: PoseConfig = PoseConfig()) -> tuple:
    """Centre (X, Y) on the table (m) and yaw (rad) of the object: one uniform draw each, the offsets
    through :func:`~bnsae.data.twin.geometry.spread`, Y then moved away from the camera by ``cfg.near``
    times the footprint's reach toward it at that yaw."""
    tab = scene["table"]
    X0 = tab["x0"] + spread(rng.uniform(), *cfg.x, cfg.law)
    Y0 = tab["y0"] + spread(rng.uniform(), *cfg.y, cfg.law)
    phi = rng.uniform(0, 2 * math.pi)
    if cfg.near:
        Y0 += cfg.near * near_extent(obj, phi)
    return X0, Y0, phi


def _image_box(scene: dict, obj: ObjectSpec, pose: tuple):
    """Image slices of the object's bounding cylinder and its cast shadow; ``ls``: the horizontal
    offset toward the light per metre up."""
    X0, Y0, _ = pose
    ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    ring = np.stack([X0 + obj.radius * np.cos(ang), Y0 + obj.radius * np.sin(ang)], axis=1)
    L = scene["light"]["dir"]                                       # unit vector toward the light
    ls = L[:2] / L[2]
    corners = np.concatenate([np.c_[ring, np.zeros(16)], np.c_[ring, np.full(16, obj.zmax)],
                              np.c_[ring - obj.zmax * ls, np.zeros(16)]])     # + the cast shadow
    uv = scene["cam"].project(corners)
    u0, v0 = np.floor(uv.min(0)).astype(int) - 3
    u1, v1 = np.ceil(uv.max(0)).astype(int) + 4
    u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, W), min(v1, H)
    if u1 <= u0 or v1 <= v0:
        raise RuntimeError("object outside the image")
    return (slice(v0, v1), slice(u0, u1)), ls


def _march(O, flat, obj: ObjectSpec, pose_cs: tuple, local):
    """Ray-march the height field: which rays hit (indices) and the height of each hit (m)."""
    steps = max(8, int(math.ceil(obj.zmax / 0.0018)))               # coarse steps of about 1.8 mm
    zs = np.linspace(obj.zmax, 0.0, steps + 1)[:-1]                 # exclude the table itself
    with np.errstate(divide="ignore", invalid="ignore"):
        tt = (zs[None, :] - O[2]) / flat[:, 2:3]                    # (P, S)
        Px = O[0] + flat[:, 0:1] * tt
        Py = O[1] + flat[:, 1:2] * tt
    X0, Y0, c, s = pose_cs
    dx, dy = Px - X0, Py - Y0
    a, b = c * dx + s * dy, -s * dx + c * dy
    near = a * a + b * b < obj.radius ** 2 * 1.1
    hgt = np.zeros_like(a)
    if near.any():
        hgt[near] = obj.height(a[near], b[near])
    hitk = hgt >= zs[None, :]
    hit = hitk.any(axis=1) & (flat[:, 2] < 0)
    k = np.argmax(hitk, axis=1)
    idx = np.flatnonzero(hit)
    lo = np.where(k[idx] > 0, zs[np.maximum(k[idx] - 1, 0)], obj.zmax + 1e-3)
    hi = zs[k[idx]]
    d = flat[idx]
    for _ in range(8):                                              # bisection: lo above, hi on/inside surface
        mid = 0.5 * (lo + hi)
        tm = (mid - O[2]) / d[..., 2]
        inside = obj.height(*local(O + d * tm[..., None])) >= mid
        hi = np.where(inside, mid, hi)
        lo = np.where(inside, lo, mid)
    return idx, d, hi


def render_object(scene: dict, obj: ObjectSpec, pose: tuple, cfg: TwinConfig = _TWIN):
    """Ray-march the object's height field inside its image bounding box.

    Returns a dict with the box slices, hit indices, camera depth t, albedo, normals,
    dark-surface mask and the cast-shadow factor over the box.
    """
    cam = scene["cam"]
    X0, Y0, phi = pose
    c, s = math.cos(phi), math.sin(phi)
    sl, ls = _image_box(scene, obj, pose)
    dw = scene["dw"][sl]                                            # (h, w, 3)
    O = cam.origin

    def local(P):
        dx, dy = P[..., 0] - X0, P[..., 1] - Y0
        return c * dx + s * dy, -s * dx + c * dy

    idx, d, zhit = _march(O, dw.reshape(-1, 3), obj, (X0, Y0, c, s), local)
    t_hit = (zhit - O[2]) / d[:, 2]
    P = O + d * t_hit[:, None]
    la, lb = local(P)
    eps = 0.0008                                                    # normals: central differences
    ga = (obj.height(la + eps, lb) - obj.height(la - eps, lb)) / (2 * eps)
    gb = (obj.height(la, lb + eps) - obj.height(la, lb - eps)) / (2 * eps)
    gx, gy = c * ga - s * gb, s * ga + c * gb
    n = unit(np.stack([-gx, -gy, np.ones_like(gx)], axis=1))
    part = obj.part_index(la, lb)
    alb = np.zeros((len(idx), 3))
    dark = np.zeros(len(idx), dtype=bool)
    for j, p in enumerate(obj.parts):
        m = part == j
        if m.any():
            alb[m] = p.albedo(la[m], lb[m], zhit[m])
            dark[m] = p.dark
    alb = blue_yellow(alb, cfg.colour.blue_yellow)
    bgP = scene["P"][sl].reshape(-1, 3)                             # cast shadow: march toward the light
    sh = np.zeros(len(bgP))
    for zz in np.linspace(0.004, obj.zmax, 6):
        qa, qb = local(bgP + np.r_[ls * zz, 0.0])
        sh = np.maximum(sh, (obj.height(qa, qb) >= zz + bgP[:, 2]).astype(float))
    shape = dw.shape[:2]
    return dict(sl=sl, idx=idx, shape=shape, t=t_hit, alb=alb, n=n, dark=dark, P=P,
                shadow=sh.reshape(shape), part=part, zhit=zhit)


def _place(scene: dict, obj: ObjectSpec, rng, cfg: TwinConfig):
    """Poses are redrawn (at most 20) until the object is in view, its render over 30 px, and a
    positive rectangle exists; returns the pose, the render, the object mask and the rectangles."""
    ren = mask = pos = neg = pose = None
    for _ in range(20):
        pose = object_pose(scene, obj, rng, cfg.pose)
        try:
            ren = render_object(scene, obj, pose, cfg)
        except RuntimeError:
            continue
        if len(ren["idx"]) <= 30:
            continue
        mask = np.zeros((H, W), dtype=bool)
        mb = mask[ren["sl"]].reshape(-1)
        mb[ren["idx"]] = True
        mask[ren["sl"]] = mb.reshape(ren["shape"])
        pos, neg = grasp_rectangles(scene, obj, pose, mask, rng, cfg.rects)
        if len(pos):
            break
    return pose, ren, mask, pos, neg


def _colour_image(seed: int, scene: dict, ren: dict, rng, cfg: TwinConfig) -> np.ndarray:
    """The lit scene with the object (diffuse, specular, cast shadow) through the colour camera."""
    sl, idx, shape = ren["sl"], ren["idx"], ren["shape"]
    gain = rng.uniform(0.93, 1.06)
    rgb = scene["rgb"] * gain
    box = rgb[sl].reshape(-1, 3).copy()
    shade = 1 - 0.35 * cv2.blur(ren["shadow"].astype(np.float32), (5, 5)).reshape(-1)
    box *= shade[:, None]
    L = scene["light"]["dir"]
    view = unit(scene["cam"].origin - ren["P"])
    ndl = np.clip(ren["n"] @ L, 0, 1)
    half = unit(view + L)
    spec = np.clip((ren["n"] * half).sum(1), 0, 1) ** 25
    lum = scene["lum"][sl].reshape(-1)[idx] * gain
    box[idx] = ren["alb"] * lum[:, None] * (0.45 + 0.6 * ndl)[:, None] + 60 * spec[:, None]
    rgb[sl] = box.reshape(shape + (3,))
    rgb *= np.asarray(cfg.colour.white_balance, dtype=np.float32)
    return colour_camera(rgb, normals(seed, rng, rgb.shape), cfg.camera)


def _depth_and_holes(seed: int, scene: dict, ren: dict, rng, cfg: TwinConfig):
    """The Kinect's depth of the scene with the object (mm) and where it returns nothing."""
    sl, idx, shape = ren["sl"], ren["idx"], ren["shape"]
    t_true = scene["t"].copy()
    tb = t_true[sl].reshape(-1)
    tb[idx] = ren["t"]
    t_true[sl] = tb.reshape(shape)
    field = smooth_noise(rng, (24, 32))
    t_seen = window_depth(t_true, cfg.depth.window_px)             # what the correlation window resolves
    zmm = kinect_depth(t_seen, normals(seed, rng, (H, W)), field / max(float(field.std()), 1e-6), cfg.depth)
    holes = scene["holes"].copy()
    vs, us = sl
    region = (slice(max(vs.start - 2, 0), min(vs.stop + 2, H)), slice(max(us.start - 40, 0), min(us.stop + 2, W)))
    holes[region] |= projector_shadow(t_true[region])
    edges = scene["edges"].copy()
    edges[region] |= discontinuities(t_true[region])
    holes |= edges & (normals(seed, rng, (H, W)) < -0.1257)         # P = 0.45 at a discontinuity
    blot = smooth_noise(rng, (16, 20)) + 0.35 * smooth_noise(rng, (60, 80))
    holes |= blot > np.quantile(blot, 1 - cfg.depth.blob_holes)    # IR dropouts: oblique, shiny, far surfaces
    if ren["dark"].any():                                           # dark surfaces return no IR: blotchy holes
        darkm = np.zeros(shape[0] * shape[1], dtype=bool)
        darkm[idx] = ren["dark"]
        blot = smooth_noise(rng, (max(2, shape[0] // 20), max(2, shape[1] // 20)), shape) \
            + 0.6 * normals(seed, rng, shape)
        holes[sl] |= darkm.reshape(shape) & (blot > 0.2)
    return zmm, holes


def _measured(scene: dict, zmm: np.ndarray, holes: np.ndarray, rng, want_cloud: bool):
    """Range tiff (m, holes inpainted), the measured pixels and the point cloud (mm, camera frame)."""
    dc = scene["dc"]
    X = np.round(dc[..., 0] * zmm, 3)
    Y = np.round(dc[..., 1] * zmm, 3)
    Z = zmm
    # the real mirrors' spurious ~3 cm depth in column 0, rows 432-470
    spur = np.zeros((H, W), dtype=bool)
    spur[432:471, 0] = True
    scale = (30.0 + rng.uniform(-3, 3, 471 - 432)) / np.linalg.norm(dc[432:471, 0], axis=-1)
    X[432:471, 0] = np.round(dc[432:471, 0, 0] * scale, 3)
    Y[432:471, 0] = np.round(dc[432:471, 0, 1] * scale, 3)
    Z[432:471, 0] = np.round(scale, 3)
    holes &= ~spur
    valid = ~holes
    rng_m = np.sqrt(X * X + Y * Y + Z * Z) / 1000.0                # range from the written values
    depth = inpaint_rows(rng_m, valid & ~spur)                      # holes filled from real measurements only
    depth[spur] = rng_m[spur]
    depth = depth.astype(np.float32)                                # exact at valid pixels
    index = np.flatnonzero(valid.reshape(-1))
    cloud = None
    if want_cloud:
        cloud = (np.stack([X.reshape(-1)[index], Y.reshape(-1)[index], Z.reshape(-1)[index]], axis=1), index)
    return depth, valid, cloud


def render_image(seed: int, plan, config: TwinConfig = _TWIN):
    """Render one image of ``plan`` (an :class:`~bnsae.data.twin.plan.ImagePlan`): ``dict(rgb (H,W,3)
    uint8, depth (H,W) float32 range m, cloud ((n,3) mm, (n,) index) or None, pos/neg (K,4,2), mask
    (object pixels), valid (measured pixels), obj, pose)``."""
    scene = background_scene(seed, plan.background, config.scene)
    obj = make_object(seed, plan.object_id, plan.family, plan.object_name, config.shapes, config.colour)
    rng = np.random.default_rng([seed, plan.image_id])
    pose, ren, mask, pos, neg = _place(scene, obj, rng, config)
    if ren is None:
        raise RuntimeError(f"image {plan.image_id}: could not place object {plan.object_id} in view")
    rgb = _colour_image(seed, scene, ren, rng, config)
    zmm, holes = _depth_and_holes(seed, scene, ren, rng, config)
    depth, valid, cloud = _measured(scene, zmm, holes, rng, plan.pointcloud)
    return dict(rgb=rgb, depth=depth, cloud=cloud, pos=pos, neg=neg, mask=mask, valid=valid, obj=obj, pose=pose)
