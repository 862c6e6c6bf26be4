"""The real-dataset fetch helper, on archives the test builds (no network here)."""
import tarfile
import zipfile

import pytest

from bnsae.data.fetch import FetchError, fetch, unpack


@pytest.fixture
def archives(tmp_path, real_root):
    tgz = tmp_path / "data01.tar.gz"
    with tarfile.open(tgz, "w:gz") as t:
        for i in (100, 101, 102):
            for s in ("r.png", "d.tiff", "cpos.txt", "cneg.txt"):
                t.add(real_root / "01" / f"pcd{i:04d}{s}", arcname=f"01/pcd{i:04d}{s}")
        t.add(real_root / "z.txt", arcname="z.txt")
    zp = tmp_path / "backgrounds.zip"
    with zipfile.ZipFile(zp, "w") as z:
        for p in (real_root / "backgrounds").iterdir():
            z.write(p, f"backgrounds/{p.name}")
    return tgz, zp


@pytest.mark.real_data
def test_fetch_from_urls_and_verify(tmp_path, archives):
    urls = [a.as_uri() for a in archives]
    report = fetch(tmp_path / "cornell", urls=urls, progress=False)
    assert report.images == 3 and report.backgrounds == 11 and report.positive > 0
    assert not (tmp_path / "cornell" / ".downloads").exists()


@pytest.mark.real_data
def test_fetch_local_archives(tmp_path, archives):
    report = fetch(tmp_path / "c2", archives=list(archives), progress=False)
    assert report.images == 3


def test_bad_archives(tmp_path):
    bad = tmp_path / "x.tar.gz"
    bad.write_bytes(b"not an archive")
    with pytest.raises(FetchError, match="not a tar or zip"):
        unpack(bad, tmp_path / "o")
    evil = tmp_path / "evil.tar"
    with tarfile.open(evil, "w") as t:
        f = tmp_path / "f.txt"
        f.write_text("x")
        t.add(f, arcname="../escape.txt")
    with pytest.raises(FetchError, match="outside"):
        unpack(evil, tmp_path / "o")
    with pytest.raises(FetchError, match="download failed"):
        fetch(tmp_path / "o2", urls=[(tmp_path / "missing.tar.gz").as_uri()], progress=False)
