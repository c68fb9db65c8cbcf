"""Exit 1 unless every package the given locks pin is installed here at the locked version.

    python tools/check_lock.py locks/demo.txt locks/demo-models.txt
"""

from __future__ import annotations

import re
import sys
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;\\]+)")


def pins(path: Path) -> dict[str, str]:
    return {m[1]: m[2] for line in path.read_text().splitlines() if (m := PIN.match(line))}


def main(paths: list[str]) -> int:
    if not paths:
        print(__doc__, file=sys.stderr)
        return 2
    wrong, count = [], 0
    for path in map(Path, paths):
        for name, locked in pins(path).items():
            count += 1
            try:
                here = version(name)
            except PackageNotFoundError:
                here = "not installed"
            if here != locked:
                wrong.append(f"{name} {here} (locked {locked} in {path})")
    if wrong:
        print("not as locked: " + "; ".join(wrong), file=sys.stderr)
        return 1
    print(f"{count} packages installed as locked in {', '.join(paths)}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
