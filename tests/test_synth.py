"""The synthetic Cornell twin (bnsae.data.twin): layout, formats, consistency, determinism, and
each setting of TwinConfig doing what its field says."""
from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile
from PIL import Image

from bnsae.config import SearchConfig, SynthConfig
from bnsae.data import twin
from bnsae.data.twin import colours, families, files, geometry, render, rects, scene, sensor, shapes
from bnsae.data.twin.config import (CameraConfig, ColourConfig, PoseConfig, RectConfig, ShapeConfig,
                                    TwinConfig)
from bnsae.data.pointcloud import pcd_to_images, range_image, read_pcd

N, SEED, PCS, BGS = 12, 5, 2, 2
TWIN = TwinConfig()


def _rects_cfg(base: TwinConfig = TWIN, **fit) -> TwinConfig:
    """``base`` with the RectConfig fields ``fit`` replaced."""
    return replace(base, rects=replace(base.rects, **fit))


def _gen(path: Path, seed=SEED, workers=1) -> Path:
    return twin.write_synthetic_dataset(path, images=N, seed=seed, pointclouds=PCS, backgrounds=BGS,
                                         progress=False, workers=workers)


@pytest.fixture(scope="module")
def ds(tmp_path_factory) -> Path:
    return _gen(tmp_path_factory.mktemp("synth") / "cornell")


def _rects(path: Path) -> np.ndarray:
    rows = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    return np.array(rows, dtype=float).reshape(-1, 4, 2)


def _files(root: Path) -> dict:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_layout_and_marker(ds):
    ids = twin.image_ids(N)
    assert ids == list(range(100, 112))
    assert twin.image_ids(886)[849:852] == [949, 1000, 1001]          # Cornell's 0949 -> 1000 jump
    assert twin.image_folder(1034) == "10" and twin.image_folder(199) == "01"
    for i in ids:
        for suffix in ("r.png", "d.tiff", "cpos.txt", "cneg.txt"):
            assert (ds / "01" / f"pcd{i:04d}{suffix}").is_file()
    clouds = sorted(p.name for p in (ds / "01").glob("pcd????.txt"))
    assert len(clouds) == PCS
    assert sorted(p.name for p in (ds / "backgrounds").iterdir()) == ["pcdb0002r.png", "pcdb0003r.png"]
    m = json.loads((ds / twin.MARKER).read_text())
    assert m["config"] == dict(images=N, seed=SEED, pointclouds=PCS, backgrounds=BGS)
    assert m["counts"]["images"] == N
    assert not list(ds.parent.glob(".*partial*"))                        # the partial folder was renamed


def test_image_and_depth_files(ds):
    for i in (100, 111):
        rgb = np.array(Image.open(ds / "01" / f"pcd{i:04d}r.png"))
        assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8
        assert rgb.std() > 5                                             # not a flat image
        d = tifffile.imread(ds / "01" / f"pcd{i:04d}d.tiff")
        assert d.shape == (480, 640) and d.dtype == np.float32
        assert (d > 0).all()                                             # holes are inpainted, as the mirrors
        body = np.delete(d, 0, axis=1)                                   # column 0 holds the spurious 3 cm quirk
        assert 0.65 < body.min() < 0.85 and 1.6 < body.max() < 2.4       # oblique view: 0.75-2.0 m of range
        # (the real sample's farthest pixel is at 2.03-2.04 m; the twin's board reads up to ~2.3 m plus noise)
        assert np.median(d[400:, 200:440]) < np.median(d[:80, 200:440])  # near rows closer than far rows
        assert 0.02 < d[432:471, 0].mean() < 0.04
        bg = np.array(Image.open(ds / "backgrounds" / "pcdb0002r.png"))
        assert bg.shape == (480, 640, 3)


def test_point_cloud_matches_tiff(ds):
    for pc in sorted((ds / "01").glob("pcd????.txt")):
        cloud = read_pcd(pc)
        xyz, valid = pcd_to_images(cloud)
        d = tifffile.imread(pc.with_name(pc.stem + "d.tiff"))
        assert 0.75 < valid.mean() < 0.9999                              # holes exist and are omitted (~15%, docs/twin.md)
        np.testing.assert_allclose(range_image(xyz)[valid], d[valid], atol=2e-6)
        assert (xyz[valid][:, 2] > 0).all()                              # camera frame: z forward
        # camera frame: x grows to the right, y downward, as the pixel index says
        rows, cols = np.nonzero(valid)
        assert np.corrcoef(cols, xyz[valid][:, 0] / xyz[valid][:, 2])[0, 1] > 0.99
        assert np.corrcoef(rows, xyz[valid][:, 1] / xyz[valid][:, 2])[0, 1] > 0.99


def test_rectangles_inside_image_and_shaped_like_cornell(ds):
    pos, neg = [], []
    for i in twin.image_ids(N):
        p = _rects(ds / "01" / f"pcd{i:04d}cpos.txt")
        p = p[~np.isnan(p).any(axis=(1, 2))]
        n = _rects(ds / "01" / f"pcd{i:04d}cneg.txt")
        assert len(p) >= 1
        for r in (p, n):
            if len(r):
                assert (r[..., 0] >= 0).all() and (r[..., 0] <= 639).all()
                assert (r[..., 1] >= 0).all() and (r[..., 1] <= 479).all()
                # rectangles: p1p2 perpendicular to p2p3, opposite sides equal
                e1, e2 = r[:, 1] - r[:, 0], r[:, 2] - r[:, 1]
                assert np.abs((e1 * e2).sum(1)).max() < 0.05 * (np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)).max()
                np.testing.assert_allclose(r[:, 3] - r[:, 0], e2, atol=0.01)
        pos.append(p)
        neg.append(n)
    pos, neg = np.concatenate(pos), np.concatenate(neg)
    w = lambda r: np.linalg.norm(r[:, 1] - r[:, 0], axis=1)
    h = lambda r: np.linalg.norm(r[:, 2] - r[:, 1], axis=1)
    assert 3.5 < len(pos) / N < 8 and 1.5 < len(neg) / N < 5
    # Cornell's proportions (positives w/h > 1 > negatives) are checked on the CI twin's 60 images in
    # tests/test_calibration.py (3 objects here are too few), and so is the overlap of the classes'
    # openings (``test_ci_twin_is_hard_in_the_way_cornell_is``); here: negatives narrower at the median
    assert np.median(w(neg)) < np.median(w(pos))


def test_rect_from_params_is_one_rectangle_of_bnsae_rectangles():
    """The twin draws its rectangles with the one implementation, in both windings."""
    from bnsae.rectangles import rect_params, rects_from_params
    for flip in (False, True):
        r = rects.rect_from_params(300.5, 200.25, 0.7, 41.0, 23.0, flip)
        assert r.shape == (4, 2)
        np.testing.assert_array_equal(r, rects_from_params(300.5, 200.25, 0.7, 41.0, 23.0, flip)[0])
        np.testing.assert_allclose([v[0] for v in rect_params(r)], [300.5, 200.25, 0.7, 41.0, 23.0], atol=1e-9)
    a, b = rects.rect_from_params(0, 0, 0, 4, 2), rects.rect_from_params(0, 0, 0, 4, 2, True)
    np.testing.assert_array_equal(a, [[-2, -1], [2, -1], [2, 1], [-2, 1]])
    np.testing.assert_array_equal(b, [[-2, 1], [2, 1], [2, -1], [-2, -1]])


def _centres_on(plans, which, config=TWIN):
    """For each ``which`` ("pos" or "neg") rectangle of the plans' renders: is there object within 3 px
    of its centre?"""
    on = []
    for p in plans:
        res = render.render_image(SEED, p, config)
        for q in res[which]:
            c = np.round(q.mean(0)).astype(int)
            on.append(res["mask"][max(c[1] - 3, 0):c[1] + 4, max(c[0] - 3, 0):c[0] + 4].any())
    return np.array(on)


def test_labels_follow_the_scene(ds, monkeypatch):
    """Positive centres lie on the object; so do nearly all negatives' (drawn on the object, their middle
    on it, as the real annotators drew 98% of theirs), but not those of the "off" kind (2% of the
    draws): with every draw of that kind, none."""
    plan = twin.make_plan(N, SEED, PCS, BGS)[:6]
    assert _centres_on(plan, "pos").mean() > 0.95
    assert _centres_on(plan, "neg").mean() > 0.8
    off = _centres_on(plan, "neg", _rects_cfg(neg_kinds=(0.0, 0.0, 1.0, 0.0, 0.0)))      # "off" only
    assert len(off) >= 6 and not off.any()


def test_z_txt_consistent(ds):
    lines = (ds / "z.txt").read_text().splitlines()
    per_image: dict[str, set] = {}
    counts: dict[str, int] = {}
    for ln in lines:
        iid, oid, name, bg = ln.split()
        assert len(iid) == 4 and bg.startswith("pcdb_") and len(bg) == 9
        assert (ds / "backgrounds" / f"pcdb{bg[5:]}r.png").is_file()
        per_image.setdefault(iid, set()).add((oid, name, bg))
        counts[iid] = counts.get(iid, 0) + 1
    assert sorted(per_image) == [f"{i:04d}" for i in twin.image_ids(N)]
    assert all(len(v) == 1 for v in per_image.values())                  # one object per image
    for iid, n in counts.items():                                         # one line per rectangle
        k = len(_rects(ds / "01" / f"pcd{iid}cpos.txt")) + len(_rects(ds / "01" / f"pcd{iid}cneg.txt"))
        assert n == k
    objs = [next(iter(v))[0] for _, v in sorted(per_image.items())]
    assert max(objs.count(o) for o in set(objs)) >= 3                     # several images per object
    names = {next(iter(v))[1] for v in per_image.values()}
    assert names <= {n for _, ns in ShapeConfig().families for n in ns}


def test_quirks_present(ds):
    m = json.loads((ds / twin.MARKER).read_text())
    (e,), (c,), (n,) = m["quirks"]["empty_cneg"], m["quirks"]["crlf"], m["quirks"]["nan_rect"]
    assert (ds / "01" / f"pcd{e:04d}cneg.txt").stat().st_size == 0
    assert b"\r\n" in (ds / "01" / f"pcd{c:04d}cpos.txt").read_bytes()
    crlf_files = [p for p in (ds / "01").glob("pcd*c*.txt") if b"\r\n" in p.read_bytes()]
    assert {p.name for p in crlf_files} <= {f"pcd{c:04d}cpos.txt", f"pcd{c:04d}cneg.txt"}   # only the quirk image
    assert "NaN" in (ds / "01" / f"pcd{n:04d}cpos.txt").read_text()
    first = (ds / "01" / "pcd0100cpos.txt").read_text().splitlines()
    assert first[0].endswith(" ") and not first[3].endswith(" ")       # trailing spaces as the originals


def test_deterministic_and_seed_dependent(ds, tmp_path):
    again = _gen(tmp_path / "again", workers=2)                           # also: independent of worker count
    assert _files(again) == _files(ds)
    other = _gen(tmp_path / "other", seed=SEED + 1)
    a, b = _files(ds), _files(other)
    assert a["01/pcd0100r.png"] != b["01/pcd0100r.png"]
    assert a["01/pcd0100cpos.txt"] != b["01/pcd0100cpos.txt"]


def test_existing_output_and_interrupted_run(tmp_path, monkeypatch):
    out = tmp_path / "x"
    out.mkdir()
    with pytest.raises(FileExistsError):
        twin.write_synthetic_dataset(out, images=2, progress=False, workers=1)
    calls = {"n": 0}
    real = files.write_image

    def flaky(*a, **k):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(files, "write_image", flaky)
    with pytest.raises(KeyboardInterrupt):
        twin.write_synthetic_dataset(tmp_path / "y", images=3, backgrounds=1, progress=False, workers=1)
    assert not (tmp_path / "y").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x"]           # partial folder removed


def test_ensure_synthetic(tmp_path):
    cfg = SynthConfig(images=3, pointclouds=1, backgrounds=1, seed=2)
    root = tmp_path / "syn"
    assert twin.ensure_synthetic(root, cfg, progress=False) == root.absolute()
    assert twin.is_complete(root, cfg)
    stamp = (root / "01" / "pcd0100r.png").stat().st_mtime_ns
    twin.ensure_synthetic(root, cfg, progress=False)                     # complete: not regenerated
    assert (root / "01" / "pcd0100r.png").stat().st_mtime_ns == stamp
    cfg2 = SynthConfig(images=4, pointclouds=1, backgrounds=1, seed=2)
    twin.ensure_synthetic(root, cfg2, progress=False)                    # another config: replaced
    assert twin.is_complete(root, cfg2) and (root / "01" / "pcd0103r.png").is_file()
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="not a synthetic dataset"):
        twin.ensure_synthetic(foreign, cfg, progress=False)
    assert (foreign / "notes.txt").read_text() == "keep me"


def test_cornell_loader_reads_it(ds):
    cornell = pytest.importorskip("bnsae.data.cornell")
    d = cornell.load_dataset(ds)
    m = json.loads((ds / twin.MARKER).read_text())["counts"]
    rep = d.report
    assert rep.images == N == len(d.records)
    assert rep.positive == m["positive"] and rep.negative == m["negative"]
    assert rep.dropped_nan == m["nan_rectangles"] == 1
    assert rep.point_clouds == PCS and rep.backgrounds == BGS and rep.no_depth == 0
    assert rep.objects == m["objects"] and rep.images_without_object == 0
    assert rep.empty_files >= 1
    assert sum(len(r.pos) for r in d.records) == m["positive"]
    rec = d.records[0]
    assert rec.background_path is not None and rec.background_path.is_file()
    assert rec.pos.shape[1:] == (4, 2)


def test_objects_appear_in_as_many_images_as_cornells_do():
    """Images per object follow Cornell's object map (ShapeConfig.images_per_object: mostly 4, mean 3.67),
    consecutive; the paper's 885 images then show about its 240 objects."""
    plan = twin.make_plan(885, 0, 20, 11)
    oids = [p.object_id for p in plan]
    assert oids == sorted(oids)                                          # consecutive runs
    runs = np.bincount(oids)[:-1]                                        # the last run may be cut short
    assert set(runs) <= set(dict(ShapeConfig().images_per_object))
    assert 3.5 < runs.mean() < 3.85 and (runs == 4).mean() > 0.7
    assert 225 <= len(set(oids)) <= 255


def test_blue_yellow_scales_one_opponent_axis_and_keeps_the_rest():
    """``ColourConfig.blue_yellow``: B - (R + G) / 2 scaled by a, R + G + B and R - G kept."""
    col = np.array([[0.2, 0.5, 0.9], [0.8, 0.7, 0.1], [0.4, 0.4, 0.4]])
    out = colours.blue_yellow(col, 0.5)
    by = lambda c: c[..., 2] - (c[..., 0] + c[..., 1]) / 2
    np.testing.assert_allclose(by(out), 0.5 * by(col))
    np.testing.assert_allclose(out.sum(-1), col.sum(-1))
    np.testing.assert_allclose(out[:, 0] - out[:, 1], col[:, 0] - col[:, 1])
    np.testing.assert_allclose(out[2], col[2])                           # a grey stays grey
    # by hand: (0.2, 0.5, 0.9): B - (R+G)/2 = 0.55, half of it removed: 0.275 -> R, G + 0.0917, B - 0.1833
    np.testing.assert_allclose(out[0], [0.2 + 0.275 / 3, 0.5 + 0.275 / 3, 0.9 - 2 * 0.275 / 3])
    np.testing.assert_allclose(colours.blue_yellow(col, 1.0), col)
    assert colours.blue_yellow(np.array([0.0, 0.0, 1.0]), 0.0).min() >= 0.0    # clipped into 0..1


def test_hue_draws_warm_hues_from_the_same_single_draw():
    """``ColourConfig.warm``: a uniform draw below ``warm`` maps onto the warm hues, the rest onto the
    whole circle; with ``warm`` = 0 the draw is the hue."""
    cfg = replace(ColourConfig(), warm=0.6, warm_hues=(0.0, 0.17))
    assert colours.hue(0.0, cfg) == 0.0
    assert colours.hue(0.3, cfg) == pytest.approx(0.085)          # half-way through the warm draws
    assert colours.hue(0.6, cfg) == pytest.approx(0.0)            # the circle starts again at red
    assert colours.hue(0.8, cfg) == pytest.approx(0.5)            # (0.8 - 0.6) / 0.4
    u = np.random.default_rng(0).random(20000)
    h = np.array([colours.hue(x, cfg) for x in u])
    assert np.mean(h < 0.17) == pytest.approx(0.6 + 0.4 * 0.17, abs=0.02)
    plain = replace(cfg, warm=0.0)
    assert [colours.hue(x, plain) for x in (0.0, 0.25, 0.9)] == [0.0, 0.25, 0.9]


def test_spread_maps_one_draw_by_hand():
    """The pose law: uniform is ``lo + (hi - lo) u`` (``rng.uniform``'s draw, bit for bit), the
    symmetric triangular law's inverse distribution function at hand-computed points, an unknown law
    an error that names it."""
    rng, ref = np.random.default_rng(5), np.random.default_rng(5)
    assert [geometry.spread(rng.uniform(), -0.2, 0.1, "uniform") for _ in range(4)] == \
        [ref.uniform(-0.2, 0.1) for _ in range(4)]
    # F(t) = 2 t^2 below the middle: u = 0.125 -> t = 0.25; u = 0.5 -> 0.5; u = 0.98 -> 1 - sqrt(0.01) = 0.9
    for u, t in ((0.0, 0.0), (0.125, 0.25), (0.5, 0.5), (0.875, 0.75), (0.98, 0.9)):
        assert geometry.spread(u, 1.0, 3.0, "triangular") == pytest.approx(1.0 + 2.0 * t)
    u = np.random.default_rng(0).uniform(size=20000)
    t = np.array([geometry.spread(x, 0.0, 1.0, "triangular") for x in u])
    assert np.quantile(t, 0.75) - np.quantile(t, 0.25) == pytest.approx(1 - 2 ** -0.5, abs=0.01)  # 0.293
    with pytest.raises(ValueError, match="normal"):
        geometry.spread(0.5, 0.0, 1.0, "normal")


def _box_object(half_a: float, half_b: float) -> shapes.ObjectSpec:
    box = shapes.Part("box", dict(c=np.array([0.0, 0.0]), hs=(half_a, half_b), hz=0.02, e=0.002), (0.5, 0.5, 0.5))
    return shapes.ObjectSpec(object_id=0, family="box", name="Box", parts=[box], sites=[],
                             radius=float(np.hypot(half_a, half_b)) + 0.01, zmax=0.02)


def test_near_extent_of_a_box_by_hand():
    """A 20 x 6 cm box reaches 3 cm toward the camera lying across the Y axis (yaw 0), 10 cm along it
    (yaw 90 degrees: local a points along world Y), 13 / sqrt(2) = 9.2 cm at 45 degrees (grid step 2.8 mm)."""
    obj = _box_object(0.10, 0.03)
    assert render.near_extent(obj, 0.0) == pytest.approx(0.03, abs=0.004)
    assert render.near_extent(obj, np.pi / 2) == pytest.approx(0.10, abs=0.004)
    assert render.near_extent(obj, np.pi / 4) == pytest.approx(0.13 / np.sqrt(2), abs=0.004)
    assert render.near_extent(obj, np.pi) == pytest.approx(render.near_extent(obj, 0.0), abs=1e-9)


def test_footprint_is_evaluated_once_per_object(monkeypatch):
    """``ObjectSpec.footprint`` holds the grid points under the object (a 20 x 6 cm box: about
    0.2 x 0.06 / 2.8 mm^2 of them) and is not re-evaluated by later pose draws."""
    obj = _box_object(0.10, 0.03)
    step = 2 * obj.radius / 80
    assert len(obj.footprint) == pytest.approx(0.20 * 0.06 / step ** 2, rel=0.15)
    assert np.abs(obj.footprint[:, 0]).max() <= 0.10 and np.abs(obj.footprint[:, 1]).max() <= 0.03
    calls = []
    monkeypatch.setattr(shapes.ObjectSpec, "height", lambda self, a, b: calls.append(1) or np.zeros_like(a))
    render.near_extent(obj, 0.3), render.near_extent(obj, 1.2)
    assert calls == []                                    # the cached points, not a new evaluation


def test_object_pose_draws_its_centre_inside_pose_config():
    """PoseConfig: the object's centre lies within its offsets of the table's centre point (``near`` 0),
    drawn peaked at the middle (triangular: 27% of the draws within the middle 14.6% of the
    range, against 14.6% for a uniform law), and ``near`` moves it away from the camera by that
    share of the footprint's reach toward it, the yaw and the offsets drawn as before."""
    sc = scene.background_scene(0, 1)
    obj = _box_object(0.10, 0.03)
    far = replace(PoseConfig(), x=(-0.178, -0.038), y=(-0.331, -0.161), near=0.0)
    rng = np.random.default_rng(3)
    P = np.array([render.object_pose(sc, obj, rng, far) for _ in range(2000)])
    dx, dy = P[:, 0] - sc["table"]["x0"], P[:, 1] - sc["table"]["y0"]
    assert dx.min() >= -0.178 and dx.max() <= -0.038 and dy.min() >= -0.331 and dy.max() <= -0.161
    assert dx.max() - dx.min() > 0.12 and dy.max() - dy.min() > 0.15      # spread over the whole range
    mid = np.abs(dy - (-0.246)) < 0.17 * 0.073                            # the middle 14.6%: 1 - (1 - 0.146)^2 = 27%
    assert mid.mean() == pytest.approx(1 - (1 - 0.146) ** 2, abs=0.03)
    P0 = render.object_pose(sc, obj, np.random.default_rng(3), replace(far, near=0.8))
    P1 = render.object_pose(sc, obj, np.random.default_rng(3), far)
    assert P0[0] == P1[0] and P0[2] == P1[2]
    assert P0[1] - P1[1] == pytest.approx(0.8 * render.near_extent(obj, P1[2]))


def _local_grid(step: float):
    """An object's local frame sampled every ``step`` m over 30 x 30 cm (metres, as Part.height takes)."""
    g = np.arange(-0.15, 0.15, step)
    return np.meshgrid(g, g)


@pytest.mark.parametrize("name", ["Sun_Glasses", "Scissors"])
def test_flat_objects_are_lower_than_the_depth_masks_threshold(name):
    """The flat family lies under SearchConfig.depth_min_height_m (8 mm) everywhere, has a positive
    grasp site and a footprint of several centimetres."""
    a, b = _local_grid(0.001)
    for oid in range(6):
        obj = families.make_object(0, oid, "flat", name)
        h = obj.height(a, b)
        assert 0 < h.max() < SearchConfig().depth_min_height_m
        assert (h > 0).sum() * 1e-6 > 8e-4                                 # over 8 cm^2 of footprint
        assert any(s.positive for s in obj.sites)


def test_ring_part_is_an_annulus():
    p = shapes.Part("ring", dict(c=np.zeros(2), hs=(0.02, 0.01), inner=0.5, hz=0.01), (0.5, 0.5, 0.5))
    a = np.array([0.0, 0.015, 0.0, 0.025, 0.0])
    b = np.array([0.0, 0.0, 0.008, 0.0, 0.004])
    np.testing.assert_allclose(p.height(a, b), ShapeConfig().height * np.array([0.0, 0.01, 0.01, 0.0, 0.0]))
    taller = shapes.Part("ring", p.geo, p.colour, shapes=replace(ShapeConfig(), height=1.0))
    np.testing.assert_allclose(taller.height(a, b), [0.0, 0.01, 0.01, 0.0, 0.0])     # the height scale, per part


def test_markers_straddle_the_depth_masks_threshold():
    """Markers are thin enough that some lie under SearchConfig.depth_min_height_m (the real sample's
    depth mask misses 2 of its 4 marker images) and some stand above it."""
    a, b = _local_grid(0.0005)
    tops = np.array([families.make_object(0, oid, "bar", "Marker").height(a, b).max() for oid in range(40)])
    thr = SearchConfig().depth_min_height_m
    assert 0.2 < (tops < thr).mean() < 0.8
    assert tops.max() < 3 * thr


def test_window_depth_loses_structures_narrower_than_the_window():
    """``sensor.window_depth``: a raised strip narrower than the correlation window takes the table's
    depth, a wider block keeps its depth and its straight edges; k < 2 changes nothing."""
    k = TWIN.depth.window_px
    t = np.full((60, 80), 0.70)
    t[10:50, 20:20 + k // 2 + 1] = 0.68                               # a strip k//2 + 1 px wide
    t[15:45, 45:75] = 0.65                                            # a 30 x 30 px block
    seen = sensor.window_depth(t, k)
    assert seen.dtype == t.dtype and seen.shape == t.shape
    np.testing.assert_allclose(seen[10:50, 15:35], 0.70, atol=1e-6)   # the strip is gone
    np.testing.assert_allclose(seen[15:45, 50:70], 0.65, atol=1e-6)   # the block's edges away from its corners
    np.testing.assert_allclose(seen[20:40, 45:75], 0.65, atol=1e-6)
    assert (np.abs(seen - 0.65) < 1e-6).sum() > 0.97 * 30 * 30        # only the corners are rounded
    np.testing.assert_allclose(seen[:, :12], 0.70, atol=1e-6)         # the plane elsewhere unchanged
    assert sensor.window_depth(t, 1) is t


def _renders(plans, config: TwinConfig = TWIN, seed: int = 1):
    return [render.render_image(seed, p, config) for p in plans]


def test_positives_across_a_flat_top_keep_plates_on_the_object():
    """``RectConfig.pos_on_p``: positives on a wide flat-topped part open about its silhouette and
    keep their plates on it, so more positives have a plate on the object (here on parts of every
    height and not on the collar walls, with no family's own share)."""
    plan = twin.make_plan(60, 1, 0, 2)
    shoes = [p for p in plan if p.family == "shoe"][:2]
    assert len(shoes) == 2
    base = _rects_cfg(pos_on_min_z=0.0, pos_on_min_px=25.0, pos_on_wall_p=0.0, pos_on_family=(),
                      pos_wall_weight=0.5, pos_on_span=False)

    def plates_on(p_on):
        return np.mean([max(rects.plate_ends(res["mask"], q)) >= 0.2
                        for res in _renders(shoes, _rects_cfg(base, pos_on_p=p_on)) for q in res["pos"]])

    off, on = plates_on(0.0), plates_on(1.0)
    assert on > off + 0.2 and on > 0.8          # (shoes: the collar wall already puts one plate inside)


def _box_plans(n=3):
    """Plans of the first ``n`` "Box" objects of a 200-image plan (one image each)."""
    seen, out = set(), []
    for p in twin.make_plan(200, 1, 0, 2):
        if p.object_name == "Box" and p.object_id not in seen:
            seen.add(p.object_id)
            out.append(p)
    assert len(out) >= n
    return out[:n]


def _plates_on_share(plans, base: TwinConfig = TWIN, **fit) -> float:
    """The share of the positives of ``render_image(1, p)`` over ``plans``, with the RectConfig fields
    ``fit`` set on ``base``, whose plates lie on the rendered object as the calibration row counts them
    (:func:`bnsae.experiments.calibration._coverage_counts`)."""
    from bnsae.experiments.calibration import _coverage_counts
    counts = [_coverage_counts(r["mask"], r["pos"], r["neg"]) for r in _renders(plans, _rects_cfg(base, **fit))]
    return sum(c["pos_plates_on"] for c in counts) / sum(c["pos_n"] for c in counts)


def test_tall_boxes_stand_at_the_sample_boxes_height():
    """``ShapeConfig.tall_box`` maps the Box's height draw onto that range (m above the table, after
    the height scale); None leaves it drawn as the other boxes' (7-27 mm once scaled). The same draw
    either way, and the other boxes (decks of cards here) and the colours stay as they were."""
    sh = ShapeConfig()
    lo, hi = sh.tall_box
    assert (lo, hi) == (0.045, 0.16)

    def objects(name, cfg):
        return [families.make_object(0, i, "box", name, cfg) for i in range(40)]

    low_cfg = replace(sh, tall_box=None)
    tall, deck = objects("Box", sh), objects("Deck_of_Cards", sh)
    low, deck0 = objects("Box", low_cfg), objects("Deck_of_Cards", low_cfg)
    zt, zl = np.array([o.sites[0].ztop for o in tall]), np.array([o.sites[0].ztop for o in low])
    assert lo - 1e-9 <= zt.min() and zt.max() <= hi + 1e-9 and zl.max() < 0.03
    b0, b1 = sh.box_height
    u = (zl / sh.height - b0) / (b1 - b0)                                # the height draw, 0..1
    np.testing.assert_allclose(zt, lo + (hi - lo) * u, rtol=1e-9)
    assert [o.sites[0].ztop for o in deck] == [o.sites[0].ztop for o in deck0]
    assert all(o.parts[0].colour == q.parts[0].colour for o, q in zip(tall, low))
    assert all(abs(o.zmax - o.sites[0].ztop - 0.002) < 1e-6 for o in tall)     # the box is the top


def test_positives_across_a_tall_top_put_their_plates_on_its_sides():
    """On a part standing at least ``pos_on_min_z`` above the table (a tall box), a share
    ``pos_on_p`` of the positive draws opens about the silhouette, so that its plates lie on the
    box's sides (both plate thirds mostly on the rendered object, as the calibration row counts);
    with ``pos_on_p`` 0 the positives keep their plate ends off it, and above ``pos_on_min_z`` no part
    draws them."""
    plans = _box_plans(3)
    assert RectConfig().pos_on_p == 0.15 and RectConfig().pos_on_min_z == 0.014
    default = _plates_on_share(plans)
    none = _plates_on_share(plans, pos_on_p=0.0)
    too_high = _plates_on_share(plans, pos_on_p=1.0, pos_on_min_z=0.5)
    assert default > 0.3 and none < 0.1 and too_high < 0.1


def test_family_weights_thin_a_family_turn_by_turn():
    """``ShapeConfig.family_weights``: a family of weight w keeps each of its turns with probability w
    (the light bulb 0.25, as z.txt names Light_Bulb on 6 of its 1035 images); weight 0 drops it,
    no weights is the plain rotation (each family a ninth of the images)."""
    assert ShapeConfig().family_weights == (("bulb", 0.25),)

    def bulb_share(weights):
        plan = twin.make_plan(885, 0, 0, 11, replace(ShapeConfig(), family_weights=weights))
        assert len(plan) == 885 and [p.image_id for p in plan] == twin.image_ids(885)
        return np.mean([p.family == "bulb" for p in plan])

    assert bulb_share(()) == pytest.approx(1 / 9, abs=0.02)
    assert bulb_share((("bulb", 0.0),)) == 0.0
    assert 0.015 < bulb_share((("bulb", 0.25),)) < 0.05


@pytest.mark.parametrize("weights, says", [
    ((("lamp", 0.5),), "names no family"),
    ((("bulb", 1.5),), r"\[0, 1\]"),
    ((("bulb", -0.1),), r"\[0, 1\]"),
    (tuple((f, 0.0) for f, _ in ShapeConfig().families), "every family weight 0"),
])
def test_family_weights_that_cannot_plan_are_refused(weights, says):
    """A weight outside [0, 1], a name that is no family, or every family at 0 (which would leave the
    rotation turning forever) is a ValueError naming the problem, before any draw."""
    with pytest.raises(ValueError, match=says):
        twin.make_plan(20, 0, 0, 2, replace(ShapeConfig(), family_weights=weights))


def test_negatives_drawn_on_the_object_keep_their_middle_on_it():
    """``RectConfig.neg_middle_on`` (0.25): a negative of any kind but "off" is kept only with over a
    quarter of its middle third on the object, as the real annotators drew 98% of theirs; an "off"
    negative lies wholly beside it. Without the rule some negatives (the "edge" kind on thin parts)
    have their middle beside the object."""
    assert RectConfig().neg_middle_on == 0.25
    plan = twin.make_plan(60, 1, 0, 2)[:24]

    def middles(rule):
        return np.array([(rects.zone_fraction(res["mask"], q, 1 / 3, 2 / 3),
                          rects.zone_fraction(res["mask"], q, 0.0, 1.0, 9))
                         for res in _renders(plan, _rects_cfg(neg_middle_on=rule)) for q in res["neg"]])

    kept = middles(0.25)
    assert len(kept) > 30
    assert ((kept[:, 0] > 0.25) | (kept[:, 1] < 0.03)).all()
    free = middles(0.0)
    assert ((free[:, 0] <= 0.25) & (free[:, 1] >= 0.03)).any()


def test_saturation_maps_one_draw_by_hand():
    """``colours.saturation``: with no vivid or pale share it is ``rng.uniform(*saturation)`` bit for
    bit; with shares it maps the one draw piecewise (vivid, then pale, then the rest)."""
    cfg = ColourConfig()
    lo, hi = cfg.saturation
    assert cfg.vivid[0] == 0 and cfg.pale[0] == 0
    a, b = np.random.default_rng(3), np.random.default_rng(3)
    assert [colours.saturation(a.random()) for _ in range(500)] == [b.uniform(lo, hi) for _ in range(500)]
    mixed = replace(cfg, vivid=(0.2, (0.5, 0.9)), pale=(0.1, (0.0, 0.08)), saturation=(0.1, 0.45))
    assert colours.saturation(0.1, mixed) == pytest.approx(0.7)          # half-way through the vivid share
    assert colours.saturation(0.25, mixed) == pytest.approx(0.04)        # half-way through the pale share
    assert colours.saturation(0.37, mixed) == pytest.approx(0.135)       # the rest: 0.1 of its way at 0.37
    assert colours.saturation(0.65, mixed) == pytest.approx(0.275)       # ... and half-way at (0.3 + 1) / 2


def test_camera_without_the_mosaic_is_blur_then_white_noise():
    """``colour_camera`` with ``bayer`` False: the optics' 3x3 Gaussian, then ``noise`` times the
    normals, rounded and clipped (written out by hand here)."""
    rng = np.random.default_rng(0)
    rgb = rng.uniform(-20, 280, (16, 20, 3)).astype(np.float32)
    z = rng.standard_normal((16, 20, 3)).astype(np.float32)
    cfg = CameraConfig(bayer=False, noise=2.2, blur=0.7)
    want = np.clip(np.rint(cv2.GaussianBlur(rgb, (3, 3), 0.7) + z * np.float32(2.2)), 0, 255).astype(np.uint8)
    assert np.array_equal(sensor.colour_camera(rgb, z, cfg), want)


def test_camera_mosaic_keeps_flat_colours_and_puts_false_colour_at_edges():
    """``colour_camera`` with ``bayer``: an RGGB mosaic interpolated back. A flat colour comes back as
    it was (no noise, no blur); across a sharp grey step (no colour anywhere in the scene) the
    interpolation makes colour, the demosaiced camera's fringe the real images show (docs/twin.md,
    "A demosaiced colour camera"); with noise on, the flat grey's pixel colours spread less than white
    RGB noise of the same level."""
    clean = CameraConfig(bayer=True, noise=0.0, blur=0.0)
    flat = np.broadcast_to(np.float32([200, 100, 30]), (12, 12, 3)).copy()
    out = sensor.colour_camera(flat, np.zeros_like(flat), clean)
    assert (out[2:-2, 2:-2] == (200, 100, 30)).all()
    step = np.full((12, 12, 3), 40, np.float32)
    step[:, 6:] = 220                                                      # a vertical grey edge
    out = sensor.colour_camera(step, np.zeros_like(step), clean).astype(int)
    spread = out.max(-1) - out.min(-1)                                     # 0 where the pixel is grey
    assert spread[2:-2, 2:4].max() == 0 and spread[2:-2, 8:10].max() == 0   # flat sides stay grey
    assert spread[2:-2, 5:7].max() > 40                                    # colour at the step
    z = np.random.default_rng(1).standard_normal((64, 64, 3)).astype(np.float32)
    grey = np.full((64, 64, 3), 128, np.float32)
    noisy = replace(clean, noise=4.0)
    mosaic = sensor.colour_camera(grey, z, noisy).astype(float)
    white = sensor.colour_camera(grey, z, replace(noisy, bayer=False)).astype(float)
    chroma = lambda im: (im[4:-4, 4:-4, 0] - im[4:-4, 4:-4, 1]).std()    # noqa: E731
    assert 0.3 * chroma(white) < chroma(mosaic) < 0.9 * chroma(white)


def test_mask_span_is_the_run_of_object_pixels_through_the_centre():
    """``rects.mask_span``: the length of the run of mask pixels through a point along an angle,
    by hand on a 20 x 40 px block (0.5 px steps: a run of k pixels reads k px); 0 off the mask, and
    the run stops at the first gap."""
    m = np.zeros((geometry.H, geometry.W), bool)
    m[100:120, 200:240] = True                      # 20 rows, 40 columns
    m[100:120, 250:260] = True                      # another blob 10 px to the right, past a gap
    assert rects.mask_span(m, (220.0, 110.0), 0.0) == pytest.approx(40.0, abs=0.5)
    assert rects.mask_span(m, (220.0, 110.0), math.pi / 2) == pytest.approx(20.0, abs=0.5)
    assert rects.mask_span(m, (220.0, 110.0), math.pi) == pytest.approx(40.0, abs=0.5)   # either way
    assert rects.mask_span(m, (220.0, 110.0), math.pi / 4) == pytest.approx(20 * math.sqrt(2), abs=1.0)
    assert rects.mask_span(m, (245.0, 110.0), 0.0) == 0.0


def test_positives_across_a_top_open_no_wider_than_the_rendered_silhouette(monkeypatch):
    """``RectConfig.pos_on_span``: a positive drawn across a flat-topped part opens about the
    narrower of the part's outline and the silhouette as rendered through its centre
    (:func:`rects.mask_span`); off, the outline alone sets it. A stand-in span of 12 px shows the
    wiring: every box positive then opens at most 12 px, and off it is not consulted (on boxes the
    rendered silhouette is a few per cent narrower than the outline)."""
    plans = _box_plans(3)
    across = _rects_cfg(pos_on_p=1.0)
    assert across.rects.pos_on_span

    def openings(config):
        return np.concatenate([np.linalg.norm(r["pos"][:, 1] - r["pos"][:, 0], axis=1) for r in _renders(plans, config)])

    rendered = openings(across)
    monkeypatch.setattr(rects, "mask_span", lambda mask, centre, theta: 12.0)
    assert openings(across).max() <= 12.0 + 1e-6
    outline = openings(_rects_cfg(across, pos_on_span=False))     # the stand-in is not asked
    assert np.median(outline) > 30.0 and np.median(rendered) <= np.median(outline)


def test_shoes_draw_across_their_body_and_wall_at_their_own_shares():
    """A shoe's body (15-19 mm high, over ``pos_on_min_z`` 14 mm) draws across its top at the shoe's own
    share ``pos_on_family`` shoe (0.45; other families ``pos_on_p``), and its collar wall, where a
    draw across it keeps its plates on the wall's two faces (``pos_on_wall_p`` 1), takes
    ``pos_wall_weight`` (0.25) times a body's share of the draws. Either share, raised, puts more of
    the shoes' positives' plates on the shoe as the calibration row counts them; the family's share
    leaves the boxes as they were."""
    shoes = [p for p in twin.make_plan(200, 1, 0, 2) if p.family == "shoe"][:6]
    assert len(shoes) == 6
    assert RectConfig().pos_wall_weight == 0.25 and RectConfig().pos_on_family == (("shoe", 0.45),)
    default = _plates_on_share(shoes)
    assert _plates_on_share(shoes, pos_on_family=(("shoe", 0.0),)) < default - 0.1
    assert _plates_on_share(shoes, pos_on_family=(("shoe", 1.0),)) > default + 0.05
    wall_only = _rects_cfg(pos_on_family=(("shoe", 0.0),))                 # only the wall draws across
    assert _plates_on_share(shoes, wall_only, pos_wall_weight=4.0) > \
        _plates_on_share(shoes, wall_only, pos_wall_weight=0.25) + 0.05
    boxes = _box_plans(3)
    assert _plates_on_share(boxes, pos_on_family=()) == _plates_on_share(boxes, pos_on_family=(("shoe", 1.0),))


def test_a_zero_wall_weight_on_a_shoe_with_no_other_positive_site_is_an_error():
    """A shoe too wide to grasp across its body has the collar wall as its only positive site; with
    ``pos_wall_weight`` 0 no positive could be drawn, and rendering says so and names the object."""
    plan = next(p for p in twin.make_plan(400, 1, 0, 2) if p.family == "shoe"
                and [s.kind for s in families.make_object(1, p.object_id, "shoe", p.object_name).sites
                     if s.positive] == ["wall"])
    render.render_image(1, plan)                                       # the default weight draws
    with pytest.raises(ValueError, match=f"Shoe \\(object {plan.object_id}\\).*pos_wall_weight"):
        render.render_image(1, plan, _rects_cfg(pos_wall_weight=0.0))


def test_positive_plates_overlap_the_object_at_most_pos_plates_max():
    """``RectConfig.pos_plates_max`` (0.2): a positive is kept only while each of its plate ends (the
    outer 14% of the opening) has under that share on the rendered object (shoes' collar walls, where
    one plate goes inside, aside), so a larger value keeps positives whose ends overlap the object
    more."""
    assert RectConfig().pos_plates_max == 0.2
    base = _rects_cfg(pos_on_p=0.0)                       # no draws across a top, which keep their plates
    plan = [p for p in twin.make_plan(60, 1, 0, 2) if p.family != "shoe"][:12]

    def plates(v):
        return np.array([max(rects.plate_ends(res["mask"], q))
                         for res in _renders(plan, _rects_cfg(base, pos_plates_max=v)) for q in res["pos"]])

    tight, loose = plates(0.2), plates(0.5)
    assert tight.max() < 0.2 and loose.max() < 0.5
    assert (loose >= 0.2).mean() > 0.05


def test_the_default_camera_is_the_demosaiced_one():
    """The default colour camera: the Bayer mosaic behind optics of sigma 0.5 px, fitted to the real
    sample's edge fringe (docs/twin.md, "A demosaiced colour camera"); 8-bit RGB of the render's
    shape comes out."""
    assert TWIN.camera == CameraConfig(bayer=True, noise=2.2, blur=0.5)
    out = sensor.colour_camera(np.full((8, 10, 3), 100.0, np.float32), np.zeros((8, 10, 3), np.float32))
    assert out.dtype == np.uint8 and out.shape == (8, 10, 3)


def test_colour_with_a_saturation_range_maps_the_same_draw():
    """``rand_colour(rng, dark_p, sat_range)``: the same draws as without the range (dark or not, hue,
    saturation, value), the saturation mapped uniformly over the range from its draw by hand; without
    a range it is the object colours' own draw (:func:`colours.saturation`)."""
    import colorsys
    for seed in range(20):
        u = np.random.default_rng(seed).random(4)                          # dark?, hue, saturation, value
        plain = colours.rand_colour(np.random.default_rng(seed), 0.0)
        inked = colours.rand_colour(np.random.default_rng(seed), 0.0, (0.4, 0.9))
        h0, s0, v0 = colorsys.rgb_to_hsv(*plain[0])
        h1, s1, v1 = colorsys.rgb_to_hsv(*inked[0])
        assert not plain[1] and not inked[1]
        assert s1 == pytest.approx(0.4 + 0.5 * u[2], abs=1e-9)
        assert s0 == pytest.approx(colours.saturation(u[2]), abs=1e-9)
        assert v1 == pytest.approx(v0) and v0 == pytest.approx(0.35 + 0.6 * u[3])
        assert h1 == pytest.approx(h0, abs=1e-9)


def test_printed_labels_take_their_inks_saturation():
    """A box's printed label and a bottle's or can's label stripe are inked with
    ``ColourConfig.label_saturation`` and ``stripe_saturation``; the box's label at (0, 0.3) comes out
    paler than at the default (0.5, 1.0), the objects' own colours unchanged (docs/twin.md, "Printed
    labels"); a stripe of None takes the object colours' own draw."""
    import colorsys
    cfg = ColourConfig()
    assert cfg.label_saturation == (0.5, 1.0) and cfg.stripe_saturation == (0.4, 0.9)

    def inks(colour):
        box = [families.make_object(0, i, "box", "Box", ShapeConfig(), colour) for i in range(30)]
        bottle = [families.make_object(0, i, "bottle", "Bottle", ShapeConfig(), colour) for i in range(30)]
        sat = lambda c: colorsys.rgb_to_hsv(*c)[1]                          # noqa: E731
        return (np.array([sat(o.parts[0].tex["col2"]) for o in box]), [o.parts[0].colour for o in box],
                np.array([sat(o.parts[0].tex["col2"]) for o in bottle]))

    label, body, stripe = inks(cfg)
    assert label.min() >= 0.5 - 1e-9 and stripe.min() >= 0.4 - 1e-9 and stripe.max() <= 0.9 + 1e-9
    label0, body0, stripe0 = inks(replace(cfg, label_saturation=(0.0, 0.3), stripe_saturation=None))
    assert label0.max() <= 0.3 + 1e-9 and body0 == body
    lo, hi = cfg.saturation
    assert stripe0.max() <= hi + 1e-9 and np.median(stripe0) < np.median(stripe)


def test_a_changed_knob_changes_the_twin_and_its_marker(tmp_path):
    """A TwinConfig other than the default writes other files, records its settings in the marker,
    and is not taken for the default twin of the same sizes by ``is_complete``."""
    cfg = _rects_cfg(pos_on_p=0.30)
    assert cfg != TWIN and hash(cfg) != hash(TWIN) and TWIN.rects.pos_on_p == 0.15   # frozen, hashable
    with pytest.raises(AttributeError):
        cfg.rects.pos_on_p = 0.5                                            # frozen: replace(), not assignment
    kw = dict(images=2, seed=1, pointclouds=0, backgrounds=1, progress=False)
    a = twin.write_synthetic_dataset(tmp_path / "a", **kw)
    b = twin.write_synthetic_dataset(tmp_path / "b", config=replace(TWIN, camera=replace(TWIN.camera, noise=6.0)), **kw)
    assert (a / "01" / "pcd0100r.png").read_bytes() != (b / "01" / "pcd0100r.png").read_bytes()
    assert (a / "01" / "pcd0100cpos.txt").read_bytes() == (b / "01" / "pcd0100cpos.txt").read_bytes()
    mb = json.loads((b / twin.MARKER).read_text())
    assert mb["twin_config"]["camera"]["noise"] == 6.0 and "twin_config" not in json.loads((a / twin.MARKER).read_text())
    sizes = SynthConfig(images=2, seed=1, pointclouds=0, backgrounds=1)
    assert twin.is_complete(a, sizes) and not twin.is_complete(b, sizes) and twin.is_complete(b)
