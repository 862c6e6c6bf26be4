"""Object colours: hues leaning warm, pale saturations, the blue-yellow axis narrowed, vivid inks
on printed labels (docs/twin.md, "Colours" and "Printed labels").

Each draw maps one uniform number, so that changing a range or a share moves a colour without
shifting the random stream of anything drawn after it.
"""
from __future__ import annotations

import colorsys

import numpy as np

from .config import ColourConfig
from .geometry import spread

_COLOUR = ColourConfig()


def hue(u: float, cfg: ColourConfig = _COLOUR) -> float:
    """A hue in turns from one uniform draw ``u``: with probability ``cfg.warm`` uniform over the
    warm hues ``cfg.warm_hues`` (red to yellow), else uniform over the circle (``warm`` 0: ``u``)."""
    w = cfg.warm
    if u < w:
        a, b = cfg.warm_hues
        return a + (b - a) * u / w
    return (u - w) / (1.0 - w)


def saturation(u: float, cfg: ColourConfig = _COLOUR) -> float:
    """An object colour's saturation from one uniform draw ``u``: with probability ``cfg.vivid[0]``
    uniform over the vivid range ``cfg.vivid[1]``, with probability ``cfg.pale[0]`` over the pale
    range ``cfg.pale[1]``, else uniform over ``cfg.saturation`` (both shares 0:
    ``rng.uniform(*saturation)``, bit for bit)."""
    p, (vlo, vhi) = cfg.vivid
    q, (plo, phi) = cfg.pale
    if u < p:
        return vlo + (vhi - vlo) * u / p
    if u < p + q:
        return plo + (phi - plo) * (u - p) / q
    lo, hi = cfg.saturation
    return lo + (hi - lo) * (u - p - q) / (1.0 - p - q)


def hsv(h, s, v):
    return colorsys.hsv_to_rgb(h % 1.0, float(np.clip(s, 0, 1)), float(np.clip(v, 0, 1)))


def rand_colour(rng, dark_p=0.15, sat_range=None, cfg: ColourConfig = _COLOUR):
    """An object colour and whether it is dark; ``sat_range`` (lo, hi): the saturation's draw mapped
    uniformly onto that range instead of through :func:`saturation` (the same four draws either
    way: dark or not, hue, saturation, value)."""
    if rng.random() < dark_p:
        g = rng.uniform(0.05, 0.14)
        return (g, g, g * rng.uniform(0.9, 1.1)), True
    h, u = hue(rng.random(), cfg), rng.random()
    sat = saturation(u, cfg) if sat_range is None else spread(u, *sat_range, "uniform")
    return hsv(h, sat, rng.uniform(0.35, 0.95)), False


def blue_yellow(col: np.ndarray, a: float) -> np.ndarray:
    """Scale the blue-yellow opponent axis ``B - (R + G) / 2`` of RGB colours (..., 3) by ``a``,
    keeping ``R + G + B`` and ``R - G`` (``ColourConfig.blue_yellow``: the real objects are less blue
    and less yellow than hues drawn uniformly)."""
    by = (1.0 - a) * (col[..., 2] - 0.5 * (col[..., 0] + col[..., 1]))
    out = col + np.stack([by / 3.0, by / 3.0, -2.0 * by / 3.0], axis=-1)
    return np.clip(out, 0.0, 1.0)
