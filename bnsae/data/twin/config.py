"""Every setting of the twin: one frozen dataclass per concern, composed into :class:`TwinConfig`.

Each field carries the source of its value beside it: the measurement on the real 61-image sample
(``../shared/cornell``) it was calibrated to, named by its calibration row or statistic
(:mod:`bnsae.experiments.calibration`, docs/twin.md), or a physical fact. Change one knob with
:func:`dataclasses.replace`::

    cfg = TwinConfig()
    cfg = replace(cfg, rects=replace(cfg.rects, pos_on_p=0.30))
    write_synthetic_dataset(out, images=150, config=cfg)

Mappings are tuples of ``(key, value)`` pairs, so that every config is hashable (the scene and
object caches are keyed by it) and equal configs write equal bytes.
"""
from __future__ import annotations

from dataclasses import dataclass, field

Range = tuple[float, float]


@dataclass(frozen=True)
class SceneConfig:
    """The table, the board behind it and the lamp (docs/twin.md, "Scene, camera and table")."""
    # far table edge behind the image centre's table point (m): the real depth images' far edge, where
    # the upright board stands, lies at rows 120-134 across the middle columns
    far: Range = (0.57, 0.66)
    # half the table's width (m): the real table fills Lenz's 100 px search frame (93% of it within
    # 1 cm of the fitted table surface), so its sides never show in the frame
    half_width: Range = (0.75, 1.0)
    # share of backgrounds with the upright board: every real background has it
    board: float = 1.0
    # where the board ends, right of the table's centre (m): the real board ends near column 440
    board_right: Range = (0.25, 0.6)
    # the lamp's level (8-bit units): the real backgrounds' median Y 0.83 in Lenz's YUV
    # (calibration.table_colour of each of the 11 background files)
    light: Range = (215.0, 240.0)
    # table albedos (R, G, B factors): every real background is the same white table, median (Y, U, V)
    # of its inner frame (0.83, -0.107, 0.028), Y spread 0.03; these whites, under the lamp and the
    # camera's white balance, give (0.81, -0.103, 0.037)
    table_palette: tuple = ((0.99, 1.04, 1.00), (0.95, 1.00, 0.97), (1.02, 1.07, 1.03), (0.93, 0.98, 0.95))
    # common brightness factor of a table and the per-channel one: the real backgrounds' U spans only
    # -0.109 to -0.102 over the 11 files
    table_gain: Range = (0.95, 1.03)
    table_tint: Range = (0.99, 1.01)


@dataclass(frozen=True)
class ShapeConfig:
    """Which objects, how many images each, and their size (docs/twin.md, "Object families")."""
    # images per object, (images, objects): Cornell's z.txt names 282 objects on its 1035 images,
    # 14 in 1 image, 11 in 2, 30 in 3, 226 in 4, 1 in 5 (mean 3.67; the paper's 885 show 240)
    images_per_object: tuple = ((1, 14), (2, 11), (3, 30), (4, 226), (5, 1))
    # families and the Cornell object names each stands for (Table II names first; a name listed
    # twice is drawn twice as often). "flat": Cornell's sunglasses (8 of the 282 objects) and
    # scissors (9), lower than the depth mask's 8 mm: the real depth mask misses 7 of 61 images,
    # all sunglasses or markers
    families: tuple = (
        ("bar", ("Marker", "Flashlight", "Rolling_Pin", "Marker")),
        ("curved", ("Banana",)),
        ("shovel", ("Shovel", "Spatula", "Large_Spoon")),
        ("brush", ("Brush", "Hair_Brush", "Brush")),
        ("box", ("Box", "Remote_Controller", "Deck_of_Cards")),
        ("bottle", ("Bottle", "Spices_Bottle", "Aluminum_Can")),
        ("bulb", ("Light_Bulb",)),
        ("shoe", ("Shoe",)),
        ("flat", ("Sun_Glasses", "Scissors")),
    )
    # share of a family's turns in the rotation it keeps (absent: 1): Light_Bulb is on 6 of Cornell's
    # 1035 images, and white glass on the white table is what the background mask misses most
    family_weights: tuple = (("bulb", 0.25),)
    # power p of a lying tube's superellipse cross-section |x/r|^p + |z/r - 1|^p = 1: Cornell's
    # objects have flat faces; fitted with `height` to the normals and depth feature rows
    section_power: float = 4.0
    # every part's height scale: the depth feature's spread inside positives within its tolerance
    height: float = 0.45
    # every part's footprint scale: the depth-mask object size, 2561 px against the sample's 2322
    footprint: float = 1.35
    # log sd of an object's own size factor exp(size_sd z), z clipped to +-1.5
    size_sd: float = 0.3
    # the Box's height above the table (m, not scaled by `height`; None: drawn as the other boxes'):
    # the real boxes' height above the table inside the background-image object, per image, median
    # 69 mm, 95th percentile 123 mm
    tall_box: Range | None = (0.045, 0.16)
    # a box's height draw (m, before `height`); `tall_box` maps the Box's draw onto its range
    box_height: Range = (0.015, 0.06)

    def family_names(self) -> dict:
        return dict(self.families)


@dataclass(frozen=True)
class ColourConfig:
    """Object colours, printed inks and the camera's white balance (docs/twin.md, "Colours")."""
    # object colours' saturation: the V channel's spread inside positives and the object-table
    # chroma distance rows, with the inks below carrying the spread inside one object
    saturation: Range = (0.06, 0.34)
    # camera white balance on R, G, B: the real V channel is redder, its U channel not bluer
    white_balance: tuple = (1.07, 0.965, 1.0)
    # scale of the blue-yellow opponent axis B - (R + G)/2: an object's median U spreads 0.052 over
    # the real images (background mask), uniform hues gave 0.126
    blue_yellow: float = 0.75
    # share of hues drawn among the warm ones, and their range (turns, red to yellow): the real
    # objects are redder than the table (object-table chroma distance row)
    warm: float = 0.6
    warm_hues: Range = (0.0, 0.17)
    # (share, range) of the saturation draw taken from a vivid or a pale range instead; share 0: off
    # (neither raised the V spread inside positives without pushing the chroma distance past its tolerance)
    vivid: tuple = (0.0, (0.5, 0.9))
    pale: tuple = (0.0, (0.0, 0.08))
    # saturation of a box's printed label and of a bottle's or can's label stripe (None: the object
    # colours' own draw): the real positives' V spread sits inside one object (a box's printing:
    # 0.044 inside one positive on boxes), not between objects' median colours
    label_saturation: Range = (0.5, 1.0)
    stripe_saturation: Range | None = (0.4, 0.9)


@dataclass(frozen=True)
class PoseConfig:
    """Where the object lies on the table (docs/twin.md, "Where the object lies")."""
    # offsets (m) of the object's centre from the table point under the image centre, X right, Y away
    # from the camera: the real rectangles' centres at row 280, column 265 (medians; 10-90%: rows
    # 238-310, columns 222-296), and the table's range gradient under the positives (real 1.94 mm a px)
    x: Range = (-0.178, -0.038)
    y: Range = (-0.331, -0.161)
    # the offsets' law, "triangular" (peaked) or "uniform": the real objects' centre rows have an
    # IQR of 16 px
    law: str = "triangular"
    # share of the footprint's reach toward the camera by which the centre moves away from it: a
    # taller real object reaches up the image, not down (centre row against box height, slope
    # -0.20), and under 2% reach the bottom of the 100 px frame
    near: float = 0.8


@dataclass(frozen=True)
class CameraConfig:
    """The colour camera (docs/twin.md, "A demosaiced colour camera")."""
    # an RGGB Bayer mosaic demosaiced bilinearly (the Kinect v1's colour sensor): the real images' U
    # and V lie 5x and 4x further off their local median at the strongest luminance edges than a
    # smooth camera's; False: blur, then white RGB noise
    bayer: bool = True
    # sensor noise (8-bit levels, on the raw mosaic)
    noise: float = 2.2
    # the optics' Gaussian sigma (px): the edge-fringe row, real 0.113 (training folds 0.109-0.117);
    # 150-image twins give 0.129 at 0.45, 0.110 at 0.5, 0.077 at 0.6
    blur: float = 0.5


@dataclass(frozen=True)
class DepthConfig:
    """The Kinect-like depth sensor (docs/twin.md, "Kinect-like depth")."""
    # axial noise sigma(z) = base + quad (z - z0)^2 (m): Nguyen, Izadi and Lovell, 3DIMPVT 2012
    sigma_base: float = 0.0012
    sigma_quad: float = 0.0019
    sigma_z0: float = 0.4
    # shares of sigma(z) that are white per pixel and spatially smooth: the real tiffs have 0.36 mm
    # pixel-to-pixel noise but 1.05 mm rms about a fitted table
    white: float = 0.09
    smooth: float = 0.24
    # disparity steps per pixel (fitted; the Kinect's own 1/8 px steps are far coarser than the real
    # pixel noise)
    subpixel: float = 64.0
    # share of pixels in IR-dropout hole blotches (inpainted in the tiff): real tiffs hold 17% of
    # their pixels on exactly linear (inpainted) runs
    blob_holes: float = 0.14
    # the correlation window (px): the Kinect's 9 x 9 window (Konolige and Mihelich, "Technical
    # description of Kinect calibration"); the real markers, 10 px wide, read 2.6-3.2 mm high
    window_px: int = 9


@dataclass(frozen=True)
class RectConfig:
    """Grasp rectangles drawn from the scene geometry (docs/twin.md, "Grasp labels")."""
    # per image 2 + Binomial(6, pos_p) positives, 1 + Binomial(5, neg_p) negatives: real 4.84 and 2.87
    pos_p: float = 0.47
    neg_p: float = 0.37
    # a positive's opening: part width x U(pos_scale) + U(pos_margin) px (log sd of the openings
    # 0.42 against 0.48 real; the real marker positives open 25.1 px)
    pos_scale: Range = (1.0, 1.35)
    pos_margin: Range = (8.0, 18.0)
    # a positive's plates: median pos_plate (w / pos_opening_ref)^pos_plate_slope px, log sd
    # pos_plate_sd (the real log opening and log plate length correlate 0.49 in positives; real
    # plate median 24.2 px), at least pos_plate_min on a short part (real 10th percentile 16.8 px)
    pos_plate: float = 27.5
    pos_opening_ref: float = 36.0
    pos_plate_slope: float = 0.6
    pos_plate_sd: float = 0.3
    pos_plate_min: float = 16.0
    # annotators' spread of a positive's angle (deg) and centre (px) about its site; the features see
    # where a rectangle lies (logistic regression row)
    pos_angle_sd: float = 18.0
    pos_centre_sd: float = 10.0
    # no two positives of an image closer (px): the real annotators drew none within 5 px, 1.4%
    # within 10 px (median distance to the nearest 18.2 px); pos_tries draws per image keep the count
    pos_min_sep: float = 12.0
    pos_tries: int = 400
    # a negative's opening: median neg_opening (h / neg_plate_ref)^neg_opening_slope px (the real log
    # opening and log plate correlate 0.26 in negatives); its plates: median neg_plate px, at most
    # neg_plate_max (real 90th percentile 43.8), at least the part's width + U(neg_margin) px
    neg_opening: float = 21.0
    neg_plate_ref: float = 32.0
    neg_opening_slope: float = 0.2
    neg_plate: float = 27.0
    neg_plate_max: float = 46.0
    neg_margin: Range = (0.0, 10.0)
    # shares of the negative kinds (rotated, narrow, off, edge, askew): real negatives off the object
    # 0.7-2.9% over the training folds
    neg_kinds: tuple = (0.33, 0.15, 0.02, 0.15, 0.35)
    # a negative other than "off" is kept with over this share of its middle third on the object: the
    # real annotators drew 97.7% of their negatives with the middle third on it
    neg_middle_on: float = 0.25
    # positives across a part's top, plates on its sides (the plates-on row: real boxes 0.38 of their
    # positives, shoes 0.385): the share of draws on a flat-topped part standing pos_on_min_z (m)
    # high and pos_on_min_px wide, a family's own share in pos_on_family
    pos_on_p: float = 0.15
    pos_on_family: tuple = (("shoe", 0.45),)
    pos_on_min_z: float = 0.014
    pos_on_min_px: float = 10.0
    # such a draw opens U(pos_on_scale) times the part, or the narrower of the part's outline and the
    # silhouette as rendered when pos_on_span (a few per cent narrower on boxes)
    pos_on_scale: Range = (0.85, 1.0)
    pos_on_span: bool = True
    # a shoe's collar wall: its weight among the positive sites (a body's is 1) and the share of its
    # draws across it (None: pos_on_p); the shoes' plates-on row
    pos_wall_weight: float = 0.25
    pos_on_wall_p: float | None = 1.0
    # a positive is kept while each plate end has under this share on the object (at 0.3 the
    # bnsae+bnsae row fell 3.8 points below the sample)
    pos_plates_max: float = 0.2


@dataclass(frozen=True)
class QuirkConfig:
    """Shares of images with the real files' quirks (docs/twin.md, "Cornell file quirks"): a few of
    each, as the originals have, the rates not measured; at least one of each from 10 images up."""
    empty_cneg: float = 0.015       # an empty cneg file
    crlf: float = 0.03              # CRLF line endings
    nan_rect: float = 0.01          # a rectangle with NaN vertices (the loader drops and counts it)


@dataclass(frozen=True)
class TwinConfig:
    """The whole twin: one field per concern."""
    scene: SceneConfig = field(default_factory=SceneConfig)
    shapes: ShapeConfig = field(default_factory=ShapeConfig)
    colour: ColourConfig = field(default_factory=ColourConfig)
    pose: PoseConfig = field(default_factory=PoseConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    depth: DepthConfig = field(default_factory=DepthConfig)
    rects: RectConfig = field(default_factory=RectConfig)
    quirks: QuirkConfig = field(default_factory=QuirkConfig)
