#!/usr/bin/env bash
# One entry point that does all set-up on a fresh machine, then runs a job.
#   bash scripts/run.sh reproduce [--profile paper|ci] [--data ROOT] [--out DIR]
#   bash scripts/run.sh test      [extra pytest args]
#   bash scripts/run.sh test-browser  (JupyterLab in headless Chromium: tests/test_browser.py)
#   bash scripts/run.sh lab       (JupyterLab with the repo's nbconfig/)
#   bash scripts/run.sh setup     (set-up only)
#   bash scripts/run.sh lock      (refresh requirements.lock and environment.yml's pins)
# Set-up: the system library libusb-1.0 (needed by open3d's wheels), a virtual
# environment in .venv (or $BNSAE_VENV) with every package at the version and
# hash in requirements.lock, then the project itself (no other packages);
# BNSAE_LOCK=0 resolves pyproject.toml under constraints.txt instead.
# Repeated runs skip what is done.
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
lock=${BNSAE_LOCK:-1}
want=$(cat pyproject.toml constraints.txt requirements.lock | sha256sum | cut -d' ' -f1)-lock$lock
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  pip=("$venv/bin/python" -m pip install -q --disable-pip-version-check)
  if [ "$lock" = 1 ]; then
    echo "[setup] installing requirements.lock (exact versions, hashes checked) and bnsae into $venv"
    "${pip[@]}" --require-hashes -r requirements.lock
    "${pip[@]}" --no-deps --no-build-isolation -e .
  else
    echo "[setup] BNSAE_LOCK=0: resolving pyproject.toml under constraints.txt into $venv"
    "${pip[@]}" -c constraints.txt -e ".[dev]"
  fi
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
    # two workers share the cores: torch threads per worker (and per notebook kernel it starts) so
    # that they do not oversubscribe them
    cores=$(nproc 2>/dev/null || echo 2)
    export OMP_NUM_THREADS=${OMP_NUM_THREADS:-$(( cores > 3 ? cores / 2 : 1 ))}
    exec python -m pytest -n 2 --maxschedchunk=1 --durations=30 --nbmake --nbmake-kernel=bnsae --nbmake-timeout=600 tests notebooks "$@" ;;
  test-browser)
    export BNSAE_PROFILE=${BNSAE_PROFILE:-ci}
    if ! command -v chromium >/dev/null && [ -z "${BNSAE_CHROMIUM:-}" ]; then
      if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        echo "[setup] installing the system package chromium (the browser test drives it headless)"
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium >/dev/null \
          || echo "[setup] chromium could not be installed; the browser test will be skipped" >&2
      else
        echo "[setup] no chromium and not root: install Debian's 'chromium' (or set BNSAE_CHROMIUM); the browser test will be skipped" >&2
      fi
    fi
    exec python -m pytest -p no:cacheprovider -m browser -rs -v -s tests/test_browser.py "$@" ;;
  lab)
    export BNSAE_PROFILE=${BNSAE_PROFILE:-lesson}
    echo "[lab] profile $BNSAE_PROFILE (BNSAE_PROFILE=paper for the paper's sizes; BNSAE_DATA=ROOT for a real Cornell copy)"
    if [ "$(id -u)" = 0 ]; then
      echo "[lab] running as root (as in most containers): passing --allow-root to Jupyter"
      set -- --allow-root "$@"
    fi
    exec jupyter lab "$@" ;;
  lock)
    # Recompile the lock from pyproject.toml + constraints.txt with uv (Linux x86_64, Python 3.11),
    # then write the same pins into environment.yml. Review the diff, then commit both files.
    uvdir="$venv/.uv-tool"
    [ -x "$uvdir/bin/uv" ] || "$venv/bin/python" -m pip install -q --target "$uvdir" "uv==0.13.15"
    find_links=()
    for d in ${PIP_FIND_LINKS:-} $(python -m pip config get global.find-links 2>/dev/null || true); do
      find_links+=(--find-links "$d")
    done
    PYTHONPATH="$uvdir" "$uvdir/bin/uv" pip compile pyproject.toml --extra dev -c constraints.txt \
      --generate-hashes --python-version 3.11 --python-platform x86_64-manylinux_2_35 \
      "${find_links[@]}" --no-emit-find-links --custom-compile-command "bash scripts/run.sh lock" \
      -o requirements.lock "$@"
    python scripts/lock_env.py
    echo "[lock] requirements.lock and environment.yml written; review and commit both" ;;
  setup) echo "[setup] done: $venv" ;;
  *) echo "usage: bash scripts/run.sh {reproduce|test|test-browser|lab|setup|lock} [args]" >&2; exit 2 ;;
esac
