"""benchmarks/run_all.py (``make bench``): every benchmark in one run, one report of them.

Runs two benchmarks at their CI sizes (the closest-point search and the forward solver) and
checks the report: each one's status, its files moved into OUT, its own markdown table inside
REPORT.md under the machine/stack/commit header; an existing report is never overwritten,
``--resume`` keeps what finished, a benchmark killed by ``--timeout`` is reported FAILED with
no files, and a misspelt benchmark name is refused before anything is written.
"""

import femreg_fenicsx  # noqa: F401, I001  (first: the PyPI wheel must initialise before petsc4py)

import json
import os
import subprocess
import sys

import pytest

from conftest import REPO

pytestmark = pytest.mark.serial  # runs the benchmarks as subprocesses

RUN_ALL = REPO / "benchmarks" / "run_all.py"


def _run(*args, timeout=900):
    env = {**os.environ, "PYTHONPATH": str(REPO), "OPENBLAS_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, str(RUN_ALL), *map(str, args)], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=timeout)


def test_quick_report_of_two_benchmarks(tmp_path):
    out = tmp_path / "report"
    r = _run("--quick", "--only", "closest,forward", "--out", out)
    assert r.returncode == 0, r.stdout + r.stderr
    state = json.loads((out / "report.json").read_text())
    assert state["quick"] is True and set(state["benches"]) == {"closest", "forward"}
    for name in ("closest", "forward"):
        b = state["benches"][name]
        assert b["status"] == "ok", b
        assert {f.rsplit(".", 1)[1] for f in b["files"]} == {"json", "md", "png"}, b
        for f in b["files"]:
            assert (out / f).stat().st_size > 0, f
    report = (out / "REPORT.md").read_text()
    forward_md = next(f for f in state["benches"]["forward"]["files"] if f.endswith(".md"))
    assert (out / forward_md).read_text().strip() in report  # the benchmark's own table
    assert "## forward:" in report and "## closest:" in report
    assert state["commit"] in report and "cores" in report and "dolfinx" in report.lower()
    assert not (out / ".work").exists()

    # an earlier report is never overwritten
    before = (out / "REPORT.md").read_text()
    r = _run("--quick", "--only", "closest", "--out", out)
    assert r.returncode == 2 and "--resume" in r.stderr and str(out) in r.stderr, r.stderr
    assert (out / "REPORT.md").read_text() == before

    # --resume keeps what finished (no benchmark is run again)
    r = _run("--quick", "--only", "closest,forward", "--out", out, "--resume")
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count("kept from the earlier run") == 2, r.stdout
    assert json.loads((out / "report.json").read_text())["benches"] == state["benches"]


def test_killed_benchmark_is_reported_failed(tmp_path):
    out = tmp_path / "report"
    r = _run("--quick", "--only", "closest", "--out", out, "--timeout", "0.01")
    assert r.returncode == 1, r.stdout + r.stderr
    b = json.loads((out / "report.json").read_text())["benches"]["closest"]
    assert b["status"].startswith("FAILED (killed after") and b["files"] == [], b
    assert "FAILED" in (out / "REPORT.md").read_text()
    assert sorted(p.name for p in out.iterdir()) == ["REPORT.md", "closest.log", "report.json"]


def test_unknown_benchmark_is_refused_before_anything_is_written(tmp_path):
    out = tmp_path / "report"
    r = _run("--quick", "--only", "forward,gradiant", "--out", out)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "--only" in r.stderr and "gradiant" in r.stderr and "gradient" in r.stderr, r.stderr
    assert not out.exists()
