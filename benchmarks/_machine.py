"""Machine and version facts recorded by every benchmark (shared by the bench_* scripts)."""

import femreg_fenicsx  # noqa: I001  (first: the PyPI wheel must initialise before petsc4py)

import datetime
import importlib.util
import os
import platform
import subprocess
import sys
from pathlib import Path

from mpi4py import MPI

from femreg_fenicsx.misfit import closest_point_backend
from femreg_fenicsx.report import write_json

comm = MPI.COMM_WORLD


def cpu_info() -> dict[str, object]:
    info: dict[str, object] = {"cpu_model": platform.processor() or "unknown"}
    try:
        text = Path("/proc/cpuinfo").read_text()
        models = [ln.split(":", 1)[1].strip() for ln in text.splitlines()
                  if ln.startswith("model name")]
        if models:
            info["cpu_model"] = models[0]
        flags = [ln for ln in text.splitlines() if ln.startswith("flags")]
        if flags:
            fl = set(flags[0].split(":", 1)[1].split())
            info["avx2"] = "avx2" in fl
            info["avx512f"] = "avx512f" in fl
    except OSError:
        pass
    try:
        for ln in Path("/proc/meminfo").read_text().splitlines():
            if ln.startswith("MemTotal"):
                info["mem_total_gib"] = round(int(ln.split()[1]) / 2**20, 1)
    except OSError:
        pass
    info["nproc"] = os.cpu_count()
    try:
        info["nproc_affinity"] = len(os.sched_getaffinity(0))
    except AttributeError:
        pass
    try:
        info["loadavg_at_start"] = list(os.getloadavg())
    except OSError:
        pass
    return info


def git_commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True,
                              cwd=Path(__file__).resolve().parent).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def default_env(with_closest_points: bool = True) -> str:
    """Result-file tag: stack, DOLFINx version, ``-igl`` with libigl closest points, ranks."""
    stack = "wheel" if importlib.util.find_spec("dolfinx_solver") is not None else "debian"
    name = f"{stack}-{femreg_fenicsx.compat.DOLFINX_VERSION}"
    if with_closest_points and closest_point_backend() == "libigl":
        name += "-igl"
    return name + (f"-np{comm.size}" if comm.size > 1 else "")


def machine_info() -> dict[str, object]:
    vers = dict(femreg_fenicsx.compat.versions())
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
    return {"versions": vers, "machine": cpu_info(), "ranks": comm.size,
            "hostname": platform.node(), "python_executable": sys.executable,
            "git_commit": git_commit(), "closest_point_backend": closest_point_backend(),
            "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds")}


def write_results(stem: Path | str, res: dict, markdown, plot, *, echo: bool = True) -> None:
    """The three result files of a benchmark: ``stem.json`` (collective), ``stem.md`` from
    ``markdown(res)`` and ``stem.png`` from ``plot(res, path)`` on rank 0, which also prints
    the markdown with ``echo``. Collective (ends with a barrier)."""
    write_json(Path(f"{stem}.json"), res, comm)
    if comm.rank == 0:
        text = markdown(res)
        Path(f"{stem}.md").write_text(text)
        plot(res, Path(f"{stem}.png"))
        if echo:
            print(text, flush=True)
            print(f"wrote {stem}.json/.md/.png", flush=True)
    comm.Barrier()


def rerender(stem: Path | str, markdown, plot) -> None:
    """``--report-only``: ``stem.md`` and ``stem.png`` again from an existing ``stem.json``,
    on rank 0 (which prints the markdown)."""
    if comm.rank == 0:
        import json  # noqa: PLC0415

        res = json.loads(Path(f"{stem}.json").read_text())
        Path(f"{stem}.md").write_text(markdown(res))
        plot(res, Path(f"{stem}.png"))
        print(markdown(res), flush=True)


def git_dirty() -> list[str] | None:
    """``git status --porcelain`` lines of the package at start: HEAD alone does not name
    the code when the working tree has uncommitted edits (None: no git)."""
    try:
        out = subprocess.run(["git", "status", "--porcelain", "--", "femreg_fenicsx"],
                             capture_output=True, text=True, check=True,
                             cwd=Path(__file__).resolve().parent.parent).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    return [ln for ln in out.splitlines() if ln.strip()]
