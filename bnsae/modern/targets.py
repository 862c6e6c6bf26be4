"""Training targets of GR-ConvNet and GG-CNN drawn from Cornell's positive rectangles.

Both papers (Morrison et al., RSS 2018, Sec. IV-A; Kumra et al., IROS 2020, Sec. IV) turn
each positive rectangle into four maps of the crop's size (docs/modern.md):

* quality: 1 on the rectangle's centre third along the gripper axis (a third of the opening,
  the plates' full length), 0 elsewhere;
* angle: ``cos 2θ`` and ``sin 2θ`` there (2θ: a grasp is the same under a half turn);
* width: the opening divided by 150 px there.

Where rectangles overlap, the later one in file order wins (as drawing them one over the
other would). Rectangles follow docs/architecture.md: ``θ = atan2(y2 - y1, x2 - x1)``, the
opening ``|p1 p2|`` and the plate length ``|p2 p3|`` (:func:`bnsae.rectangles.rect_params`).
Pixel ``(row i, column j)`` sits at ``(x, y) = (j, i)``, the convention of ``cv2.warpAffine``
that cuts the crops (:mod:`bnsae.modern.pipeline`).
"""
from __future__ import annotations

import numpy as np
import torch

from ..rectangles import rect_params


def encode_angle(theta):
    """``θ -> (cos 2θ, sin 2θ)``: the angle maps' encoding, the same for θ and θ + π."""
    t = torch.as_tensor(theta, dtype=torch.float32)
    return torch.cos(2 * t), torch.sin(2 * t)


def decode_angle(cos2, sin2):
    """``(cos 2θ, sin 2θ) -> θ = atan2(sin, cos) / 2`` in ``(-π/2, π/2]``."""
    return 0.5 * torch.atan2(torch.as_tensor(sin2), torch.as_tensor(cos2))


def grasp_maps(rects, size: int, width_scale: float = 150.0, centre_fraction: float = 1 / 3,
               device=None) -> torch.Tensor:
    """The four target maps ``(4, size, size)`` (quality, cos 2θ, sin 2θ, width) of positive
    rectangles ``(K, 4, 2)`` given in the map's pixel coordinates (module docstring).

    ``width_scale``: the width map holds ``opening / width_scale``. Rectangles partly or wholly
    outside the map draw what falls inside. Vectorised over rectangles and pixels."""
    r = np.asarray(rects, dtype=np.float64).reshape(-1, 4, 2)
    maps = torch.zeros(4, size, size, device=device)
    if len(r) == 0:
        return maps
    cx, cy, th, w, h = (torch.as_tensor(v, dtype=torch.float32, device=device) for v in rect_params(r))
    ys, xs = torch.meshgrid(torch.arange(size, device=device, dtype=torch.float32),
                            torch.arange(size, device=device, dtype=torch.float32), indexing="ij")
    dx, dy = xs[None] - cx[:, None, None], ys[None] - cy[:, None, None]             # (K, S, S)
    c, s = torch.cos(th)[:, None, None], torch.sin(th)[:, None, None]
    u, v = dx * c + dy * s, -dx * s + dy * c                                        # along the opening / plates
    inside = (u.abs() <= (w * centre_fraction / 2)[:, None, None]) & (v.abs() <= (h / 2)[:, None, None])
    k = len(r)
    # the last rectangle covering a pixel wins: argmax over reversed order of the first True
    last = (k - 1) - torch.flip(inside, [0]).to(torch.uint8).argmax(0)              # (S, S)
    hit = inside.any(0)
    cos2, sin2 = encode_angle(th)
    maps[0] = hit.float()
    maps[1] = torch.where(hit, cos2[last], 0.0)
    maps[2] = torch.where(hit, sin2[last], 0.0)
    maps[3] = torch.where(hit, (w / width_scale)[last], 0.0)
    return maps
