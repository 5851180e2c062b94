"""Write a pip constraints file pinning every Python distribution Debian installed.

Usage: VENV/bin/python scripts/debian_pins.py OUT.txt   (VENV made with --system-site-packages)

Only distributions under /usr/ outside the venv count (Debian's site-packages); with these
constraints no ``pip install`` into the venv can pull a newer numpy/scipy/mpi4py/petsc4py over
Debian's ABI-bound builds.
"""

import importlib.metadata as md
import sys

from pip._vendor.packaging.utils import canonicalize_name
from pip._vendor.packaging.version import InvalidVersion, Version

SKIP = {"pip", "setuptools", "wheel", "femreg-fenicsx"}


def main(out: str) -> None:
    pins: dict[str, str] = {}
    for d in md.distributions():
        loc = str(d.locate_file(""))
        if loc.startswith(sys.prefix) or not loc.startswith("/usr/"):
            continue
        name, ver = d.metadata["Name"], d.version
        if not name or canonicalize_name(name) in SKIP:
            continue
        try:
            Version(ver)
        except InvalidVersion:
            continue
        pins.setdefault(canonicalize_name(name), ver)
    with open(out, "w") as f:
        f.write("# written by scripts/debian_pins.py from the Python packages Debian installed\n")
        for n in sorted(pins):
            f.write(f"{n}=={pins[n]}\n")
    print(f"[femreg] {len(pins)} Debian packages pinned in {out}", file=sys.stderr)


if __name__ == "__main__":
    main(sys.argv[1])
