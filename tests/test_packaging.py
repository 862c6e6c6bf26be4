"""Project hygiene: pyproject and environment.yml in step, notebooks stripped, CI wiring."""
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
        m = re.match(r"^\s{6,}- (.+?)\s*(#.*)?$", ln)
        if not m:
            break
        out.append(m.group(1))
    return out


def test_environment_mirrors_pyproject():
    meta = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    wanted = meta["dependencies"] + meta["optional-dependencies"]["dev"]
    entries = _env_pip_entries()
    assert "-e .[dev]" in entries
    got = {_norm(e) for e in entries if not e.startswith("-")}
    assert got == {_norm(w) for w in wanted}


def test_torch_pinned_for_install_not_in_library():
    assert "torch==2.13.0" in (REPO / "constraints.txt").read_text()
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
    ignore = (REPO / ".gitignore").read_text()
    assert "nbconfig/lab/user-settings/" in ignore and "nbconfig/lab/workspaces/" in ignore
