"""Write requirements.lock's pins into environment.yml's pip section (called by `bash scripts/run.sh lock`).

The conda environment then installs exactly the versions that ``scripts/run.sh`` installs from the
lock (conda's pip cannot check the lock's hashes beside an editable install, so it gets the pins).
"""
from __future__ import annotations

import re
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BEGIN = "      # begin pins from requirements.lock (bash scripts/run.sh lock writes them)"
END = "      # end pins"


def lock_pins(lock: Path) -> list[str]:
    """``name==version`` for every package of a pip-compile / uv lock file, in file order."""
    pins = [m.group(1) for m in re.finditer(r"^([A-Za-z0-9][A-Za-z0-9._-]*==[^\s\\;]+)", lock.read_text(), re.M)]
    if not pins:
        raise SystemExit(f"{lock}: no name==version lines; is it a lock file?")
    return pins


def main() -> int:
    env = REPO / "environment.yml"
    lines = env.read_text().splitlines()
    try:
        i, j = lines.index(BEGIN), lines.index(END)
    except ValueError:
        print(f"{env}: the markers '{BEGIN.strip()}' and '{END.strip()}' are missing", file=sys.stderr)
        return 2
    pins = [f"      - {p}" for p in lock_pins(REPO / "requirements.lock")]
    env.write_text("\n".join(lines[:i + 1] + pins + lines[j:]) + "\n")
    print(f"{env.name}: {len(pins)} pins from requirements.lock")
    return 0


if __name__ == "__main__":
    sys.exit(main())
