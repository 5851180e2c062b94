"""The notebooks (jupytext ``.py`` files in notebooks/) are regression tests: each is run as a
script in a subprocess with this Python and ``FEMREG_QUICK=1``, and its ``RESULT`` line is
checked. Serial only (the subprocess is a fresh one-rank MPI job)."""

import femreg_fenicsx  # noqa: F401, I001  (first: the PyPI wheel must initialise before petsc4py)

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import clean_mpi_env

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = REPO / "notebooks"


def _run(name: str, tmp_path: Path, timeout: float = 600) -> dict[str, float]:
    env = clean_mpi_env()
    env.update({"FEMREG_QUICK": "1", "FEMREG_NOTEBOOK_OUT": str(tmp_path),
                "PYTHONPATH": os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(
                    os.pathsep), "MPLBACKEND": "Agg"})
    proc = subprocess.run([sys.executable, str(NOTEBOOKS / name)], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"{name} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert len(lines) == 1, proc.stdout[-3000:]
    return {k: float(v) for k, v in re.findall(r"(\w+)=([-+0-9.eE]+)", lines[0])}


@pytest.mark.serial
def test_notebook_table1(tmp_path):
    """Quick mode: true E 50, 250, 450 at mesh size 0.7 (2796 dofs). Measured: largest
    error 0.084 % in 45 iterations (0.5.2), 0.103 % in 32 (0.11); the paper: 18 % in
    100 + 5 + 4 = 109. (The README's 0.1 % is claimed at mesh size 0.6, asserted in
    tests/test_estimate.py.)"""
    r = _run("table1.py", tmp_path)
    assert r["cases"] == 3
    assert 0 <= r["max_rel_error"] < 2e-3, r
    assert 3 * 3 <= r["iterations"] <= 109, r  # at least 3 a case, at most the paper's
    assert 2000 < r["dofs"] < 4000, r
    assert (tmp_path / "table1.png").stat().st_size > 5000


@pytest.mark.serial
def test_notebook_sensitivity(tmp_path):
    r = _run("sensitivity.py", tmp_path)
    # dr/dE is hundreds of times larger at E 20-50 than at 700-1000 (the paper's reading)
    assert r["slope_ratio_inner"] > 50 and r["slope_ratio_outer"] > 50
    assert r["linearity_error"] < 0.02
    assert (tmp_path / "sensitivity.png").stat().st_size > 5000


@pytest.mark.serial
def test_notebook_user_law(tmp_path):
    """A user's Mooney–Rivlin energy in a few lines runs through the same Newton: at 0.1 %
    compression it, neo-Hookean and linear elasticity agree within 1 % (measured 0.44 %); at
    10 % neo-Hookean moves the core 1.7× and Mooney–Rivlin (c = 0.3) 1.28× as far as linear."""
    r = _run("user_law.py", tmp_path)
    assert r["small_spread"] < 0.01
    assert 1.4 < r["nh_over_linear"] < 2.0
    assert 1.1 < r["mr_over_linear"] < r["nh_over_linear"]


@pytest.mark.serial
def test_notebook_phantom_case(tmp_path):
    """The clinical case end to end on the phantom, quick mode (the paper's 0.1 × 0.1 × 0.3 cm
    voxels, coarser meshes, short competitor settings): labels in → a new mesh (no inverse
    crime) → E, warped image, Fig. 8, landmark table. The goals of issue 9 at full settings
    are in benchmarks/bench_phantom.py; here the prostate E ratio (true 12) within 50 %
    (measured +14.2 % on 0.5.2 in 31 iterations, 47k dofs; from labels E is only determined
    to the E/F valley the segmentation error leaves, 8–15 on this case: RESULTS.md "Pelvis
    phantom"), the RMS surface distance below the voxel, our landmark error below identity's
    by 10x (measured 0.018 against 0.48 cm: the displacement is well determined), and every
    output written."""
    pytest.importorskip("SimpleITK")
    if os.environ.get("FEMREG_PHANTOM_NOTEBOOK", "1") == "0":
        pytest.skip("FEMREG_PHANTOM_NOTEBOOK=0: CI runs this 5-15 minute notebook on the host's "
                    "Debian env only; its parts (labels in, segmentation, competitors, images) "
                    "are tested on every env by test_clinical, test_segment, test_compare and "
                    "test_imaging")
    # 216-313 s on 0.5.2 with one other job; over 600 s on the wheel env under a load of 3
    r = _run("phantom_case.py", tmp_path, timeout=1800)
    assert 12 * 0.5 < r["E_ratio"] < 12 * 1.5, r
    assert r["rms_after"] < r["voxel"], r
    assert r["ours"] < r["identity"] / 10, r
    assert r["fig8"] == 1, r
    assert (tmp_path / "registration" / "warped.nii.gz").stat().st_size > 10000
    assert (tmp_path / "registration" / "report.md").read_text().count("| ours (FEM) |") >= 1
