"""The object families, named after Cornell's objects: bar (Marker, Flashlight, Rolling_Pin),
curved (Banana), shovel and brush (head + handle), box, bottle and can, light bulb, shoe, and flat
objects (sunglasses, scissors). Each builder draws one object's parts and grasp sites in its local
frame (metres); :func:`make_object` scales the footprint, centres it and measures it.

Sizes are drawn per object (fixed across its images) and scaled by ``ShapeConfig.footprint`` times
the object's own log-normal factor (docs/twin.md, "Object families").
"""
from __future__ import annotations

import functools
import math

import numpy as np

from .colours import hsv, rand_colour
from .config import ColourConfig, ShapeConfig
from .shapes import GraspSite, ObjectSpec, Part, enlarge, lower, shift

_SHAPES, _COLOUR = ShapeConfig(), ColourConfig()


def _bar(rng, name, sh, co, parts, sites):
    U = rng.uniform
    L = U(0.11, 0.2) if name == "Marker" else U(0.16, 0.3)
    # markers 4-8 mm in radius: the real marker images hold 700 px in the background mask, and the
    # depth mask misses 2 of the 4
    r = U(0.004, 0.008) if name == "Marker" else U(0.013, 0.024)
    col, dark = rand_colour(rng, 0.25, cfg=co)
    p0, p1 = np.array([-L / 2, 0]), np.array([L / 2, 0])
    parts.append(Part("tube", dict(p0=p0, p1=p1, r0=r, r1=r), col,
                      dict(kind="stripes", at=U(-L / 4, L / 4), half=U(0.01, 0.03), col2=(0.9, 0.9, 0.88)), dark, sh))
    capL = U(0.03, 0.05)
    ccol, cdark = rand_colour(rng, 0.3, cfg=co)
    parts.append(Part("tube", dict(p0=np.array([L / 2 - capL, 0]), p1=p1, r0=r * 1.15, r1=r * 1.15), ccol, {}, cdark, sh))
    sites.append(GraspSite("segment", dict(p0=p0, p1=p1, w0=2 * r, w1=2 * r, s0=0.12, s1=0.8), 2 * r))


def _curved(rng, name, sh, co, parts, sites):                       # banana
    U = rng.uniform
    rc = U(0.09, 0.15)
    span = U(math.radians(65), math.radians(100))
    a0, a1 = math.pi / 2 - span / 2, math.pi / 2 + span / 2
    c = np.array([0.0, -rc * (1 + math.cos(span / 2)) / 2])         # centre the arc near the origin
    r0, r1 = U(0.015, 0.021), U(0.005, 0.008)
    yellow = hsv(U(0.12, 0.17), U(0.6, 0.9), U(0.75, 0.95))
    parts.append(Part("arc", dict(c=c, rc=rc, a0=a0, a1=a1, r0=r0, r1=r1), yellow,
                      dict(kind="spots", f1=U(150, 300), f2=U(150, 300), f3=U(80, 200), p1=U(0, 6), p2=U(0, 6),
                           thr=U(0.7, 1.1), col2=(0.35, 0.25, 0.1)), shapes=sh))
    end = c + rc * np.array([math.cos(a1), math.sin(a1)])
    tang = np.array([math.sin(a1), -math.cos(a1)])
    parts.append(Part("tube", dict(p0=end, p1=end - tang * U(0.015, 0.025), r0=0.005, r1=0.004), (0.3, 0.25, 0.1),
                      shapes=sh))
    sites.append(GraspSite("arc", dict(c=c, rc=rc, a0=a0, a1=a1, r0=r0, r1=r1, s0=0.25, s1=0.75), 2 * r0))


def _handled(rng, name, sh, co, parts, sites, family):              # shovel or brush: handle + head
    U = rng.uniform
    Lh = U(0.11, 0.19)
    rh = U(0.007, 0.013)
    hcol, hdark = rand_colour(rng, 0.2, cfg=co)
    p0, p1 = np.array([-Lh / 2, 0]), np.array([Lh / 2, 0])
    parts.append(Part("tube", dict(p0=p0, p1=p1 + [0.01, 0], r0=rh, r1=rh), hcol, {}, hdark, sh))
    if family == "shovel":
        hl, hw = U(0.05, 0.1), U(0.045, 0.09)
        hz = U(0.004, 0.009)
        if name == "Large_Spoon":
            parts.append(Part("dome", dict(c=np.array([Lh / 2 + hl / 2, 0]), hs=(hl / 2, hw / 2), zc=0.0, rz=U(0.012, 0.02)),
                              hsv(0, 0, U(0.6, 0.85)), shapes=sh))
        else:
            metal = rng.random() < 0.5
            bcol = hsv(0, 0, U(0.55, 0.8)) if metal else rand_colour(rng, 0.2, cfg=co)[0]
            parts.append(Part("box", dict(c=np.array([Lh / 2 + hl / 2, 0]), hs=(hl / 2, hw / 2), hz=hz, e=0.002), bcol,
                              shapes=sh))
        sites.append(GraspSite("segment", dict(p0=[Lh / 2, 0], p1=[Lh / 2 + hl, 0], w0=hw, w1=hw, s0=0.2, s1=0.8),
                               0.01, section="rect", positive=False))
    else:
        hl, hw = U(0.05, 0.09), U(0.028, 0.055)
        hz_head = U(0.025, 0.04)
        bcol, bdark = rand_colour(rng, 0.25, cfg=co)
        parts.append(Part("box", dict(c=np.array([Lh / 2 + hl / 2, 0]), hs=(hl / 2, hw / 2), hz=hz_head, e=0.005), bcol,
                          dict(kind="ridges", ang=math.pi / 2 * rng.integers(2), freq=U(600, 1200), amp=0.35), bdark, sh))
        c = Lh / 2 + hl / 2
        sites.append(GraspSite("segment", dict(p0=[c - hl / 2, 0], p1=[c + hl / 2, 0], w0=hw, w1=hw, s0=0.3, s1=0.7),
                               hz_head, section="rect", positive=hw <= 0.045))
    sites.append(GraspSite("segment", dict(p0=p0, p1=p1, w0=2 * rh, w1=2 * rh, s0=0.1, s1=0.8), 2 * rh))


def _box(rng, name, sh, co, parts, sites):
    U = rng.uniform
    L = U(0.09, 0.2)
    Wd = U(0.035, 0.085) if name != "Deck_of_Cards" else U(0.06, 0.065)
    Hz = U(*sh.box_height) if name != "Remote_Controller" else U(0.015, 0.025)
    if name == "Box" and sh.tall_box is not None:                    # the same draw, mapped to a tall box's
        (lo, hi), (b0, b1) = sh.tall_box, sh.box_height              # height above the table (m, not lowered)
        Hz = (lo + (hi - lo) * (Hz - b0) / (b1 - b0)) / sh.height
    if name == "Remote_Controller":
        col, dark = (U(0.04, 0.1),) * 3, True
        tex = dict(kind="spots", f1=U(250, 400), f2=U(250, 400), f3=0, p1=0, p2=0, thr=0.55, col2=(0.45, 0.45, 0.45))
    else:
        col, dark = rand_colour(rng, 0.1, cfg=co)
        tex = dict(kind="label", c=(U(-L / 6, L / 6), 0), hs=(L * U(0.2, 0.35), Wd * U(0.25, 0.4)),
                   freq=U(300, 600), col2=hsv(rng.random(), U(*co.label_saturation), U(0.8, 1.0)))
    parts.append(Part("box", dict(c=np.zeros(2), hs=(L / 2, Wd / 2), hz=Hz, e=min(0.006, Hz / 3)), col, tex, dark, sh))
    sites.append(GraspSite("segment", dict(p0=[-L / 2, 0], p1=[L / 2, 0], w0=Wd, w1=Wd, s0=0.2, s1=0.8), Hz, section="rect",
                           positive=Wd <= 0.085))


def _bottle(rng, name, sh, co, parts, sites):
    U = rng.uniform
    r = U(0.024, 0.038)
    Lb = U(0.1, 0.17) if name != "Aluminum_Can" else U(0.1, 0.12)
    col, dark = rand_colour(rng, 0.15, cfg=co)
    label = dict(kind="stripes", at=U(-Lb / 6, Lb / 6), half=Lb * U(0.15, 0.3),
                 col2=rand_colour(rng, 0.0, co.stripe_saturation, co)[0])
    p0, p1 = np.array([-Lb / 2, 0]), np.array([Lb / 2, 0])
    parts.append(Part("tube", dict(p0=p0, p1=p1, r0=r, r1=r), col, label, dark, sh))
    sites.append(GraspSite("segment", dict(p0=p0, p1=p1, w0=2 * r, w1=2 * r, s0=0.25, s1=0.75), 2 * r))
    if name != "Aluminum_Can":
        rn, Ln = U(0.009, 0.015), U(0.03, 0.05)
        ncol = rand_colour(rng, 0.3, cfg=co)[0]
        parts.append(Part("tube", dict(p0=p1 - [0.01, 0], p1=p1 + [Ln, 0], r0=rn, r1=rn), ncol, shapes=sh))
        sites.append(GraspSite("segment", dict(p0=p1 + [0.012, 0], p1=p1 + [Ln, 0], w0=2 * rn, w1=2 * rn, s0=0.2, s1=0.8),
                               2 * rn))


def _bulb(rng, name, sh, co, parts, sites):
    U = rng.uniform
    rg = U(0.028, 0.04)
    rb, Lb = U(0.012, 0.016), U(0.025, 0.035)
    parts.append(Part("dome", dict(c=np.zeros(2), hs=(rg * 1.15, rg), zc=rg, rz=rg), hsv(U(0.1, 0.15), U(0, 0.15), U(0.85, 1.0)),
                      shapes=sh))
    parts.append(Part("tube", dict(p0=np.array([rg * 0.9, 0]), p1=np.array([rg * 0.9 + Lb, 0]), r0=rb, r1=rb * 0.85),
                      hsv(0, 0, U(0.5, 0.7)), dict(kind="ridges", ang=0.0, freq=U(900, 1400), amp=0.3), shapes=sh))
    sites.append(GraspSite("segment", dict(p0=[rg * 1.05, 0], p1=[rg * 0.9 + Lb, 0], w0=2 * rb, w1=1.7 * rb, s0=0.2, s1=0.8),
                           2 * rb))
    sites.append(GraspSite("segment", dict(p0=[-rg * 0.3, 0], p1=[rg * 0.3, 0], w0=2 * rg, w1=2 * rg, s0=0.3, s1=0.7),
                           2 * rg, positive=rg <= 0.036))


def _shoe(rng, name, sh, co, parts, sites):
    U = rng.uniform
    la, lb = U(0.15, 0.19), U(0.022, 0.032)
    toe, heel = U(0.03, 0.05), U(0.07, 0.1)
    cav_hs = (la * U(0.3, 0.4), lb - U(0.008, 0.013))
    cav_c = la - cav_hs[0] - U(0.012, 0.02)
    col, dark = rand_colour(rng, 0.3, cfg=co)
    parts.append(Part("shoe", dict(hs=(la, lb), toe=toe, heel=heel, cav_c=cav_c, cav_hs=cav_hs, sole=U(0.015, 0.025)),
                      col, dict(sole=U(0.008, 0.015), sole_col=hsv(0, 0, U(0.7, 0.95))), dark, sh))
    th = lb - cav_hs[1]
    sites.append(GraspSite("wall", dict(c=cav_c, hs=cav_hs, th=th, a0=-math.pi * 0.55, a1=math.pi * 0.55, s0=0.0, s1=1.0),
                           0.9 * heel, section="rect"))
    sites.append(GraspSite("segment", dict(p0=[-la * 0.6, 0], p1=[la * 0.5, 0], w0=2 * lb, w1=2 * lb, s0=0, s1=1),
                           toe, section="rect", positive=2 * lb <= 0.06))   # across the body


def _sunglasses(rng, name, sh, co, parts, sites):                    # folded, lying on the lenses
    U = rng.uniform
    fcol, fdark = rand_colour(rng, 0.6, cfg=co)
    lcol = (U(0.04, 0.1),) * 3
    cx, la, lb = U(0.028, 0.032), U(0.022, 0.026), U(0.017, 0.02)
    for sgn in (-1, 1):
        parts.append(Part("dome", dict(c=np.array([sgn * cx, 0.0]), hs=(la, lb), zc=0.002, rz=0.005), lcol, {}, True, sh))
    parts.append(Part("box", dict(c=np.array([0.0, 0.6 * lb]), hs=(cx - 0.6 * la, 0.0025), hz=0.007, e=0.002), fcol, {},
                      fdark, sh))
    parts.append(Part("box", dict(c=np.array([0.0, -0.25 * lb]), hs=(cx + la - 0.003, 0.0025), hz=U(0.008, 0.011), e=0.002),
                      fcol, {}, fdark, sh))                          # the folded temples across the lenses
    sites.append(GraspSite("segment", dict(p0=[-0.004, 0.6 * lb], p1=[0.004, 0.6 * lb], w0=0.005, w1=0.005, s0=0, s1=1),
                           0.01, section="rect"))                   # across the bridge
    for sgn in (-1, 1):                                             # across the hinge end of the frame
        x = sgn * (cx + la - 0.004)
        sites.append(GraspSite("segment", dict(p0=[x, -0.6 * lb], p1=[x, 0.6 * lb], w0=0.008, w1=0.008, s0=0.2, s1=0.8),
                               0.012, section="rect"))
    sites.append(GraspSite("segment", dict(p0=[-cx - la / 2, 0], p1=[cx + la / 2, 0], w0=2 * lb, w1=2 * lb, s0=0.1, s1=0.9),
                           0.012, section="rect", positive=False))


def _scissors(rng, name, sh, co, parts, sites):                      # closed, lying flat
    U = rng.uniform
    metal = hsv(0, 0, U(0.35, 0.65))
    hcol, hdark = rand_colour(rng, 0.3, cfg=co)
    bl, bw = U(0.08, 0.11), U(0.007, 0.009)
    parts.append(Part("box", dict(c=np.array([bl / 2, 0.0]), hs=(bl / 2, bw), hz=0.006, e=0.002), metal, shapes=sh))
    ra, rb = U(0.02, 0.025), U(0.012, 0.015)
    for sgn in (-1, 1):
        parts.append(Part("ring", dict(c=np.array([-ra, sgn * rb * 1.05]), hs=(ra, rb), inner=U(0.5, 0.65), hz=0.009),
                          hcol, {}, hdark, sh))
    sites.append(GraspSite("segment", dict(p0=[0.004, 0], p1=[bl, 0], w0=2 * bw, w1=0.8 * bw, s0=0.1, s1=0.8), 0.008,
                           section="rect"))                         # across the blades
    sites.append(GraspSite("segment", dict(p0=[-2 * ra, 0], p1=[0.0, 0], w0=4.2 * rb, w1=4.2 * rb, s0=0.3, s1=0.7),
                           0.013, section="rect", positive=4.2 * rb <= 0.05))   # across both handles
    for sgn in (-1, 1):                                             # across one ring's outer bar
        y = sgn * rb * 1.05 * 1.8
        sites.append(GraspSite("segment", dict(p0=[-1.5 * ra, y], p1=[-0.5 * ra, y], w0=0.006, w1=0.006, s0=0.2, s1=0.8),
                               0.013, section="rect"))


def _builder(family: str, name: str):
    if family in ("shovel", "brush"):
        return functools.partial(_handled, family=family)
    if family == "flat":
        return _sunglasses if name == "Sun_Glasses" else _scissors
    builders = dict(bar=_bar, curved=_curved, box=_box, bottle=_bottle, bulb=_bulb, shoe=_shoe)
    if family not in builders:
        raise ValueError(f"unknown family {family!r}")
    return builders[family]


@functools.lru_cache(maxsize=64)
def make_object(seed: int, object_id: int, family: str, name: str,
                shapes: ShapeConfig = _SHAPES, colour: ColourConfig = _COLOUR) -> ObjectSpec:
    """Size, shape and colours of one object (fixed across its images)."""
    rng = np.random.default_rng([seed, 3_000_000 + object_id])
    parts: list[Part] = []
    sites: list[GraspSite] = []
    _builder(family, name)(rng, name, shapes, colour, parts, sites)
    # the footprint scale and the object's own log-normal size factor
    k = shapes.footprint * math.exp(shapes.size_sd * float(np.clip(rng.standard_normal(), -1.5, 1.5)))
    for p in parts:
        enlarge(p.geo, k)
        enlarge(p.tex, k)
    for site in sites:
        enlarge(site.geo, k)
        site.ztop = float(lower(site.ztop * k if site.section == "round" else site.ztop, shapes))
    # centre the footprint on the local origin and measure it on a 2 mm grid
    g = np.arange(-0.3, 0.3, 0.002)
    ga, gb = np.meshgrid(g, g)
    hh = np.max([p.height(ga, gb) for p in parts], axis=0)
    fa, fb = ga[hh > 0], gb[hh > 0]
    centre = np.array([(fa.min() + fa.max()) / 2, (fb.min() + fb.max()) / 2])
    for p in parts:
        shift(p.geo, centre)
    for s in sites:
        shift(s.geo, centre)
    rad = float(np.sqrt((fa - centre[0]) ** 2 + (fb - centre[1]) ** 2).max()) + 0.006
    zmax = float(hh.max()) + 0.002
    return ObjectSpec(object_id, family, name, parts, sites, rad, zmax)
