"""The synthetic Cornell twin: a Cornell-format dataset rendered from simple 3-D tabletop scenes,
calibrated against the real 61-image sample (docs/twin.md; docs/method.md s.2 for the formats).

Package map, in the order an image is made:

* :mod:`.config`: every setting, one frozen dataclass per concern composed into :class:`TwinConfig`
  (``scene``, ``shapes``, ``colour``, ``pose``, ``camera``, ``depth``, ``rects``, ``quirks``), each
  field beside the measurement or physical fact its value comes from.
* :mod:`.plan`: Cornell's ids and folders; which object, background, point cloud and quirks each
  image gets.
* :mod:`.geometry`: the Kinect-like pinhole camera (640 x 480, f = 525 px, 7.5 cm projector baseline).
* :mod:`.scene`: one background's empty scene: camera pose, the white table, board, floor, wall, lamp.
* :mod:`.shapes`, :mod:`.families`, :mod:`.colours`: objects as analytic height fields (parts and
  grasp sites), the nine families named after Cornell's objects, their colours.
* :mod:`.sensor`: the colour camera (Bayer mosaic) and the Kinect depth (correlation window,
  axial noise, disparity steps, holes).
* :mod:`.rects`: grasp rectangles labelled from the geometry, as Cornell's annotators drew them.
* :mod:`.render`: one image: pose, ray-marching, shading, both sensors, rectangles.
* :mod:`.files`, :mod:`.dataset`: Cornell's file formats and quirks; the whole root (process pool,
  z.txt, the ``SYNTH_COMPLETE.json`` marker, atomic rename), the cache check.

Change one setting with :func:`dataclasses.replace`::

    from dataclasses import replace
    from bnsae.data.twin import TwinConfig, write_synthetic_dataset
    cfg = TwinConfig()
    cfg = replace(cfg, rects=replace(cfg.rects, pos_on_p=0.30))
    write_synthetic_dataset("data/twin-pos-on-0.30", images=150, config=cfg)
"""
from .config import (CameraConfig, ColourConfig, DepthConfig, PoseConfig, QuirkConfig, RectConfig, SceneConfig,
                     ShapeConfig, TwinConfig)
from .dataset import MARKER, TWIN_VERSION, ensure_synthetic, is_complete, write_synthetic_dataset
from .files import format_rectangles
from .plan import ImagePlan, image_folder, image_ids, make_plan

__all__ = ["CameraConfig", "ColourConfig", "DepthConfig", "PoseConfig", "QuirkConfig", "RectConfig", "SceneConfig",
           "ShapeConfig", "TwinConfig", "MARKER", "TWIN_VERSION", "ensure_synthetic", "is_complete",
           "write_synthetic_dataset", "format_rectangles", "ImagePlan", "image_folder", "image_ids", "make_plan"]
