"""The synthetic Cornell twin: a Cornell-format dataset rendered from simple 3-D scenes.

What it imitates (docs/method.md s.2, and the
real sample in ``../shared/cornell``):

* **Layout and formats.** Folders ``01``..``10`` (image ids 0100-0949, then
  1000 upward, 100 ids per folder as in Cornell), per image ``pcdNNNNr.png``
  (640x480 RGB), ``pcdNNNNd.tiff`` (float32 *range* in metres, holes inpainted,
  as the public mirrors ship), ``pcdNNNNcpos.txt`` / ``pcdNNNNcneg.txt``
  (four ``x y`` lines per rectangle, trailing spaces as in the originals), the
  ASCII point cloud ``pcdNNNN.txt`` (mm, camera frame, only measured pixels) for
  a subset, ``backgrounds/pcdbNNNNr.png`` and ``z.txt`` (one line per
  rectangle: ``image_id object_id object_name background``).
* **Camera.** A Kinect-like pinhole camera (f = 525 px) about 0.67 m above a
  table, pitched about 36 degrees down, so that the table spans about
  0.75-2.0 m of range across the image, as in the real ``d.tiff`` files;
  beyond the table a floor, a vertical board and a wall.
* **Objects.** One object per image from eight shape families named after
  Cornell objects (bar/marker, curved/banana, shovel and brush = head +
  handle, box, bottle/can, light bulb, shoe), each an analytic height field
  over the table, ray-marched per pixel (vertical walls, occlusion and
  perspective come out right). Each object (an object id with fixed size and
  colours) appears in consecutive images with a new pose each, as many as
  Cornell's objects do (:data:`IMAGES_PER_OBJECT`: mostly 4; object-wise
  folds need that).
* **Depth sensor.** The true depth as a 9 px correlation window resolves it
  (a grey closing: raised structures narrower than the window are lost,
  :func:`_window_depth`; generator 10), axial noise
  sigma(z) = 1.2 mm + 1.9 mm (z - 0.4 m)^2 (Nguyen, Izadi & Lovell, 3DIMPVT 2012),
  disparity quantisation to 1/64 px (fitted; the Kinect's own steps are 1/8 px,
  docs/twin.md) with f*b = 525 px * 7.5 cm, millimetre output; holes in the projector's
  shadow beside objects, at depth discontinuities and on dark surfaces, plus
  sparse dropouts. The point cloud omits holes; the tiff holds inpainted
  values there, and ``sqrt(x^2 + y^2 + z^2) / 1000`` of every point equals its
  tiff pixel. The real sample's spurious ~0.03 m depth in column 0, rows
  432-470 is reproduced (in the tiff and the cloud).
* **Grasp labels from geometry** (docs/method.md s.2 conventions: ``p1->p2``
  is the gripper's closing direction and ``|p1 p2|`` its opening; the winding
  ``p2->p3`` is left or right at random, as in the real files). Positives: the
  plates straddle a graspable part (its width within the opening, closing
  across the part's axis, centred on it, plates off the object), no two of an
  image within ``RECT_FIT["pos_min_sep"]`` px of each other. Negatives:
  closing along the part (plates land on it), an opening narrower than the
  part (Cornell-like proportions), off the object, or one plate on the
  object's edge. Negatives of the last three kinds take positive-like shapes,
  so rectangle shape alone is a weaker cue than on the real data.
* **Quirks.** A few empty ``cneg`` files, CRLF line endings in a few files,
  trailing spaces everywhere (as the originals), a few rectangles with NaN
  vertices (the loader drops and counts them).

PNGs are written by OpenCV (zlib level 1, Huffman-only), about twice as fast
as Pillow here at ~420 kB a file, close to the originals' size.

Deterministic: every image draws from ``np.random.default_rng([seed, id])``,
backgrounds and objects from their own keyed streams, so the same seed gives
byte-identical files whatever the number of worker processes. The dataset is
generated in ``.<name>.partial-XXXX`` beside ``out`` and renamed at the end;
``SYNTH_COMPLETE.json`` (the configuration and the counts) is written last.
"""
from __future__ import annotations

import colorsys
import functools
import json
import math
import multiprocessing as mp
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import tifffile
from tqdm.auto import tqdm

from ..rectangles import rect_points, rects_from_params
from .cornell import PAPER_OBJECTS  # Table II/IV object -> the names standing for it
from .pointcloud import format_pcd

H, W = 480, 640
# 2: rectangles and depth noise calibrated on the real sample; 3: flatter objects (superellipse
# cross-sections of the lying tubes, lower and larger objects), less saturated colours and a camera
# white balance, shorter negative plates, wider positive openings (SHAPE_FIT, COLOUR_FIT,
# RECT_FIT["neg_margin"], RECT_FIT["pos_margin"]; docs/twin.md, "Generator 3"); 4: as many images
# per object as Cornell's objects have (IMAGES_PER_OBJECT; docs/twin.md, "Images per object (generator 4)");
# 5: the real sample's white table (TABLE_PALETTE) and more saturated objects (COLOUR_FIT["saturation"];
# docs/twin.md, "Generator 5: the white table"); 6: the table fills the view as the real sample's does
# (SCENE_FIT), objects at the real sample's size in the image (SHAPE_FIT), openings and plates refitted
# (RECT_FIT; docs/twin.md, "Generator 6: the table fills the view, objects at the real size"); 7: flat
# objects (the "flat" family: sunglasses, scissors), the blue-yellow axis of object colours narrowed
# (COLOUR_FIT["blue_yellow"]), plates that grow with the opening as annotators drew them (RECT_FIT;
# docs/twin.md, "Generator 7: flat objects, less blue and yellow, rectangles drawn in proportion"); 8: the
# positives' centres spread as the annotators' do (RECT_FIT["pos_centre_sd"] 7 -> 10 px) and thinner
# markers (docs/twin.md, "Generator 8: where the annotators put the centre, thinner markers"); 9: no
# two positives of an image closer than the annotators drew them (RECT_FIT["pos_min_sep"]; docs/twin.md,
# "Generator 9: positives spaced as the annotators spaced them"); 10: the Kinect's correlation window
# loses raised structures narrower than it (DEPTH_FIT["window_px"], _window_depth; docs/twin.md,
# "Generator 10: what the correlation window cannot see"). Positives across a wide flat part's top
# (RECT_FIT["pos_on_p"]) were measured as a generator 11 and not made the default (docs/twin.md,
# "Generator 11 trials: where the annotators put the plates"); 11: objects where the real sample's lie
# in the image (POSE_FIT; smaller footprint, SHAPE_FIT), warmer and less saturated object colours
# (COLOUR_FIT["warm"], COLOUR_FIT["saturation"]; docs/twin.md, "Generator 11: objects where the real
# ones lie, warmer colours"); 12: object centres drawn peaked (triangular), long objects reaching away from
# the camera (POSE_FIT["law"], POSE_FIT["near"]; footprint 1.41 -> 1.35; docs/twin.md, "Generator 12: objects
# placed as the real ones are"); 13: negatives drawn on the object keep their middle on it and few are
# off it (RECT_FIT["neg_middle_on"], RECT_FIT["neg_kinds"]), a quarter as many light bulbs (FAMILY_WEIGHTS),
# shorter positive plates (RECT_FIT["pos_plate"]; docs/twin.md, "Generator 13: negatives drawn on the object");
# 14: a demosaiced colour camera (CAMERA_FIT: an RGGB Bayer mosaic, sharper optics), the false colour on
# the objects' edges the real images show, and less saturated objects (COLOUR_FIT["saturation"]); the
# positives' plate ends kept to under RECT_FIT["pos_plates_max"] = 0.2 of them on the object, as before (0.3
# was tried: bnsae+bnsae 3.8 points below the sample; docs/twin.md, "Generator 14: a demosaiced camera");
# 15: printed labels in vivid inks (COLOUR_FIT["label_saturation"] on the boxes' labels,
# COLOUR_FIT["stripe_saturation"] on the bottles' and cans'), the objects' own colours a little paler
# (COLOUR_FIT["saturation"]): the V spread inside positives comes from colour that varies inside one
# object, not from the spread of the objects' median colours (docs/twin.md, "Generator 15: printed labels");
# 16: tall boxes (SHAPE_FIT["tall_box"]: the Box's height above the table, as the real sample's boxes
# stand), and positives across a tall part's top (a tall box's, a shoe's collar wall) opening about its
# silhouette with their plates on the sides the camera sees (RECT_FIT["pos_on_p"], "pos_on_wall_p",
# "pos_on_min_z", "pos_on_min_px"; docs/twin.md, "Generator 16: tall boxes, plates on their sides"); 17:
# the plates-on positives per object as the real sample's (boxes 0.38, shoes 0.385): fewer across tall box
# tops (pos_on_p 0.25 -> 0.15), any flat-topped part from 14 mm up (pos_on_min_z 25 -> 14 mm: shoes' bodies,
# decks of cards), a shoe's body at the shoe's own share (RECT_FIT["pos_on_family"] shoe 0.45), its collar
# wall less often and always across (RECT_FIT["pos_wall_weight"] 0.5 -> 0.25, "pos_on_wall_p" 0.9 -> 1),
# opening no wider than the silhouette as rendered (RECT_FIT["pos_on_span"]; docs/twin.md, "Generator 17:
# plates on the object, object by object")
GENERATOR_VERSION = 17
MARKER = "SYNTH_COMPLETE.json"

# camera (Kinect v1-like)
FOCAL = 525.0
CX, CY = 319.5, 239.5
FB = 525.0 * 0.075                  # focal (px) * projector baseline (m): disparity = FB / z px

# How many images show one object, as in Cornell's object map: of the 282 objects that z.txt names
# for its 1035 images (ids 0000-1034), 14 appear in 1 image, 11 in 2, 30 in 3, 226 in 4 and 1 in 5
# (mean 3.67; the paper's 885 images show 240 objects, 3.69). Generators 1-3 drew 3-6 (mean 4.5).
IMAGES_PER_OBJECT = {1: 14, 2: 11, 3: 30, 4: 226, 5: 1}

# object families: Cornell object names used for each (the first ones are the
# paper's Table II names where the paper lists the family). "flat" (generator 7): objects lower than
# the 8 mm the depth object mask needs, as Cornell's sunglasses (8 of the 282 objects z.txt names)
# and scissors (9) are; on the real sample the depth mask misses 7 of 61 images, all sunglasses or markers
FAMILIES = {
    "bar": ("Marker", "Flashlight", "Rolling_Pin", "Marker"),
    "curved": ("Banana",),
    "shovel": ("Shovel", "Spatula", "Large_Spoon"),
    "brush": ("Brush", "Hair_Brush", "Brush"),
    "box": ("Box", "Remote_Controller", "Deck_of_Cards"),
    "bottle": ("Bottle", "Spices_Bottle", "Aluminum_Can"),
    "bulb": ("Light_Bulb",),
    "shoe": ("Shoe",),
    "flat": ("Sun_Glasses", "Scissors"),
}

# the share of a family's turns it takes (1: every turn of the families' rotation; below 1 a turn is
# kept with that probability, one draw, else the next family takes it); {} is generator 12's plan.
# Generator 13: the light bulb 0.25 (3% of the images, was 11%): it stands for Light_Bulb alone, which
# z.txt names on 6 of its 1035 images, and its white glass on the white table is what the background
# image's object misses most (a third of its rectangles' middles; docs/twin.md, "Generator 13").
FAMILY_WEIGHTS: dict = {"bulb": 0.25}

QUIRK_RATES = {"empty_cneg": 0.015, "crlf": 0.03, "nan_rect": 0.01}


# =========================================================================== ids and plan
def image_ids(n: int) -> list[int]:
    """Cornell's id scheme: 0100-0949 first (850 ids), then 1000 upward."""
    first = list(range(100, 100 + min(n, 850)))
    return first + list(range(1000, 1000 + max(0, n - 850)))


def image_folder(image_id: int) -> str:
    """``01`` for 0100-0199, ..., ``09`` for 0900-0999, ``10`` for 1000-1099."""
    return f"{image_id // 100:02d}"


def background_ids(n: int) -> list[int]:
    """Background numbers (``pcdb0002`` ...), as the real set starts at 2."""
    return list(range(2, 2 + n))


@dataclass
class ImagePlan:
    image_id: int
    object_id: int
    family: str
    object_name: str
    background: int              # background number (pcdbNNNN)
    pointcloud: bool
    quirks: tuple = ()


def make_plan(images: int, seed: int, pointclouds: int, backgrounds: int) -> list[ImagePlan]:
    """Which object, background, point cloud and quirks each image gets (deterministic)."""
    if images < 1 or backgrounds < 1:
        raise ValueError("need at least one image and one background")
    rng = np.random.default_rng([seed, 7_000_001])
    runs = np.array(list(IMAGES_PER_OBJECT))
    run_p = np.array(list(IMAGES_PER_OBJECT.values()), float) / sum(IMAGES_PER_OBJECT.values())
    ids = image_ids(images)
    fams = list(FAMILIES)
    unknown = sorted(set(FAMILY_WEIGHTS) - set(fams))
    if unknown:
        raise ValueError(f"FAMILY_WEIGHTS names no family of FAMILIES: {unknown}")
    bad = {f: w for f, w in FAMILY_WEIGHTS.items() if not 0.0 <= w <= 1.0}
    if bad:
        raise ValueError(f"FAMILY_WEIGHTS must lie in [0, 1] (a share of each turn): {bad}")
    if all(FAMILY_WEIGHTS.get(f, 1.0) == 0.0 for f in fams):
        raise ValueError("FAMILY_WEIGHTS gives every family weight 0: no image could be planned")
    plan: list[ImagePlan] = []
    oid = 0
    order: list[str] = []
    k = 0
    while k < images:
        if not order:
            order = list(rng.permutation(fams))
        fam = str(order.pop())
        w = FAMILY_WEIGHTS.get(fam, 1.0)
        if w < 1.0 and rng.random() >= w:                           # this turn goes to the next family
            continue
        names = FAMILIES[fam]
        name = names[int(rng.integers(len(names)))]
        run = int(rng.choice(runs, p=run_p))
        for _ in range(min(run, images - k)):
            plan.append(ImagePlan(ids[k], oid, fam, name, 0, False))
            k += 1
        oid += 1
    bgs = background_ids(backgrounds)
    for i, p in enumerate(plan):                                    # sessions: contiguous blocks
        p.background = bgs[min(backgrounds - 1, i * backgrounds // images)]
    npc = max(0, min(pointclouds, images))
    if npc:
        for i in np.unique(np.round(np.linspace(0, images - 1, npc)).astype(int)):
            plan[i].pointcloud = True
    quirks = {p.image_id: [] for p in plan}
    for q, rate in QUIRK_RATES.items():
        count = int(round(rate * images)) if images >= 10 else 0
        count = max(count, 1) if images >= 10 else 0
        for i in rng.choice(images, size=count, replace=False):
            quirks[plan[int(i)].image_id].append(q)
    for p in plan:
        p.quirks = tuple(quirks[p.image_id])
    return plan


# =========================================================================== camera and background
@dataclass(frozen=True)
class Camera:
    height: float                # above the table top (m)
    pitch: float                 # downward tilt of the optical axis (rad)
    yaw: float

    @functools.cached_property
    def rotation(self) -> np.ndarray:
        """Columns: camera x (right), y (down), z (forward) in world (X right, Y forward, Z up)."""
        t, y = self.pitch, self.yaw
        xc = np.array([math.cos(y), math.sin(y), 0.0])
        fwd_flat = np.array([-math.sin(y), math.cos(y), 0.0])
        zc = math.cos(t) * fwd_flat + np.array([0, 0, -math.sin(t)])
        yc = np.cross(zc, xc)
        return np.stack([xc, yc, zc], axis=1)

    @property
    def origin(self) -> np.ndarray:
        return np.array([0.0, 0.0, self.height])

    def project(self, pts: np.ndarray) -> np.ndarray:
        """World points (..., 3) -> pixel (u, v) (..., 2)."""
        c = (np.asarray(pts) - self.origin) @ self.rotation       # camera coords
        return np.stack([FOCAL * c[..., 0] / c[..., 2] + CX, FOCAL * c[..., 1] / c[..., 2] + CY], axis=-1)


def _camera_dirs() -> np.ndarray:
    """Per-pixel camera-frame ray directions with z = 1, (H, W, 3)."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    return np.stack([(u - CX) / FOCAL, (v - CY) / FOCAL, np.ones_like(u)], axis=-1)


def _smooth_noise(rng, shape_small, shape=(H, W)) -> np.ndarray:
    g = rng.standard_normal(shape_small).astype(np.float32)
    return cv2.resize(g, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)


# Table albedos (generator 5, docs/twin.md "Generator 5: the white table"): every background of the
# real sample is the same white table, median (Y, U, V) of its inner frame (0.83, -0.107, 0.028) in
# Lenz's YUV with a spread of 0.03 in Y over its 11 background files (`calibration.table_colour` of each;
# its 61 images name one of them, Y 0.817).
# Generators 1-4 drew wood, blue, green and grey tables (Y 0.64, V 0.058, spread 0.12 in Y). These
# near-neutral whites, under the scene light and ``COLOUR_FIT["white_balance"]``, give (0.81, -0.103, 0.037).
# Scene layout (generator 6, docs/twin.md "Generator 6: the table fills the view"), read off the real sample's
# 61 depth images (rows where the table begins, column by column, and the table's share of the search frame):
# its white table fills the 100 px search frame (93% of it is table within 1 cm of the fitted surface) and
# its far edge, where the upright backboard stands, lies at rows 120-134 across the middle columns. The board
# spans the image from its left edge to about column 440. Generators 1-5 drew a table 0.84-1.12 m wide whose
# sides showed inside the frame (79% table), the far edge at rows 141-149 and a board in 70% of the sessions.
# ``far``: the far edge behind the image centre's table point (m); ``half_width`` (m); ``board``: the share of
# sessions with a board; ``board_right``: where the board ends, right of the table's centre (m); ``light``:
# the lamp's level (generators 1-5: 200-240; the twin's backgrounds came out darker in Y than the real ones,
# 0.74 against 0.83 median, once the frame held table only).
SCENE_FIT = dict(far=(0.57, 0.66), half_width=(0.75, 1.0), board=1.0, board_right=(0.25, 0.6), light=(215.0, 240.0))
TABLE_PALETTE = [(0.99, 1.04, 1.00), (0.95, 1.00, 0.97), (1.02, 1.07, 1.03), (0.93, 0.98, 0.95)]


@functools.lru_cache(maxsize=16)
def background_scene(seed: int, bg: int) -> dict:
    """Empty scene of one background (session): camera, surfaces, colours, depth, holes.

    Surfaces: table top Z = 0 (a rotated rectangle), floor Z = -0.02 m, a vertical
    board at the table's far end (sometimes), a wall behind. Ray-plane
    intersections per pixel; camera depth t is the camera-frame z (dirs have z = 1).
    """
    rng = np.random.default_rng([seed, 5_000_000 + bg])
    cam = Camera(height=0.67 + rng.uniform(-0.03, 0.03), pitch=math.radians(36 + rng.uniform(-2.5, 2.5)),
                 yaw=math.radians(rng.uniform(-3, 3)))
    R, O = cam.rotation, cam.origin
    dc = _camera_dirs()
    dw = dc @ R.T                                                   # (H, W, 3) world dirs, t = camera z
    centre_y = cam.height / math.tan(cam.pitch)                     # table point at the image centre
    tab = dict(x0=rng.uniform(-0.08, 0.08), y0=centre_y + rng.uniform(-0.05, 0.05),
               half_w=rng.uniform(*SCENE_FIT["half_width"]), near=0.25, far=rng.uniform(*SCENE_FIT["far"]),
               rot=math.radians(rng.uniform(-6, 6)))
    board = rng.random() < SCENE_FIT["board"]
    board_x = (tab["x0"] - tab["half_w"] - 0.05, tab["x0"] + rng.uniform(*SCENE_FIT["board_right"]))
    board_y = tab["y0"] + tab["far"]
    wall_y = board_y + rng.uniform(0.15, 0.3)
    inf = np.full((H, W), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        # table top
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
    surf = np.argmin(ts, axis=0)                                    # 0 table 1 floor 2 board 3 wall
    t = np.take_along_axis(ts, surf[None], 0)[0]
    t = np.where(np.isfinite(t), t, 3.0)
    P = O + dw * t[..., None]
    # colours
    # generator 6: a common brightness factor and a small per-channel one (the real backgrounds' U spans
    # -0.109 to -0.102 over 11 files; a per-channel 0.95-1.03 gave the twin -0.13 to -0.06)
    base = np.array(TABLE_PALETTE[int(rng.integers(len(TABLE_PALETTE)))]) * rng.uniform(0.95, 1.03) * rng.uniform(0.99, 1.01, 3)
    tex = 0.035 * _smooth_noise(rng, (6, 8)) + 0.02 * _smooth_noise(rng, (30, 40))
    albedo = (base[None, None, :] * (1 + tex[..., None])).astype(np.float32)
    for _ in range(int(rng.integers(2, 9))):                        # marks and stains on the table
        cx, cy = tab["x0"] + rng.uniform(-0.4, 0.4), tab["y0"] + rng.uniform(-0.2, 0.45)
        r = rng.uniform(0.002, 0.02)
        depth_of_mark = rng.uniform(0.05, 0.25)
        d2 = ((P[..., 0] - cx) ** 2 + (P[..., 1] - cy) ** 2) / r ** 2
        m = (d2 < 16) & (surf == 0)
        albedo[m] *= (1 - depth_of_mark * np.exp(-d2[m]))[:, None].astype(np.float32)
    carpet_base = np.array([0.42, 0.38, 0.33]) * rng.uniform(0.8, 1.2, 3)
    fine = cv2.GaussianBlur(rng.standard_normal((H, W)).astype(np.float32), (3, 3), 0.8)
    coarse = _smooth_noise(rng, (12, 16))
    board_tex = _smooth_noise(rng, (8, 10))
    wallc = np.array([0.80, 0.76, 0.68]) * rng.uniform(0.9, 1.1)
    m = surf == 1
    albedo[m] = (carpet_base[None, :] * (1 + 0.18 * fine[m] + 0.1 * coarse[m])[:, None]).astype(np.float32)
    m = surf == 2
    albedo[m] = (np.array([0.92, 0.92, 0.91])[None, :] * (1 + 0.02 * board_tex[m])[:, None]).astype(np.float32)
    albedo[surf >= 3] = wallc.astype(np.float32)
    light = dict(pos=np.array([rng.uniform(-0.4, 0.4), centre_y + rng.uniform(-0.3, 0.3), rng.uniform(1.2, 2.0)]),
                 dir=_unit(np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.2), 1.0])),
                 level=rng.uniform(*SCENE_FIT["light"]))
    dist = np.linalg.norm(P - light["pos"], axis=-1)
    lum = light["level"] * (light["pos"][2] / dist) ** 1.5
    rr = ((np.arange(W) - CX) / W) ** 2 + ((np.arange(H)[:, None] - CY) / H) ** 2
    lum = lum * (1 - 0.35 * rr)                                      # vignetting
    rgb = albedo * lum[..., None].astype(np.float32)
    # sensor holes of the empty scene: projector shadow and discontinuities
    t_true = t
    holes_fixed = _projector_shadow(t_true) | (rng.random((H, W)) < 0.0008)
    edges = _discontinuities(t_true)
    return dict(cam=cam, dw=dw, dc=dc, t=t_true, P=P, surf=surf, rgb=rgb, lum=lum, light=light,
                table=tab, holes=holes_fixed, edges=edges)


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _projector_shadow(t: np.ndarray) -> np.ndarray:
    """Pixels the Kinect's projector (7.5 cm right of the camera) cannot see.

    A pixel at column u, depth z is lit by projector column g(u) = u - FB / z; it is
    in shadow when a pixel further right maps to a projector column left of it.
    """
    g = np.arange(t.shape[-1])[None, :] - FB / t
    cmin = np.minimum.accumulate(g[:, ::-1], axis=1)[:, ::-1]
    nxt = np.concatenate([cmin[:, 1:], np.full((t.shape[0], 1), np.inf)], axis=1)
    return g > nxt + 0.25


def _discontinuities(t: np.ndarray, jump: float = 0.02) -> np.ndarray:
    d = np.zeros(t.shape, dtype=bool)
    dh = np.abs(np.diff(t, axis=1)) > jump
    dv = np.abs(np.diff(t, axis=0)) > jump
    d[:, 1:] |= dh
    d[:, :-1] |= dh
    d[1:, :] |= dv
    d[:-1, :] |= dv
    return d


# =========================================================================== objects
def _seg_dist(a, b, p0, p1):
    """Distance from (a, b) to the segment p0-p1 and the segment parameter s in [0, 1]."""
    da, db = p1[0] - p0[0], p1[1] - p0[1]
    L2 = da * da + db * db
    s = np.clip(((a - p0[0]) * da + (b - p0[1]) * db) / L2, 0.0, 1.0)
    return np.hypot(a - p0[0] - s * da, b - p0[1] - s * db), s


# Object-shape settings (generator 3, docs/twin.md), fitted to the feature rows of the real sample's
# training folds. Cornell's objects are everyday objects with flat faces, mostly low on the table, so
# a lying tube's cross-section is a superellipse |x/r|^p + |z/r - 1|^p = 1 (p = 2: generator 2's
# circle; larger p: a flatter top); every part's height is scaled by ``height`` and its footprint
# (lengths, widths, radii) by ``footprint`` (generator 2: 1 and 1). The height moves the normals'
# and depth rows; the footprint brings the object size and the positives' opening back.
# Generator 6 (docs/twin.md, "Generator 6"): footprint 1.1 -> 1.55 and height 0.55 -> 0.45. Measured by
# the mask detection uses (background image), generator 5's objects were 45% smaller than the real
# sample's (1443 px against 2612 px, median over images); generator 6's 885 images give 2668 px. The
# lower height keeps the depth feature's spread inside positives within its row (+28%; at 0.55, +32%).
# Generator 11: footprint 1.55 -> 1.41, as its objects lie nearer the camera (POSE_FIT) and so larger in the image.
# Generator 12: 1.41 -> 1.35, as its objects lie nearer still (POSE_FIT) and fewer are cut by the frame (the
# depth-mask object size, 2768 px at 1.41 against the sample's 2322, +19%; at 1.35: 2561 px, +10%).
# Generator 16: ``tall_box`` (None: generators 1-15, the Box's height drawn with the other boxes', 7-27 mm
# once lowered): the Box's height above the table (m, not lowered) from the same draw, as the real
# sample's boxes stand (height above the table inside the background-image object, per image: median
# 69 mm, 95th percentile 123 mm; docs/twin.md, "Generator 16: tall boxes, plates on their sides").
SHAPE_FIT = dict(section_power=4.0, height=0.45, footprint=1.35, size_sd=0.3, tall_box=(0.045, 0.16))
BOX_HEIGHT = (0.015, 0.06)      # a box's height draw (m, before lowering); "tall_box" maps the Box's onto its range
# Colour settings (generator 3): object colours take a saturation in ``saturation`` (generator 2:
# 0.4-1.0), and the camera's white balance multiplies R, G, B by ``white_balance`` (generator 2: none;
# the real sample's V channel is redder than generator 2's, its U channel is not bluer). Generator 5
# widens the saturation from 0.1-0.5 to 0.15-0.65: with the white table alone, the V channel's spread
# inside positives fell to 0.044 against 0.055-0.068 on the real sample's training folds. Generator 7
# narrows the blue-yellow axis to ``blue_yellow`` of its width: the median U of the real sample's
# objects (background mask) spreads 0.052 over its images, generator 6's 0.126, and the U feature's
# spread inside negatives was +37-54% (docs/twin.md, "Generator 7"); 0.6 overshot (-27% inside positives).
# Generator 11 draws 60% of the hues among the warm ones (red to yellow, ``warm_hues``) and the saturation
# from 0.1-0.5: the real sample's objects are redder than its table, generator 10's greener and bluer,
# and its object-table chroma distance was +35% (docs/twin.md, "Generator 11: objects where the real
# ones lie, warmer colours"). ``vivid`` and ``pale`` (generator 13's trials T4-T5, off: share 0): shares of
# the saturation draw taken from a vivid or a pale range instead (:func:`_saturation`); neither raised the
# V spread inside positives without pushing the chroma distance or the Jiang-style row over its tolerance.
# Generator 14: saturation 0.08-0.4. Generator 15: the printed label on a box takes its ink's saturation
# from ``label_saturation`` (generators 1-14: 0-0.3) and the label stripe of a bottle or can from
# ``stripe_saturation`` (None: the object colours' own draw, :func:`_saturation`, as generators 1-14),
# and the object colours' saturation is 0.06-0.34: the real sample's positives' V spread sits inside one
# object (its boxes' printing), which the object-table chroma distance (the object's median colour) does
# not see (docs/twin.md, "Generator 15: printed labels").
COLOUR_FIT = dict(saturation=(0.06, 0.34), white_balance=(1.07, 0.965, 1.0), blue_yellow=0.75, warm=0.6,
                  warm_hues=(0.0, 0.17), vivid=(0.0, (0.5, 0.9)), pale=(0.0, (0.0, 0.08)),
                  label_saturation=(0.5, 1.0), stripe_saturation=(0.4, 0.9))


def _hue(u: float) -> float:
    """A hue in turns from one uniform draw ``u`` (generator 11): with probability ``COLOUR_FIT["warm"]``
    uniform over the warm hues ``COLOUR_FIT["warm_hues"]`` (red to yellow), else uniform over the circle.
    One draw either way, so the random stream is the same as generator 10's (``warm`` = 0: ``u``)."""
    w = COLOUR_FIT["warm"]
    if u < w:
        a, b = COLOUR_FIT["warm_hues"]
        return a + (b - a) * u / w
    return (u - w) / (1.0 - w)


def _blue_yellow(col: np.ndarray, a: float) -> np.ndarray:
    """Scale the blue-yellow opponent axis ``B - (R + G) / 2`` of RGB colours (..., 3) by ``a``, keeping
    ``R + G + B`` and ``R - G`` (generator 7: the real sample's objects are less blue and less yellow
    than hues drawn uniformly; ``COLOUR_FIT["blue_yellow"]``)."""
    by = (1.0 - a) * (col[..., 2] - 0.5 * (col[..., 0] + col[..., 1]))
    out = col + np.stack([by / 3.0, by / 3.0, -2.0 * by / 3.0], axis=-1)
    return np.clip(out, 0.0, 1.0)


def _lower(h):
    """Generator 3's object heights: ``SHAPE_FIT["height"]`` times generator 2's."""
    return SHAPE_FIT["height"] * np.asarray(h)


_LENGTHS = ("p0", "p1", "c", "hs", "r0", "r1", "rc", "r", "w0", "w1", "th", "cav_c", "cav_hs", "at", "half")
_FREQUENCIES = ("f1", "f2", "f3", "freq")


def _enlarge(g: dict, k: float) -> None:
    """Scale the footprint lengths of a part's or site's geometry (or a texture) by ``k`` in place;
    heights (hz, e, zc, rz, toe, heel, sole) are left alone, texture frequencies divided by ``k``."""
    for key in _LENGTHS:
        if key in g:
            g[key] = np.asarray(g[key], dtype=float) * k if np.ndim(g[key]) else float(g[key]) * k
    for key in _FREQUENCIES:
        if key in g:
            g[key] = float(g[key]) / k


def _section(d, r):
    """Height of a lying tube's top at distance ``d`` (< r) from its axis: the superellipse
    cross-section of power ``SHAPE_FIT["section_power"]`` resting on the table."""
    p = SHAPE_FIT["section_power"]
    q = np.clip(np.abs(d) / r, 0.0, 1.0)
    return r + r * (1.0 - q ** p) ** (1.0 / p)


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

    def height(self, a, b):
        """Height (m) above the table at local points; 0 off the part. Generator 3 lowers every
        part by :func:`_lower`; :func:`make_object` scales the footprints."""
        return _lower(self._height(a, b))

    def _height(self, a, b):
        g = self.geo
        k = self.kind
        if k == "tube":
            d, s = _seg_dist(a, b, g["p0"], g["p1"])
            r = g["r0"] + (g["r1"] - g["r0"]) * s
            return np.where(d < r, _section(d, r), 0.0)
        if k == "arc":
            c = g["c"]
            ang = np.arctan2(b - c[1], a - c[0])
            ang = np.clip(ang, g["a0"], g["a1"])
            s = (ang - g["a0"]) / (g["a1"] - g["a0"])
            qa, qb = c[0] + g["rc"] * np.cos(ang), c[1] + g["rc"] * np.sin(ang)
            d = np.hypot(a - qa, b - qb)
            r = g["r1"] + (g["r0"] - g["r1"]) * np.sin(np.pi * s) ** 0.6
            return np.where(d < r, _section(d, r), 0.0)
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

    def albedo(self, a, b, z):
        """RGB reflectance (P, 3) in 0..1 at local points."""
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
        return _blue_yellow(col, COLOUR_FIT["blue_yellow"])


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
            return p0 + s * (p1 - p0), _unit(p1 - p0), g["w0"] + s * (g["w1"] - g["w0"])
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
            normal = _unit(np.array([math.cos(ang) / ra, math.sin(ang) / rb]))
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
        bounding radius; fixed per object, so evaluated once (:func:`_near_extent` rotates it)."""
        g = np.linspace(-self.radius, self.radius, 81)
        a, b = np.meshgrid(g, g)
        on = self.height(a, b) > 0
        return np.stack([a[on], b[on]], axis=1)


def _hsv(h, s, v):
    return colorsys.hsv_to_rgb(h % 1.0, float(np.clip(s, 0, 1)), float(np.clip(v, 0, 1)))


def _rand_colour(rng, dark_p=0.15, saturation=None):
    """An object colour and whether it is dark; ``saturation`` (lo, hi): the saturation's draw mapped
    uniformly onto that range (:func:`_spread`) instead of through :func:`_saturation` (the same four
    draws either way: dark or not, hue, saturation, value)."""
    if rng.random() < dark_p:
        g = rng.uniform(0.05, 0.14)
        return (g, g, g * rng.uniform(0.9, 1.1)), True
    h, u = _hue(rng.random()), rng.random()
    sat = _saturation(u) if saturation is None else _spread(u, *saturation, "uniform")
    return _hsv(h, sat, rng.uniform(0.35, 0.95)), False


def _saturation(u: float) -> float:
    """An object colour's saturation from one uniform draw ``u``: with probability ``COLOUR_FIT["vivid"][0]``
    uniform over the vivid range ``COLOUR_FIT["vivid"][1]``, with probability ``COLOUR_FIT["pale"][0]`` over
    the pale range ``COLOUR_FIT["pale"][1]``, else uniform over ``COLOUR_FIT["saturation"]`` (both shares 0:
    ``rng.uniform(*saturation)`` of generator 12, bit for bit)."""
    p, (vlo, vhi) = COLOUR_FIT["vivid"]
    q, (plo, phi) = COLOUR_FIT["pale"]
    if u < p:
        return vlo + (vhi - vlo) * u / p
    if u < p + q:
        return plo + (phi - plo) * (u - p) / q
    lo, hi = COLOUR_FIT["saturation"]
    return lo + (hi - lo) * (u - p - q) / (1.0 - p - q)


@functools.lru_cache(maxsize=64)
def make_object(seed: int, object_id: int, family: str, name: str) -> ObjectSpec:
    """Size, shape and colours of one object (fixed across its images)."""
    rng = np.random.default_rng([seed, 3_000_000 + object_id])
    U = rng.uniform
    parts: list[Part] = []
    sites: list[GraspSite] = []
    if family == "bar":
        L = U(0.11, 0.2) if name == "Marker" else U(0.16, 0.3)
        # generator 8: markers r 6-11 -> 4-8 mm (real marker images: 700 px from the background, 2 of 4
        # missed by the depth mask; generator 7 with 10 px centres: 1160 px, none of 50 missed)
        r = U(0.004, 0.008) if name == "Marker" else U(0.013, 0.024)
        col, dark = _rand_colour(rng, 0.25)
        p0, p1 = np.array([-L / 2, 0]), np.array([L / 2, 0])
        parts.append(Part("tube", dict(p0=p0, p1=p1, r0=r, r1=r), col,
                          dict(kind="stripes", at=U(-L / 4, L / 4), half=U(0.01, 0.03), col2=(0.9, 0.9, 0.88)), dark))
        capL = U(0.03, 0.05)
        ccol, cdark = _rand_colour(rng, 0.3)
        parts.append(Part("tube", dict(p0=np.array([L / 2 - capL, 0]), p1=p1, r0=r * 1.15, r1=r * 1.15), ccol, {}, cdark))
        sites.append(GraspSite("segment", dict(p0=p0, p1=p1, w0=2 * r, w1=2 * r, s0=0.12, s1=0.8), 2 * r))
    elif family == "curved":                                        # banana
        rc = U(0.09, 0.15)
        span = U(math.radians(65), math.radians(100))
        a0, a1 = math.pi / 2 - span / 2, math.pi / 2 + span / 2
        c = np.array([0.0, -rc * (1 + math.cos(span / 2)) / 2])     # centre the arc near the origin
        r0, r1 = U(0.015, 0.021), U(0.005, 0.008)
        yellow = _hsv(U(0.12, 0.17), U(0.6, 0.9), U(0.75, 0.95))
        parts.append(Part("arc", dict(c=c, rc=rc, a0=a0, a1=a1, r0=r0, r1=r1), yellow,
                          dict(kind="spots", f1=U(150, 300), f2=U(150, 300), f3=U(80, 200), p1=U(0, 6), p2=U(0, 6),
                               thr=U(0.7, 1.1), col2=(0.35, 0.25, 0.1))))
        end = c + rc * np.array([math.cos(a1), math.sin(a1)])
        tang = np.array([math.sin(a1), -math.cos(a1)])
        parts.append(Part("tube", dict(p0=end, p1=end - tang * U(0.015, 0.025), r0=0.005, r1=0.004), (0.3, 0.25, 0.1)))
        sites.append(GraspSite("arc", dict(c=c, rc=rc, a0=a0, a1=a1, r0=r0, r1=r1, s0=0.25, s1=0.75), 2 * r0))
    elif family in ("shovel", "brush"):
        Lh = U(0.11, 0.19)
        rh = U(0.007, 0.013)
        hcol, hdark = _rand_colour(rng, 0.2)
        p0, p1 = np.array([-Lh / 2, 0]), np.array([Lh / 2, 0])
        parts.append(Part("tube", dict(p0=p0, p1=p1 + [0.01, 0], r0=rh, r1=rh), hcol, {}, hdark))
        if family == "shovel":
            hl, hw = U(0.05, 0.1), U(0.045, 0.09)
            hz = U(0.004, 0.009)
            if name == "Large_Spoon":
                parts.append(Part("dome", dict(c=np.array([Lh / 2 + hl / 2, 0]), hs=(hl / 2, hw / 2), zc=0.0, rz=U(0.012, 0.02)),
                                  _hsv(0, 0, U(0.6, 0.85))))
            else:
                metal = rng.random() < 0.5
                bcol = _hsv(0, 0, U(0.55, 0.8)) if metal else _rand_colour(rng, 0.2)[0]
                parts.append(Part("box", dict(c=np.array([Lh / 2 + hl / 2, 0]), hs=(hl / 2, hw / 2), hz=hz, e=0.002), bcol))
            sites.append(GraspSite("segment", dict(p0=[Lh / 2, 0], p1=[Lh / 2 + hl, 0], w0=hw, w1=hw, s0=0.2, s1=0.8),
                                   0.01, section="rect", positive=False))
            hz_head = 0.02
        else:
            hl, hw = U(0.05, 0.09), U(0.028, 0.055)
            hz_head = U(0.025, 0.04)
            bcol, bdark = _rand_colour(rng, 0.25)
            parts.append(Part("box", dict(c=np.array([Lh / 2 + hl / 2, 0]), hs=(hl / 2, hw / 2), hz=hz_head, e=0.005), bcol,
                              dict(kind="ridges", ang=math.pi / 2 * rng.integers(2), freq=U(600, 1200), amp=0.35), bdark))
            c = Lh / 2 + hl / 2
            sites.append(GraspSite("segment", dict(p0=[c - hl / 2, 0], p1=[c + hl / 2, 0], w0=hw, w1=hw, s0=0.3, s1=0.7),
                                   hz_head, section="rect", positive=hw <= 0.045))
        sites.append(GraspSite("segment", dict(p0=p0, p1=p1, w0=2 * rh, w1=2 * rh, s0=0.1, s1=0.8), 2 * rh))
    elif family == "box":
        L = U(0.09, 0.2)
        Wd = U(0.035, 0.085) if name != "Deck_of_Cards" else U(0.06, 0.065)
        Hz = U(*BOX_HEIGHT) if name != "Remote_Controller" else U(0.015, 0.025)
        if name == "Box" and SHAPE_FIT["tall_box"] is not None:     # the same draw, mapped to a tall box's
            (lo, hi), (b0, b1) = SHAPE_FIT["tall_box"], BOX_HEIGHT   # height above the table (m, not lowered)
            Hz = (lo + (hi - lo) * (Hz - b0) / (b1 - b0)) / SHAPE_FIT["height"]
        if name == "Remote_Controller":
            col, dark = (U(0.04, 0.1),) * 3, True
            tex = dict(kind="spots", f1=U(250, 400), f2=U(250, 400), f3=0, p1=0, p2=0, thr=0.55, col2=(0.45, 0.45, 0.45))
        else:
            col, dark = _rand_colour(rng, 0.1)
            tex = dict(kind="label", c=(U(-L / 6, L / 6), 0), hs=(L * U(0.2, 0.35), Wd * U(0.25, 0.4)),
                       freq=U(300, 600), col2=_hsv(rng.random(), U(*COLOUR_FIT["label_saturation"]), U(0.8, 1.0)))
        parts.append(Part("box", dict(c=np.zeros(2), hs=(L / 2, Wd / 2), hz=Hz, e=min(0.006, Hz / 3)), col, tex, dark))
        sites.append(GraspSite("segment", dict(p0=[-L / 2, 0], p1=[L / 2, 0], w0=Wd, w1=Wd, s0=0.2, s1=0.8), Hz, section="rect",
                               positive=Wd <= 0.085))
    elif family == "bottle":
        r = U(0.024, 0.038)
        Lb = U(0.1, 0.17) if name != "Aluminum_Can" else U(0.1, 0.12)
        col, dark = _rand_colour(rng, 0.15)
        label = dict(kind="stripes", at=U(-Lb / 6, Lb / 6), half=Lb * U(0.15, 0.3),
                     col2=_rand_colour(rng, 0.0, COLOUR_FIT["stripe_saturation"])[0])
        p0, p1 = np.array([-Lb / 2, 0]), np.array([Lb / 2, 0])
        parts.append(Part("tube", dict(p0=p0, p1=p1, r0=r, r1=r), col, label, dark))
        sites.append(GraspSite("segment", dict(p0=p0, p1=p1, w0=2 * r, w1=2 * r, s0=0.25, s1=0.75), 2 * r))
        if name != "Aluminum_Can":
            rn, Ln = U(0.009, 0.015), U(0.03, 0.05)
            ncol = _rand_colour(rng, 0.3)[0]
            parts.append(Part("tube", dict(p0=p1 - [0.01, 0], p1=p1 + [Ln, 0], r0=rn, r1=rn), ncol))
            sites.append(GraspSite("segment", dict(p0=p1 + [0.012, 0], p1=p1 + [Ln, 0], w0=2 * rn, w1=2 * rn, s0=0.2, s1=0.8),
                                   2 * rn))
    elif family == "bulb":
        rg = U(0.028, 0.04)
        rb, Lb = U(0.012, 0.016), U(0.025, 0.035)
        parts.append(Part("dome", dict(c=np.zeros(2), hs=(rg * 1.15, rg), zc=rg, rz=rg), _hsv(U(0.1, 0.15), U(0, 0.15), U(0.85, 1.0))))
        parts.append(Part("tube", dict(p0=np.array([rg * 0.9, 0]), p1=np.array([rg * 0.9 + Lb, 0]), r0=rb, r1=rb * 0.85),
                          _hsv(0, 0, U(0.5, 0.7)), dict(kind="ridges", ang=0.0, freq=U(900, 1400), amp=0.3)))
        sites.append(GraspSite("segment", dict(p0=[rg * 1.05, 0], p1=[rg * 0.9 + Lb, 0], w0=2 * rb, w1=1.7 * rb, s0=0.2, s1=0.8),
                               2 * rb))
        sites.append(GraspSite("segment", dict(p0=[-rg * 0.3, 0], p1=[rg * 0.3, 0], w0=2 * rg, w1=2 * rg, s0=0.3, s1=0.7),
                               2 * rg, positive=rg <= 0.036))
    elif family == "shoe":
        la, lb = U(0.15, 0.19), U(0.022, 0.032)                    # generator 7: narrower, longer (docs/twin.md)
        toe, heel = U(0.03, 0.05), U(0.07, 0.1)
        cav_hs = (la * U(0.3, 0.4), lb - U(0.008, 0.013))
        cav_c = la - cav_hs[0] - U(0.012, 0.02)
        col, dark = _rand_colour(rng, 0.3)
        parts.append(Part("shoe", dict(hs=(la, lb), toe=toe, heel=heel, cav_c=cav_c, cav_hs=cav_hs, sole=U(0.015, 0.025)),
                          col, dict(sole=U(0.008, 0.015), sole_col=_hsv(0, 0, U(0.7, 0.95))), dark))
        th = lb - cav_hs[1]
        sites.append(GraspSite("wall", dict(c=cav_c, hs=cav_hs, th=th, a0=-math.pi * 0.55, a1=math.pi * 0.55, s0=0.0, s1=1.0),
                               0.9 * heel, section="rect"))
        sites.append(GraspSite("segment", dict(p0=[-la * 0.6, 0], p1=[la * 0.5, 0], w0=2 * lb, w1=2 * lb, s0=0, s1=1),
                               toe, section="rect", positive=2 * lb <= 0.06))   # across the body
    elif family == "flat" and name == "Sun_Glasses":                  # folded, lying on the lenses
        fcol, fdark = _rand_colour(rng, 0.6)
        lcol = (U(0.04, 0.1),) * 3
        cx, la, lb = U(0.028, 0.032), U(0.022, 0.026), U(0.017, 0.02)
        for sgn in (-1, 1):
            parts.append(Part("dome", dict(c=np.array([sgn * cx, 0.0]), hs=(la, lb), zc=0.002, rz=0.005), lcol, {}, True))
        parts.append(Part("box", dict(c=np.array([0.0, 0.6 * lb]), hs=(cx - 0.6 * la, 0.0025), hz=0.007, e=0.002), fcol, {}, fdark))
        parts.append(Part("box", dict(c=np.array([0.0, -0.25 * lb]), hs=(cx + la - 0.003, 0.0025), hz=U(0.008, 0.011), e=0.002),
                          fcol, {}, fdark))                          # the folded temples across the lenses
        sites.append(GraspSite("segment", dict(p0=[-0.004, 0.6 * lb], p1=[0.004, 0.6 * lb], w0=0.005, w1=0.005, s0=0, s1=1),
                               0.01, section="rect"))               # across the bridge
        for sgn in (-1, 1):                                         # across the hinge end of the frame
            x = sgn * (cx + la - 0.004)
            sites.append(GraspSite("segment", dict(p0=[x, -0.6 * lb], p1=[x, 0.6 * lb], w0=0.008, w1=0.008, s0=0.2, s1=0.8),
                                   0.012, section="rect"))
        sites.append(GraspSite("segment", dict(p0=[-cx - la / 2, 0], p1=[cx + la / 2, 0], w0=2 * lb, w1=2 * lb, s0=0.1, s1=0.9),
                               0.012, section="rect", positive=False))
    elif family == "flat":                                          # scissors, closed, lying flat
        metal = _hsv(0, 0, U(0.35, 0.65))
        hcol, hdark = _rand_colour(rng, 0.3)
        bl, bw = U(0.08, 0.11), U(0.007, 0.009)
        parts.append(Part("box", dict(c=np.array([bl / 2, 0.0]), hs=(bl / 2, bw), hz=0.006, e=0.002), metal))
        ra, rb = U(0.02, 0.025), U(0.012, 0.015)
        for sgn in (-1, 1):
            parts.append(Part("ring", dict(c=np.array([-ra, sgn * rb * 1.05]), hs=(ra, rb), inner=U(0.5, 0.65), hz=0.009),
                              hcol, {}, hdark))
        sites.append(GraspSite("segment", dict(p0=[0.004, 0], p1=[bl, 0], w0=2 * bw, w1=0.8 * bw, s0=0.1, s1=0.8), 0.008,
                               section="rect"))                     # across the blades
        sites.append(GraspSite("segment", dict(p0=[-2 * ra, 0], p1=[0.0, 0], w0=4.2 * rb, w1=4.2 * rb, s0=0.3, s1=0.7),
                               0.013, section="rect", positive=4.2 * rb <= 0.05))   # across both handles
        for sgn in (-1, 1):                                         # across one ring's outer bar
            y = sgn * rb * 1.05 * 1.8
            sites.append(GraspSite("segment", dict(p0=[-1.5 * ra, y], p1=[-0.5 * ra, y], w0=0.006, w1=0.006, s0=0.2, s1=0.8),
                                   0.013, section="rect"))
    else:
        raise ValueError(f"unknown family {family!r}")
    # generator 3: larger, lower objects; generator 6: each object's own size factor (log-normal)
    k = SHAPE_FIT["footprint"] * math.exp(SHAPE_FIT["size_sd"] * float(np.clip(rng.standard_normal(), -1.5, 1.5)))
    for p in parts:
        _enlarge(p.geo, k)
        _enlarge(p.tex, k)
    for site in sites:
        _enlarge(site.geo, k)
        site.ztop = float(_lower(site.ztop * k if site.section == "round" else site.ztop))
    # centre the footprint on the local origin and measure it on a 2 mm grid
    g = np.arange(-0.3, 0.3, 0.002)
    ga, gb = np.meshgrid(g, g)
    hh = np.max([p.height(ga, gb) for p in parts], axis=0)
    fa, fb = ga[hh > 0], gb[hh > 0]
    centre = np.array([(fa.min() + fa.max()) / 2, (fb.min() + fb.max()) / 2])
    for p in parts:
        _shift(p.geo, centre)
    for s in sites:
        _shift(s.geo, centre)
    rad = float(np.sqrt((fa - centre[0]) ** 2 + (fb - centre[1]) ** 2).max()) + 0.006
    zmax = float(hh.max()) + 0.002
    return ObjectSpec(object_id, family, name, parts, sites, rad, zmax)


def _shift(g: dict, centre: np.ndarray) -> None:
    for key in ("p0", "p1", "c"):
        if key in g:
            v = g[key]
            if np.ndim(v) == 1:
                g[key] = np.asarray(v, dtype=float) - centre
            elif key == "c":                                         # shoe cavity centre (scalar a)
                g[key] = float(v) - float(centre[0])
    if "cav_c" in g:
        g["cav_c"] = float(g["cav_c"]) - float(centre[0])


# =========================================================================== rendering one image
def _render_object(scene: dict, obj: ObjectSpec, pose: tuple):
    """Ray-march the object's height field inside its image bounding box.

    Returns a dict with the box slices, hit mask, camera depth t, albedo, normals,
    dark-surface mask and the cast-shadow factor over the box.
    """
    cam: Camera = scene["cam"]
    X0, Y0, phi = pose
    c, s = math.cos(phi), math.sin(phi)
    # image box of the object's bounding cylinder
    ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    ring = np.stack([X0 + obj.radius * np.cos(ang), Y0 + obj.radius * np.sin(ang)], axis=1)
    L = scene["light"]["dir"]                                       # unit vector toward the light
    ls = L[:2] / L[2]                                               # horizontal offset toward the light per metre up
    corners = np.concatenate([np.c_[ring, np.zeros(16)], np.c_[ring, np.full(16, obj.zmax)],
                              np.c_[ring - obj.zmax * ls, np.zeros(16)]])     # + the cast shadow
    uv = cam.project(corners)
    u0, v0 = np.floor(uv.min(0)).astype(int) - 3
    u1, v1 = np.ceil(uv.max(0)).astype(int) + 4
    u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, W), min(v1, H)
    if u1 <= u0 or v1 <= v0:
        raise RuntimeError("object outside the image")
    sl = (slice(v0, v1), slice(u0, u1))
    dw = scene["dw"][sl]                                            # (h, w, 3)
    O = cam.origin

    def local(P):
        dx, dy = P[..., 0] - X0, P[..., 1] - Y0
        return c * dx + s * dy, -s * dx + c * dy

    def height_at(z, d):                                            # ray point at height z
        tt = (z - O[2]) / d[..., 2]
        P = O + d * tt[..., None]
        a, b = local(P)
        return obj.height(a, b)

    # coarse march from zmax down to 0 (each ray, 1.2 mm steps in height)
    steps = max(8, int(math.ceil(obj.zmax / 0.0018)))
    zs = np.linspace(obj.zmax, 0.0, steps + 1)[:-1]                 # exclude the table itself
    flat = dw.reshape(-1, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        tt = (zs[None, :] - O[2]) / flat[:, 2:3]                    # (P, S)
        Px = O[0] + flat[:, 0:1] * tt
        Py = O[1] + flat[:, 1:2] * tt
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
        inside = height_at(mid, d) >= mid
        hi = np.where(inside, mid, hi)
        lo = np.where(inside, lo, mid)
    zhit = hi
    t_hit = (zhit - O[2]) / d[:, 2]
    P = O + d * t_hit[:, None]
    la, lb = local(P)
    # normals from the height field's gradient (central differences, local frame)
    eps = 0.0008
    ga = (obj.height(la + eps, lb) - obj.height(la - eps, lb)) / (2 * eps)
    gb = (obj.height(la, lb + eps) - obj.height(la, lb - eps)) / (2 * eps)
    gx, gy = c * ga - s * gb, s * ga + c * gb
    n = _unit(np.stack([-gx, -gy, np.ones_like(gx)], axis=1))
    part = obj.part_index(la, lb)
    alb = np.zeros((len(idx), 3))
    dark = np.zeros(len(idx), dtype=bool)
    for j, p in enumerate(obj.parts):
        m = part == j
        if m.any():
            alb[m] = p.albedo(la[m], lb[m], zhit[m])
            dark[m] = p.dark
    # cast shadow on the background pixels of the box: march toward the light
    bgP = scene["P"][sl].reshape(-1, 3)
    sh = np.zeros(len(bgP))
    for zz in np.linspace(0.004, obj.zmax, 6):
        qa, qb = local(bgP + np.r_[ls * zz, 0.0])
        sh = np.maximum(sh, (obj.height(qa, qb) >= zz + bgP[:, 2]).astype(float))
    shape = dw.shape[:2]
    return dict(sl=sl, idx=idx, shape=shape, t=t_hit, alb=alb, n=n, dark=dark, P=P,
                shadow=sh.reshape(shape), part=part, zhit=zhit)


# Where the object lies (generator 11, docs/twin.md "Generator 11: objects where the real ones lie, warmer colours"):
# offsets (m) of its centre from the table point under the image centre, X to the right, Y away from
# the camera. The real sample's rectangles are centred at image row 280 and column 265 (medians; 10-90%:
# rows 238-310, columns 222-296), generator 10's (offsets X -0.12..0.12, Y -0.1..0.07) at row 241 and
# column 319: its objects lay farther, where the table's range grows faster down the image (2.95 mm
# a px under its positives against the sample's 1.94; generator 11: 293, 265 and 2.10).
# Generator 12 (docs/twin.md, "Generator 12: objects placed as the real ones are"): the real objects'
# bounding boxes are centred tightly (centre row IQR 16 px, generator 11: 31) and a taller object reaches
# farther up the image rather than down (centre row against box height: slope -0.20; generator 11 +0.06),
# so that under 2% of them reach the bottom of the 100 px frame (generator 11: 18%, whose depth masks
# then take the backboard). So the offsets are drawn triangular (``law``), and the centre moves away from
# the camera by ``near`` times the footprint's reach toward it (:func:`_near_extent`); ``y`` moves 0.066 m
# nearer to keep the rectangles' centre row (293) and the table's gradient under them (2.16 mm a px).
POSE_FIT = dict(x=(-0.178, -0.038), y=(-0.331, -0.161), law="triangular", near=0.8)


def _spread(u: float, lo: float, hi: float, law: str) -> float:
    """A value in ``[lo, hi]`` from one uniform draw ``u`` in [0, 1): ``"uniform"``, or ``"triangular"``
    (symmetric, peaked at the middle: the inverse of its distribution function)."""
    if law == "uniform":
        return lo + (hi - lo) * u
    if law == "triangular":
        t = math.sqrt(u / 2.0) if u < 0.5 else 1.0 - math.sqrt((1.0 - u) / 2.0)
        return lo + (hi - lo) * t
    raise ValueError(f"POSE_FIT law {law!r}: expected 'uniform' or 'triangular'")


def _object_pose(scene: dict, obj: ObjectSpec, rng) -> tuple:
    """Centre (X, Y) on the table (m) and yaw (rad) of the object (``POSE_FIT``): one uniform draw each,
    the offsets through :func:`_spread`, Y then moved away from the camera by ``POSE_FIT["near"]`` times
    the footprint's reach toward it at that yaw (generator 12)."""
    tab = scene["table"]
    X0 = tab["x0"] + _spread(rng.uniform(), *POSE_FIT["x"], POSE_FIT["law"])
    Y0 = tab["y0"] + _spread(rng.uniform(), *POSE_FIT["y"], POSE_FIT["law"])
    phi = rng.uniform(0, 2 * math.pi)
    if POSE_FIT["near"]:
        Y0 += POSE_FIT["near"] * _near_extent(obj, phi)
    return X0, Y0, phi


def _near_extent(obj: ObjectSpec, phi: float) -> float:
    """How far (m) the object's footprint (where :meth:`ObjectSpec.height` > 0, on an 81 x 81 grid over
    its bounding radius) reaches from its centre toward the camera (-Y) at yaw ``phi``: the largest
    ``-(sin(phi) a + cos(phi) b)``, as :func:`_render_object` puts local (a, b) at world offset
    ``(cos(phi) a - sin(phi) b, sin(phi) a + cos(phi) b)``; 0 for an empty footprint."""
    ab = obj.footprint
    if not len(ab):
        return 0.0
    return float(max(0.0, -(math.sin(phi) * ab[:, 0] + math.cos(phi) * ab[:, 1]).min()))


@functools.lru_cache(maxsize=4)
def _noise_bank(seed: int) -> np.ndarray:
    """4M standard normals (float32) per seed; images read windows at random offsets.

    Cheaper than drawing 1.2M fresh normals per image, and just as deterministic.
    """
    return np.random.default_rng([seed, 9_000_000]).standard_normal(1 << 22, dtype=np.float32)


def _normals(seed: int, rng, shape) -> np.ndarray:
    bank = _noise_bank(seed)
    n = int(np.prod(shape))
    off = int(rng.integers(0, bank.size - n))
    return bank[off:off + n].reshape(shape)


# The colour camera (generator 14). ``bayer`` False: optics blur, then white RGB noise of
# ``noise`` levels per channel (generators 1-13). True: the blurred image is sampled through an RGGB
# Bayer mosaic (one colour per pixel, the Kinect v1's colour sensor), the noise added to that raw
# image, and the three colours interpolated back bilinearly (OpenCV's demosaicing); this puts the
# false colour of a demosaiced camera at luminance edges, which the real sample's images show:
# U and V 5x and 4x further off their local median at the 2% strongest Y edges than the twin's
# (docs/twin.md, "Generator 14: a demosaiced camera"). The same noise draws either way, so the random stream (and every
# depth file) is unchanged. ``blur``: the optics' Gaussian sigma (px). Generator 14: the mosaic, and
# ``blur`` 0.7 -> 0.5, fitted to the fringe row on the real sample's training folds (0.109-0.117;
# 150-image twins: blur 0.45 0.129, 0.5 0.110, 0.6 0.077; the old camera 0.015).
CAMERA_FIT = dict(bayer=True, noise=2.2, blur=0.5)


# OpenCV's code for an RGGB mosaic (R at (0, 0), B at (1, 1)) to RGB: it names the pattern by its
# second row's 2nd and 3rd pixels
_RGGB_TO_RGB = cv2.COLOR_BayerBG2RGB


def _camera(rgb: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """A float RGB render (H, W, 3) and standard normals of the same shape -> the camera's 8-bit RGB."""
    c = CAMERA_FIT
    rgb = cv2.GaussianBlur(rgb, (3, 3), c["blur"]) if c["blur"] > 0 else rgb
    if not c["bayer"]:
        return np.clip(np.rint(rgb + noise * np.float32(c["noise"])), 0, 255).astype(np.uint8)
    raw = np.empty(rgb.shape[:2], np.float32)
    for (i, j), ch in (((0, 0), 0), ((0, 1), 1), ((1, 0), 1), ((1, 1), 2)):
        raw[i::2, j::2] = rgb[i::2, j::2, ch] + noise[i::2, j::2, ch] * np.float32(c["noise"])
    raw8 = np.clip(np.rint(raw), 0, 255).astype(np.uint8)
    return cv2.cvtColor(raw8, _RGGB_TO_RGB)


# Depth-noise settings fitted to the real sample's training folds (docs/twin.md): the share of
# sigma(z) that is white per pixel and the share that is spatially smooth (the real d.tiff files
# have 0.4 mm pixel-to-pixel noise but 1 mm rms about a fitted table), the disparity sub-pixel
# steps, and the share of pixels in hole blotches (inpainted in the tiff, as the mirrors ship).
# ``window_px``: the Kinect v1's correlation window (9x9 or 9x7 px; Konolige and Mihelich,
# "Technical description of Kinect calibration", ROS wiki), not fitted (docs/twin.md, "Generator 10").
DEPTH_FIT = dict(white=0.09, smooth=0.24, subpixel=64.0, blob_holes=0.14, window_px=9)


def _window_depth(t: np.ndarray, k: int) -> np.ndarray:
    """The depth a ``k``-px correlation window sees: a grey closing of the true depth ``t`` (metres)
    with a ``k``-px disc. A raised structure narrower than ``k`` px (a marker lying on the table, a
    frame of sunglasses) takes the depth of what surrounds it; a wider one keeps its depth and its
    edges where they are. The real sample's 4 markers, 10 px wide in the background mask, read
    2.6-3.2 mm above the table (median), none of their pixels 8 mm (docs/twin.md, "Generator 10")."""
    if k < 2:
        return t
    t = np.asarray(t)
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (int(k), int(k)))
    return cv2.morphologyEx(t.astype(np.float32), cv2.MORPH_CLOSE, disc).astype(t.dtype)


def _kinect_depth(t_true: np.ndarray, noise: np.ndarray, smooth: np.ndarray | None = None) -> np.ndarray:
    """Noisy, disparity-quantised camera depth in millimetres (float64).

    ``noise``: standard normals of the image's shape; ``smooth``: a spatially smooth
    field of unit standard deviation (None: none). sigma(z) is Nguyen et al.'s model.
    """
    sigma = 0.0012 + 0.0019 * (t_true - 0.4) ** 2
    z = t_true + sigma * DEPTH_FIT["white"] * noise
    if smooth is not None:
        z = z + sigma * DEPTH_FIT["smooth"] * smooth
    q = DEPTH_FIT["subpixel"]
    disp = np.round(FB / z * q) / q
    return np.round(FB / disp * 1000.0, 2)


def render_image(seed: int, plan: ImagePlan):
    """Render one image: ``dict(rgb (H,W,3) uint8, depth (H,W) float32 range m, cloud
    ((n,3) mm, (n,) index) or None, pos/neg (K,4,2), mask (object pixels), valid
    (measured pixels), obj, pose)``. Poses are redrawn until a positive exists."""
    scene = background_scene(seed, plan.background)
    obj = make_object(seed, plan.object_id, plan.family, plan.object_name)
    rng = np.random.default_rng([seed, plan.image_id])
    ren = None
    for _ in range(20):                  # a pose in view whose graspable parts are visible (>= 1 positive)
        pose = _object_pose(scene, obj, rng)
        try:
            ren = _render_object(scene, obj, pose)
        except RuntimeError:
            continue
        if len(ren["idx"]) <= 30:
            continue
        mask = np.zeros((H, W), dtype=bool)
        mb = mask[ren["sl"]].reshape(-1)
        mb[ren["idx"]] = True
        mask[ren["sl"]] = mb.reshape(ren["shape"])
        pos, neg = grasp_rectangles(scene, obj, pose, mask, rng)
        if len(pos):
            break
    if ren is None:
        raise RuntimeError(f"image {plan.image_id}: could not place object {plan.object_id} in view")
    sl, idx, shape = ren["sl"], ren["idx"], ren["shape"]
    cam = scene["cam"]
    # ---- colour
    gain = rng.uniform(0.93, 1.06)
    rgb = scene["rgb"] * gain
    box = rgb[sl].reshape(-1, 3).copy()
    shade = 1 - 0.35 * cv2.blur(ren["shadow"].astype(np.float32), (5, 5)).reshape(-1)
    box *= shade[:, None]
    L = scene["light"]["dir"]
    view = _unit(cam.origin - ren["P"])
    ndl = np.clip(ren["n"] @ L, 0, 1)
    half = _unit(view + L)
    spec = np.clip((ren["n"] * half).sum(1), 0, 1) ** 25
    lum = scene["lum"][sl].reshape(-1)[idx] * gain
    obj_rgb = ren["alb"] * lum[:, None] * (0.45 + 0.6 * ndl)[:, None] + 60 * spec[:, None]
    box[idx] = obj_rgb
    rgb[sl] = box.reshape(shape + (3,))
    rgb *= np.asarray(COLOUR_FIT["white_balance"], dtype=np.float32)
    rgb = _camera(rgb, _normals(seed, rng, rgb.shape))
    # ---- depth: true camera depth, Kinect model, holes
    t_true = scene["t"].copy()
    tb = t_true[sl].reshape(-1)
    tb[idx] = ren["t"]
    t_true[sl] = tb.reshape(shape)
    field = _smooth_noise(rng, (24, 32))
    t_seen = _window_depth(t_true, DEPTH_FIT["window_px"])         # what the correlation window resolves
    zmm = _kinect_depth(t_seen, _normals(seed, rng, (H, W)), field / max(float(field.std()), 1e-6))
    holes = scene["holes"].copy()
    vs, us = sl
    region = (slice(max(vs.start - 2, 0), min(vs.stop + 2, H)), slice(max(us.start - 40, 0), min(us.stop + 2, W)))
    holes[region] |= _projector_shadow(t_true[region])
    edges = scene["edges"].copy()
    edges[region] |= _discontinuities(t_true[region])
    holes |= edges & (_normals(seed, rng, (H, W)) < -0.1257)        # P = 0.45
    blot = _smooth_noise(rng, (16, 20)) + 0.35 * _smooth_noise(rng, (60, 80))
    holes |= blot > np.quantile(blot, 1 - DEPTH_FIT["blob_holes"])  # IR dropouts: oblique, shiny, far surfaces
    if ren["dark"].any():                                           # dark surfaces return no IR: blotchy holes
        darkm = np.zeros(shape[0] * shape[1], dtype=bool)
        darkm[idx] = ren["dark"]
        blot = _smooth_noise(rng, (max(2, shape[0] // 20), max(2, shape[1] // 20)), shape) \
            + 0.6 * _normals(seed, rng, shape)
        holes[sl] |= darkm.reshape(shape) & (blot > 0.2)
    # points (camera frame, mm); x, y from the pixel ray and the measured z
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
    depth = _inpaint_rows(rng_m, valid & ~spur)                     # holes filled from real measurements only
    depth[spur] = rng_m[spur]
    depth = depth.astype(np.float32)                                # exact at valid pixels
    index = np.flatnonzero(valid.reshape(-1))
    cloud = None
    if plan.pointcloud:
        cloud = (np.stack([X.reshape(-1)[index], Y.reshape(-1)[index], Z.reshape(-1)[index]], axis=1), index)
    return dict(rgb=rgb, depth=depth, cloud=cloud, pos=pos, neg=neg, mask=mask, valid=valid, obj=obj, pose=pose)


def _inpaint_rows(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fill invalid pixels by linear interpolation along the row-major pixel order."""
    flat = values.reshape(-1)
    v = valid.reshape(-1)
    if v.all():
        return values.copy()
    pos = np.flatnonzero(v)
    out = np.interp(np.arange(flat.size), pos, flat[pos])
    return out.reshape(values.shape)


# =========================================================================== grasp rectangles
def rect_from_params(cx, cy, theta, w, h, flip=False) -> np.ndarray:
    """(4, 2) vertices p1..p4 of one rectangle: p1->p2 along theta (length w, the opening),
    p2->p3 across (h); ``flip`` chooses the winding of p2->p3 (the real files use both).
    One rectangle of :func:`bnsae.rectangles.rects_from_params`."""
    return rects_from_params(cx, cy, theta, w, h, flip)[0]


@functools.lru_cache(maxsize=64)
def _zone_grid(u0: float, u1: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The (n*n,) sample fractions along p1->p2 and p1->p4 of :func:`_zone_fraction` (read-only)."""
    uu, vv = np.meshgrid(np.linspace(u0, u1, n), np.linspace(0.05, 0.95, n))
    uu, vv = uu.reshape(-1), vv.reshape(-1)
    uu.flags.writeable = vv.flags.writeable = False
    return uu, vv


def _zone_fraction(mask: np.ndarray, rect: np.ndarray, u0: float, u1: float, n: int = 7) -> float:
    """Share of object pixels in the part of ``rect`` between fractions u0..u1 of p1->p2."""
    pts = rect_points(rect[None], *_zone_grid(float(u0), float(u1), int(n)))[0]
    x = np.minimum(np.maximum(np.round(pts[:, 0]).astype(int), 0), W - 1)
    y = np.minimum(np.maximum(np.round(pts[:, 1]).astype(int), 0), H - 1)
    inside = mask[y, x]
    return np.count_nonzero(inside) / inside.size


def _plate_ends(mask: np.ndarray, rect: np.ndarray) -> tuple[float, float]:
    """:func:`_zone_fraction` of ``rect``'s two plate ends, the outer 14% of the opening at each side."""
    return _zone_fraction(mask, rect, 0.0, 0.14), _zone_fraction(mask, rect, 0.86, 1.0)


_SPAN_T = np.arange(-200.0, 200.5, 0.5)                      # px along the closing line, both ways


def _mask_span(mask: np.ndarray, centre, theta: float) -> float:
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


_SECTION_ANGLES = np.linspace(0, 2 * np.pi, 12, endpoint=False)     # a round part's cross-section
_SECTION_COS, _SECTION_SIN = np.cos(_SECTION_ANGLES), np.sin(_SECTION_ANGLES)
_BOX_X, _BOX_Z = np.array([-1, 1, 1, -1]), np.array([0, 0, 1, 1])    # a flat part's (x, z) corners


def _site_image(cam: Camera, pose, site: GraspSite, rng, s=None):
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
    a_img = _unit(uv[-1] - uv[-2])
    close = np.array([-a_img[1], a_img[0]])
    proj = (uv[:-2] - uv[-2:].mean(0)) @ close
    lo, hi = proj.min(), proj.max()
    cc = uv[-2:].mean(0) + close * (lo + hi) / 2
    return cc, math.atan2(close[1], close[0]), float(hi - lo)


def _site_length_px(cam: Camera, pose, site: GraspSite) -> float:
    """Projected length (px) of the stretch of the part where plates may rest."""
    rng = np.random.default_rng(0)                                  # deterministic ends: s = s0, s1
    c0, _, _ = _site_image(cam, pose, site, rng, s=site.geo.get("s0", 0.0))
    c1, _, _ = _site_image(cam, pose, site, rng, s=site.geo.get("s1", 1.0))
    seg = float(np.hypot(*(c1 - c0)))
    if site.kind == "segment":                                      # s0..s1 covers part of the segment
        seg /= max(1e-6, site.geo.get("s1", 1.0) - site.geo.get("s0", 0.0))
    return seg


# Rectangle settings fitted to the real sample's training folds (docs/twin.md): binomial rates of
# the positives and negatives per image, the positives' opening margin over the part (px) and plate
# length median (px), their angle (deg) and centre (px) spread, the negatives' opening and plate
# medians (px) and the shares of the five kinds (rotated, narrow, off, edge, askew).
# ``neg_margin`` (generator 3): the negatives' plates reach this far (px) past the part (generator 2
# used ``pos_margin``, and its negatives' plates came out too long: w/h median 0.56 against 0.67).
# ``pos_margin`` is 8-27 px in generator 3 (generator 2: 6-24): SHAPE_FIT's lower objects have
# narrower silhouettes, and the narrower openings made shape alone too weak a cue (docs/twin.md).
# Generator 6: with the larger parts, ``pos_margin`` 8-27 -> 6-24 px, ``pos_plate`` 27 -> 30 px and
# ``neg_margin`` 4-20 -> 0-10 px bring the openings, plates and aspects back to the real medians
# (positive aspect 1.67 against 1.40 before, 1.42 after, on a 150-image twin).
# Generator 7 (docs/twin.md, "Generator 7"): the real sample's annotators drew in proportion. The log
# opening and log plate length correlate (0.49 in positives, 0.26 in negatives; generator 6: -0.01 and
# 0.07), so a positive's plates scale with its opening (``pos_plate_slope``), a negative's opening with
# its plates (``neg_opening_slope``), and a positive's opening with its part (``pos_scale``; log sd of
# the openings 0.42 against 0.48 real, generator 6 0.32), past it by ``pos_margin`` (thin parts: the real
# marker positives open 25.1 px, their negatives 17.1 px). Short segment sites keep plates of at least
# ``pos_plate_min`` px (real 10th percentile 16.8 px; generator 6 11.4), a negative's plates stay under
# ``neg_plate_max`` px (real 90th percentile 43.8; generator 6 59.5) and their median ``neg_plate``
# rose 22 -> 27 px. On 300 images the classes' aspect overlap fell from 0.41 to 0.30 (real 0.31).
# Generator 8: ``pos_centre_sd`` 7 -> 10 px, the spread of a positive's centre about its site. Shape
# alone does not see where a rectangle lies; the features do, and with 7 px logistic regression on
# them scored 3.95 points above the real sample (docs/twin.md, "Generator 8").
# Generator 9: a positive whose centre lies within ``pos_min_sep`` px of another positive's is redrawn.
# The real sample's annotators drew no two positives of an image within 5 px of each other and 1.4% of
# them within 10 px (10th percentile of the distance to the nearest other positive 12.9 px, median
# 18.2); generator 8, drawing each centre independently, put 34% within 5 px and 62% within 10
# (median 7.5), so its positives covered less of the object (docs/twin.md, "Generator 9"). The
# redraws need ``pos_tries`` draws per image (100 before), or images average 3.56 positives (real 4.84).
# ``pos_on_p`` (0: off, and then no random draw, so generator 10's files are unchanged): the share of
# positive draws on a flat-topped ("rect") part at least ``pos_on_min_px`` wide that open
# ``pos_on_scale`` times the part's silhouette, no margin, and keep their plates wherever they land, as
# the real sample's annotators drew 22% of its positives (plates mostly on the object as the background
# image shows it; generator 10: none). Trial C of docs/twin.md, "Generator 11 trials", set it to 0.8 with
# the "off" negatives' share 0.10 -> 0.02: the Jiang-style row came within 3 points of the sample, but
# sae-reg and bnsae+bnsae fell 4.5 and 6.5 points below it, so it stayed off (generators 10-15).
# Generator 13 (docs/twin.md, "Generator 13: negatives drawn on the object"): the real sample's
# annotators drew 97.7% of their negatives with the middle third on the object (background image; the
# training folds' 5th percentile of that share 0.17-0.29), generator 12 80%: a negative of any kind but
# "off" is now kept only with over ``neg_middle_on`` of its middle third on the rendered object, and the
# "off" kind is 0.02 of the draws (the folds' 0.7-2.9% of negatives off the object; rotated 0.30 -> 0.33,
# askew 0.30 -> 0.35). ``pos_plate`` 30 -> 27.5 px: with fewer bulbs (short plates on their bases) the
# positives' plate median rose to 28.0 px (+16% against the sample's 24.2).
# Generator 16 (docs/twin.md, "Generator 16: tall boxes, plates on their sides"): ``pos_on_p`` 0.25 only
# on parts whose top stands at least ``pos_on_min_z`` (m) above the table (0: any height, generators 11
# trials) and whose silhouette is at least ``pos_on_min_px`` wide (25 px before): the tall boxes' tops;
# ``pos_on_wall_p`` (None: ``pos_on_p``) the share on a shoe's collar wall, 0.9. The real sample's boxes
# and shoes hold 44% of its positives and 78% of those with their plates on the object (each 0.38); a
# tall part's sides, which the camera sees, are on the background-image object, and a positive across
# its top, plates on them, does not look like a negative there as it does on a low slab (generator 11's
# trial C, generator 14's e1).
# Generator 17 (docs/twin.md, "Generator 17: plates on the object, object by object"): generator 16's
# boxes had their plates on them for 0.56 of their positives (the sample's 0.38, its folds 0.32-0.44) and
# its shoes 0.19 (0.385; 0.33-0.44), whose body (15-19 mm high) never drew across its top. ``pos_on_p``
# 0.15 on tops from ``pos_on_min_z`` = 14 mm (shoes' bodies and decks of cards now too), a family's own
# share in ``pos_on_family`` ({}: ``pos_on_p`` for all; shoe 0.45: a tall box's ordinary draws are the
# ones the plate-end rule turns away, so a box keeps more of its draws across than it makes, a shoe's
# body does not); the collar wall takes ``pos_wall_weight`` = 0.25 times a body's share of a shoe's
# draws (generators 1-16: 0.5), every one across it (``pos_on_wall_p`` 1); and ``pos_on_span`` (False:
# generators 11-16) opens such a draw about the narrower of the part's outline and the silhouette as
# rendered through its centre (``_mask_span``; a few per cent narrower on boxes).
RECT_FIT = dict(pos_p=0.47, neg_p=0.37, pos_scale=(1.0, 1.35), pos_margin=(8.0, 18.0), pos_plate=27.5,
                pos_plate_slope=0.6, pos_plate_sd=0.3, pos_plate_min=16.0, pos_angle_sd=18.0, pos_centre_sd=10.0,
                pos_min_sep=12.0, pos_tries=400,
                neg_opening=21.0, neg_opening_slope=0.2, neg_plate=27.0, neg_plate_max=46.0, neg_margin=(0.0, 10.0),
                neg_kinds=(0.33, 0.15, 0.02, 0.15, 0.35), neg_middle_on=0.25,
                pos_on_p=0.15, pos_on_scale=(0.85, 1.0), pos_on_min_px=10.0, pos_on_min_z=0.014, pos_on_wall_p=1.0,
                pos_on_span=True, pos_wall_weight=0.25, pos_on_family={"shoe": 0.45}, pos_plates_max=0.2)
# reference sizes (px) of the two slopes: a positive of opening pos_opening has plates of median pos_plate,
# a negative with plates neg_plate an opening of median neg_opening (near the real sample's medians)
RECT_REF = dict(pos_opening=36.0, neg_plate=32.0)


def _plate_length(rng, median, sd=0.3):
    return float(np.clip(median * math.exp(sd * rng.standard_normal()), 10, 60))


def _negative_plates(rng, floor: float) -> float:
    """A negative's plate length (px): a ``neg_plate`` draw, at least ``floor``, at most ``neg_plate_max``."""
    return min(max(floor, _plate_length(rng, RECT_FIT["neg_plate"])), RECT_FIT["neg_plate_max"])


def grasp_rectangles(scene: dict, obj: ObjectSpec, pose, mask: np.ndarray, rng):
    """Positive and negative rectangles ((P,4,2), (Q,4,2)) labelled from the scene geometry."""
    cam = scene["cam"]
    n_pos = 2 + int(rng.binomial(6, RECT_FIT["pos_p"]))
    n_neg = 1 + int(rng.binomial(5, RECT_FIT["neg_p"]))
    psites = [s for s in obj.sites if s.positive]
    pw = np.array([1.0 if s.kind != "wall" else RECT_FIT["pos_wall_weight"] for s in psites])
    if not pw.sum() > 0:
        raise ValueError(f"{obj.name} (object {obj.object_id}): its only positive site is a collar wall and "
                         f"RECT_FIT['pos_wall_weight'] is {RECT_FIT['pos_wall_weight']}: no positive can be drawn")
    pw = pw / pw.sum()
    pos: list[np.ndarray] = []
    centres: list[np.ndarray] = []                                  # the positives' centres
    # projected plate stretch of each segment site: fixed for the pose, and drawing nothing from rng
    lengths = {id(s): _site_length_px(cam, pose, s) for s in psites if s.kind == "segment"}
    tries = 0
    while len(pos) < n_pos and tries < RECT_FIT["pos_tries"]:
        tries += 1
        site = psites[int(rng.choice(len(psites), p=pw))]
        cc, th, part_px = _site_image(cam, pose, site, rng)
        # on a tall flat-topped part (a tall box, a shoe's collar wall) annotators also drew the opening
        # across the part's top, its plates on the sides around it (``pos_on_p``, ``pos_on_wall_p``)
        p_on = RECT_FIT["pos_on_family"].get(obj.family, RECT_FIT["pos_on_p"]) \
            if site.kind != "wall" or RECT_FIT["pos_on_wall_p"] is None else RECT_FIT["pos_on_wall_p"]
        on_faces = (p_on > 0 and site.section == "rect"                              # 0: no draw at all
                    and part_px >= RECT_FIT["pos_on_min_px"] and site.ztop >= RECT_FIT["pos_on_min_z"]
                    and rng.random() < p_on)
        if on_faces:
            if RECT_FIT["pos_on_span"]:                              # the silhouette as rendered
                part_px = min(part_px, _mask_span(mask, cc, th)) or part_px
            w = part_px * rng.uniform(*RECT_FIT["pos_on_scale"])
        else:
            w = part_px * rng.uniform(*RECT_FIT["pos_scale"]) + rng.uniform(*RECT_FIT["pos_margin"])
        grow = (w / RECT_REF["pos_opening"]) ** RECT_FIT["pos_plate_slope"]      # drawn in proportion
        h = _plate_length(rng, RECT_FIT["pos_plate"] * grow, RECT_FIT["pos_plate_sd"])
        if site.kind == "segment":                                  # short parts (bulb base, neck): short plates
            h = min(h, max(RECT_FIT["pos_plate_min"], lengths[id(site)] * rng.uniform(0.6, 1.0)))
        th += math.radians(rng.normal(0, RECT_FIT["pos_angle_sd"]))      # annotators' spread
        cc = cc + rng.normal(0, RECT_FIT["pos_centre_sd"], 2)
        flip = rng.random() < 0.45
        if any(np.hypot(*(q - cc)) < RECT_FIT["pos_min_sep"] for q in centres):
            continue                                                  # the same grasp drawn twice
        r = rect_from_params(cc[0], cc[1], th, w, h, flip)
        if not _inside(r):
            continue
        plates = max(_plate_ends(mask, r))
        middle = _zone_fraction(mask, r, 0.35, 0.65)
        if site.kind == "wall":                                      # one plate goes inside the shoe
            plates = min(_plate_ends(mask, r))
        if (on_faces or plates < RECT_FIT["pos_plates_max"]) and middle > 0.25:
            pos.append(r)
            centres.append(r.mean(0))
    neg: list[np.ndarray] = []
    tries = 0
    kinds = ["rotated", "narrow", "off", "edge", "askew"]
    kp = np.asarray(RECT_FIT["neg_kinds"])
    while len(neg) < n_neg and tries < 80:
        tries += 1
        kind = kinds[int(rng.choice(len(kinds), p=kp))]
        site = obj.sites[int(rng.integers(len(obj.sites)))]
        cc, th, part_px = _site_image(cam, pose, site, rng, s=rng.uniform(0.05, 0.95))
        # Cornell's annotators drew negatives with a short opening and long plates (real sample:
        # w/h median 0.67 against 1.4 for positives): a positive-sized rectangle turned across the part
        h = _negative_plates(rng, part_px + rng.uniform(*RECT_FIT["neg_margin"]))
        w = _plate_length(rng, RECT_FIT["neg_opening"] * (h / RECT_REF["neg_plate"]) ** RECT_FIT["neg_opening_slope"])
        flip = rng.random() < 0.45
        if kind == "rotated":                                        # closing along the part: plates on it
            th += math.radians(90 + rng.normal(0, 12))
            r = rect_from_params(cc[0], cc[1], th, w, h, flip)
            ok = max(_plate_ends(mask, r)) > 0.3
        elif kind == "askew":                                        # across the part at a wrong angle
            th += math.radians(rng.uniform(15, 40)) * (1 if rng.random() < 0.5 else -1)
            r = rect_from_params(cc[0], cc[1], th, w, h, flip)
            ok = max(_plate_ends(mask, r)) > 0.3
        elif kind == "narrow":
            if part_px < 20:
                continue
            w = part_px * rng.uniform(0.4, 0.8)
            h = _negative_plates(rng, h)
            th += math.radians(rng.normal(0, 8))
            r = rect_from_params(cc[0], cc[1], th, w, h, flip)
            ok = min(_plate_ends(mask, r)) > 0.5
        elif kind == "off":
            ocx, ocy = cam.project(np.array([pose[0], pose[1], 0.0]))
            rad_px = FOCAL * obj.radius / float(np.linalg.norm(np.array([pose[0], pose[1], 0]) - cam.origin))
            a = rng.uniform(0, 2 * math.pi)
            dist = rad_px * rng.uniform(0.6, 1.3) + rng.uniform(5, 35)
            r = rect_from_params(ocx + dist * math.cos(a), ocy + dist * math.sin(a), rng.uniform(0, math.pi), w, h, flip)
            ok = _zone_fraction(mask, r, 0.0, 1.0, 9) < 0.03
        else:                                                        # edge: one plate on the part
            off = (w / 2) * rng.uniform(0.75, 1.05) * (1 if rng.random() < 0.5 else -1)
            cc = cc + off * np.array([math.cos(th), math.sin(th)])
            th += math.radians(rng.normal(0, 6))
            r = rect_from_params(cc[0], cc[1], th, w, h, flip)
            ok = max(_plate_ends(mask, r)) > 0.3
        if ok and kind != "off" and RECT_FIT["neg_middle_on"] > 0:    # drawn on the object: its middle on it
            ok = _zone_fraction(mask, r, 1 / 3, 2 / 3) > RECT_FIT["neg_middle_on"]
        if ok and _inside(r):
            neg.append(r)
    P = np.array(pos).reshape(-1, 4, 2)
    Q = np.array(neg).reshape(-1, 4, 2)
    return P, Q


# =========================================================================== files
def _fmt_num(v: float) -> str:
    s = f"{v:.3f}".rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


def format_rectangles(rects: np.ndarray, crlf: bool = False) -> str:
    """Cornell's cpos/cneg text: 4 lines ``x y`` per rectangle, a trailing space on
    the first three (as the original files), NaN written as ``NaN``."""
    lines = []
    for r in rects:
        for k in range(4):
            x, y = r[k]
            xs = "NaN" if math.isnan(x) else _fmt_num(x)
            ys = "NaN" if math.isnan(y) else _fmt_num(y)
            lines.append(f"{xs} {ys}" + (" " if k < 3 else ""))
    if not lines:
        return ""
    nl = "\r\n" if crlf else "\n"
    return nl.join(lines) + nl


def _write_bytes(path: Path, data: bytes) -> None:
    with open(path, "wb") as fh:
        fh.write(data)


def _png_bytes(rgb: np.ndarray) -> bytes:
    """8-bit RGB PNG; OpenCV's encoder with Huffman-only zlib is about 2x faster than
    Pillow's at a similar size (~420 kB, as the real files)."""
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]),
                           [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def _write_tiff(path: Path, depth: np.ndarray) -> None:
    tifffile.imwrite(path, depth.astype(np.float32), photometric="minisblack", metadata=None)


def write_background(out: Path, seed: int, bg: int) -> None:
    scene = background_scene(seed, bg)
    rng = np.random.default_rng([seed, 6_000_000 + bg])
    rgb = scene["rgb"] * rng.uniform(0.97, 1.03) * np.asarray(COLOUR_FIT["white_balance"], dtype=np.float32)
    _write_bytes(out / "backgrounds" / f"pcdb{bg:04d}r.png", _png_bytes(_camera(rgb, _normals(seed, rng, rgb.shape))))


def write_image(out: Path, seed: int, plan: ImagePlan) -> dict:
    """Render one image and write its files; return what z.txt and the manifest need."""
    res = render_image(seed, plan)
    folder = out / image_folder(plan.image_id)
    stem = f"pcd{plan.image_id:04d}"
    _write_bytes(folder / f"{stem}r.png", _png_bytes(res["rgb"]))
    _write_tiff(folder / f"{stem}d.tiff", res["depth"])
    pos, neg = res["pos"], res["neg"]
    nan_rects = 0
    if "nan_rect" in plan.quirks:                                    # an unusable, NaN-vertex rectangle
        bad = pos[:1].copy() if len(pos) else rect_from_params(320, 240, 0, 30, 20)[None]
        bad[0, 2:] = np.nan
        pos = np.concatenate([pos, bad])
        nan_rects = 1
    if "empty_cneg" in plan.quirks:
        neg = neg[:0]
    crlf = "crlf" in plan.quirks
    _write_bytes(folder / f"{stem}cpos.txt", format_rectangles(pos, crlf).encode())
    _write_bytes(folder / f"{stem}cneg.txt", format_rectangles(neg, crlf).encode())
    if plan.pointcloud:
        xyz, index = res["cloud"]
        _write_bytes(folder / f"{stem}.txt", format_pcd(xyz, index, decimals=3).encode())
    return dict(image_id=plan.image_id, positive=int(len(pos) - nan_rects), negative=int(len(neg)),
                nan=nan_rects, z_lines=int(len(pos) + len(neg)))


def _init_worker():
    cv2.setNumThreads(1)


def _worker(args):
    kind, out, seed, item = args
    if kind == "bg":
        write_background(Path(out), seed, item)
        return None
    return write_image(Path(out), seed, item)


def write_synthetic_dataset(out, images: int = 885, seed: int = 0, pointclouds: int = 40,
                            backgrounds: int = 11, progress: bool = True, workers: int | None = None,
                            overwrite: bool = False) -> Path:
    """Write a complete Cornell-format synthetic dataset at ``out`` and return its path.

    Generated in ``out.parent/.<name>.partial-XXXX`` and renamed to ``out`` when
    complete (``SYNTH_COMPLETE.json`` written last, before the rename). ``out``
    must not exist unless ``overwrite`` (then it is replaced). ``workers``
    processes (default: 1 below 40 images, else up to 2) render images in
    parallel; the output does not depend on it.
    """
    out = Path(out).expanduser().absolute()
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} exists (pass overwrite=True to replace it)")
    out.parent.mkdir(parents=True, exist_ok=True)
    plan = make_plan(images, seed, pointclouds, backgrounds)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        for folder in sorted({image_folder(p.image_id) for p in plan}) + ["backgrounds"]:
            (tmp / folder).mkdir()
        tasks = [("bg", str(tmp), seed, b) for b in background_ids(backgrounds)]
        tasks += [("img", str(tmp), seed, p) for p in plan]
        if workers is None:                                         # a pool only pays off for larger sets
            workers = 1 if images < 40 else min(2, os.cpu_count() or 1)
        results = []
        bar = None
        if progress:
            bar = tqdm(total=len(tasks), desc="synthetic Cornell", unit="file set")
        if workers <= 1:
            for t in tasks:
                results.append(_worker(t))
                if bar is not None:
                    bar.update()
        else:
            ctx = mp.get_context("spawn")
            with ctx.Pool(workers, initializer=_init_worker) as pool:
                # images of one background in one chunk keep the per-process scene cache warm
                for r in pool.imap(_worker, tasks, chunksize=4):
                    results.append(r)
                    if bar is not None:
                        bar.update()
        if bar is not None:
            bar.close()
        by_id = {r["image_id"]: r for r in results if r is not None}
        zl = []
        for p in plan:
            line = f"{p.image_id:04d} {p.object_id} {p.object_name} pcdb_{p.background:04d}\n"
            zl.append(line * by_id[p.image_id]["z_lines"])
        _write_bytes(tmp / "z.txt", "".join(zl).encode())
        manifest = dict(
            generator="bnsae.data.synth", generator_version=GENERATOR_VERSION,
            config=dict(images=images, seed=seed, pointclouds=pointclouds, backgrounds=backgrounds),
            counts=dict(images=len(plan), positive=sum(r["positive"] for r in by_id.values()),
                        negative=sum(r["negative"] for r in by_id.values()),
                        nan_rectangles=sum(r["nan"] for r in by_id.values()),
                        objects=len({p.object_id for p in plan}),
                        point_clouds=sum(p.pointcloud for p in plan), backgrounds=backgrounds),
            quirks={q: [p.image_id for p in plan if q in p.quirks] for q in QUIRK_RATES},
            point_cloud_ids=[p.image_id for p in plan if p.pointcloud],
            objects={str(p.object_id): [p.family, p.object_name] for p in plan},
            paper_objects={k: list(v) for k, v in PAPER_OBJECTS.items()},
        )
        _write_bytes(tmp / MARKER, (json.dumps(manifest, indent=1, sort_keys=True) + "\n").encode())
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            os.replace(out, old / "x")
            shutil.rmtree(old, ignore_errors=True)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def is_complete(root, cfg=None) -> bool:
    """True when ``root`` holds a finished synthetic dataset (for ``cfg``, if given)."""
    marker = Path(root) / MARKER
    if not marker.is_file():
        return False
    if cfg is None:
        return True
    try:
        m = json.loads(marker.read_text())
    except (OSError, ValueError):
        return False
    want = dict(images=cfg.images, seed=cfg.seed, pointclouds=cfg.pointclouds, backgrounds=cfg.backgrounds)
    return m.get("config") == want and m.get("generator_version") == GENERATOR_VERSION


def ensure_synthetic(root, cfg, progress: bool = True) -> Path:
    """Generate the synthetic dataset for ``cfg`` (a :class:`~bnsae.config.SynthConfig`) at
    ``root`` unless it already holds it (its ``SYNTH_COMPLETE.json`` matches).

    A root holding another synthetic set (marker with a different config) is
    replaced; a non-empty folder without a marker is never touched (error).
    """
    root = Path(root).expanduser().absolute()
    if is_complete(root, cfg):
        return root
    overwrite = False
    if root.exists():
        if (root / MARKER).is_file():
            overwrite = True
        elif root.is_dir() and not any(root.iterdir()):
            root.rmdir()
        else:
            raise FileExistsError(f"{root} exists and is not a synthetic dataset (no {MARKER}); "
                                  f"refusing to overwrite it")
    try:
        return write_synthetic_dataset(root, images=cfg.images, seed=cfg.seed, pointclouds=cfg.pointclouds,
                                       backgrounds=cfg.backgrounds, progress=progress, overwrite=overwrite)
    except FileExistsError:
        if is_complete(root, cfg):                                   # another process finished first
            return root
        raise
