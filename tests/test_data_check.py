"""`data check` opens every file: each kind of bad file is listed (text and --json), all of them, exit 2."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from bnsae.cli import main
from bnsae.data.pointcloud import write_pcd

IDS = (100, 101, 102)


@pytest.fixture
def good_root(tmp_path, synth_root):
    """Three synthetic images (each with a small point cloud), their backgrounds and z.txt."""
    root = tmp_path / "cornell"
    (root / "01").mkdir(parents=True)
    for i in IDS:
        for s in ("r.png", "d.tiff", "cpos.txt", "cneg.txt"):
            shutil.copy(synth_root / "01" / f"pcd{i:04d}{s}", root / "01")
        rng = np.random.default_rng(i)
        write_pcd(root / "01" / f"pcd{i:04d}.txt", rng.uniform(-300, 900, (50, 3)),
                  rng.choice(640 * 480, 50, replace=False))
    shutil.copytree(synth_root / "backgrounds", root / "backgrounds")
    zlines = [ln for ln in (synth_root / "z.txt").read_text().splitlines() if int(ln.split()[0]) in IDS]
    (root / "z.txt").write_text("\n".join(zlines) + "\n")
    return root


def _check(root, capsys, *extra):
    code = main(["--quiet", "data", "check", str(root), *extra])
    out = capsys.readouterr()
    return code, out.out, out.err


def _truncate(p):
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


def _small_png(p):
    from PIL import Image
    Image.new("RGB", (320, 240)).save(p)


def _pcd_rows(p):
    lines = p.read_text().splitlines()
    p.write_text("\n".join(lines[:-5]) + "\n")                     # 5 data rows fewer than POINTS


def _pcd_header(p):
    text = p.read_text().replace("FIELDS x y z rgb index", "FIELDS x y rgb index")
    p.write_text(text)


def _tiff_nan(p):
    import tifffile
    d = tifffile.imread(p)
    d[10, 10] = np.nan
    tifffile.imwrite(p, d)


def _tiff_rgb(p):
    import tifffile
    tifffile.imwrite(p, np.ones((480, 640, 3), np.float32), photometric="rgb")


def _rect_bad(p):
    p.write_text("1 2\n3 x\n")


def _first_background(root):
    return sorted((root / "backgrounds").glob("pcdb*r.png"))[0]


CASES = {   # kind -> (file under the root, how to break it, words of the problem)
    "truncated png": (lambda r: r / "01" / "pcd0101r.png", _truncate, "truncated"),
    "missing png": (lambda r: r / "01" / "pcd0101r.png", lambda p: p.unlink(), "RGB image missing"),
    "small png": (lambda r: r / "01" / "pcd0101r.png", _small_png, "320x240, expected 640x480"),
    "truncated tiff": (lambda r: r / "01" / "pcd0102d.tiff", _truncate, "truncated TIFF"),
    "nan tiff": (lambda r: r / "01" / "pcd0102d.tiff", _tiff_nan, "NaN/inf"),
    "3-channel tiff": (lambda r: r / "01" / "pcd0102d.tiff", _tiff_rgb, "3 channels"),
    "pcd row count": (lambda r: r / "01" / "pcd0100.txt", _pcd_rows, "45 data rows but POINTS says 50"),
    "pcd header": (lambda r: r / "01" / "pcd0100.txt", _pcd_header, "lack 'z'"),
    "background": (_first_background, _small_png, "320x240"),
    "rectangles": (lambda r: r / "01" / "pcd0101cpos.txt", _rect_bad, "line 2: non-numeric value"),
}


def test_good_root_is_clean(good_root, capsys):
    code, out, err = _check(good_root, capsys, "--json")
    d = json.loads(out)
    assert code == 0 and d["bad_files"] == [] and d["images"] == 3 and d["point_clouds"] == 3, err


@pytest.mark.parametrize("kind", CASES)
def test_each_bad_file_kind_is_listed(good_root, capsys, kind):
    where, breaker, words = CASES[kind]
    path = where(good_root)
    clean = json.loads(_check(good_root, capsys, "--json")[1])
    from bnsae.data.cornell import load_dataset
    before = {r.image_id: r for r in load_dataset(good_root).records}
    breaker(path)
    code, out, err = _check(good_root, capsys)
    assert code == 2
    lines = [ln for ln in err.splitlines() if not ln.startswith("error:")]
    assert len(lines) == 1 and lines[0].startswith(f"{path.resolve()}: ") and words in lines[0], err
    assert "1 bad file" in err.splitlines()[-1]
    code, out, _ = _check(good_root, capsys, "--json")
    d = json.loads(out)
    assert code == 2 and len(d["bad_files"]) == 1
    assert d["bad_files"][0]["file"] == str(path.resolve()) and words in d["bad_files"][0]["problem"]
    if kind == "background":                          # a bad background is not counted, images stay usable
        assert d["backgrounds"] == clean["backgrounds"] - 1 and d["positive"] == clean["positive"]
    else:                                             # nothing bad is counted as usable
        r = before[int(path.name[3:7])]
        assert d["bad_images"] == 1 and d["images"] == 3
        assert d["positive"] == clean["positive"] - len(r.pos) and d["negative"] == clean["negative"] - len(r.neg)


def test_quick_skips_the_pixels(good_root, capsys):
    _truncate(good_root / "01" / "pcd0101r.png")
    code, out, _ = _check(good_root, capsys, "--quick", "--json")
    assert code == 0 and json.loads(out)["bad_files"] == []
    _rect_bad(good_root / "01" / "pcd0100cneg.txt")            # rectangles are still parsed
    code, out, _ = _check(good_root, capsys, "--quick", "--json")
    assert code == 2 and [b["file"] for b in json.loads(out)["bad_files"]] == [
        str((good_root / "01" / "pcd0100cneg.txt").resolve())]


def test_several_bad_files_are_all_listed(good_root):
    """Through a real subprocess, as a user runs it: three different bad files, all named."""
    broken = {good_root / "01" / "pcd0100.txt": _pcd_rows, good_root / "01" / "pcd0101r.png": _truncate,
              good_root / "01" / "pcd0102d.tiff": _truncate, _first_background(good_root): _truncate}
    for p, f in broken.items():
        f(p)
    cmd = [sys.executable, "-m", "bnsae", "--quiet", "data", "check", str(good_root)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    listed = [ln.split(": ")[0] for ln in r.stderr.splitlines() if not ln.startswith("error:")]
    assert sorted(listed) == sorted(str(p.resolve()) for p in broken)
    assert "4 bad file(s)" in r.stderr and "3 image(s) unusable" in r.stderr
    r = subprocess.run(cmd + ["--json"], capture_output=True, text=True, timeout=300)
    d = json.loads(r.stdout)
    assert r.returncode == 2 and len(d["bad_files"]) == 4 and d["positive"] == d["negative"] == 0
    assert {"images", "objects", "positive", "negative", "dropped_nan", "no_depth", "empty_files"} <= set(d)


def test_fetch_with_bad_files_keeps_them_and_names_what_to_download(tmp_path, good_root):
    import tarfile
    from bnsae.data.fetch import FetchError, fetch
    _truncate(good_root / "01" / "pcd0101r.png")
    tgz = tmp_path / "data01.tar.gz"
    with tarfile.open(tgz, "w:gz") as t:
        t.add(good_root / "01", arcname="01")
        t.add(good_root / "z.txt", arcname="z.txt")
    out = tmp_path / "fetched"
    with pytest.raises(FetchError, match=r"1 bad file.*Re-download data01\.tar\.gz"):
        fetch(out, archives=[tgz], progress=False)
    assert (out / "01" / "pcd0100r.png").exists() and (out / "01" / "pcd0101r.png").exists()
    note = (out / "BAD_FILES.txt").read_text()
    assert "pcd0101r.png" in note and "data01.tar.gz" in note
