"""The empty scene of one background (session): the camera above the table, the white table that
fills the view, the floor, the upright board at the table's far end and the wall behind, their
colours under one lamp, and the sensor holes of the empty scene (docs/twin.md, "Scene, camera and
table").

The camera is Kinect-like (f = 525 px) about 0.67 m above the table, pitched about 36 degrees down,
so that the table spans about 0.75-2.0 m of range across the image, as in the real ``d.tiff`` files.
"""
from __future__ import annotations

import functools
import math

import cv2
import numpy as np

from .config import SceneConfig
from .geometry import CX, CY, H, W, Camera, camera_dirs, smooth_noise, unit
from .sensor import discontinuities, projector_shadow

TABLE, FLOOR, BOARD, WALL = 0, 1, 2, 3        # surface codes of ``scene["surf"]``


@functools.lru_cache(maxsize=16)
def background_scene(seed: int, bg: int, cfg: SceneConfig = SceneConfig()) -> dict:
    """Empty scene of one background (session): camera, surfaces, colours, depth, holes.

    Surfaces: table top Z = 0 (a rotated rectangle), floor Z = -0.02 m, a vertical
    board at the table's far end (in a share ``cfg.board`` of the sessions), a wall behind.
    Ray-plane intersections per pixel; camera depth t is the camera-frame z (dirs have z = 1).
    """
    rng = np.random.default_rng([seed, 5_000_000 + bg])
    cam = Camera(height=0.67 + rng.uniform(-0.03, 0.03), pitch=math.radians(36 + rng.uniform(-2.5, 2.5)),
                 yaw=math.radians(rng.uniform(-3, 3)))
    dc = camera_dirs()
    dw = dc @ cam.rotation.T                                        # (H, W, 3) world dirs, t = camera z
    centre_y = cam.height / math.tan(cam.pitch)                     # table point at the image centre
    tab = dict(x0=rng.uniform(-0.08, 0.08), y0=centre_y + rng.uniform(-0.05, 0.05),
               half_w=rng.uniform(*cfg.half_width), near=0.25, far=rng.uniform(*cfg.far),
               rot=math.radians(rng.uniform(-6, 6)))
    surf, t = _surfaces(rng, cam, dw, tab, cfg)
    P = cam.origin + dw * t[..., None]
    albedo = _albedo(rng, P, surf, tab, cfg)
    light = dict(pos=np.array([rng.uniform(-0.4, 0.4), centre_y + rng.uniform(-0.3, 0.3), rng.uniform(1.2, 2.0)]),
                 dir=unit(np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.2), 1.0])),
                 level=rng.uniform(*cfg.light))
    dist = np.linalg.norm(P - light["pos"], axis=-1)
    lum = light["level"] * (light["pos"][2] / dist) ** 1.5
    rr = ((np.arange(W) - CX) / W) ** 2 + ((np.arange(H)[:, None] - CY) / H) ** 2
    lum = lum * (1 - 0.35 * rr)                                      # vignetting
    rgb = albedo * lum[..., None].astype(np.float32)
    # sensor holes of the empty scene: projector shadow, sparse dropouts, and discontinuities
    holes = projector_shadow(t) | (rng.random((H, W)) < 0.0008)
    return dict(cam=cam, dw=dw, dc=dc, t=t, P=P, surf=surf, rgb=rgb, lum=lum, light=light,
                table=tab, holes=holes, edges=discontinuities(t))


def _surfaces(rng, cam: Camera, dw: np.ndarray, tab: dict, cfg: SceneConfig):
    """The nearest surface of each pixel's ray (``TABLE``..``WALL``) and its camera depth (m)."""
    O = cam.origin
    board = rng.random() < cfg.board
    board_x = (tab["x0"] - tab["half_w"] - 0.05, tab["x0"] + rng.uniform(*cfg.board_right))
    board_y = tab["y0"] + tab["far"]
    wall_y = board_y + rng.uniform(0.15, 0.3)
    inf = np.full((H, W), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_tab = np.where(dw[..., 2] < 0, (0.0 - O[2]) / dw[..., 2], np.inf)
        P = O + dw * t_tab[..., None]
        cr, sr = math.cos(tab["rot"]), math.sin(tab["rot"])
        lx = cr * (P[..., 0] - tab["x0"]) + sr * (P[..., 1] - tab["y0"])
        ly = -sr * (P[..., 0] - tab["x0"]) + cr * (P[..., 1] - tab["y0"])
        on_tab = (np.abs(lx) < tab["half_w"]) & (ly > -tab["near"] * 3) & (ly < tab["far"])
        t_tab = np.where(on_tab, t_tab, np.inf)
        t_floor = np.where(dw[..., 2] < 0, (-0.02 - O[2]) / dw[..., 2], np.inf)
        t_board = np.where(dw[..., 1] > 0, (board_y - O[1]) / dw[..., 1], np.inf)
        Pb = O + dw * t_board[..., None]
        ok_b = board & (Pb[..., 0] > board_x[0]) & (Pb[..., 0] < board_x[1]) & (Pb[..., 2] < 0.55) & (Pb[..., 2] > -0.02)
        t_board = np.where(ok_b, t_board, np.inf)
        t_wall = np.where(dw[..., 1] > 0, (wall_y - O[1]) / dw[..., 1], np.inf)
    ts = np.stack([t_tab, t_floor, t_board, t_wall, inf])
    surf = np.argmin(ts, axis=0)
    t = np.take_along_axis(ts, surf[None], 0)[0]
    return surf, np.where(np.isfinite(t), t, 3.0)


def _albedo(rng, P: np.ndarray, surf: np.ndarray, tab: dict, cfg: SceneConfig) -> np.ndarray:
    """RGB reflectance (H, W, 3) of the empty scene: a white table with faint texture, marks and
    stains, a carpet floor, a white board and a wall."""
    palette = cfg.table_palette
    base = np.array(palette[int(rng.integers(len(palette)))]) * rng.uniform(*cfg.table_gain) \
        * rng.uniform(*cfg.table_tint, 3)
    tex = 0.035 * smooth_noise(rng, (6, 8)) + 0.02 * smooth_noise(rng, (30, 40))
    albedo = (base[None, None, :] * (1 + tex[..., None])).astype(np.float32)
    for _ in range(int(rng.integers(2, 9))):                        # marks and stains on the table
        cx, cy = tab["x0"] + rng.uniform(-0.4, 0.4), tab["y0"] + rng.uniform(-0.2, 0.45)
        r = rng.uniform(0.002, 0.02)
        depth_of_mark = rng.uniform(0.05, 0.25)
        d2 = ((P[..., 0] - cx) ** 2 + (P[..., 1] - cy) ** 2) / r ** 2
        m = (d2 < 16) & (surf == TABLE)
        albedo[m] *= (1 - depth_of_mark * np.exp(-d2[m]))[:, None].astype(np.float32)
    carpet_base = np.array([0.42, 0.38, 0.33]) * rng.uniform(0.8, 1.2, 3)
    fine = cv2.GaussianBlur(rng.standard_normal((H, W)).astype(np.float32), (3, 3), 0.8)
    coarse = smooth_noise(rng, (12, 16))
    board_tex = smooth_noise(rng, (8, 10))
    wallc = np.array([0.80, 0.76, 0.68]) * rng.uniform(0.9, 1.1)
    m = surf == FLOOR
    albedo[m] = (carpet_base[None, :] * (1 + 0.18 * fine[m] + 0.1 * coarse[m])[:, None]).astype(np.float32)
    m = surf == BOARD
    albedo[m] = (np.array([0.92, 0.92, 0.91])[None, :] * (1 + 0.02 * board_tex[m])[:, None]).astype(np.float32)
    albedo[surf >= WALL] = wallc.astype(np.float32)
    return albedo
