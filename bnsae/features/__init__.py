"""Lenz's 7-channel rectangle features, batched in torch, and training-set whitening.

Implements docs/method.md s.3 (Lenz, Lee & Saxena, IJRR 2015, and their MATLAB release) for
*all* rectangles of a batch of images in one pass. Each step is one function, and the batched
extractor (:func:`~bnsae.features.steps.extract_chunk`) is their composition:

==========  =====================================================================================
Lenz step   function (``default`` preset; module)
==========  =====================================================================================
1 depth     ``depth`` in metres (0 = no data), range or z (``cfg.depth_source``), minus
            :func:`fit_table_surface` with ``cfg.remove_table_plane``; :func:`image_channels` (steps)
2 crop      :func:`crop_grid` + :func:`~bnsae.features.geometry.sample` (geometry): the oriented
            crop grid in a proper-rotation frame (:func:`rect_frames`); :func:`crop_rectangles`
3 outliers  :func:`masked_depth`, :func:`remove_depth_outliers` (two passes, 4 std),
            :func:`fill_holes` (push-pull) (steps)
4 normals   :func:`patch_normals` (MATLAB ``gradient``, mm per image pixel, crop frame) or
            :func:`open3d_normal_image` + :func:`point_cloud_normals` (steps)
5 colour    :func:`rgb_to_yuv` per image (Lenz's constants, Y/255, U/128, V/128), :func:`colour` (steps)
6 resize    keep aspect in :func:`crop_grid` (:func:`crop_blocks`: the rows and columns it fills),
            mip-level prefilter (:class:`Atlas`), :func:`area_average` with ``cfg.oversample > 1``
7 whiten    :func:`casewise_depth_whiten` (per rectangle) + :class:`FeatureWhitener` (whiten)
8 order     ``D, Y, U, V, Nx, Ny, Nz`` blocks of 576, each 24x24 block row-major (:func:`channel_slice`)
9 masks     :func:`scaled_mask`, :func:`network_input`; steps 7-9 as one: :func:`to_network_input`
            (the search: :func:`block_network_input` on a window's crop block, :func:`map_window_blocks`)
==========  =====================================================================================

The ``lenz`` preset (``cfg.preset``, docs/features.md) runs steps 2-6 as Lenz's MATLAB code
does (:mod:`bnsae.features.lenz`) through the same entry points; steps 1 and 7-9 are shared.

Modules: :mod:`~bnsae.features.geometry` (crop frame, crop grid, atlas),
:mod:`~bnsae.features.steps` (steps 1-6), :mod:`~bnsae.features.lenz` (the ``lenz`` preset),
:mod:`~bnsae.features.extract` (entry points, chunks, threads), :mod:`~bnsae.features.whiten`
(steps 7-9), :mod:`~bnsae.features.symmetries` (vertex orders, mirrors),
:mod:`~bnsae.features.dataset` (:func:`dataset_features`, its cache). Why each step is done this
way and what was measured: docs/features.md and docs/decisions.md ("Features: one path").
"""
from ..config import CHANNELS
from .dataset import _compute_dataset  # noqa: F401  (dataset_features calls it through here; a test replaces it)
from .dataset import FeatureSet, dataset_features, rectangles_features
from .extract import (RawFeatures, image_block_inputs, image_raw_features, image_rectangle_features,
                      image_symmetric_inputs, map_symmetric_inputs, map_window_blocks,
                      raw_rectangle_features)
from .geometry import Atlas, crop_blocks, crop_grid, crop_rectangles, rect_frames
from .steps import (YUV_MATRIX, YUV_SCALE, area_average, colour, extract_chunk, fill_holes, fit_table_surface,
                    image_channels, masked_depth, open3d_normal_image, patch_normals, point_cloud_normals,
                    remove_depth_outliers, rgb_to_yuv)
from .symmetries import HALF_TURN, PATCH_SYMMETRIES, VERTEX_ORDERS, flip_features, transform_patch
from .whiten import (FeatureWhitener, binarize, block_columns, block_network_input, casewise_block_whiten,
                     casewise_depth_whiten, channel_slice, network_input, prepare_inputs, scaled_mask,
                     to_network_input)

__all__ = [
    "CHANNELS", "YUV_MATRIX", "YUV_SCALE",
    # steps 1-6 and the extractor
    "rect_frames", "crop_grid", "crop_blocks", "crop_rectangles", "Atlas", "fit_table_surface", "rgb_to_yuv",
    "open3d_normal_image", "image_channels", "masked_depth", "remove_depth_outliers", "fill_holes",
    "patch_normals", "point_cloud_normals", "colour", "area_average", "extract_chunk",
    "RawFeatures", "raw_rectangle_features", "image_raw_features",
    # steps 7-9
    "channel_slice", "binarize", "casewise_depth_whiten", "FeatureWhitener", "scaled_mask", "network_input",
    "to_network_input", "block_columns", "block_network_input", "casewise_block_whiten", "prepare_inputs",
    "image_rectangle_features", "image_block_inputs", "map_window_blocks", "image_symmetric_inputs",
    "map_symmetric_inputs",
    # datasets, symmetries
    "FeatureSet", "dataset_features", "rectangles_features",
    "VERTEX_ORDERS", "HALF_TURN", "flip_features", "PATCH_SYMMETRIES", "transform_patch",
]
