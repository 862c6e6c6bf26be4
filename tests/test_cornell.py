"""The Cornell reader: real-sample counts, quirks, rectangle geometry, error paths."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from bnsae.data.cornell import (CornellFormatError, load_dataset, read_rectangles, rect_params,
                                rects_from_params)


# ---------------------------------------------------------------- real sample
@pytest.mark.real_data
def test_real_sample_counts(real_ds):
    r = real_ds.report
    assert (r.images, r.objects, r.positive, r.negative) == (61, 16, 295, 175)
    assert r.dropped_nan == 2 and r.empty_files == 1 and r.no_depth == 0
    assert any("pcd0132cpos.txt" in d and "NaN" in d for d in r.details)
    n_lines = sum(1 for ln in open(real_ds.record(132).pos_path) if ln.strip())
    assert len(real_ds.record(132).pos) == n_lines // 4 - 2
    assert len(real_ds.record(154).neg) == 0
    assert real_ds.all_rects().shape == (470, 4, 2)
    table = real_ds.rectangles()
    assert len(table) == 470 and table.label.sum() == 295
    assert all(rec.background_path is not None for rec in real_ds.records)


@pytest.mark.real_data
def test_real_sample_pixels(real_ds):
    rec = real_ds.records[0]
    rgb, depth = real_ds.load_rgb(rec), real_ds.load_depth(rec)
    assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    # range in metres: the oblique view puts the table between ~0.75 and ~2.04 m
    assert 0.5 < np.median(depth) < 2.5
    assert real_ds.load_points(rec) is None
    with pytest.raises(CornellFormatError, match="point cloud"):
        real_ds.load_depth(rec, source="z")


@pytest.mark.real_data
def test_real_positive_shape(real_ds):
    """p1->p2 is the longer side of positives (the opening), docs/method.md s.2."""
    pos = np.concatenate([r.pos for r in real_ds.records])
    _, _, _, w, h = rect_params(pos)
    assert 30 < np.median(w) < 45 and 18 < np.median(h) < 30


# ---------------------------------------------------------------- geometry
def test_rectangle_geometry_is_bnsae_rectangles():
    """The reader's rectangle geometry is :mod:`bnsae.rectangles` (tests/test_rectangles.py)."""
    from bnsae import rectangles
    assert rect_params is rectangles.rect_params and rects_from_params is rectangles.rects_from_params


# ---------------------------------------------------------------- rectangle files
def test_rectangle_file_quirks(tmp_path):
    f = tmp_path / "pcd0001cpos.txt"
    f.write_bytes(b"1 2 \r\n3 4\r\n5 6 \r\n7 8\r\n\r\nNaN NaN\r\n1 1\r\n2 2\r\n3 3\r\n")
    rects, nan = read_rectangles(f)
    assert rects.shape == (1, 4, 2) and nan == 1
    assert rects[0, 3].tolist() == [7, 8]


@pytest.mark.parametrize("body,msg", [("1 2\n3 4\n5 6\n", "not a multiple of 4"),
                                      ("1 2\n3 x\n5 6\n7 8\n", "non-numeric"),
                                      ("1 2 3\n", "expected 2 numbers")])
def test_rectangle_file_errors(tmp_path, body, msg):
    f = tmp_path / "pcd0001cneg.txt"
    f.write_text(body)
    with pytest.raises(CornellFormatError, match=msg) as e:
        read_rectangles(f)
    assert str(f) in str(e.value)


# ---------------------------------------------------------------- dataset-level errors
def _mini_root(tmp_path, real_root, ids=(100, 101)):
    root = tmp_path / "root"
    (root / "01").mkdir(parents=True)
    for i in ids:
        for suffix in ("r.png", "d.tiff", "cpos.txt", "cneg.txt"):
            shutil.copy(real_root / "01" / f"pcd{i:04d}{suffix}", root / "01")
    return root


def test_root_errors(tmp_path):
    with pytest.raises(CornellFormatError, match="does not exist"):
        load_dataset(tmp_path / "nope")
    (tmp_path / "file.txt").write_text("x")
    with pytest.raises(CornellFormatError, match="is a file"):
        load_dataset(tmp_path / "file.txt")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CornellFormatError, match="no Cornell images"):
        load_dataset(tmp_path / "empty")


@pytest.mark.real_data
def test_flat_root_and_missing_depth(tmp_path, real_root):
    root = _mini_root(tmp_path, real_root)
    for p in (root / "01").iterdir():
        p.rename(root / p.name)                    # files directly in the root
    (root / "pcd0101d.tiff").unlink()
    ds = load_dataset(root)
    assert ds.report.images == 2 and ds.report.no_depth == 1
    assert ds.load_depth(ds.record(101)) is None
    assert ds.record(100).object_id is None        # no z.txt here


@pytest.mark.real_data
def test_truncated_and_wrong_size_images(tmp_path, real_root):
    from PIL import Image
    root = _mini_root(tmp_path, real_root)
    png = root / "01" / "pcd0100r.png"
    png.write_bytes(png.read_bytes()[:5000])
    tif = root / "01" / "pcd0101d.tiff"
    tif.write_bytes(tif.read_bytes()[:3000])
    ds = load_dataset(root)
    with pytest.raises(CornellFormatError, match="pcd0100r.png.*truncated"):
        ds.load_rgb(ds.record(100))
    with pytest.raises(CornellFormatError, match="pcd0101d.tiff.*(truncated|unreadable)"):
        ds.load_depth(ds.record(101))
    Image.new("RGB", (320, 240)).save(png)
    with pytest.raises(CornellFormatError, match="320x240, expected 640x480"):
        ds.load_rgb(ds.record(100))


@pytest.mark.real_data
@pytest.mark.parametrize("fill,msg", [(0.0, "zero everywhere"), (np.nan, "NaN/inf"), (np.inf, "NaN/inf")])
def test_bad_depth_values(tmp_path, real_root, fill, msg):
    import tifffile
    root = _mini_root(tmp_path, real_root, ids=(100,))
    tif = root / "01" / "pcd0100d.tiff"
    d = tifffile.imread(tif)
    if fill == 0.0:
        d[:] = 0
    else:
        d[10:20, 10:20] = fill
    tifffile.imwrite(tif, d)
    ds = load_dataset(root)
    with pytest.raises(CornellFormatError, match=msg):
        ds.load_depth(ds.records[0])


@pytest.mark.real_data
def test_outside_and_degenerate_rectangles(tmp_path, real_root):
    root = _mini_root(tmp_path, real_root, ids=(100,))
    extra = "700 10\n720 10\n720 30\n700 30\n5 5\n5 5\n5 5\n5 5\n-10 100\n30 100\n30 120\n-10 120\n"
    p = root / "01" / "pcd0100cneg.txt"
    p.write_text(p.read_text() + "\n" + extra)
    ds = load_dataset(root)
    r = ds.report
    assert (r.dropped_outside, r.dropped_degenerate, r.partly_outside) == (1, 1, 1)


@pytest.mark.real_data
def test_missing_rgb_is_an_error(tmp_path, real_root):
    root = _mini_root(tmp_path, real_root)
    (root / "01" / "pcd0101r.png").unlink()
    with pytest.raises(CornellFormatError, match="pcd0101r.png: RGB image missing"):
        load_dataset(root)
