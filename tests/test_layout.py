"""The code's layout rules (docs/architecture.md): one cache-key helper, imports at the top.

These read the source with :mod:`ast`, so they hold for code no other test runs."""
import ast
from pathlib import Path

import pytest

from bnsae import cache

PKG = Path(__file__).resolve().parents[1] / "bnsae"
MODULES = sorted(p for p in PKG.rglob("*.py"))

# Function-local imports that stay, and why (docs/architecture.md, "Imports"). Anything else a
# function imports belongs at the top of its module.
LOCAL_IMPORTS_ALLOWED = {
    "cli.py": "*",                                   # `python -m bnsae --help` loads no torch: each command imports its own
    "config.py": {"torch"},                          # config is imported first by everything; torch only for device()
    "data/cornell.py": {"pandas", "PIL", "tifffile", ".pointcloud"},   # the reader stays a leaf (test_paper)
    "data/pointcloud.py": {"pandas"},                # imported by the reader, a leaf
    "features/steps.py": {"open3d"},                 # optional, heavy: only for FeatureConfig.normals == "open3d"
    "baselines.py": {"open3d"},                      # optional, heavy: only for the FPFH baseline
    "reproduce.py": {"open3d"},                      # optional: only to print its version
    "html.py": {"nbconvert", "nbconvert.filters"},   # heavy: only when a page is written
}


def _local_imports(tree):
    out = []
    for fn in ast.walk(tree):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for node in ast.walk(fn):
                if isinstance(node, ast.Import):
                    out += [(node.lineno, a.name) for a in node.names]
                elif isinstance(node, ast.ImportFrom):
                    out.append((node.lineno, "." * node.level + (node.module or "")))
    return out


def test_function_local_imports_are_only_the_documented_ones():
    bad = []
    for path in MODULES:
        rel = path.relative_to(PKG).as_posix()
        allowed = LOCAL_IMPORTS_ALLOWED.get(rel, set())
        if allowed == "*":
            continue
        for line, mod in _local_imports(ast.parse(path.read_text())):
            if mod not in allowed:
                bad.append(f"bnsae/{rel}:{line} imports {mod} inside a function")
    assert not bad, "\n".join(bad)


def test_every_cache_key_comes_from_make_key():
    """No key is built by hand: no module but cache.py defines a *_VERSION for a cache key or writes a
    "code"/"version" entry into a dict, and every module that calls cached() calls make_key()."""
    bad = []
    for path in MODULES:
        rel = path.relative_to(PKG).as_posix()
        if rel == "cache.py":
            continue
        tree = ast.parse(path.read_text())
        for node in tree.body:
            for t in getattr(node, "targets", []):
                if isinstance(t, ast.Name) and t.id.endswith("_VERSION") and t.id != "TWIN_VERSION":  # the twin marker's identity
                    bad.append(f"bnsae/{rel}: defines {t.id}")
        calls = {getattr(n.func, "attr", getattr(n.func, "id", None))
                 for n in ast.walk(tree) if isinstance(n, ast.Call)}
        for n in ast.walk(tree):
            if isinstance(n, ast.Dict) and any(isinstance(k, ast.Constant) and k.value in ("code", "version")
                                               for k in n.keys):
                bad.append(f"bnsae/{rel}:{n.lineno}: a dict with a 'code'/'version' entry")
        if "cached" in calls and "make_key" not in calls:
            bad.append(f"bnsae/{rel}: calls cached() without make_key()")
    assert not bad, "\n".join(bad)


def test_make_key_names_each_stage_version():
    k = cache.make_key(("features", "train"), a=1)
    assert k == {"a": 1, "code": {"features": cache.CODE_VERSIONS["features"],
                                  "train": cache.CODE_VERSIONS["train"]}}
    assert cache.make_key("features", a=1) == cache.make_key(("features",), a=1)


def test_a_version_bump_moves_exactly_the_keys_that_name_its_stage(monkeypatch):
    feats = lambda: cache.key_hash(cache.make_key("features", root="r"))
    mined = lambda: cache.key_hash(cache.make_key(("mining", "train", "features"), root="r"))
    f0, m0 = feats(), mined()
    monkeypatch.setitem(cache.CODE_VERSIONS, "mining", cache.CODE_VERSIONS["mining"] + 1)
    assert feats() == f0 and mined() != m0


def test_make_key_errors():
    with pytest.raises(KeyError, match="unknown stage"):
        cache.make_key("featurs", a=1)
    with pytest.raises(ValueError, match="reserved"):
        cache.make_key("features", code=1)
