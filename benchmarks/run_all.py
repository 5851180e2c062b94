"""Every benchmark in one run, and one report of them (``make bench``, ``make bench-quick``).

    PYTHONPATH=. .venv/bin/python benchmarks/run_all.py [--quick] [--out DIR] [--only a,b]
                                                        [--skip a,b] [--resume] [--list]

Runs the bench_* scripts one after the other, each in its own process (``--quick``: their CI
sizes), each writing its JSON, markdown table and PNG into OUT, then writes ``OUT/REPORT.md``:
the machine, the stack and the commit once, a table of what ran (status, seconds, files), and
every benchmark's own table and figure below it. ``OUT/report.json`` is rewritten after each
benchmark, so an interrupted run keeps what finished and ``--resume`` runs only the rest.
OUT (default ``benchmarks/report-<commit>[-quick]``) must be new or empty unless ``--resume``:
an earlier report is never overwritten. benchmarks/RESULTS.md is the commented record of these
numbers (with the load each was measured under); this script regenerates its tables and figures.

The benchmarks run with the Python that runs this script: ``.venv-wheel/bin/python
benchmarks/run_all.py`` reports the wheel stack (and runs the dolfinx-adjoint comparison when
``scripts/setup-wheel.sh --adjoint`` installed it); the 2-rank benchmark uses that venv's own
mpiexec when it has one, else Debian's mpirun.

Exit status: 0 when every selected benchmark finished (a benchmark whose optional dependency
is missing, e.g. dolfinx-adjoint, is reported as skipped with the reason), 1 when one failed,
2 for bad arguments (before anything is written).
"""

import argparse
import datetime
import importlib.util
import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent


@dataclass(frozen=True)
class Bench:
    name: str
    script: str
    full: tuple[str, ...] = ()
    quick: tuple[str, ...] | None = ("--quick",)  # None: not run with --quick
    ranks: int = 1
    needs: tuple[str, ...] = ()  # importable modules, else skipped
    what: str = ""
    extra: dict = field(default_factory=dict)


BENCHES = (
    Bench("forward", "bench_forward.py",
          what="forward error and solver time against dofs (analytic composite sphere)"),
    Bench("forward-np2", "bench_forward.py", ranks=2,
          full=("--sizes", "0.34", "0.25", "0.2", "0.16"),
          what="the same on 2 ranks (speedups: divide by the 1-rank table)"),
    Bench("gradient", "bench_gradient.py", what="cost of Φ + ∇Φ in triangular solves"),
    Bench("solvers", "bench_solvers.py",
          what="MUMPS LU / LDLᵀ against CG + GAMG / BoomerAMG: time, memory and accuracy"),
    Bench("profile", "bench_profile.py",
          what="where an estimate's time goes, by phase and part; CG refactorization budget"),
    Bench("profile-np2", "bench_profile.py", ranks=2,
          what="the same on 2 ranks (run into one --out with the 1-rank file: speedups)"),
    Bench("closest", "bench_closest.py",
          quick=("--subdivisions", "4", "--points", "1000", "--repeats", "2"),
          what="closest-point queries with the search tree kept per target"),
    Bench("estimate", "bench_estimate.py",
          what="Table 1 and recovered-E error against time to solution"),
    Bench("discretization", "bench_discretization.py",
          what="P1 / P2 / P2-P1: recovered-E error against cost on analytic targets"),
    Bench("noise", "bench_noise.py", what="Table 1 on noisy targets against the linearized bound"),
    Bench("force_basis", "bench_force_basis.py", what="force bases on loads outside them"),
    Bench("tube", "bench_tube.py", full=("--max-iterations", "1500"),
          what="a curved tube: force bases, identifiability and recovered E per load"),
    Bench("basis_check", "bench_basis_check.py",
          what="E with a richer force basis: does the basis check see the error?"),
    Bench("rim", "bench_rim.py", what="noisy open targets: the rims' tangent planes against "
                                      "plain closest points"),
    Bench("uncertainty", "bench_uncertainty.py", quick=("--seeds", "2", "--true-E", "50",
                                                         "--initial-E", "100"),
          what="reported standard deviation of E against the observed scatter"),
    Bench("law", "bench_law.py", quick=None,
          what="linear against neo-Hookean at the paper's 20 % compression"),
    Bench("adjoint", "bench_adjoint.py", needs=("dolfinx_adjoint",),
          what="gradient against dolfinx-adjoint in one process"),
    Bench("phantom", "bench_phantom.py", quick=None,
          what="the pelvis phantom: same-mesh and labels-in, against Demons and B-splines"),
)
NAMES = tuple(b.name for b in BENCHES)


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, check=True,
                              capture_output=True, text=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "nogit"


def _dirty() -> bool | None:
    """Uncommitted changes in the package or the benchmarks (None: no git here)."""
    try:
        return bool(subprocess.run(["git", "status", "--porcelain", "--", "femreg_fenicsx",
                                    "benchmarks"], cwd=REPO, capture_output=True, text=True,
                                   check=True).stdout.strip())
    except (OSError, subprocess.CalledProcessError):
        return None


def _launcher(ranks: int) -> list[str] | None:
    """The MPI launcher that belongs to this Python: the venv's own mpiexec (the wheel's
    MPICH), else Debian's Open MPI mpirun (with the root flags it needs)."""
    if ranks == 1:
        return []
    own = Path(sys.executable).parent / "mpiexec"
    if own.exists():
        return [str(own), "-n", str(ranks)]
    mpirun = shutil.which("mpirun.openmpi") or shutil.which("mpirun")
    if mpirun is None:
        return None
    cmd = [mpirun, "-n", str(ranks)]
    if os.geteuid() == 0:
        cmd.append("--allow-run-as-root")
    if ranks > (os.cpu_count() or 1):
        cmd.append("--oversubscribe")
    return cmd


def _names(text: str | None, option: str) -> list[str]:
    if not text:
        return []
    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in NAMES]
    if bad:
        raise SystemExit(f"run_all.py: {option} {text!r}: unknown benchmark(s) "
                         f"{', '.join(bad)}; expected names among {', '.join(NAMES)}")
    return names


def _machine_header() -> str:
    """Machine, stack and commit, from the same facts every benchmark records (a subprocess,
    so that this process never initialises MPI or PETSc)."""
    code = (f"import sys; sys.path.insert(0, {str(HERE)!r}); import json, _machine; "
            "print(json.dumps(_machine.machine_info(), default=str))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(REPO)})
    if r.returncode != 0:
        return f"(machine facts unavailable: {r.stderr.strip().splitlines()[-1:]})"
    info = json.loads(r.stdout.strip().splitlines()[-1])
    v, m = info["versions"], info["machine"]
    stack = ", ".join(f"{k} {val}" for k, val in v.items() if val)
    return (f"Machine: {m.get('cpu_model')}, {m.get('nproc')} cores, "
            f"{m.get('mem_total_gib')} GiB, load at start {m.get('loadavg_at_start')}; "
            f"host {info['hostname']}. Stack: {stack}. Closest points: "
            f"{info['closest_point_backend']}. Python: {info['python_executable']}.")


SPEEDUP_PHASES = (("mesh_s", "mesh + distribute"), ("assemble_s", "assemble"),
                  ("factorize_s", "factorize"), ("resolve_s", "re-solve"),
                  ("refactor_s", "refactorize"))


def _speedups(out: Path, state: dict) -> list[str]:
    """2-rank speedups of the forward phases (1-rank time / 2-rank time), from the two
    forward benchmarks of this run, at the mesh sizes both ran."""
    runs = {}
    for name in ("forward", "forward-np2"):
        r = state["benches"].get(name, {})
        js = [f for f in r.get("files", []) if f.endswith(".json")]
        if r.get("status") != "ok" or not js:
            return []
        runs[name] = {s["h"]: s for s in json.loads((out / js[0]).read_text())["sizes"]}
    common = sorted(set(runs["forward"]) & set(runs["forward-np2"]), reverse=True)
    if not common:
        return []
    threads = {n: state["benches"][n].get("blas_threads", "default") for n in runs}
    lines = ["", "## MPI speedup of the forward solve (1 rank / 2 ranks, this run)", "",
             f"OpenBLAS threads: {threads['forward']} (1 rank), {threads['forward-np2']} per "
             "rank (2 ranks). Above 1: two ranks are faster.", "",
             "| h | dofs | " + " | ".join(t for _, t in SPEEDUP_PHASES) + " | peak RSS per rank 1 / 2 (MiB) |",
             "|---" * (len(SPEEDUP_PHASES) + 3) + "|"]
    for h in common:
        a, b = runs["forward"][h], runs["forward-np2"][h]
        ratios = [f"{a[k] / b[k]:.2f}" if a.get(k) and b.get(k) else "–" for k, _ in SPEEDUP_PHASES]
        rss = f"{a.get('peak_rss_mib_max_rank', 0):.0f} / {b.get('peak_rss_mib_max_rank', 0):.0f}"
        lines.append(f"| {h:g} | {a['dofs']} | " + " | ".join(ratios) + f" | {rss} |")
    return lines


def _write_report(out: Path, state: dict) -> None:
    (out / "report.json.tmp").write_text(json.dumps(state, indent=1))
    (out / "report.json.tmp").replace(out / "report.json")
    dirty = {True: " (uncommitted changes)", None: " (no git: changes unknown)"}
    commits = {r["commit"] for r in state["benches"].values() if "commit" in r}
    lines = [f"# Benchmark report ({'quick' if state['quick'] else 'full'})", "",
             f"Commit {state['commit']}"
             f"{dirty.get(state['dirty'], '')}, "
             f"started {state['started']}."
             + (f" Resumed: the benchmarks ran at commits {', '.join(sorted(commits))}."
                if len(commits) > 1 else ""), "", state["machine"], "",
             "Times are wall-clock seconds of each benchmark's whole process on this machine at "
             "the time (other jobs included); each benchmark's own table gives its ratios, "
             "measured within one run.", "",
             "| benchmark | what | status | seconds | files |", "|---|---|---|---|---|"]
    for b in BENCHES:
        r = state["benches"].get(b.name)
        if r is None:
            continue
        files = ", ".join(f"[{f}]({f})" for f in r.get("files", []))
        lines.append(f"| {b.name} | {b.what} | {r['status']} | {r.get('seconds', '')} | "
                     f"{files} |")
    lines += _speedups(out, state)
    for b in BENCHES:
        r = state["benches"].get(b.name)
        if not r or r["status"] != "ok":
            continue
        lines += ["", f"## {b.name}: {b.what}", "", f"`{r['command']}` (OpenBLAS threads: "
                  f"{r.get('blas_threads', 'default')})", ""]
        for f in r["files"]:
            if f.endswith(".md"):
                lines += [(out / f).read_text().rstrip(), ""]
            elif f.endswith(".png"):
                lines += [f"![{f}]({f})", ""]
    (out / "REPORT.md").write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="each benchmark's CI sizes (minutes)")
    p.add_argument("--out", type=Path, default=None,
                   help="report directory (default benchmarks/report-<commit>[-quick]); must "
                        "be new or empty unless --resume")
    p.add_argument("--only", default=None, help=f"comma-separated subset of: {', '.join(NAMES)}")
    p.add_argument("--skip", default=None, help="comma-separated benchmarks to leave out")
    p.add_argument("--resume", action="store_true",
                   help="keep OUT's finished benchmarks and run the others")
    p.add_argument("--timeout", type=float, default=None,
                   help="seconds per benchmark before it is killed (default none; 1800 quick)")
    p.add_argument("--list", action="store_true", help="print the benchmarks and exit")
    try:
        args = p.parse_args(argv)
    except SystemExit as e:
        return int(e.code or 0) and 2
    if args.list:
        for b in BENCHES:
            print(f"{b.name:15s} {b.script:26s} {b.what}"
                  f"{'' if b.quick is not None else '  (full only)'}")
        return 0
    try:
        only, skip = _names(args.only, "--only"), _names(args.skip, "--skip")
    except SystemExit as e:
        print(e, file=sys.stderr)
        return 2
    commit = _commit()
    out = args.out or HERE / f"report-{commit}{'-quick' if args.quick else ''}"
    state_path = out / "report.json"
    if out.exists() and any(out.iterdir()) and not args.resume:
        print(f"run_all.py: --out {out} exists and is not empty: choose a new directory, or "
              f"--resume to finish the report in it", file=sys.stderr)
        return 2
    if args.resume and state_path.exists():
        state = json.loads(state_path.read_text())
        if state.get("quick") != args.quick:
            print(f"run_all.py: --resume: {out} holds a {'quick' if state.get('quick') else 'full'}"
                  f" report; run with{'' if state.get('quick') else 'out'} --quick", file=sys.stderr)
            return 2
    else:
        state = {"quick": args.quick, "commit": commit, "benches": {},
                 "started": datetime.datetime.now().astimezone().isoformat(timespec="seconds")}
    out.mkdir(parents=True, exist_ok=True)
    state["dirty"] = _dirty()
    state["machine"] = _machine_header()
    timeout = args.timeout or (1800 if args.quick else None)

    selected = [b for b in BENCHES if (not only or b.name in only) and b.name not in skip]
    failed = 0
    for b in selected:
        done = state["benches"].get(b.name)
        if done and done["status"] == "ok":
            print(f"== {b.name}: kept from the earlier run (commit {done.get('commit')})",
                  flush=True)
            continue
        if args.quick and b.quick is None:
            state["benches"][b.name] = {"status": "skipped (full only)"}
            _write_report(out, state)
            continue
        missing = [m for m in b.needs if importlib.util.find_spec(m) is None]
        if missing:
            state["benches"][b.name] = {"status": f"skipped (needs {', '.join(missing)}: "
                                                  "scripts/setup-wheel.sh --adjoint)"}
            _write_report(out, state)
            continue
        launcher = _launcher(b.ranks)
        if launcher is None:
            state["benches"][b.name] = {"status": "skipped (no mpirun or mpiexec found)"}
            _write_report(out, state)
            continue
        work = out / ".work" / b.name  # the benchmark's files appear in OUT only when it ends
        shutil.rmtree(work, ignore_errors=True)
        work.mkdir(parents=True)
        cmd = [*launcher, sys.executable, str(HERE / b.script),
               *(b.quick if args.quick else b.full), "--out", str(work)]
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(
            [str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])}
        if b.ranks > 1:
            env.setdefault("OPENBLAS_NUM_THREADS", "1")  # one BLAS thread per rank
        print(f"== {b.name}: {shlex.join(cmd)}", flush=True)
        t0 = time.perf_counter()
        try:
            with open(out / f"{b.name}.log", "w") as log:
                rc = subprocess.run(cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT,
                                    timeout=timeout).returncode
        except subprocess.TimeoutExpired:
            rc = f"killed after {timeout:.0f} s (--timeout)"
        seconds = round(time.perf_counter() - t0, 1)
        files = sorted(f.name for f in work.iterdir()
                       if f.is_file() and f.suffix in (".json", ".md", ".png"))
        if rc == 0 and not any(f.endswith(".md") for f in files):
            rc = "wrote no markdown table"
        if rc == 0:
            for f in files:
                (work / f).replace(out / f)
            status = "ok"
        else:
            status = f"FAILED ({'exit ' + str(rc) if isinstance(rc, int) else rc}; see {b.name}.log)"
            files = []
            failed += 1
        shown = [c.replace(f"{REPO}/", "") for c in cmd[:-2]] + ["--out", "OUT"]
        state["benches"][b.name] = {
            "status": status, "seconds": seconds, "files": files, "command": shlex.join(shown),
            "commit": commit,
            "blas_threads": env.get("OPENBLAS_NUM_THREADS", "default")}
        _write_report(out, state)
        print(f"   {status} in {seconds} s", flush=True)
    shutil.rmtree(out / ".work", ignore_errors=True)
    _write_report(out, state)
    print(f"wrote {out / 'REPORT.md'}" + (f"; {failed} benchmark(s) FAILED" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
