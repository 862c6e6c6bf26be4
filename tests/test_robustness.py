"""Robustness suite: bad input gets a clear error naming the file, or a counted skip;
caches never serve a corrupt or foreign entry."""
from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest
import torch

from bnsae import config
from bnsae.data.cornell import CornellFormatError, load_dataset


def _copy_images(real_root, dst, ids=(100, 101, 102)):
    (dst / "01").mkdir(parents=True)
    for i in ids:
        for s in ("r.png", "d.tiff", "cpos.txt", "cneg.txt"):
            shutil.copy(real_root / "01" / f"pcd{i:04d}{s}", dst / "01")
    shutil.copy(real_root / "z.txt", dst / "z.txt")
    return dst


@pytest.mark.real_data
@pytest.mark.parametrize("body,msg", [
    ("FIELDS x y z rgb index\nSIZE 4 4 4 4 4\nTYPE F F F F U\nCOUNT 1 1 1 1 1\nWIDTH 2\nHEIGHT 1\n"
     "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n1 2 3 0 5\n", "2"),                      # short body
    ("FIELDS x y z rgb index\nGARBAGE\nDATA ascii\n1 2 3 0 5\n", ""),                       # bad header
    ("FIELDS x y z rgb index\nSIZE 4 4 4 4 4\nTYPE F F F F U\nCOUNT 1 1 1 1 1\nWIDTH 1\nHEIGHT 1\n"
     "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 1\nDATA ascii\n1 2 abc 0 5\n", ""),                      # non-numeric
])
def test_bad_point_cloud_through_the_dataset(tmp_path, real_root, body, msg):
    root = _copy_images(real_root, tmp_path / "r", ids=(100,))
    (root / "01" / "pcd0100d.tiff").unlink()
    (root / "01" / "pcd0100.txt").write_text(body)
    ds = load_dataset(root)
    with pytest.raises(CornellFormatError) as e:
        ds.load_depth(ds.records[0])
    assert "pcd0100.txt" in str(e.value) and msg in str(e.value)


@pytest.mark.real_data
def test_image_without_depth_is_a_counted_skip(tmp_path, real_root):
    from bnsae.features import dataset_features
    root = _copy_images(real_root, tmp_path / "r")
    (root / "01" / "pcd0101d.tiff").unlink()
    ds = load_dataset(root)
    assert ds.report.no_depth == 1
    fs = dataset_features(ds, progress=False)
    assert fs.skipped == 1 and list(fs.skipped_ids) == [101]
    assert 101 not in set(fs.image_ids.tolist())
    assert len(fs.y) == len(ds.record(100).pos) + len(ds.record(100).neg) + len(ds.record(102).pos) + \
        len(ds.record(102).neg)


@pytest.mark.real_data
def test_bad_depth_values_stop_feature_extraction(tmp_path, real_root):
    import tifffile
    from bnsae.features import dataset_features
    root = _copy_images(real_root, tmp_path / "r")
    d = tifffile.imread(root / "01" / "pcd0102d.tiff")
    d[5, 5] = np.inf
    tifffile.imwrite(root / "01" / "pcd0102d.tiff", d)
    with pytest.raises(CornellFormatError, match="pcd0102d.tiff.*NaN/inf"):
        dataset_features(load_dataset(root), progress=False)


@pytest.mark.real_data
def test_truncated_feature_cache_is_rebuilt(tmp_path, real_root, monkeypatch):
    from bnsae.features import dataset_features
    monkeypatch.setenv("BNSAE_HOME", str(tmp_path / "home"))
    ds = load_dataset(_copy_images(real_root, tmp_path / "r"))
    first = dataset_features(ds, progress=False)
    (entry,) = (tmp_path / "home" / "data" / "cache" / "features").glob("*.npz")
    entry.write_bytes(entry.read_bytes()[: entry.stat().st_size // 3])       # a run died mid-write
    again = dataset_features(ds, progress=False)
    np.testing.assert_array_equal(first.x, again.x)


def _toy(n=120, d=70, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, d, generator=g)
    return dict(x_train=x, mask_train=torch.ones_like(x), y_train=(x[:, 0] > 0).long())


def test_cached_model_from_other_configuration_is_not_used(tmp_path, monkeypatch):
    from bnsae import training as T
    monkeypatch.setenv("BNSAE_HOME", str(tmp_path))
    prof = config.profile("ci")
    quick = dict(train=dataclasses.replace(prof.train, pretrain_iters=3, finetune_epochs=0),
                 sae=dataclasses.replace(prof.sae, hidden=8), bnsae=dataclasses.replace(prof.bnsae, hidden=6),
                 plain_sae=dataclasses.replace(prof.plain_sae, hidden=6))
    data = _toy()
    a = T.train_cached("sae+bnsae", **data, **quick, seed=0, device="cpu", progress=False)
    other = dict(quick, sae=dataclasses.replace(quick["sae"], hidden=10))
    b = T.train_cached("sae+bnsae", **data, **other, seed=0, device="cpu", progress=False)
    assert not b.from_cache and b.model.layer1.weight.shape[0] == 10 and a.model.layer1.weight.shape[0] == 8
    # a truncated model entry is rebuilt, not loaded
    entries = sorted((tmp_path / "data" / "cache" / "models").glob("*.pt"), key=lambda p: p.stat().st_mtime)
    entries[0].write_bytes(entries[0].read_bytes()[:200])
    c = T.train_cached("sae+bnsae", **data, **quick, seed=0, device="cpu", progress=False)
    assert not c.from_cache
    assert torch.equal(c.model.layer1.weight, a.model.layer1.weight)          # deterministic rebuild


def test_default_data_resolution(tmp_path, monkeypatch, real_root):
    from bnsae.data import default
    monkeypatch.setenv("BNSAE_DATA", str(real_root))
    assert default.default_root() == real_root.resolve()
    assert default.real_sample_root().resolve() == real_root.resolve()
    fake = tmp_path / "syn"
    fake.mkdir()
    (fake / "SYNTH_COMPLETE.json").write_text("{}")
    monkeypatch.setenv("BNSAE_DATA", str(fake))       # a synthetic root is never the "real" comparison
    assert default.default_root() == fake.resolve()
    found = default.real_sample_root()
    assert found is None or found.resolve() == real_root.resolve()
    assert "synthetic twin" in default.describe_source(fake)


def test_default_twin_from_an_older_generator_is_regenerated(tmp_path, monkeypatch):
    """The default synthetic root is regenerated when its marker names another generator
    version (or config), and used as it is when it matches."""
    import json
    from bnsae import config
    from bnsae.data import default, twin
    monkeypatch.delenv("BNSAE_DATA", raising=False)
    monkeypatch.setenv("BNSAE_HOME", str(tmp_path))
    prof = config.profile("ci")
    root = config.synthetic_root(prof)
    root.mkdir(parents=True)
    s = prof.synth
    marker = {"config": dict(images=s.images, seed=s.seed, pointclouds=s.pointclouds, backgrounds=s.backgrounds),
              "generator": twin.dataset.TWIN_NAME, "generator_version": twin.TWIN_VERSION - 1}
    (root / twin.MARKER).write_text(json.dumps(marker))
    calls = []
    monkeypatch.setattr(twin, "ensure_synthetic", lambda r, c: calls.append((r, c)))
    assert default.default_root(prof) == root and calls == [(root, s)]
    marker["generator_version"] = twin.TWIN_VERSION
    (root / twin.MARKER).write_text(json.dumps(marker))
    calls.clear()
    assert default.default_root(prof) == root and calls == []
