"""Grasp rectangles labelled from the scene geometry, as Cornell's annotators drew them
(docs/method.md s.2 conventions: ``p1->p2`` is the gripper's closing direction and ``|p1 p2|`` its
opening; the winding ``p2->p3`` left or right at random, as in the real files).

Positives: the plates straddle a graspable part (its width within the opening, closing across the
part's axis, centred on it, plates off the object), no two of an image within
``RectConfig.pos_min_sep`` px of each other; on a flat-topped part a share open across its top with
their plates on its sides. Negatives: closing along the part (plates land on it), an opening narrower
than the part, off the object, one plate on the object's edge, or askew; all but "off" with their
middle on the object (docs/twin.md, "Grasp labels").
"""
from __future__ import annotations

import functools
import math

import numpy as np

from ...rectangles import rect_points, rects_from_params
from .config import RectConfig
from .geometry import FOCAL, H, W, Camera, unit
from .shapes import GraspSite, ObjectSpec

_RECTS = RectConfig()
NEG_KINDS = ("rotated", "narrow", "off", "edge", "askew")        # the order of RectConfig.neg_kinds
_SPAN_T = np.arange(-200.0, 200.5, 0.5)                          # px along the closing line, both ways
_SECTION_ANGLES = np.linspace(0, 2 * np.pi, 12, endpoint=False)  # a round part's cross-section
_SECTION_COS, _SECTION_SIN = np.cos(_SECTION_ANGLES), np.sin(_SECTION_ANGLES)
_BOX_X, _BOX_Z = np.array([-1, 1, 1, -1]), np.array([0, 0, 1, 1])  # a flat part's (x, z) corners


def rect_from_params(cx, cy, theta, w, h, flip=False) -> np.ndarray:
    """(4, 2) vertices p1..p4 of one rectangle: p1->p2 along theta (length w, the opening),
    p2->p3 across (h); ``flip`` chooses the winding of p2->p3 (the real files use both).
    One rectangle of :func:`bnsae.rectangles.rects_from_params`."""
    return rects_from_params(cx, cy, theta, w, h, flip)[0]


@functools.lru_cache(maxsize=64)
def _zone_grid(u0: float, u1: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The (n*n,) sample fractions along p1->p2 and p1->p4 of :func:`zone_fraction` (read-only)."""
    uu, vv = np.meshgrid(np.linspace(u0, u1, n), np.linspace(0.05, 0.95, n))
    uu, vv = uu.reshape(-1), vv.reshape(-1)
    uu.flags.writeable = vv.flags.writeable = False
    return uu, vv


def zone_fraction(mask: np.ndarray, rect: np.ndarray, u0: float, u1: float, n: int = 7) -> float:
    """Share of object pixels in the part of ``rect`` between fractions u0..u1 of p1->p2."""
    pts = rect_points(rect[None], *_zone_grid(float(u0), float(u1), int(n)))[0]
    x = np.minimum(np.maximum(np.round(pts[:, 0]).astype(int), 0), W - 1)
    y = np.minimum(np.maximum(np.round(pts[:, 1]).astype(int), 0), H - 1)
    inside = mask[y, x]
    return np.count_nonzero(inside) / inside.size


def plate_ends(mask: np.ndarray, rect: np.ndarray) -> tuple[float, float]:
    """:func:`zone_fraction` of ``rect``'s two plate ends, the outer 14% of the opening at each side."""
    return zone_fraction(mask, rect, 0.0, 0.14), zone_fraction(mask, rect, 0.86, 1.0)


def mask_span(mask: np.ndarray, centre, theta: float) -> float:
    """The length (px) of the run of ``mask`` pixels on the line through ``centre`` at angle
    ``theta`` that holds ``centre`` (nearest pixel, 0.5 px steps): the object's silhouette across
    there as it was rendered. 0 when ``centre`` itself is off the mask."""
    x = np.round(centre[0] + _SPAN_T * math.cos(theta)).astype(int)
    y = np.round(centre[1] + _SPAN_T * math.sin(theta)).astype(int)
    ok = (x >= 0) & (x < W) & (y >= 0) & (y < H)
    on = ok & mask[np.clip(y, 0, H - 1), np.clip(x, 0, W - 1)]
    mid = len(_SPAN_T) // 2
    if not on[mid]:
        return 0.0
    off = np.flatnonzero(~on)
    lo = off[off < mid].max() + 1 if (off < mid).any() else 0
    hi = off[off > mid].min() - 1 if (off > mid).any() else len(on) - 1
    return float((hi - lo + 1) * 0.5)


def _inside(rect: np.ndarray, margin: float = 1.0) -> bool:
    return bool((rect[:, 0] >= margin).all() and (rect[:, 0] <= W - 1 - margin).all()
                and (rect[:, 1] >= margin).all() and (rect[:, 1] <= H - 1 - margin).all())


def site_image(cam: Camera, pose, site: GraspSite, rng, s=None):
    """Image centre, closing angle and visible part width (px) of a site sample.

    As a person labelling the image would: the closing direction is perpendicular
    (in the image) to the part's projected axis, and the width is the extent of the
    part's projected cross-section (its silhouette) along that direction.
    """
    X0, Y0, phi = pose
    c, s_ = math.cos(phi), math.sin(phi)
    centre, axis, width = site.sample(rng, s)
    across = np.array([-axis[1], axis[0]])
    if site.section == "round":
        xs, zs = width / 2 * _SECTION_COS, site.ztop / 2 * (1 + _SECTION_SIN)
    else:
        xs = _BOX_X * width / 2
        zs = _BOX_Z * site.ztop
    loc = centre[None, :] + xs[:, None] * across[None, :]
    pts = np.column_stack([X0 + c * loc[:, 0] - s_ * loc[:, 1], Y0 + s_ * loc[:, 0] + c * loc[:, 1], zs])
    ax = np.array([[c * axis[0] - s_ * axis[1], s_ * axis[0] + c * axis[1], 0.0]]) * 0.01
    mid = np.array([X0 + c * centre[0] - s_ * centre[1], Y0 + s_ * centre[0] + c * centre[1], site.ztop / 2])
    uv = cam.project(np.vstack([pts, mid - ax, mid + ax]))
    a_img = unit(uv[-1] - uv[-2])
    close = np.array([-a_img[1], a_img[0]])
    proj = (uv[:-2] - uv[-2:].mean(0)) @ close
    lo, hi = proj.min(), proj.max()
    cc = uv[-2:].mean(0) + close * (lo + hi) / 2
    return cc, math.atan2(close[1], close[0]), float(hi - lo)


def _site_length_px(cam: Camera, pose, site: GraspSite) -> float:
    """Projected length (px) of the stretch of the part where plates may rest."""
    rng = np.random.default_rng(0)                                  # deterministic ends: s = s0, s1
    c0, _, _ = site_image(cam, pose, site, rng, s=site.geo.get("s0", 0.0))
    c1, _, _ = site_image(cam, pose, site, rng, s=site.geo.get("s1", 1.0))
    seg = float(np.hypot(*(c1 - c0)))
    if site.kind == "segment":                                      # s0..s1 covers part of the segment
        seg /= max(1e-6, site.geo.get("s1", 1.0) - site.geo.get("s0", 0.0))
    return seg


def _plate_length(rng, median, sd=0.3):
    return float(np.clip(median * math.exp(sd * rng.standard_normal()), 10, 60))


def _negative_plates(rng, floor: float, cfg: RectConfig) -> float:
    """A negative's plate length (px): a ``neg_plate`` draw, at least ``floor``, at most ``neg_plate_max``."""
    return min(max(floor, _plate_length(rng, cfg.neg_plate)), cfg.neg_plate_max)


def _positive_weights(obj: ObjectSpec, psites: list, cfg: RectConfig) -> np.ndarray:
    pw = np.array([1.0 if s.kind != "wall" else cfg.pos_wall_weight for s in psites])
    if not pw.sum() > 0:
        raise ValueError(f"{obj.name} (object {obj.object_id}): its only positive site is a collar wall and "
                         f"RectConfig.pos_wall_weight is {cfg.pos_wall_weight}: no positive can be drawn")
    return pw / pw.sum()


def _positive_opening(rng, obj: ObjectSpec, site: GraspSite, mask, cc, th, part_px, cfg: RectConfig):
    """Whether the draw goes across the part's top (plates on its sides) and its opening (px)."""
    # on a flat-topped part (a tall box, a shoe's body or collar wall) annotators also drew the
    # opening across the part's top, its plates on the sides around it
    p_on = dict(cfg.pos_on_family).get(obj.family, cfg.pos_on_p) \
        if site.kind != "wall" or cfg.pos_on_wall_p is None else cfg.pos_on_wall_p
    on_faces = (p_on > 0 and site.section == "rect"                              # 0: no draw at all
                and part_px >= cfg.pos_on_min_px and site.ztop >= cfg.pos_on_min_z
                and rng.random() < p_on)
    if on_faces:
        if cfg.pos_on_span:                                          # the silhouette as rendered
            part_px = min(part_px, mask_span(mask, cc, th)) or part_px
        return True, part_px * rng.uniform(*cfg.pos_on_scale)
    return False, part_px * rng.uniform(*cfg.pos_scale) + rng.uniform(*cfg.pos_margin)


def _positives(cam: Camera, obj: ObjectSpec, pose, mask, rng, n_pos: int, cfg: RectConfig) -> list:
    psites = [s for s in obj.sites if s.positive]
    pw = _positive_weights(obj, psites, cfg)
    pos: list[np.ndarray] = []
    centres: list[np.ndarray] = []                                  # the positives' centres
    # projected plate stretch of each segment site: fixed for the pose, and drawing nothing from rng
    lengths = {id(s): _site_length_px(cam, pose, s) for s in psites if s.kind == "segment"}
    tries = 0
    while len(pos) < n_pos and tries < cfg.pos_tries:
        tries += 1
        site = psites[int(rng.choice(len(psites), p=pw))]
        cc, th, part_px = site_image(cam, pose, site, rng)
        on_faces, w = _positive_opening(rng, obj, site, mask, cc, th, part_px, cfg)
        grow = (w / cfg.pos_opening_ref) ** cfg.pos_plate_slope      # drawn in proportion
        h = _plate_length(rng, cfg.pos_plate * grow, cfg.pos_plate_sd)
        if site.kind == "segment":                                  # short parts (bulb base, neck): short plates
            h = min(h, max(cfg.pos_plate_min, lengths[id(site)] * rng.uniform(0.6, 1.0)))
        th += math.radians(rng.normal(0, cfg.pos_angle_sd))         # annotators' spread
        cc = cc + rng.normal(0, cfg.pos_centre_sd, 2)
        flip = rng.random() < 0.45
        if any(np.hypot(*(q - cc)) < cfg.pos_min_sep for q in centres):
            continue                                                  # the same grasp drawn twice
        r = rect_from_params(cc[0], cc[1], th, w, h, flip)
        if not _inside(r):
            continue
        plates = max(plate_ends(mask, r))
        middle = zone_fraction(mask, r, 0.35, 0.65)
        if site.kind == "wall":                                      # one plate goes inside the shoe
            plates = min(plate_ends(mask, r))
        if (on_faces or plates < cfg.pos_plates_max) and middle > 0.25:
            pos.append(r)
            centres.append(r.mean(0))
    return pos


def _negative(kind: str, cam: Camera, obj: ObjectSpec, pose, mask, rng, cc, th, part_px, w, h, flip,
              cfg: RectConfig):
    """One negative of ``kind`` about a site sample, or None when it does not look like its kind."""
    if kind in ("rotated", "askew"):
        if kind == "rotated":                                        # closing along the part: plates on it
            th += math.radians(90 + rng.normal(0, 12))
        else:                                                        # across the part at a wrong angle
            th += math.radians(rng.uniform(15, 40)) * (1 if rng.random() < 0.5 else -1)
        r = rect_from_params(cc[0], cc[1], th, w, h, flip)
        ok = max(plate_ends(mask, r)) > 0.3
    elif kind == "narrow":
        if part_px < 20:
            return None
        w = part_px * rng.uniform(0.4, 0.8)
        h = _negative_plates(rng, h, cfg)
        th += math.radians(rng.normal(0, 8))
        r = rect_from_params(cc[0], cc[1], th, w, h, flip)
        ok = min(plate_ends(mask, r)) > 0.5
    elif kind == "off":
        ocx, ocy = cam.project(np.array([pose[0], pose[1], 0.0]))
        rad_px = FOCAL * obj.radius / float(np.linalg.norm(np.array([pose[0], pose[1], 0]) - cam.origin))
        a = rng.uniform(0, 2 * math.pi)
        dist = rad_px * rng.uniform(0.6, 1.3) + rng.uniform(5, 35)
        r = rect_from_params(ocx + dist * math.cos(a), ocy + dist * math.sin(a), rng.uniform(0, math.pi), w, h, flip)
        ok = zone_fraction(mask, r, 0.0, 1.0, 9) < 0.03
    else:                                                            # edge: one plate on the part
        off = (w / 2) * rng.uniform(0.75, 1.05) * (1 if rng.random() < 0.5 else -1)
        cc = cc + off * np.array([math.cos(th), math.sin(th)])
        th += math.radians(rng.normal(0, 6))
        r = rect_from_params(cc[0], cc[1], th, w, h, flip)
        ok = max(plate_ends(mask, r)) > 0.3
    if ok and kind != "off" and cfg.neg_middle_on > 0:               # drawn on the object: its middle on it
        ok = zone_fraction(mask, r, 1 / 3, 2 / 3) > cfg.neg_middle_on
    return r if ok and _inside(r) else None


def _negatives(cam: Camera, obj: ObjectSpec, pose, mask, rng, n_neg: int, cfg: RectConfig) -> list:
    neg: list[np.ndarray] = []
    kp = np.asarray(cfg.neg_kinds)
    tries = 0
    while len(neg) < n_neg and tries < 80:
        tries += 1
        kind = NEG_KINDS[int(rng.choice(len(NEG_KINDS), p=kp))]
        site = obj.sites[int(rng.integers(len(obj.sites)))]
        cc, th, part_px = site_image(cam, pose, site, rng, s=rng.uniform(0.05, 0.95))
        # Cornell's annotators drew negatives with a short opening and long plates (real sample:
        # w/h median 0.67 against 1.4 for positives): a positive-sized rectangle turned across the part
        h = _negative_plates(rng, part_px + rng.uniform(*cfg.neg_margin), cfg)
        w = _plate_length(rng, cfg.neg_opening * (h / cfg.neg_plate_ref) ** cfg.neg_opening_slope)
        flip = rng.random() < 0.45
        r = _negative(kind, cam, obj, pose, mask, rng, cc, th, part_px, w, h, flip, cfg)
        if r is not None:
            neg.append(r)
    return neg


def grasp_rectangles(scene: dict, obj: ObjectSpec, pose, mask: np.ndarray, rng, cfg: RectConfig = _RECTS):
    """Positive and negative rectangles ((P,4,2), (Q,4,2)) labelled from the scene geometry."""
    cam = scene["cam"]
    n_pos = 2 + int(rng.binomial(6, cfg.pos_p))
    n_neg = 1 + int(rng.binomial(5, cfg.neg_p))
    pos = _positives(cam, obj, pose, mask, rng, n_pos, cfg)
    neg = _negatives(cam, obj, pose, mask, rng, n_neg, cfg)
    return np.array(pos).reshape(-1, 4, 2), np.array(neg).reshape(-1, 4, 2)
