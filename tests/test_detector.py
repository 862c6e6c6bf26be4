"""The grasp detector as a tool (bnsae.detector, bnsae.data.rgbd, bnsae.detector_cli): the model
file's round trip, format checks, every bad input, depth units, other image sizes, the CLI."""
import dataclasses
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import tifffile
import torch
from PIL import Image

from bnsae import config
from bnsae.data.cornell import load_dataset
from bnsae.data.rgbd import RGBDError, read_depth, read_frame
from bnsae.detector import FORMAT, Detector, ModelFileError, evaluate_model
from bnsae.detector_cli import main, pair_inputs

REPO = Path(__file__).resolve().parents[1]


def _tiny():
    """The CI profile with one mining pass over 3 images (no hard-negative round) and a coarser
    search (4 angles, 50 windows reranked): a few seconds to train, a fraction of one to search."""
    ci = config.profile("ci")
    return dataclasses.replace(ci, mining=dataclasses.replace(ci.mining, rounds=0, max_images=3),
                               search=dataclasses.replace(ci.search, angles_deg=(0, 45, 90, 135), rerank_top=50))


@pytest.fixture(scope="module")
def model(synth_root, tmp_path_factory):
    det = Detector.train(synth_root, prof=_tiny(), progress=False)
    path = tmp_path_factory.mktemp("model") / "model.bnsae"
    det.save(path)
    return det, path


@pytest.fixture(scope="module")
def image(synth_root):
    ds = load_dataset(synth_root)
    rec = next(r for r in ds.records if r.has_depth and len(r.pos))
    return rec.rgb_path, rec.depth_path, ds.load_rgb(rec), ds.load_depth(rec)


def _cli(capsys, *args):
    rc = main(["--quiet", *map(str, args)])
    out, err = capsys.readouterr()
    return rc, out, err


# --------------------------------------------------------------------------- the model file
def test_model_file_loads_weights_only_and_holds_everything(model, synth_root):
    det, path = model
    p = torch.load(path, weights_only=True)
    assert (p["format"], p["format_version"]) == FORMAT
    assert p["method"] == "sae+bnsae" and p["detector"] == "mined"
    sd = p["model"]["state_dict"]                                   # both layers and the classifier
    assert {"layer1.weight", "layer2.weight", "layer2.bn.running_var", "classifier.weight"} <= set(sd)
    assert json.loads(p["model"]["config"])["hidden"] == [64, 64]
    assert p["whitener"]["mean_"].shape == (4032,)
    for k, v in det.evaluator.model.state_dict().items():
        assert torch.equal(sd[k], v.cpu()), k
    prof = json.loads(p["profile"])
    plain = lambda c: json.loads(json.dumps(config.as_dict(c)))          # tuples as JSON lists
    assert prof == plain(_tiny())
    assert json.loads(p["search"]) == plain(_tiny().search)
    assert json.loads(p["features"])["preset"] == _tiny().features.preset
    td = json.loads(p["training_data"])
    assert td["images"] == len(load_dataset(synth_root).records) and td["images_trained"] > 0
    assert len(td["content_sha256"]) == 64
    back = Detector.load(path)
    assert back.profile == _tiny() and back.method == det.method and back.seed == det.seed


def test_fresh_process_gives_bit_identical_scores(model, image, tmp_path):
    det, path = model
    rgb, depth = image[:2]
    g = det.predict(rgb, depth, top=None)
    top = det.search.rerank_top                                      # ranked on the rescored mean, then the rest
    assert len(g) == g.n_candidates > 10 and (np.diff(g.score[:top]) <= 0).all() and (np.diff(g.score[top:]) <= 0).all()
    code = ("import sys, numpy as np, torch; torch.set_num_threads(int(sys.argv[4])); "
            "from bnsae.detector import Detector; "
            "g = Detector.load(sys.argv[1]).predict(sys.argv[2], sys.argv[3], top=None); "
            "np.savez(sys.argv[5], rects=g.rects, score=g.score, p=g.p_graspable)")
    out = tmp_path / "fresh.npz"
    r = subprocess.run([sys.executable, "-c", code, str(path), str(rgb), str(depth), str(torch.get_num_threads()),
                        str(out)], capture_output=True, text=True, timeout=300, cwd=REPO)
    assert r.returncode == 0, r.stderr
    with np.load(out) as z:
        assert np.array_equal(z["rects"], g.rects)
        assert np.array_equal(z["score"], g.score) and np.array_equal(z["p"], g.p_graspable)


def _rewrite(path, out, **changes):
    p = torch.load(path, weights_only=True)
    p.update(changes)
    torch.save(p, out)
    return out


def test_other_version_damaged_and_foreign_files_are_refused(model, tmp_path):
    _, path = model
    cases = {
        "version": (_rewrite(path, tmp_path / "v2.bnsae", format_version=2), "format version 2"),
        "foreign format": (_rewrite(path, tmp_path / "f.bnsae", format="something-else"), "not a bnsae detector file"),
        "missing entry": (_rewrite(path, tmp_path / "m.bnsae", whitener=None, model={}), "damaged model file"),
    }
    data = path.read_bytes()
    for cut in (len(data) // 2, len(data) - 50, 100):
        (tmp_path / f"cut{cut}.bnsae").write_bytes(data[:cut])
        cases[f"truncated at {cut}"] = (tmp_path / f"cut{cut}.bnsae", "damaged or truncated")
    (tmp_path / "text.bnsae").write_text("hello\n")
    cases["text"] = (tmp_path / "text.bnsae", "not a bnsae model file")
    torch.save({"a": torch.zeros(3)}, tmp_path / "tensors.pt")
    cases["other torch file"] = (tmp_path / "tensors.pt", "not a bnsae detector file")
    torch.save([1, 2], tmp_path / "list.pt")
    cases["a list"] = (tmp_path / "list.pt", "not a bnsae detector file")
    cases["missing"] = (tmp_path / "nope.bnsae", "model file not found")
    for name, (f, msg) in cases.items():
        with pytest.raises(ModelFileError, match=msg) as e:
            Detector.load(f)
        text = str(e.value)
        assert text.startswith(str(f)) and "\n" not in text, (name, text)


def test_save_is_atomic_and_refuses_a_folder(model, tmp_path):
    det, _ = model
    with pytest.raises(ModelFileError, match="is a folder"):
        det.save(tmp_path)
    out = det.save(tmp_path / "sub" / "m.bnsae")
    assert out.is_file() and not list(out.parent.glob(".*.tmp"))
    mask = os.umask(0)
    os.umask(mask)
    assert out.stat().st_mode & 0o777 == 0o666 & ~mask          # as a plain open() would, not the temp's 0600


# --------------------------------------------------------------------------- depth units, sizes
def test_depth_units_read_to_the_same_metres(image, tmp_path):
    _, tiff, _, depth = image
    m, unit = read_depth(tiff)
    assert unit == "m" and np.array_equal(m, depth)
    mm16 = np.round(depth * 1000).astype(np.uint16)
    Image.fromarray(mm16).save(tmp_path / "d.png")                        # what RealSense/Kinect tools write
    assert np.asarray(Image.open(tmp_path / "d.png")).dtype == np.uint16
    np.save(tmp_path / "m.npy", depth)
    np.save(tmp_path / "mm.npy", depth * 1000)
    np.save(tmp_path / "mm16.npy", mm16)
    tifffile.imwrite(tmp_path / "mm16.tiff", mm16)
    for name, exact in [("d.png", False), ("m.npy", True), ("mm.npy", False), ("mm16.npy", False),
                        ("mm16.tiff", False)]:
        d, u = read_depth(tmp_path / name)
        assert d.dtype == np.float32 and u == ("m" if name == "m.npy" else "mm"), name
        if exact:
            assert np.array_equal(d, depth)
        else:
            np.testing.assert_allclose(d, depth, atol=5.01e-4, rtol=1e-6, err_msg=name)   # mm rounding
    # the unit given overrides the rule; NaN and inf are "no data"
    d, u = read_depth(tmp_path / "mm.npy", unit="mm")
    assert u == "mm"
    nan = depth.copy()
    nan[:10] = np.nan
    nan[10:20] = np.inf
    np.save(tmp_path / "nan.npy", nan)
    d, _ = read_depth(tmp_path / "nan.npy")
    assert (d[:20] == 0).all() and np.array_equal(d[20:], depth[20:])


def test_a_2x_image_gives_rectangles_at_2x(model, image, tmp_path):
    det, _, = model
    rgb_path, tiff, rgb, depth = image
    g = det.predict(rgb, depth, top=10)
    big_rgb = np.repeat(np.repeat(rgb, 2, 0), 2, 1)                     # 1280x960, every pixel doubled
    big_d = np.repeat(np.repeat(depth, 2, 0), 2, 1)
    Image.fromarray(big_rgb).save(tmp_path / "big.png")
    np.save(tmp_path / "big.npy", big_d)
    gb = det.predict(tmp_path / "big.png", tmp_path / "big.npy", top=10)
    assert gb.size == (1280, 960) and gb.scale == 2.0
    assert np.array_equal(gb.score, g.score)                               # the same search ...
    np.testing.assert_allclose(gb.rects, 2 * g.rects + 0.5, atol=1e-9)     # ... mapped to the file's pixels
    cb, _, _, wb, hb = gb.params()
    c, _, _, w, h = g.params()
    np.testing.assert_allclose(wb, 2 * w)
    np.testing.assert_allclose(cb, 2 * c + 0.5)
    # half size: a bilinear/nearest resize up to 640x480, rectangles back at half the coordinates
    Image.fromarray(rgb[::2, ::2]).save(tmp_path / "small.png")
    np.save(tmp_path / "small.npy", depth[::2, ::2])
    gs = det.predict(tmp_path / "small.png", tmp_path / "small.npy", top=3)
    assert gs.size == (320, 240) and gs.scale == 0.5 and len(gs)
    assert (gs.rects[..., 0] > -1).all() and (gs.rects[..., 0] < 321).all()


def test_other_aspect_ratios_are_refused(image, tmp_path):
    rgb, depth = image[2], image[3]
    Image.fromarray(np.zeros((360, 640, 3), np.uint8)).save(tmp_path / "wide.png")
    np.save(tmp_path / "wide.npy", depth[:360])
    with pytest.raises(RGBDError, match=r"wide.png: image is 640x360, not 4:3"):
        read_frame(tmp_path / "wide.png", tmp_path / "wide.npy")


# --------------------------------------------------------------------------- bad input, CLI
@pytest.fixture(scope="module")
def bad_inputs(image, tmp_path_factory):
    rgb_path, tiff, rgb, depth = image
    d = tmp_path_factory.mktemp("bad")
    (d / "garbage.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"not really" * 20)
    Image.fromarray(rgb).save(d / "trunc.png")
    (d / "trunc.png").write_bytes((d / "trunc.png").read_bytes()[:2000])
    np.save(d / "small.npy", depth[::2, ::2])
    np.save(d / "zero.npy", np.zeros_like(depth))
    np.save(d / "nan.npy", np.full_like(depth, np.nan))
    np.save(d / "neg.npy", depth - 10)
    tifffile.imwrite(d / "trunc.tiff", depth)
    (d / "trunc.tiff").write_bytes((d / "trunc.tiff").read_bytes()[:500])
    Image.fromarray(np.round(depth * 1000).astype(np.uint16)).save(d / "mm.png")
    Image.fromarray(rgb).save(d / "rgb8.png")
    R, D = str(rgb_path), str(tiff)
    return {
        "missing rgb": ([d / "nope.png", D], "nope.png: RGB file not found"),
        "unreadable rgb": ([d / "garbage.png", D], "garbage.png: unreadable or truncated RGB image"),
        "truncated rgb": ([d / "trunc.png", D], "trunc.png: unreadable or truncated RGB image"),
        "missing depth": ([R, d / "nope.tiff"], "nope.tiff: depth file not found"),
        "truncated depth": ([R, d / "trunc.tiff"], "trunc.tiff: unreadable or truncated depth file"),
        "depth wrong shape": ([R, d / "small.npy"], "small.npy: depth is 320x240, the RGB image"),
        "depth all zero": ([R, d / "zero.npy"], "zero.npy: depth is zero everywhere"),
        "depth all NaN": ([R, d / "nan.npy"], "nan.npy: depth is NaN everywhere"),
        "negative depth": ([R, d / "neg.npy"], "neg.npy: .* negative depth"),
        "mm given for metres": ([R, D, "--depth-unit", "mm"], r"d.tiff: median depth .* m reading the pixels as "
                                                              r"mm \(as given\).* is the unit m\?"),
        "m given for mm": ([R, d / "mm.png", "--depth-unit", "m"], r"mm.png: median depth .* as m .* unit mm\?"),
        "8-bit depth": ([R, d / "rgb8.png"], "rgb8.png: depth PNG is 8-bit"),
    }


def test_every_bad_input_is_one_line_exit_2_and_nothing_drawn(model, bad_inputs, capsys, tmp_path):
    import re
    _, path = model
    for name, (args, msg) in bad_inputs.items():
        vis = tmp_path / f"{name.replace(' ', '_')}.png"
        rgb, depth, *rest = args
        rc, out, err = _cli(capsys, "predict", "--model", path, "--rgb", rgb, "--depth", depth, *rest,
                            "--vis", vis, "--json")
        assert rc == 2, (name, err)
        assert len(err.strip().splitlines()) == 1 and re.search(msg, err), (name, err)
        assert not vis.exists() and not out, name
        assert not list(tmp_path.glob(".*.tmp"))


def test_bad_model_files_through_the_cli(model, image, capsys, tmp_path):
    _, path = model
    p = torch.load(path, weights_only=True)
    p["format_version"] = 99
    torch.save(p, tmp_path / "v99.bnsae")
    (tmp_path / "cut.bnsae").write_bytes(path.read_bytes()[:5000])
    for f, msg in [(tmp_path / "v99.bnsae", "format version 99, this bnsae reads version 1"),
                   (tmp_path / "cut.bnsae", "cut.bnsae: damaged or truncated model file"),
                   (Path(image[0]), "not a bnsae model file")]:
        rc, out, err = _cli(capsys, "predict", "--model", f, "--rgb", image[0], "--depth", image[1],
                            "--vis", tmp_path / "v.png")
        assert rc == 2 and msg in err and len(err.strip().splitlines()) == 1, err
        assert not (tmp_path / "v.png").exists()


def test_predict_json_and_vis(model, image, capsys, tmp_path):
    _, path = model
    vis = tmp_path / "out.png"
    rc, out, err = _cli(capsys, "predict", "--model", path, "--rgb", image[0], "--depth", image[1], "--top", 3,
                        "--vis", vis, "--json")
    assert rc == 0, err
    lines = out.strip().splitlines()
    assert len(lines) == 1
    res = json.loads(lines[0])
    assert res["size"] == [640, 480] and res["depth_unit"] == "m" and len(res["grasps"]) == 3
    g = res["grasps"][0]
    assert set(g) == {"rank", "cx", "cy", "angle_deg", "width", "height", "score", "p_graspable", "corners"}
    assert 0 <= g["angle_deg"] < 180 and np.asarray(g["corners"]).shape == (4, 2)
    assert [x["score"] for x in res["grasps"]] == sorted((x["score"] for x in res["grasps"]), reverse=True)
    np.testing.assert_allclose(np.mean(g["corners"], 0), [g["cx"], g["cy"]])
    with Image.open(vis) as im:
        assert im.size == (640, 480)
        drawn = np.asarray(im.convert("RGB")).astype(int)
    assert (np.abs(drawn - image[2]).sum(-1) > 60).sum() > 100             # the rectangles are on it


def test_folders_and_globs_one_json_line_per_image(model, synth_root, capsys, tmp_path):
    _, path = model
    folder = sorted(p for p in Path(synth_root).iterdir() if p.is_dir() and list(p.glob("pcd*r.png")))[0]
    n = len(list(folder.glob("pcd*r.png")))
    pairs = pair_inputs(str(folder), str(folder))                          # Cornell names: paired by number
    assert len(pairs) == n and all(r.name[3:7] == d.name[3:7] for r, d in pairs)
    rgbs = sorted(folder.glob("pcd*r.png"))[:2]
    sub = tmp_path / "mine"
    sub.mkdir()
    for k, r in enumerate(rgbs):                                           # other names: sorted order
        (sub / f"img_{k}_color.png").symlink_to(r)
        (sub / f"img_{k}_depth.tiff").symlink_to(r.with_name(r.name.replace("r.png", "d.tiff")))
    assert [(r.name, d.name) for r, d in pair_inputs(str(sub / "*_color.png"), str(sub / "*_depth.tiff"))] == \
        [("img_0_color.png", "img_0_depth.tiff"), ("img_1_color.png", "img_1_depth.tiff")]
    vis = tmp_path / "vis"
    rc, out, err = _cli(capsys, "predict", "--model", path, "--rgb", sub / "*_color.png",
                        "--depth", sub / "*_depth.tiff", "--vis", vis, "--json", "--top", 2)
    assert rc == 0, err
    lines = [json.loads(x) for x in out.strip().splitlines()]
    assert [Path(x["rgb"]).name for x in lines] == ["img_0_color.png", "img_1_color.png"]
    assert sorted(p.name for p in vis.iterdir()) == ["img_0_color.grasps.png", "img_1_color.grasps.png"]
    rc, _, err = _cli(capsys, "predict", "--model", path, "--rgb", sub / "*_color.png", "--depth",
                      sub / "img_0_depth.tiff")
    assert rc == 2 and "paired in sorted order" in err
    rc, _, err = _cli(capsys, "predict", "--model", path, "--rgb", sub / "*.jpg", "--depth", sub)
    assert rc == 2 and "no RGB file matches" in err


def test_evaluate_model_reproduces_detect_on(model, synth_root, tmp_path, capsys):
    from bnsae.experiments.detection import detect_on
    _, path = model
    test_root = tmp_path / "test"                                        # 3 of the training images
    (test_root / "01").mkdir(parents=True)
    for f in sorted((Path(synth_root) / "01").glob("pcd010[0-2]*")):
        (test_root / "01" / f.name).symlink_to(f)
    for f in ("backgrounds", "z.txt"):
        if (Path(synth_root) / f).exists():
            (test_root / f).symlink_to(Path(synth_root) / f)
    per_image, summary = evaluate_model(path, test_root, progress=False)
    ref = detect_on(load_dataset(synth_root), load_dataset(test_root), "sae+bnsae", _tiny(), progress=False,
                    detector="mined")
    assert len(ref) == 3
    assert per_image["image_id"].tolist() == ref["image_id"].tolist()
    assert per_image["correct"].tolist() == ref["correct"].tolist()
    np.testing.assert_array_equal(per_image["best_iou"].to_numpy(), ref["best_iou"].to_numpy())
    assert summary["top1"] == pytest.approx(float(ref["correct"].mean()))
    assert summary["images"] == 3 and summary["images_also_trained_on"] == [100, 101, 102]   # seen in training
    sd = per_image["correct"].astype(float).std(ddof=1) / np.sqrt(3)
    assert summary["top1_std"] == pytest.approx(sd, nan_ok=True) and summary["spread"].startswith("standard error")
    # the rectangle metric's thresholds: IoU above 0 and any angle accept at least what the defaults do
    drawn = []
    loose, _ = evaluate_model(path, test_root, progress=False, iou_threshold=0.0, angle_threshold=90.0,
                              n_grasps=1, draw=lambda rec, rgb, g, title: drawn.append((rec.image_id, len(g))))
    assert (loose["correct"] >= per_image["correct"]).all() and (loose["topk"] == loose["correct"]).all()
    assert drawn == [(100, 1), (101, 1), (102, 1)]
    # the command line: detect --model reproduces it, draws every test image beside its positives
    vis = tmp_path / "vis"
    rc, out, err = _cli(capsys, "detect", "--train", test_root, "--model", path, "--vis", vis, "--n-grasps", 3, "--json")
    assert rc == 0, err
    res = json.loads(out)
    assert res["top1"] == summary["top1"] and res["protocol"] == "saved model" and res["n_grasps"] == 3
    assert sorted(p.name for p in vis.iterdir()) == [f"pcd010{i}.grasps.png" for i in range(3)]
    for args, msg in ((("--iou-threshold", 1.5), "--iou-threshold must be in [0, 1)"),
                      (("--n-grasps", 0), "--n-grasps must be at least 1"),
                      (("--folds", 2), "no --folds"), (("--method", "ggcnn"), "applies to the BN-SAE search")):
        rc, _, err = _cli(capsys, "detect", "--train", test_root, "--model", path, *args)
        assert rc == 2 and msg in err and len(err.strip().splitlines()) == 1


def test_summarise_spreads_over_folds_and_images():
    import pandas as pd
    from bnsae.detector import summarise
    df = pd.DataFrame({"fold": [0, 0, 1, 1], "correct": [1, 1, 0, 1], "topk": [1, 1, 1, 1],
                       "oracle": [1, 1, 1, 1], "best_iou": [0.5, 0.7, 0.1, 0.3]})
    s = summarise(df)
    assert s["top1"] == pytest.approx(0.75) and s["top1_std"] == pytest.approx(0.25)     # folds 1.0 and 0.5
    assert s["mean_best_iou"] == pytest.approx(0.4) and s["mean_best_iou_std"] == pytest.approx(0.2)
    assert s["top1_per_fold"] == [1.0, 0.5] and s["spread"] == "std over 2 folds"
    one = summarise(df.assign(fold=0))
    assert one["top1"] == pytest.approx(0.75) and one["top1_std"] == pytest.approx(0.5 / 2)   # std 0.5 / sqrt 4


def test_train_command_in_a_fresh_process(synth_root, tmp_path):
    out = tmp_path / "paper.bnsae"
    env = dict(os.environ, BNSAE_PROFILE="ci")
    cmd = [sys.executable, "-m", "bnsae.detector_cli", "--quiet", "train", "--data", str(synth_root), "--out",
           str(out), "--detector", "paper", "--profile", "ci", "--json"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=REPO, env=env)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["detector"] == "paper" and res["profile"] == "ci" and Path(res["out"]) == out
    assert Detector.load(out).detector == "paper"
    bad = subprocess.run([*cmd[:6], str(tmp_path / "none"), "--out", str(tmp_path / "x.bnsae")],
                         capture_output=True, text=True, timeout=120, cwd=REPO, env=env)
    assert bad.returncode == 2 and "no such folder" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x.bnsae").exists()


def test_held_back_objects_by_name_or_id(synth_root, capsys, tmp_path):
    from bnsae.detector import _held_back
    ds = load_dataset(synth_root)
    rec = ds.records[0]
    same = {r.image_id for r in ds.records if r.object_name == rec.object_name}
    assert _held_back(ds, [rec.object_name.upper()]) == same                 # z.txt names, any case
    assert _held_back(ds, [str(rec.object_id)]) == {r.image_id for r in ds.records if r.object_id == rec.object_id}
    assert _held_back(ds, []) == set()
    with pytest.raises(ValueError, match="no object named 'no_such_thing'"):
        _held_back(ds, ["No_Such_Thing"])
    out = tmp_path / "m.bnsae"
    rc, _, err = _cli(capsys, "train", "--data", synth_root, "--out", out, "--exclude-objects", "No_Such_Thing",
                      "--profile", "ci")
    assert rc == 2 and "no object named" in err and len(err.strip().splitlines()) == 1 and not out.exists()
