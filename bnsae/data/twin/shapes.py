"""The geometry of the twin's objects: parts (analytic height fields over the table), grasp sites
(where a gripper can close across a part) and the object that holds them.

Every part is a height field in the object's local frame (metres), so that ray-marching it per pixel
gives vertical walls, occlusion and perspective; lying tubes have superellipse cross-sections
(``ShapeConfig.section_power``: Cornell's objects have flat faces) and every height is scaled by
``ShapeConfig.height`` (docs/twin.md, "Size and height").
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from .config import ShapeConfig
from .geometry import unit

_SHAPES = ShapeConfig()
_LENGTHS = ("p0", "p1", "c", "hs", "r0", "r1", "rc", "r", "w0", "w1", "th", "cav_c", "cav_hs", "at", "half")
_FREQUENCIES = ("f1", "f2", "f3", "freq")


def seg_dist(a, b, p0, p1):
    """Distance from (a, b) to the segment p0-p1 and the segment parameter s in [0, 1]."""
    da, db = p1[0] - p0[0], p1[1] - p0[1]
    L2 = da * da + db * db
    s = np.clip(((a - p0[0]) * da + (b - p0[1]) * db) / L2, 0.0, 1.0)
    return np.hypot(a - p0[0] - s * da, b - p0[1] - s * db), s


def lower(h, cfg: ShapeConfig = _SHAPES):
    """Heights scaled by ``cfg.height``."""
    return cfg.height * np.asarray(h)


def section(d, r, cfg: ShapeConfig = _SHAPES):
    """Height of a lying tube's top at distance ``d`` (< r) from its axis: the superellipse
    cross-section of power ``cfg.section_power`` resting on the table."""
    p = cfg.section_power
    q = np.clip(np.abs(d) / r, 0.0, 1.0)
    return r + r * (1.0 - q ** p) ** (1.0 / p)


def enlarge(g: dict, k: float) -> None:
    """Scale the footprint lengths of a part's or site's geometry (or a texture) by ``k`` in place;
    heights (hz, e, zc, rz, toe, heel, sole) are left alone, texture frequencies divided by ``k``."""
    for key in _LENGTHS:
        if key in g:
            g[key] = np.asarray(g[key], dtype=float) * k if np.ndim(g[key]) else float(g[key]) * k
    for key in _FREQUENCIES:
        if key in g:
            g[key] = float(g[key]) / k


def shift(g: dict, centre: np.ndarray) -> None:
    """Move a part's or site's geometry by ``-centre`` in place."""
    for key in ("p0", "p1", "c"):
        if key in g:
            v = g[key]
            if np.ndim(v) == 1:
                g[key] = np.asarray(v, dtype=float) - centre
            elif key == "c":                                         # shoe cavity centre (scalar a)
                g[key] = float(v) - float(centre[0])
    if "cav_c" in g:
        g["cav_c"] = float(g["cav_c"]) - float(centre[0])


@dataclass
class Part:
    """One primitive of an object, in the object's local frame (metres).

    kinds: ``tube`` (lying capsule from p0 to p1, radius r0 -> r1), ``arc`` (lying
    tube along a circular arc: centre c, radius rc, angles a0..a1, radius r0
    mid / r1 ends), ``box`` (rounded box: centre c, half sizes hs, height hz, edge
    radius e), ``dome`` (ellipsoid cap: centre c, semi-axes hs, rz, centre height zc),
    ``shoe`` (footprint half sizes hs, toe/heel heights, collar cavity), ``ring`` (flat elliptic
    annulus: centre c, outer semi-axes hs, inner/outer ratio inner, height hz).
    """
    kind: str
    geo: dict
    colour: tuple
    tex: dict = field(default_factory=dict)
    dark: bool = False
    shapes: ShapeConfig = _SHAPES

    def height(self, a, b):
        """Height (m) above the table at local points, scaled by ``ShapeConfig.height``; 0 off the part."""
        return lower(self._height(a, b), self.shapes)

    def _height(self, a, b):
        g, k = self.geo, self.kind
        if k in ("tube", "arc"):
            d, r = self._tube_distance(a, b)
            return np.where(d < r, section(d, r, self.shapes), 0.0)
        if k == "box":
            qa = np.abs(a - g["c"][0]) - g["hs"][0]
            qb = np.abs(b - g["c"][1]) - g["hs"][1]
            sd = np.hypot(np.maximum(qa, 0), np.maximum(qb, 0)) + np.minimum(np.maximum(qa, qb), 0)
            e = g["e"]
            h = np.where(sd <= -e, g["hz"], g["hz"] - e + np.sqrt(np.maximum(e * e - (sd + e) ** 2, 0)))
            return np.where(sd < 0, h, 0.0)
        if k == "dome":
            q = 1 - ((a - g["c"][0]) / g["hs"][0]) ** 2 - ((b - g["c"][1]) / g["hs"][1]) ** 2
            return np.where(q > 0, g["zc"] + g["rz"] * np.sqrt(np.maximum(q, 0)), 0.0)
        if k == "ring":
            q = ((a - g["c"][0]) / g["hs"][0]) ** 2 + ((b - g["c"][1]) / g["hs"][1]) ** 2
            return np.where((q < 1) & (q >= g["inner"] ** 2), g["hz"], 0.0)
        if k == "shoe":
            la, lb = g["hs"]
            q = (np.abs(a) / la) ** 2.4 + (np.abs(b) / lb) ** 2.4
            prof = g["toe"] + (g["heel"] - g["toe"]) * np.clip((a + la) / (2 * la), 0, 1) ** 1.5
            h = prof * np.maximum(1 - q, 0) ** 0.25
            cav = ((a - g["cav_c"]) / g["cav_hs"][0]) ** 2 + (b / g["cav_hs"][1]) ** 2 < 1
            h = np.where(cav, np.minimum(h, g["sole"]), h)
            return np.where(q < 1, h, 0.0)
        raise ValueError(k)

    def _tube_distance(self, a, b):
        """A lying tube's (``tube`` or ``arc``) distance from its axis and its radius there."""
        g = self.geo
        if self.kind == "tube":
            d, s = seg_dist(a, b, g["p0"], g["p1"])
            return d, g["r0"] + (g["r1"] - g["r0"]) * s
        c = g["c"]
        ang = np.clip(np.arctan2(b - c[1], a - c[0]), g["a0"], g["a1"])
        s = (ang - g["a0"]) / (g["a1"] - g["a0"])
        qa, qb = c[0] + g["rc"] * np.cos(ang), c[1] + g["rc"] * np.sin(ang)
        return np.hypot(a - qa, b - qb), g["r1"] + (g["r0"] - g["r1"]) * np.sin(np.pi * s) ** 0.6

    def albedo(self, a, b, z):
        """RGB reflectance (P, 3) in 0..1 at local points, before the blue-yellow scale
        (:func:`bnsae.data.twin.colours.blue_yellow`, applied by the renderer)."""
        col = np.broadcast_to(np.asarray(self.colour, dtype=np.float64), a.shape + (3,)).copy()
        t = self.tex
        kind = t.get("kind", "plain")
        if kind == "stripes":                                       # a band across the long axis
            band = np.abs(a - t["at"]) < t["half"]
            col = np.where(band[..., None], np.asarray(t["col2"]), col)
        elif kind == "spots":                                       # banana spots, remote buttons
            v = np.sin(a * t["f1"] + t["p1"]) * np.sin(b * t["f2"] + t["p2"]) + 0.5 * np.sin((a + b) * t["f3"])
            col = np.where((v > t["thr"])[..., None], np.asarray(t["col2"]), col)
        elif kind == "label":                                       # printed label with text lines
            inside = (np.abs(a - t["c"][0]) < t["hs"][0]) & (np.abs(b - t["c"][1]) < t["hs"][1])
            lines = inside & (np.sin(b * t["freq"]) > 0.6) & (np.abs(a - t["c"][0]) < t["hs"][0] * 0.8)
            col = np.where(inside[..., None], np.asarray(t["col2"]), col)
            col = np.where(lines[..., None], col * 0.3, col)
        elif kind == "ridges":                                      # bulb screw, bristles, grain
            s = a * math.cos(t["ang"]) + b * math.sin(t["ang"])
            col = col * (1 - t["amp"] * (np.sin(s * t["freq"]) > 0)[..., None])
        if "sole" in t:                                             # shoe sole band
            col = np.where((z < t["sole"])[..., None], np.asarray(t["sole_col"]), col)
        return col


@dataclass
class GraspSite:
    """Where a gripper can close across a part: centre on ``p0->p1`` (or an arc, or
    along the shoe's collar wall), closing across the axis, part width ``w0 -> w1`` (m)."""
    kind: str                    # "segment", "arc" or "wall"
    geo: dict
    ztop: float                  # top of the part at the site (m above the table)
    section: str = "round"       # cross-section outline: "round" (lying tube) or "rect"
    positive: bool = True        # False: too wide for the gripper, used for negatives only

    def sample(self, rng, s=None):
        """(centre (2,), axis unit (2,), part width m) in local coordinates."""
        g = self.geo
        s = rng.uniform(g.get("s0", 0.15), g.get("s1", 0.85)) if s is None else s
        if self.kind == "segment":
            p0, p1 = np.asarray(g["p0"]), np.asarray(g["p1"])
            return p0 + s * (p1 - p0), unit(p1 - p0), g["w0"] + s * (g["w1"] - g["w0"])
        if self.kind == "arc":
            ang = g["a0"] + s * (g["a1"] - g["a0"])
            c = np.asarray(g["c"])
            centre = c + g["rc"] * np.array([math.cos(ang), math.sin(ang)])
            r = g["r1"] + (g["r0"] - g["r1"]) * math.sin(math.pi * s) ** 0.6
            return centre, np.array([-math.sin(ang), math.cos(ang)]), 2 * r
        if self.kind == "wall":                                      # shoe collar: across the wall
            ang = g["a0"] + s * (g["a1"] - g["a0"])
            ca, (ra, rb), th = g["c"], g["hs"], g["th"]
            inner = np.array([ca + ra * math.cos(ang), rb * math.sin(ang)])
            normal = unit(np.array([math.cos(ang) / ra, math.sin(ang) / rb]))
            tangent = np.array([-normal[1], normal[0]])
            return inner + normal * th / 2, tangent, th
        raise ValueError(self.kind)


@dataclass
class ObjectSpec:
    object_id: int
    family: str
    name: str
    parts: list
    sites: list
    radius: float                # bounding radius in the local frame (m)
    zmax: float

    def height(self, a, b):
        h = self.parts[0].height(a, b)
        for p in self.parts[1:]:
            h = np.maximum(h, p.height(a, b))
        return h

    def part_index(self, a, b):
        hs = np.stack([p.height(a, b) for p in self.parts])
        return np.argmax(hs, axis=0)

    @functools.cached_property
    def footprint(self) -> np.ndarray:
        """``(N, 2)`` local ``(a, b)`` points (m) where :meth:`height` > 0 on an 81 x 81 grid over the
        bounding radius; fixed per object, so evaluated once (:func:`~bnsae.data.twin.render.near_extent`
        rotates it)."""
        g = np.linspace(-self.radius, self.radius, 81)
        a, b = np.meshgrid(g, g)
        on = self.height(a, b) > 0
        return np.stack([a[on], b[on]], axis=1)
