"""Calibration statistics (bnsae.experiments.calibration) on a constructed root with known values."""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
import tifffile
from PIL import Image

from bnsae import config
from bnsae.data.cornell import content_sha256, load_dataset, rects_from_params
from bnsae.data.twin import CameraConfig, RectConfig, format_rectangles, write_synthetic_dataset
from bnsae.data.twin.sensor import colour_camera
from bnsae.experiments import calibration as cal

N_IMAGES = 6
SIGMA = 0.001                                   # table noise (m)
OBJ = (slice(200, 260), slice(300, 360))        # 60 x 60 px object, 5 cm above the table
HOLE = (slice(30, 50), slice(30, 50))           # 20 x 20 px without depth (inside Lenz's 100 px frame)
FLAT_ROWS = slice(10, 20)                       # noise-free rows: exactly linear depth
BACKGROUNDS = [(200, 200, 200), (230, 220, 210), (250, 240, 200)]   # uniform table colours (RGB)
OBJECT_RGB = (20, 20, 250)


def _yuv(rgb):
    """Lenz step 5 by hand: Y = (.3R + .5881G + .1118B) / 255, U = (-.15R - .2941G + .3882B) / 128,
    V = (.35R - .2941G - .0559B) / 128."""
    r, g, b = rgb
    return np.array([(.3 * r + .5881 * g + .1118 * b) / 255, (-.15 * r - .2941 * g + .3882 * b) / 128,
                     (.35 * r - .2941 * g - .0559 * b) / 128])


def _background(colour) -> np.ndarray:
    bg = np.zeros((480, 640, 3), np.uint8)
    bg[100:380, 100:540] = colour                    # the inner frame; the 100 px border is ignored
    return bg


def _depth(rng) -> np.ndarray:
    d = 1.0 + SIGMA * rng.standard_normal((480, 640))
    d[OBJ] -= 0.05
    d[FLAT_ROWS] = 1.0
    d[HOLE] = 0.0
    return d.astype(np.float32)


def _write_root(root: Path) -> Path:
    """Each image: 2 positives (40 x 20 px, at 0 and 90 degrees), 1 negative (20 x 40 px at 30 degrees)."""
    rng = np.random.default_rng(0)
    (root / "01").mkdir(parents=True)
    for k in range(N_IMAGES):
        stem = root / "01" / f"pcd{100 + k:04d}"
        rgb = _background(BACKGROUNDS[k % 3]) + rng.integers(0, 10, (480, 640, 3), dtype=np.uint8)  # |diff| <= 27
        rgb[OBJ] = OBJECT_RGB                      # the object: sum |RGB - background| well above 100
        Image.fromarray(rgb).save(f"{stem}r.png")
        tifffile.imwrite(f"{stem}d.tiff", _depth(rng))
        pos = rects_from_params([330, 330], [230, 230], [0.0, np.pi / 2], [40, 40], [20, 20])
        neg = rects_from_params([330], [230], [np.pi / 6], [20], [40])
        Path(f"{stem}cpos.txt").write_text(format_rectangles(pos))
        Path(f"{stem}cneg.txt").write_text(format_rectangles(neg))
    (root / "backgrounds").mkdir()
    for b, colour in enumerate(BACKGROUNDS):
        Image.fromarray(_background(colour)).save(root / "backgrounds" / f"pcdb{b + 1:04d}r.png")
    (root / "z.txt").write_text("".join(f"{100 + k:04d} {k} object{k} pcdb_{k % 3 + 1:04d}\n"
                                        for k in range(N_IMAGES - 1)))   # the last image names no background
    return root


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    return _write_root(tmp_path_factory.mktemp("calib") / "cornell")


def test_rectangle_statistics_of_the_constructed_root(root):
    rs = cal.rectangle_statistics(load_dataset(root))
    assert len(rs) == 3 * N_IMAGES and rs.label.sum() == 2 * N_IMAGES
    pos, neg = rs[rs.label == 1], rs[rs.label == 0]
    np.testing.assert_allclose(pos.width, 40, atol=1e-3)
    np.testing.assert_allclose(pos.aspect, 2.0, atol=1e-4)
    np.testing.assert_allclose(neg.aspect, 0.5, atol=1e-4)
    np.testing.assert_allclose(neg.angle_deg, 30, atol=1e-3)
    assert sorted(np.round(pos.angle_deg.unique())) == [0, 90]
    assert cal.angle_concentration(pos.angle_deg) == pytest.approx(0.0, abs=1e-9)   # 0 and 90 cancel
    assert cal.angle_concentration(neg.angle_deg) == pytest.approx(1.0)
    assert cal.angle_concentration([10, 190]) == pytest.approx(1.0)                 # axial: modulo 180
    assert cal.distribution_overlap(pos.aspect, neg.aspect) == 0.0
    assert cal.distribution_overlap(pos.aspect, pos.aspect) == pytest.approx(1.0)


def test_nearest_distances_by_hand():
    c = [[0, 0], [3, 4], [10, 0], [50, 50], [0, 0]]
    d = cal.nearest_distances(c, [1, 1, 1, 2, 3])
    np.testing.assert_allclose(d[:3], [5.0, 5.0, np.hypot(7, 4)])       # (10,0) is nearest to (3,4)
    assert np.isnan(d[3]) and np.isnan(d[4])                          # alone in its image: no neighbour
    assert cal.nearest_distances(np.zeros((0, 2)), []).shape == (0,)


def test_positive_spacing_of_the_constructed_root(root):
    sp = cal.positive_spacing(cal.rectangle_statistics(load_dataset(root)))
    assert len(sp) == 2 * N_IMAGES and set(sp.image_id) == set(range(100, 100 + N_IMAGES))
    np.testing.assert_allclose(sp.nearest, 0.0, atol=1e-3)            # both positives share one centre


def test_depth_statistics_of_a_known_image():
    d = _depth(np.random.default_rng(1))
    s = cal.depth_image_statistics(d)
    assert s["object_px"] == 60 * 60
    assert s["table_rms_mm"] == pytest.approx(1000 * SIGMA, rel=0.05)
    assert s["pixel_noise_mm"] == pytest.approx(1000 * SIGMA, rel=0.05)
    assert s["hole_fraction"] == pytest.approx(20 * 20 / (480 * 640))
    jumps = 2 * 60 + 2 * 20                      # the object's and the hole's left and right edges
    assert s["jump_fraction"] == pytest.approx(jumps / (480 * 639))
    linear = 10 * 638 + 20 * 18                  # the flat rows and the hole's inner run (second differences)
    assert s["linear_fraction"] == pytest.approx(linear / (480 * 638), abs=2e-3)   # + rare noise coincidences


def test_table_gradient_under_the_positives_by_hand():
    """``_table_gradient``: |grad| of the fitted table (mm per px) at the positives' mean centre."""
    yy, xx = np.mgrid[0:480, 0:640].astype(np.float64)
    plane = 1.0 + 0.001 * xx + 0.002 * yy                       # 1 and 2 mm a px
    pos = rects_from_params([300, 340], [200, 240], [0.0, 0.5], [40, 30], [20, 20])
    assert cal._table_gradient(plane, pos) == pytest.approx(1000 * math.hypot(0.001, 0.002))
    bowl = 1.0 + 1e-5 * (xx - 320) ** 2                          # d/dx = 2e-5 (x - 320): 0.4 mm a px at x = 340
    assert cal._table_gradient(bowl, rects_from_params([340], [100], [0.3], [30], [10])) == pytest.approx(0.4)
    assert np.isnan(cal._table_gradient(plane, np.zeros((0, 4, 2))))
    assert np.isnan(cal._table_gradient(plane, np.full((1, 4, 2), np.nan)))    # no finite positive
    assert np.isnan(cal._table_gradient(plane, None))
    s = cal.depth_image_statistics(plane.astype(np.float32), pos=pos)        # through the robust fit
    assert s["table_gradient_mm_px"] == pytest.approx(1000 * math.hypot(0.001, 0.002), rel=1e-3)


def test_table_colour_of_the_backgrounds(root):
    ds = load_dataset(root)
    bg = cal.background_statistics(ds)
    assert len(bg) == 3                          # distinct backgrounds named by the images, each once
    for row, colour in zip(bg.itertuples(), BACKGROUNDS):
        np.testing.assert_allclose([row.Y, row.U, row.V], _yuv(colour), atol=1e-6)   # float32 YUV
    grey = np.full((480, 640, 3), 255, np.uint8)
    grey[100:380, 100:540] = 128
    np.testing.assert_allclose(cal.table_colour(grey), _yuv((128, 128, 128)), atol=1e-6)   # border pixels do not count
    st = cal.statistics(root, config.profile("ci"), recognition=False).set_index("id").value
    want = np.median([_yuv(c) for c in BACKGROUNDS], axis=0)
    for c, w in zip("YUV", want):
        assert st[f"table_{c}"] == pytest.approx(w)
    no_bg = ds.subset([N_IMAGES + 99])           # the image without a background: NaN, so the row fails
    assert np.isnan(cal.background_statistics(no_bg).Y.median())


def test_feature_statistics_by_channel_and_class():
    x = np.zeros((4, 7 * 4), np.float32)
    m = np.ones_like(x)
    x[:2, 0:4] = [1, 2, 3, 4]                     # channel D of the two positives
    m[:2, 3] = 0                                  # ... the last entry masked out
    y = np.array([1, 1, 0, 0])
    f = cal.feature_statistics(x, m, y).set_index(["channel", "label"])
    assert f.loc[("D", 1), "mean"] == pytest.approx(2.0) and f.loc[("D", 1), "n"] == 6
    assert f.loc[("D", 1), "std"] == pytest.approx(np.std([1, 2, 3, 1, 2, 3]))
    assert f.loc[("D", 0), "mean"] == 0 and f.loc[("Nz", 0), "n"] == 8


def test_statistics_and_recognition_rows(root):
    prof = config.profile("ci")
    table = cal.statistics(root, prof, recognition=True, networks=())
    st = table.set_index("id").value
    assert st["pos_per_image"] == 2 and st["neg_per_image"] == 1
    assert st["pos_width"] == pytest.approx(40, abs=1e-3)
    assert st["neg_aspect"] == pytest.approx(0.5, abs=1e-4)
    assert st["aspect_overlap"] == 0
    assert st["pos_spacing"] == pytest.approx(0, abs=1e-3)
    assert st["pos_near"] == 1.0
    assert st["object_px_depth"] == 3600
    assert st["object_px_background"] == 3600      # the 5 images naming a background
    assert st["depth_mask_off"] == 0
    assert st["hole_fraction"] == pytest.approx(400 / (480 * 640))
    assert st["centre_row"] == pytest.approx(230, abs=1e-3)
    assert st["centre_col"] == pytest.approx(330, abs=1e-3)
    assert st["table_gradient"] < 0.05             # a flat table
    assert st["accuracy_shape"] == 100.0           # positives and negatives differ in shape only
    assert 0 <= st["accuracy_chance"] <= 100 and 0 <= st["accuracy_logreg"] <= 100
    assert 0 <= st["accuracy_jiang"] <= 100        # CalibrationConfig.baselines: a Jiang-style row
    chroma = [math.hypot(*(_yuv(OBJECT_RGB)[1:] - _yuv(BACKGROUNDS[k % 3])[1:])) for k in range(N_IMAGES - 1)]
    assert st["chroma_distance"] == pytest.approx(np.median(chroma), abs=1e-4)   # the images naming a background
    # every rectangle lies inside the 60 x 60 px object: plates on it, no middle off it
    assert st["pos_plates_on"] == 1.0
    assert st["neg_middle_off"] == 0.0
    rec = [n for n in st.index if n.startswith("accuracy")]
    assert rec == [f"accuracy_{m}" for m in ("chance", "shape", "logreg", "jiang")]
    assert {f"feature_{c}_pos_std" for c in config.CHANNELS} <= set(st.index)
    # every id is unique, and each row shows its sentence beside it
    assert table["id"].is_unique
    by = table.set_index("id")
    assert by.loc["pos_plates_on", "statistic"] == \
        "positives with their plates on the object (fraction, background object)"
    assert by.loc["accuracy_shape", "statistic"] == "accuracy shape (%)"
    assert by.loc["feature_Nz_neg_std", ["group", "statistic"]].tolist() == ["features", "feature Nz negative std"]


def _stats(rows) -> pd.DataFrame:
    """A :func:`statistics`-like table of ``(id, value, extra columns)`` rows."""
    return pd.DataFrame([{"group": cal.row(i).group, "id": i, "statistic": cal.row(i).statistic, "value": v, **kw}
                         for i, v, kw in rows])


def test_compare_gaps_tolerances_and_missing_rows():
    a = _stats([("pos_aspect", 1.2, {}), ("accuracy_shape", 84.0, {"spread": 1.0}),
                ("feature_D_pos_mean", 0.3, {"scale": 2.0}), ("table_rms", 5.0, {})])
    b = _stats([("pos_aspect", 1.4, {}), ("accuracy_shape", 86.5, {"spread": 2.0}),
                ("feature_D_pos_mean", 0.1, {"scale": 0.2}), ("object_px_background", 2500.0, {})])
    t = cal.compare(a, b).set_index("id")
    assert list(t.index) == ["pos_aspect", "accuracy_shape", "feature_D_pos_mean_gap", "object_px_background",
                             "table_rms"]                                                 # b's order, then a's
    r = t.loc["pos_aspect"]
    assert r.gap == pytest.approx(-0.2) and r.tolerance == "±15%" and bool(r["pass"])       # 14.3% off
    assert r.statistic == "positive aspect w/h median" and r.group == "rectangles"
    r = t.loc["accuracy_shape"]
    assert r.gap == pytest.approx(-2.5) and bool(r["pass"]) and r["real spread"] == 2.0
    r = t.loc["feature_D_pos_mean_gap"]
    assert r.gap == pytest.approx(1.0) and not r["pass"] and r.tolerance == "±0.5"          # 1 std apart
    assert r.statistic == "feature D positive mean gap (std)"
    assert not t.loc["object_px_background", "pass"]                                        # missing on the twin
    assert not t.loc["table_rms", "pass"]                                                   # missing on the real side
    assert cal.Tolerance("absolute", 3).passes(89.0, 86.0) and not cal.Tolerance("absolute", 3).passes(90.1, 86.0)
    assert str(cal.tolerance("centre_row")) == "±20"                                        # px, not %
    assert str(cal.tolerance("table_gradient")) == "±15%"
    assert str(cal.tolerance("feature_Y_neg_std")) == "±30%" and str(cal.tolerance("accuracy_sae+bnsae")) == "±3"
    assert not cal.Tolerance("relative", 0.15).passes(1.2, 1.45)
    with pytest.raises(KeyError, match="unknown calibration row id 'object size'"):
        cal.row("object size")
    with pytest.raises(KeyError, match="feature_Q_pos_std"):
        cal.row("feature_Q_pos_std")                                                        # no channel Q


@pytest.fixture(scope="module")
def ci_twin(tmp_path_factory) -> Path:
    s = config.profile("ci").synth
    return write_synthetic_dataset(tmp_path_factory.mktemp("twin") / "cornell", images=s.images, seed=s.seed,
                                   pointclouds=0, backgrounds=s.backgrounds, progress=False)


def test_ci_twin_is_hard_in_the_way_cornell_is(ci_twin):
    """The qualitative facts of the real sample (docs/twin.md), on the CI profile's twin: shape alone
    is well above chance but does not separate the classes, the image features alone are well above
    chance too, and the classes' aspects overlap without being the same distribution.

    (On 60 images logistic regression on the 4032 features is not above shape alone, 85.7% against
    87.4% when measured; the real sample's 61 images give 86.5% against 86.6%. On 150 twin images it is
    90.4% against 85.8%, docs/twin.md.)"""
    prof = config.profile("ci")
    study = cal.study_of(ci_twin, prof)
    rec = cal.recognition_statistics(study, networks=(), k=5).set_index("method")["accuracy_%"]
    assert rec["shape"] > 65 and rec["shape"] > rec["chance"] + 10
    assert rec["shape"] < 95                                     # shape is a cue, not the answer
    assert rec["logreg"] > 75 and rec["logreg"] > rec["chance"] + 10
    rs = cal.rectangle_statistics(study.ds)
    pos, neg = rs[rs.label == 1].aspect, rs[rs.label == 0].aspect
    assert 0.1 < cal.distribution_overlap(pos, neg) < 0.7
    assert pos.median() > 1.0 > neg.median()
    # the openings overlap too: the negatives' widest quarter reaches into the positives' narrowest
    # tenth (real sample: 75th percentile 26.6 px against 10th 18.9 px)
    w = rs.width
    assert np.percentile(w[rs.label == 0], 75) > np.percentile(w[rs.label == 1], 10)


def test_ci_twin_rectangles_are_drawn_in_proportion_as_cornells_are(ci_twin):
    """On the real sample a positive's log opening and log plate length correlate (0.49; negatives
    0.26), and its negatives' plates stay under about 44 px (90th percentile 43.8): the twin draws
    them together, and caps the negatives' plates (a twin drawing them independently measured a
    correlation of -0.01, its negatives' plates following wide parts to 60 px)."""
    rs = cal.rectangle_statistics(load_dataset(ci_twin))
    pos, neg = rs[rs.label == 1], rs[rs.label == 0]
    assert np.corrcoef(np.log(pos.width), np.log(pos.height))[0, 1] > 0.25
    assert np.corrcoef(np.log(neg.width), np.log(neg.height))[0, 1] > 0.0
    assert neg.height.max() <= RectConfig().neg_plate_max + 0.01          # the files round vertices
    assert np.percentile(pos.height, 5) >= 0.9 * RectConfig().pos_plate_min


def test_ci_twin_positives_are_spaced_as_cornells_are(ci_twin):
    """The real sample's annotators drew no two positives of an image within 5 px of each other
    (1.4% within 10 px, median distance to the nearest other positive 18.2 px); a twin without a
    minimum separation measured 62% within 10 px of another (median 7.5 px)."""
    sp = cal.positive_spacing(cal.rectangle_statistics(load_dataset(ci_twin))).nearest.dropna()
    assert len(sp) > 20
    assert sp.min() >= RectConfig().pos_min_sep - 0.01                  # the files round vertices
    assert (sp < cal.NEAR_PX).mean() < 0.05 and sp.median() > 12


def test_ci_twin_has_flat_objects_the_depth_mask_misses(ci_twin):
    """The "flat" family (sunglasses, scissors) lies lower than the depth object mask's 8 mm, as 7 of
    the real sample's 61 images do (sunglasses, markers: the mask is another blob there). On the twin
    the depth mask is off the object on some images, and they are mostly flat or thin objects (on one
    of the CI twin's shoe images the strip of backboard inside the frame is a larger depth blob than
    the low shoe's, and the mask takes it, as it takes other blobs on the real images)."""
    ds = load_dataset(ci_twin)
    im = cal.image_statistics(ds)
    names = {r.image_id: r.object_name for r in ds.records}
    off = im[im.depth_mask_off == 1]
    assert 0 < len(off) < 0.4 * len(im)
    flat = off.image_id.map(names).isin({"Sun_Glasses", "Scissors", "Marker", "Light_Bulb", "Spatula"})
    assert flat.mean() >= 0.8


def test_ci_twin_table_is_white_as_cornells_is(ci_twin):
    """Every real background is one white table, median (Y, U, V) (0.83, -0.107, 0.028) with a
    spread of 0.03 in Y. The twin's backgrounds are near-neutral whites (a twin with wood, blue and
    green tables measured a V median of 0.058 and a Y spread of 0.12)."""
    bg = cal.background_statistics(load_dataset(ci_twin))
    assert len(bg) >= 2
    assert bg.Y.min() > 0.6 and 0.72 < bg.Y.median() < 0.92 and bg.Y.std(ddof=0) < 0.08
    assert bg.V.abs().max() < 0.08 and bg.U.between(-0.14, -0.07).all()   # a neutral grey's U is -0.056 Y 255/128


def test_ci_twin_surfaces_face_the_camera_as_cornells_do(ci_twin):
    """The surface normals inside the depth masks face the camera about as squarely as the real
    sample's. Measured (paper features, positives): the real sample's Nz mean 0.735, median 0.83, 13%
    of the entries below 0.4; a 150-image twin with taller, rounder objects 0.55, 0.49, 46%; the twin's
    low, flat objects about 0.65, 0.80, 32% (33% on this CI twin). The calibration table's tolerance
    on the mean is 0.735 - 0.5 * 0.265 = 0.60."""
    prof = config.profile("ci")
    fs = cal.study_of(ci_twin, prof).features
    st = cal.feature_statistics(fs.x, fs.mask, fs.y, prof.features.mask_threshold).set_index(["channel", "label"])
    assert st.loc[("Nz", 1), "mean"] > 0.60 and st.loc[("Nz", 0), "mean"] > 0.60
    assert st.loc[("Nz", 1), "std"] < 0.265 * 1.3                # within the table's 30% of the real std
    S = fs.x.shape[1] // 7
    pos = np.asarray(fs.y) == 1
    nz = np.asarray(fs.x)[pos, 6 * S:][np.asarray(fs.mask)[pos, 6 * S:] > prof.features.mask_threshold]
    assert np.median(nz) > 0.7                                   # taller, rounder objects: 0.49
    assert (nz < 0.4).mean() < 0.4                               # fewer steep walls (taller objects: 0.46)


def test_size_matched_recognition_averages_seeded_samples(synth_root):
    """The twin's recognition rows at the reference's size: one sample equals the recognition
    statistics of that seeded sample; two samples average them and report their spread."""
    prof = config.profile("ci")
    one = cal.size_matched_recognition(synth_root, prof, 8, networks=(), samples=1).set_index("id")
    ref = cal.recognition_statistics(cal.study_of(synth_root, prof, 8, seed=0), (), 5, 0, 0.01).set_index("method")
    for m in ("chance", "shape", "logreg"):
        assert one.loc[f"accuracy_{m}", "value"] == pytest.approx(ref.loc[m, "accuracy_%"])
        assert one.loc[f"accuracy_{m}", "sample_spread"] == 0
    two = cal.size_matched_recognition(synth_root, prof, 8, networks=(), samples=2).set_index("id")
    other = cal.recognition_statistics(cal.study_of(synth_root, prof, 8, seed=1), (), 5, 1, 0.01).set_index("method")
    for m in ("shape", "logreg"):
        a, b = ref.loc[m, "accuracy_%"], other.loc[m, "accuracy_%"]
        assert two.loc[f"accuracy_{m}", "value"] == pytest.approx((a + b) / 2)
        assert two.loc[f"accuracy_{m}", "sample_spread"] == pytest.approx(abs(a - b) / 2)


def test_calibration_table_measures_a_larger_twin_at_the_reference_size(synth_root, root):
    """A 16-image twin against the 6-image constructed root: recognition rows from samples of 6."""
    prof = config.profile("ci")
    t = cal.calibration_table(synth_root, root, prof, networks=()).set_index("id")
    assert "twin sample spread" in t.columns and t.index.is_unique
    assert t.attrs["twin"]["recognition"].endswith("samples of 6 images, averaged")
    assert t.attrs["twin"]["images"] == 16          # the other rows: all the twin's images


def _records(sizes, with_ids=True):
    """Fake dataset records: object k has ``sizes[k]`` images, consecutive ids."""
    recs, i = [], 0
    for k, n in enumerate(sizes):
        for _ in range(n):
            recs.append(SimpleNamespace(image_id=i, object_id=k if with_ids else None, has_depth=True))
            i += 1
    return SimpleNamespace(records=recs)


@pytest.mark.parametrize("seed", range(6))
def test_size_matched_samples_keep_objects_whole(seed):
    """A sample of about n images is whole objects (every image of each chosen object), within
    half the largest object of n, seeded; without object ids it is exactly n single images."""
    sizes = [4, 4, 1, 4, 3, 4, 2, 4, 4, 5, 4, 4]
    ds = _records(sizes)
    n = 17
    pick = cal._sample_records(ds, n, seed, whole_objects=True)
    objs = {r.object_id for r in pick}
    assert len(pick) == sum(sizes[o] for o in objs)                 # whole objects only
    assert abs(len(pick) - n) <= max(sizes) / 2
    assert [r.image_id for r in pick] == sorted(r.image_id for r in pick)
    assert [r.image_id for r in cal._sample_records(ds, n, seed, whole_objects=True)] == [r.image_id for r in pick]
    single = cal._sample_records(ds, n, seed)                        # depth statistics: single images
    assert len(single) == n
    no_ids = cal._sample_records(_records(sizes, with_ids=False), n, seed, whole_objects=True)
    assert len(no_ids) == n
    assert len(cal._sample_records(ds, 100, seed, whole_objects=True)) == sum(sizes)


def test_whole_object_samples_differ_by_seed():
    ds = _records([4] * 12)
    picks = {tuple(r.object_id for r in cal._sample_records(ds, 16, s, whole_objects=True)) for s in range(5)}
    assert len(picks) > 1 and all(len(p) == 16 for p in picks)


def test_a_roots_recognition_rows_average_fold_assignments(root, monkeypatch):
    """statistics() averages the recognition rows over CalibrationConfig.fold_seeds fold seeds,
    with the spread over seeds beside them; compare() carries both sides' sample spreads."""
    prof = config.profile("ci")
    monkeypatch.setitem(config.CALIBRATION, "ci", dataclasses.replace(config.calibration(prof), fold_seeds=2))
    st = cal.statistics(root, prof, recognition=True, networks=()).set_index("id")
    study = cal.study_of(root, prof)
    per = [cal.recognition_statistics(study, (), 5, s, 0.01).set_index("method") for s in (0, 1)]
    for m in ("chance", "logreg"):
        a, b = (p.loc[m, "accuracy_%"] for p in per)
        assert st.loc[f"accuracy_{m}", "value"] == pytest.approx((a + b) / 2)
        assert st.loc[f"accuracy_{m}", "sample_spread"] == pytest.approx(abs(a - b) / 2)
    t = cal.compare(st.reset_index(), st.reset_index())
    assert {"twin sample spread", "real sample spread"} <= set(t.columns)


def test_background_object_beside_the_depth_mask():
    bg = _background((200, 200, 200))
    rgb = bg.copy()
    rgb[OBJ] = OBJECT_RGB
    on = np.zeros((480, 640), bool)
    on[OBJ] = True
    off = np.zeros((480, 640), bool)
    off[110:130, 110:400] = True                       # a blob along the far table edge, not the object
    part = off.copy()
    part[OBJ] = True                                   # 3600 of 9400 px on the object: 38%, not off
    got = cal.background_object(rgb, bg, on)
    assert (got["object_bg_px"], got["depth_mask_off"]) == (3600.0, 0.0)
    # Lenz's (U, V) of (20, 20, 250) and of grey 200, by hand: (0.68881, -0.10045) and (-0.08734, 0)
    assert got["chroma_contrast"] == pytest.approx(math.hypot(0.68881 + 0.08734, -0.10045), abs=1e-4)
    assert cal.background_object(rgb, bg, off)["depth_mask_off"] == 1.0
    assert cal.background_object(rgb, bg, part)["depth_mask_off"] == 0.0
    assert cal.background_object(rgb, bg, np.zeros_like(on))["depth_mask_off"] == 1.0     # no depth blob at all
    assert np.isnan(cal.background_object(rgb, None, on)["object_bg_px"])
    assert np.isnan(cal.background_object(rgb, None, on)["chroma_contrast"])
    assert np.isnan(cal.background_object(bg.copy(), bg, on)["chroma_contrast"])   # no object pixels


def test_part_coverage_by_hand():
    """A 120 x 60 px rectangle along x from (10, 10): its grid points sit at x = 15, 25, ..., 125 and
    y = 15, 25, ..., 65 (no rounding), 4 x 6 of them a third."""
    rect = np.array([[[10, 10], [130, 10], [130, 70], [10, 70]]], float)
    mask = np.zeros((100, 200), bool)
    mask[:, :50] = True                                            # x < 50: the first third only
    np.testing.assert_allclose(cal.part_coverage(mask, rect), [[1, 0, 0]])
    np.testing.assert_allclose(cal.part_coverage(mask, rect[:, [1, 0, 3, 2]]), [[0, 0, 1]])   # p1 on the right
    mask[40:, :] = False                                           # and y < 40: 3 of each column's 6 points
    np.testing.assert_allclose(cal.part_coverage(mask, rect), [[0.5, 0, 0]])
    band = np.zeros((100, 200), bool)
    band[:, 50:90] = True                                          # x 50..89: the middle third
    np.testing.assert_allclose(cal.part_coverage(band, rect), [[0, 1, 0]])
    out = rect - [0, 40]                                           # y = -25 .. 25: 3 of 6 rows outside the image
    np.testing.assert_allclose(cal.part_coverage(np.ones((100, 200), bool), out), [[0.5, 0.5, 0.5]])
    assert cal.part_coverage(mask, np.zeros((0, 4, 2))).shape == (0, 3)
    counts = cal._coverage_counts(band, rect, np.vstack([rect, np.full((1, 4, 2), np.nan)]))
    # the positive's plates are off the band, the negative's middle on it; the NaN negative is not counted
    assert counts == {"pos_n": 1.0, "pos_plates_on": 0.0, "neg_n": 1.0, "neg_middle_off": 0.0}
    counts = cal._coverage_counts(mask, rect, rect)
    assert counts["neg_middle_off"] == 1.0 and counts["pos_plates_on"] == 0.0   # plates (0.5 + 0) / 2 = 0.25


def test_depth_object_size_leaves_out_the_images_whose_mask_is_off_the_object():
    im = pd.DataFrame({"object_px": [100.0, 200.0, 7000.0, 300.0, 7400.0],
                       "depth_mask_off": [0.0, 0.0, 1.0, np.nan, 1.0]})
    assert cal.depth_object_size(im) == 200.0                  # median of 100, 200, 300 (NaN: no background, kept)
    assert im.object_px.median() == 300.0                      # the plain median the row used to take
    assert np.isnan(cal.depth_object_size(im.iloc[[2, 4]]))     # every mask off the object: no size


def test_edge_fringe_is_zero_without_false_colour_and_sees_a_mosaic():
    """``edge_fringe``: a grey square on a grey table has no colour off the local median (0), and
    neither has the same scene tinted uniformly; the scene through the twin's Bayer camera
    (``twin.sensor.colour_camera``) has false colour on the square's edges; no object: NaN."""
    bg = np.full((480, 640, 3), 200, np.uint8)
    rgb = bg.copy()
    rgb[OBJ] = 60
    mask = np.zeros((480, 640), bool)
    mask[OBJ] = True
    assert cal.edge_fringe(rgb, mask) == 0.0
    tint = np.clip(rgb.astype(int) + (12, -5, 20), 0, 255).astype(np.uint8)
    assert cal.edge_fringe(tint, mask) == 0.0
    seen = colour_camera(rgb.astype(np.float32), np.zeros(rgb.shape, np.float32),
                         CameraConfig(bayer=True, noise=0.0, blur=0.0))
    assert cal.edge_fringe(seen, mask) > 0.05
    assert np.isnan(cal.edge_fringe(rgb, np.zeros_like(mask)))
    assert cal.background_object(seen, bg, mask)["edge_fringe"] > 0.05      # about the background object
    assert np.isnan(cal.background_object(rgb, None, mask)["edge_fringe"])


def test_mix_matched_share_weights_each_object_as_the_reference_does():
    """``mix_matched_share``: the twin's plates-on share per object name, weighted by the reference's
    positives on the names both roots hold (at least ``min_positives`` each), beside the reference's
    own share over the same names (hand values)."""
    a = {"Box": [10.0, 5.0], "Shoe": [40.0, 4.0], "Mug": [30.0, 30.0]}           # Mug: the twin's alone
    b = {"Box": [30.0, 9.0], "Shoe": [10.0, 5.0], "Tape": [50.0, 0.0]}           # Tape: the reference's alone
    va, vb, names = cal.mix_matched_share(a, b, min_positives=10)
    assert names == ["Box", "Shoe"]
    assert va == pytest.approx(0.75 * 0.5 + 0.25 * 0.1) and vb == pytest.approx(0.75 * 0.3 + 0.25 * 0.5)
    va, vb, names = cal.mix_matched_share(a, b, min_positives=20)               # Box 10 on a, Shoe 10 on b
    assert names == [] and math.isnan(va) and math.isnan(vb)


def test_plates_on_by_object_counts_named_images_and_compare_adds_the_matched_row():
    im = pd.DataFrame({"object_name": ["Box", "Box", None, "Shoe", "Shoe"],
                       "pos_n": [4.0, 6.0, 5.0, 3.0, np.nan], "pos_plates_on": [1.0, 3.0, 5.0, 0.0, np.nan]})
    assert cal.plates_on_by_object(im) == {"Box": [10.0, 4.0], "Shoe": [3.0, 0.0]}   # unnamed and NaN left out
    assert cal.plates_on_by_object(pd.DataFrame()) == {}
    a = _stats([("pos_plates_on", 0.05, {}), ("pos_per_image", 4.0, {})])
    b = _stats([("pos_plates_on", 0.25, {}), ("pos_per_image", 4.5, {})])
    assert "pos_plates_on_mix" not in set(cal.compare(a, b)["id"])             # no counts: no row
    a.attrs["plates_on_by_object"] = {"Box": [40.0, 20.0], "Mug": [100.0, 0.0]}
    b.attrs["plates_on_by_object"] = {"Box": [30.0, 12.0], "Tape": [30.0, 0.0]}
    t = cal.compare(a, b)
    assert list(t["id"][:2]) == ["pos_plates_on", "pos_plates_on_mix"]          # right after the plain row
    r = t.set_index("id").loc["pos_plates_on_mix"]
    assert r.twin == pytest.approx(0.5) and r.real == pytest.approx(0.4) and r.tolerance == "±0.05"
    assert r.statistic.startswith("positives with their plates on the object at the reference's object mix")
    assert not r["pass"] and not t.set_index("id").loc["pos_plates_on", "pass"]
    # the plain row is shown beside the matched one and not judged; every other row is
    assert t.set_index("id").judged.to_dict() == {"pos_plates_on": False, "pos_plates_on_mix": True,
                                                  "pos_per_image": True}
    assert cal.compare(_stats([("pos_plates_on", 0.05, {})]), b).set_index("id").judged["pos_plates_on"]
    b.attrs["plates_on_by_object"] = {"Box": [10.0, 4.0]}                      # under 20 positives: NaN
    t = cal.compare(a, b).set_index("id")
    assert np.isnan(t.loc["pos_plates_on_mix", "real"]) and t.judged["pos_plates_on"] and t.judged["pos_plates_on_mix"]


def test_print_table_prints_every_row_by_id(synth_root, root):
    """``print_table``: one line per row of the table it returns, led by the row's id, and the
    judged count."""
    import io
    buf = io.StringIO()
    t = cal.print_table(synth_root, root, recognition=False, profile="ci", file=buf)
    lines = buf.getvalue().splitlines()
    assert len(lines) == len(t) + 3 and not (t.group == "recognition").any()
    assert [ln.split()[0] for ln in lines[2:-1]] == list(t["id"])
    judged = t[t["judged"]]
    assert lines[-1] == f"{int(judged['pass'].sum())} of {len(judged)} judged rows within tolerance"


def test_reference_statistics_are_cached_by_content(root, tmp_path, monkeypatch):
    """``reference_statistics``: the second call, and a call on a copy of the root elsewhere (new
    path, new modification times), read the first one's entry back exactly, without measuring;
    a changed byte changes the content hash."""
    import shutil
    prof = config.profile("ci")
    first = cal.reference_statistics(root, prof, recognition=True, networks=())
    copy = shutil.copytree(root, tmp_path / "copy")
    assert content_sha256(copy) == content_sha256(root)

    def refuse(*a, **k):
        raise AssertionError("measured again")
    monkeypatch.setattr(cal, "statistics", refuse)
    again = cal.reference_statistics(copy, prof, recognition=True, networks=())
    pd.testing.assert_frame_equal(again, first)
    assert again.attrs["root"] == str(copy) and again.attrs["plates_on_by_object"] == first.attrs["plates_on_by_object"]
    z = next(copy.rglob("*cpos.txt"))
    z.write_text(z.read_text() + "\n")
    assert content_sha256(copy) != content_sha256(root)
