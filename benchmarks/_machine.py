"""Machine and version facts recorded by every benchmark (shared by the bench_* scripts)."""

import femreg_fenicsx  # noqa: I001  (first: the PyPI wheel must initialise before petsc4py)

import datetime
import os
import platform
import subprocess
import sys
from pathlib import Path

from mpi4py import MPI

from femreg_fenicsx.misfit import closest_point_backend

comm = MPI.COMM_WORLD


def machine_info() -> dict[str, object]:
    info: dict[str, object] = {"cpu_model": platform.processor() or "unknown",
                               "nproc": os.cpu_count()}
    try:
        models = [ln.split(":", 1)[1].strip() for ln in
                  Path("/proc/cpuinfo").read_text().splitlines() if ln.startswith("model name")]
        if models:
            info["cpu_model"] = models[0]
        for ln in Path("/proc/meminfo").read_text().splitlines():
            if ln.startswith("MemTotal"):
                info["mem_total_gib"] = round(int(ln.split()[1]) / 2**20, 1)
    except OSError:
        pass
    info["loadavg_at_start"] = list(os.getloadavg())
    vers = {k: str(v).replace("\x00", "").strip()
            for k, v in femreg_fenicsx.compat.versions().items()}
    vers["femreg_fenicsx"] = femreg_fenicsx.__version__
    try:
        import scipy  # noqa: PLC0415
        vers["scipy"] = scipy.__version__
    except ImportError:
        pass
    try:
        from importlib.metadata import version  # noqa: PLC0415
        vers["libigl"] = version("libigl")
    except Exception:  # noqa: BLE001  (not installed)
        vers["libigl"] = None
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, check=True,
                                cwd=Path(__file__).resolve().parent).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = None
    return {"versions": vers, "machine": info, "ranks": comm.size,
            "hostname": platform.node(), "python_executable": sys.executable,
            "git_commit": commit, "closest_point_backend": closest_point_backend(),
            "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds")}
