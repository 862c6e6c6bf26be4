#!/usr/bin/env bash
# One entry point that does all set-up on a fresh machine, then runs a job.
#   bash scripts/run.sh reproduce [--profile paper|ci] [--data ROOT] [--out DIR]
#   bash scripts/run.sh test      [extra pytest args]
#   bash scripts/run.sh lab       (JupyterLab with the repo's nbconfig/)
#   bash scripts/run.sh setup     (set-up only)
# Set-up: the system library libusb-1.0 (needed by open3d's wheels), a virtual
# environment in .venv (or $BNSAE_VENV) with the project installed from
# pyproject.toml under constraints.txt; repeated runs skip what is done.
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"
venv=${BNSAE_VENV:-$repo/.venv}
py=${PYTHON:-python3}

need_libusb() { ! { ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; }; }
if need_libusb; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "[setup] installing the system package libusb-1.0-0 (open3d needs libusb-1.0.so.0)"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "error: open3d needs the system library libusb-1.0.so.0." >&2
    echo "       Install the package 'libusb-1.0-0' (Debian/Ubuntu: sudo apt-get install libusb-1.0-0)" >&2
    echo "       or use the conda environment (environment.yml), then run this again." >&2
    exit 1
  fi
fi

if [ ! -x "$venv/bin/python" ]; then
  echo "[setup] creating virtual environment $venv"
  "$py" -m venv "$venv"
fi
stamp="$venv/.bnsae-install-stamp"
want=$(cat pyproject.toml constraints.txt | sha256sum | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "[setup] installing bnsae and its dependencies into $venv (a few minutes the first time)"
  "$venv/bin/python" -m pip install -q --upgrade pip >/dev/null 2>&1 || true
  "$venv/bin/python" -m pip install -q -c constraints.txt -e ".[dev]"
  echo "$want" > "$stamp"
fi

export PATH="$venv/bin:$PATH"
export JUPYTER_CONFIG_DIR="$repo/nbconfig"
export JUPYTER_PATH="$repo/nbconfig"
export JUPYTER_PREFER_ENV_PATH=0
export MPLBACKEND=${MPLBACKEND:-Agg}

job=${1:-}
[ $# -gt 0 ] && shift
case "$job" in
  reproduce) exec python -m bnsae reproduce "$@" ;;
  test)
    export BNSAE_PROFILE=${BNSAE_PROFILE:-ci}
    exec python -m pytest -n 2 --nbmake --nbmake-kernel=bnsae --nbmake-timeout=600 tests notebooks "$@" ;;
  lab) exec jupyter lab "$@" ;;
  setup) echo "[setup] done: $venv" ;;
  *) echo "usage: bash scripts/run.sh {reproduce|test|lab|setup} [args]" >&2; exit 2 ;;
esac
