"""Project hygiene: pyproject, requirements.lock and environment.yml in step, notebooks stripped, CI wiring."""
import json
import re
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _norm(req: str) -> str:
    return re.sub(r"\s+", "", req).lower()


def _env_pip_entries():
    lines = (REPO / "environment.yml").read_text().splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.strip() == "- pip:")
    out = []
    for ln in lines[start + 1:]:
        if re.match(r"^\s{6,}#", ln):
            continue
        m = re.match(r"^\s{6,}- (.+?)\s*(#.*)?$", ln)
        if not m:
            break
        out.append(m.group(1))
    return out


def _lock():
    """{canonical name: (version, [hashes])} from requirements.lock."""
    from packaging.utils import canonicalize_name
    text = (REPO / "requirements.lock").read_text()
    out = {}
    for block in re.split(r"\n(?=[A-Za-z0-9])", text):
        m = re.match(r"([A-Za-z0-9][A-Za-z0-9._-]*)==(\S+)", block)
        if m:
            out[canonicalize_name(m.group(1))] = (m.group(2), re.findall(r"--hash=sha256:([0-9a-f]{64})", block))
    return out


def _wanted():
    meta = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    return meta["dependencies"] + meta["optional-dependencies"]["dev"]


def test_lock_pins_every_dependency_with_hashes():
    """Every pyproject requirement that applies to Linux x86_64 / Python 3.11 is locked at a version
    it accepts, every locked package carries a hash, and the lock honours constraints.txt."""
    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name
    lock = _lock()
    assert len(lock) > 50, "requirements.lock looks truncated"
    assert all(h for _, h in lock.values()), [n for n, (_, h) in lock.items() if not h]
    env = {"sys_platform": "linux", "platform_machine": "x86_64", "python_version": "3.11",
           "platform_system": "Linux", "os_name": "posix", "implementation_name": "cpython"}
    constraints = [ln for ln in (REPO / "constraints.txt").read_text().splitlines()
                   if ln.strip() and not ln.startswith("#")]
    for spec in _wanted() + constraints:
        req = Requirement(spec.split("#")[0].strip())
        if req.marker is not None and not req.marker.evaluate(env):
            continue
        name = canonicalize_name(req.name)
        assert name in lock, f"{req.name} is in pyproject/constraints but not in requirements.lock"
        assert req.specifier.contains(lock[name][0], prereleases=True), (spec, lock[name][0])
    assert lock["torch"][0].endswith("+cpu"), "the lock must hold torch's CPU build"
    assert "bash scripts/run.sh lock" in (REPO / "requirements.lock").read_text()


def test_environment_uses_lock_versions():
    from packaging.utils import canonicalize_name
    entries = _env_pip_entries()
    assert entries[-1] == "-e .[dev]"
    pins = {}
    for e in entries:
        if "==" in e:
            name, ver = e.split("==")
            pins[canonicalize_name(name)] = ver
    assert pins == {n: v for n, (v, _) in _lock().items()}, "environment.yml's pins differ from requirements.lock"
    assert not [e for e in entries if not e.startswith("-") and "==" not in e], "unpinned entries"


def test_lock_env_script_round_trip(tmp_path):
    """scripts/lock_env.py rewrites only the pins between its markers (here: of a copy)."""
    import importlib.util
    spec = importlib.util.spec_from_file_location("lock_env", REPO / "scripts" / "lock_env.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    lock = tmp_path / "requirements.lock"
    lock.write_text("a-b==1.0 \\\n    --hash=sha256:" + "0" * 64 + "\n    # via x\nc==2.0+cpu \\\n")
    assert mod.lock_pins(lock) == ["a-b==1.0", "c==2.0+cpu"]
    lock.write_text("# nothing\n")
    import pytest
    with pytest.raises(SystemExit, match="no name==version"):
        mod.lock_pins(lock)


def test_run_sh_installs_from_lock():
    run = (REPO / "scripts" / "run.sh").read_text()
    assert "--require-hashes -r requirements.lock" in run
    assert 'lock=${BNSAE_LOCK:-1}' in run, "the lock must be the default"
    assert "--no-deps --no-build-isolation -e ." in run
    assert "--allow-root" in run and 'id -u)" = 0' in run
    assert "test-browser" in (REPO / ".ci" / "run").read_text()


def test_torch_pinned_for_install_not_in_library():
    assert "torch==2.13.0+cpu" in (REPO / "constraints.txt").read_text()
    meta = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    torch_req = [d for d in meta["dependencies"] if d.startswith("torch")]
    assert torch_req and "==" not in torch_req[0]


def test_notebooks_committed_without_outputs():
    nbs = sorted((REPO / "notebooks").glob("*.ipynb"))
    assert nbs, "the notebook suite is missing"
    for p in nbs:
        nb = json.loads(p.read_text())
        dirty = [i for i, c in enumerate(nb["cells"]) if c.get("outputs") or c.get("execution_count")]
        assert not dirty, f"{p.name}: cells {dirty} carry outputs"
        assert "widgets" not in nb.get("metadata", {}), f"{p.name}: widget state saved"


def test_notebooks_are_thin_and_use_bnsae():
    for p in sorted((REPO / "notebooks").glob("*.ipynb")):
        nb = json.loads(p.read_text())
        code = "\n".join("".join(c["source"]) for c in nb["cells"] if c["cell_type"] == "code")
        assert "import bnsae" in code or "from bnsae" in code, p.name
        assert not re.search(r"^\s*class\s", code, re.M), f"{p.name}: defines a class"
        assert "nn.Module" not in code and "open3d.web_visualizer" not in code, p.name
        tags = [t for c in nb["cells"] for t in c.get("metadata", {}).get("tags", [])]
        assert "parameters" in tags, f"{p.name}: no cell tagged 'parameters'"


def test_ci_runs_readme_test_command():
    readme = (REPO / "README.md").read_text()
    assert "bash scripts/run.sh test" in readme and "bash scripts/run.sh reproduce" in readme
    assert "scripts/run.sh test" in (REPO / ".ci" / "run").read_text()


def test_nbconfig():
    cfg = json.loads((REPO / "nbconfig" / "jupyter_server_config.json").read_text())
    assert cfg["ServerApp"]["ip"] == "127.0.0.1" and cfg["ServerApp"]["open_browser"] is False
    kernel = json.loads((REPO / "nbconfig" / "kernels" / "bnsae" / "kernel.json").read_text())
    assert "ipykernel_launcher" in kernel["argv"]
    assert cfg["MultiKernelManager"]["default_kernel_name"] == "bnsae"
    lab = json.loads((REPO / "nbconfig" / "labconfig" / "default_setting_overrides.json").read_text())
    assert lab["@jupyterlab/notebook-extension:tracker"]["autoStartDefaultKernel"] is True
    ignore = (REPO / ".gitignore").read_text()
    assert "nbconfig/lab/user-settings/" in ignore and "nbconfig/lab/workspaces/" in ignore


def test_the_lesson_profile_is_the_ci_sizes_under_its_own_name():
    import dataclasses

    from bnsae import config
    from bnsae.modern.settings import modern_config
    ci, lesson = config.profile("ci"), config.profile("lesson")
    assert lesson.name == "lesson" and lesson.mining.rounds == 1 and ci.mining.rounds == 0
    assert ci.train.adam_epochs < lesson.train.adam_epochs
    assert dataclasses.replace(lesson, name="ci", mining=ci.mining, train=ci.train) == ci
    assert config.calibration(lesson) == config.calibration(ci) and modern_config(lesson) == modern_config(ci)
    assert config.synthetic_root(lesson) == config.synthetic_root(ci)          # the same default data
    run = (REPO / "scripts" / "run.sh").read_text()
    lab = run[run.index("  lab)"):run.index(";;", run.index("  lab)"))]
    assert "BNSAE_PROFILE=${BNSAE_PROFILE:-lesson}" in lab
