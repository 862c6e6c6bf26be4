"""Cornell ASCII PCD reader/writer (bnsae.data.pointcloud)."""
from __future__ import annotations


import numpy as np
import pytest

from bnsae.data.pointcloud import (PointCloudFormatError, format_pcd, pcd_to_images, range_image, read_pcd,
                                   write_pcd, z_image)

HEADER = ["# .PCD v.7 - Point Cloud Data file format", "FIELDS x y z rgb index", "SIZE 4 4 4 4 4",
          "TYPE F F F F U", "COUNT 1 1 1 1 1", "WIDTH 3", "HEIGHT 1", "VIEWPOINT 0 0 0 1 0 0 0", "POINTS 3",
          "DATA ascii"]
ROWS = ["-10.5 20.25 1000 0 0", "1.5 -2.5 900.125 0 641", "0 0 1500 0 307199"]


def _write(tmp_path, header=HEADER, rows=ROWS, name="pcd0100.txt", newline="\n"):
    p = tmp_path / name
    p.write_bytes(newline.join(list(header) + list(rows)).encode() + newline.encode())
    return p


def test_round_trip_and_exact_format(tmp_path):
    rng = np.random.default_rng(0)
    n = 500
    xyz = rng.normal(0, 400, (n, 3))
    index = np.sort(rng.choice(640 * 480, n, replace=False))
    p = write_pcd(tmp_path / "pcd0101.txt", xyz, index)
    lines = p.read_text().splitlines()
    assert lines[:10] == HEADER[:5] + [f"WIDTH {n}", "HEIGHT 1", "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {n}", "DATA ascii"]
    assert len(lines) == 10 + n
    assert lines[10].split()[3] == "0" and int(lines[10].split()[4]) == index[0]
    cloud = read_pcd(p)
    assert cloud["xyz"].dtype == np.float32 and cloud["xyz"].shape == (n, 3)
    assert cloud["index"].dtype == np.int64
    np.testing.assert_array_equal(cloud["index"], index)
    np.testing.assert_allclose(cloud["xyz"], xyz, atol=6e-4)          # 3 decimals, float32
    assert [q.name for q in tmp_path.iterdir()] == ["pcd0101.txt"]      # no temporary file left behind


def test_reader_tolerates_crlf_comments_and_version(tmp_path):
    header = HEADER[:1] + ["# written by hand", "VERSION .7"] + HEADER[1:]
    cloud = read_pcd(_write(tmp_path, header=header, newline="\r\n"))
    np.testing.assert_array_equal(cloud["index"], [0, 641, 307199])
    np.testing.assert_allclose(cloud["xyz"][1], [1.5, -2.5, 900.125])


def test_images_range_and_z(tmp_path):
    cloud = read_pcd(_write(tmp_path))
    xyz, valid = pcd_to_images(cloud)
    assert xyz.shape == (480, 640, 3) and xyz.dtype == np.float32 and valid.shape == (480, 640)
    assert valid.sum() == 3 and valid[0, 0] and valid[1, 1] and valid[479, 639]
    np.testing.assert_allclose(xyz[1, 1], [0.0015, -0.0025, 0.900125], rtol=1e-6)
    r = range_image(xyz)
    assert r[0, 0] == pytest.approx(np.sqrt(0.0105 ** 2 + 0.02025 ** 2 + 1.0), rel=1e-6)
    assert r[5, 5] == 0 and z_image(xyz)[479, 639] == pytest.approx(1.5)


BAD = {
    "missing FIELDS": (dict(header=[h for h in HEADER if not h.startswith("FIELDS")]), "missing FIELDS"),
    "malformed WIDTH": (dict(header=[("WIDTH three" if h.startswith("WIDTH") else h) for h in HEADER]), "WIDTH"),
    "no DATA line": (dict(header=HEADER[:-1], rows=[]), "no DATA"),
    "binary DATA": (dict(header=HEADER[:-1] + ["DATA binary"]), "ascii"),
    "fields lack index": (dict(header=[("FIELDS x y z rgb idx" if h.startswith("FIELDS") else h) for h in HEADER]),
                          "index"),
    "SIZE count": (dict(header=[("SIZE 4 4 4 4" if h.startswith("SIZE") else h) for h in HEADER]), "SIZE"),
    "unknown key": (dict(header=HEADER[:3] + ["COLOUR red"] + HEADER[3:]), "unknown header key"),
    "too few rows": (dict(rows=ROWS[:2]), "2 data rows but POINTS says 3"),
    "too many rows": (dict(rows=ROWS + ["1 1 1 0 5"]), "4 data rows"),
    "short row": (dict(rows=[ROWS[0], "1.5 -2.5 900 0", ROWS[2]]), "4 columns, expected 5"),
    "long row": (dict(rows=[ROWS[0], ROWS[1] + " 7", ROWS[2]]), "6 columns, expected 5"),
    "all rows long": (dict(rows=[r + " 7" for r in ROWS]), "6 columns, expected 5"),
    "non-numeric": (dict(rows=[ROWS[0], "1.5 abc 900 0 641", ROWS[2]]), "non-numeric value 'abc'"),
    "index outside": (dict(rows=ROWS[:2] + ["0 0 1500 0 307200"]), "outside the 640x480 image"),
    "negative index": (dict(rows=ROWS[:2] + ["0 0 1500 0 -1"]), "outside"),
    "fractional index": (dict(rows=ROWS[:2] + ["0 0 1500 0 12.5"]), "not an integer"),
    "WIDTH*HEIGHT": (dict(header=[("HEIGHT 2" if h.startswith("HEIGHT") else h) for h in HEADER]), "WIDTH*HEIGHT"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_format_errors_name_file_and_problem(tmp_path, case):
    kwargs, problem = BAD[case]
    p = _write(tmp_path, **kwargs)
    with pytest.raises(PointCloudFormatError) as ei:
        read_pcd(p)
    msg = str(ei.value)
    assert msg.startswith(str(p)), msg
    assert problem in msg, msg
    assert isinstance(ei.value, ValueError) and ei.value.path == str(p)


def test_missing_file_is_a_format_error(tmp_path):
    with pytest.raises(PointCloudFormatError, match="cannot read"):
        read_pcd(tmp_path / "nope.txt")


def test_writer_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError):
        format_pcd(np.zeros((2, 3)), [0])
    with pytest.raises(ValueError):
        format_pcd(np.zeros((1, 3)), [640 * 480])
    with pytest.raises(ValueError):
        format_pcd(np.full((1, 3), np.nan), [0])


def test_large_cloud_round_trip(tmp_path):
    """A Kinect-sized cloud (300k points) round-trips (its speed is benchmarked, not tested)."""
    rng = np.random.default_rng(1)
    n = 300_000
    xyz = rng.normal(0, 500, (n, 3))
    index = np.sort(rng.choice(640 * 480, n, replace=False))
    cloud = read_pcd(write_pcd(tmp_path / "big.txt", xyz, index))
    assert len(cloud["index"]) == n
    np.testing.assert_array_equal(cloud["index"], index)
    np.testing.assert_allclose(cloud["xyz"], xyz, atol=6e-4, rtol=1e-6)
