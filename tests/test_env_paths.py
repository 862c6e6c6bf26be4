"""A relative BNSAE_DATA / BNSAE_HOME / BNSAE_OUT means the folder pytest was started from, not the
notebook's: the checkout's conftest.py makes them absolute before nbmake starts a kernel in the
notebook's own folder."""
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

CHECK = ["from pathlib import Path\n",
         "from bnsae import config\n",
         "root = config.real_data_root()\n",
         "assert root.is_absolute() and (root / 'marker.txt').is_file(), root\n"]


def test_a_relative_data_path_is_read_from_where_pytest_started():
    where = Path(tempfile.mkdtemp(prefix="envpaths-", dir=REPO / "tests"))       # inside the checkout
    try:
        (where / "root").mkdir()
        (where / "root" / "marker.txt").write_text("x")
        (where / "sub").mkdir()                                                  # the notebook's own folder
        nb = {"cells": [{"cell_type": "code", "execution_count": None, "id": "c0", "metadata": {},
                         "outputs": [], "source": CHECK}],
              "metadata": {"kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"}},
              "nbformat": 4, "nbformat_minor": 5}
        (where / "sub" / "check.ipynb").write_text(json.dumps(nb))
        env = {**os.environ, "BNSAE_DATA": str((where / "root").relative_to(REPO))}
        run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "no:xdist",
                              "--nbmake", f"--nbmake-kernel={_kernel()}", str(where / "sub" / "check.ipynb")],
                             cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
        assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
        assert "1 passed" in run.stdout
    finally:
        shutil.rmtree(where, ignore_errors=True)


def _kernel() -> str:
    """The project's kernel where it is registered (scripts/run.sh), else the environment's own."""
    from jupyter_client.kernelspec import KernelSpecManager
    return "bnsae" if "bnsae" in KernelSpecManager().find_kernel_specs() else "python3"
