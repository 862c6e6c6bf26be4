"""The twin's output, byte for byte: a small default twin and the first images of the paper's
885-image twin hash to the stored table ``tests/twin_bytes.json``.

The table pins what the twin writes; a change to the twin's code that is meant to change no
output (a refactor, a speed-up) must leave every hash as it is. A change that does change the
output updates the table (``python tests/test_twin_bytes.py --write``) and the twin's
``TWIN_VERSION``, so that cached twins are regenerated.
"""
from __future__ import annotations

import hashlib
import json
import sys
import tempfile
from pathlib import Path

TABLE = Path(__file__).with_name("twin_bytes.json")
SMALL = dict(images=12, seed=0, pointclouds=2, backgrounds=2)     # >= 10 images: every quirk once
PAPER_FIRST = 3                                                   # images of the 885-image twin


def _hashes(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def small_twin(tmp: Path) -> dict[str, str]:
    """Every file of a 12-image default twin (images, depth, rectangles, point clouds, backgrounds,
    z.txt, the marker)."""
    from bnsae.data.twin import write_synthetic_dataset
    return _hashes(write_synthetic_dataset(tmp / "small", progress=False, **SMALL))


def paper_first_images(tmp: Path) -> dict[str, str]:
    """The files of the first images of the default 885-image twin (seed 0, 40 point clouds, 11
    backgrounds), rendered from its plan without writing the other 882."""
    from bnsae.data.twin.files import write_image
    from bnsae.data.twin.plan import make_plan
    out = tmp / "paper"
    (out / "01").mkdir(parents=True)
    for p in make_plan(885, 0, 40, 11)[:PAPER_FIRST]:
        write_image(out, 0, p)
    return _hashes(out)


def compute(tmp: Path) -> dict:
    return dict(small=small_twin(tmp), paper_first=paper_first_images(tmp))


def test_twin_writes_the_stored_bytes(tmp_path):
    want = json.loads(TABLE.read_text())
    got = compute(tmp_path)
    for part in ("small", "paper_first"):
        assert sorted(got[part]) == sorted(want[part]), f"{part}: another set of files"
        changed = sorted(k for k in want[part] if got[part][k] != want[part][k])
        assert not changed, f"{part}: {len(changed)} files differ from tests/twin_bytes.json: {changed[:8]}"


if __name__ == "__main__" and "--write" in sys.argv:
    with tempfile.TemporaryDirectory() as d:
        TABLE.write_text(json.dumps(compute(Path(d)), indent=1, sort_keys=True) + "\n")
    print(f"wrote {TABLE}")
