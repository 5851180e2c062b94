"""Estimation layer: recovery of E on the two-sphere scene (the paper's Table 1), parallel
reproducibility, history / checkpoint / resume, the optimizer's modes and options, and the
``femreg estimate`` / ``femreg table1`` commands.

Coarse meshes (mesh size 0.8, ~2.1k dofs), except the README's Table 1, which runs at the
README's mesh size 0.6 (3939 dofs, all nine cases and E = 1000: about 20 s serially).
Every test is collective: all ranks call the same functions in the same order; files are
read on every rank only after a barrier.

The paper's setup (targets from a prescribed inward displacement, initial forces from a
Dirichlet solve) and a setup with pressure targets and zero initial forces both run on any
rank count.
"""

import femreg_fenicsx  # noqa: F401, I001  (first: the PyPI wheel must initialise before petsc4py)

import dataclasses
import json
import math
from pathlib import Path

from mpi4py import MPI

import numpy as np
import pytest


from femreg_fenicsx import cli, compat
from femreg_fenicsx import mesh as meshmod
from femreg_fenicsx.exceptions import FemregError, SceneError
from femreg_fenicsx.experiments import PAPER_TABLE1, synthetic_targets, table1, table1_case
from femreg_fenicsx.forward import ForwardProblem
from femreg_fenicsx.optimizer import EstimateOptions, _Variables, estimate, initial_forces
from femreg_fenicsx.reduced import ReducedFunctional, polynomial_basis
from femreg_fenicsx.report import table1_markdown, table1_plot

H = 0.8  # two-sphere mesh size of this file (2139 dofs with Debian's gmsh 4.8)


@pytest.fixture(scope="module")
def md(sphere_mesh):
    """The two-sphere MeshData at mesh size H on COMM_WORLD (from the session .msh)."""
    return sphere_mesh(H)


def _make_rf(meshdata, *, true_E: float, initial_E: float,
             pressure: float | None = None) -> ReducedFunctional:
    """The reduced functional of one Table 1 case, built as table1_case builds it (targets
    from an inward displacement of 0.75), or with targets from a uniform ``pressure``
    (no prescribed-displacement solve). Collective."""
    scene = meshmod.two_spheres_scene(E_inner=initial_E, mesh_size=H)
    load = {"inward": 0.75} if pressure is None else {"inward": None, "pressure": pressure}
    targets = synthetic_targets(scene, meshdata, E_true={"inner": true_E}, **load)
    return ReducedFunctional(ForwardProblem(scene, meshdata), targets)


def _read_jsonl(path: Path) -> list[dict]:
    MPI.COMM_WORLD.Barrier()
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _no_wall(records: list[dict]) -> list[dict]:
    """JSON round trip without ``wall_s`` (rank 0 writes its own clock; other ranks' in-memory
    records carry theirs)."""
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in json.loads(json.dumps(records))]


def _bcast_exists(path: Path) -> bool:
    """Whether ``path`` exists, as rank 0 sees it (the same answer on every rank)."""
    comm = MPI.COMM_WORLD
    comm.Barrier()
    return bool(comm.bcast(path.exists() if comm.rank == 0 else None, root=0))


# --- recovery ------------------------------------------------------------------------------------

#: README's "Table 1 (same-mesh synthetic targets, inward 0.75 on the outer sphere)",
#: measured with ``femreg table1 --mesh-size 0.6`` (3939 dofs, DOLFINx 0.5.2, serial):
#: true E -> (initial E, error in %, iterations); 168 iterations for the nine, and
#: true E = 1000 from 1500: -0.045 % in 18 iterations.
README_TABLE1_H = 0.6
README_TABLE1 = {50: (100, -0.083, 20), 100: (200, -0.012, 23), 150: (200, -0.004, 17),
                 200: (300, -0.073, 12), 250: (300, -0.011, 17), 300: (400, -0.009, 18),
                 350: (400, -0.041, 6), 400: (500, -0.070, 8), 450: (500, -0.019, 17)}
#: the nine cases' iterations as the README documents them, per DOLFINx minor version (each
#: stack meshes and rounds differently)
README_TABLE1_TOTALS = {"0.5": 138, "0.9": 161, "0.11": 151}
README_TABLE1_TOTAL = README_TABLE1_TOTALS[".".join(compat.DOLFINX_VERSION.split(".")[:2])]
README_E1000 = (1500, -0.045, 17)


def test_table1_as_the_readme_claims(shared_tmp):
    """The README's Table 1 at its settings (mesh size 0.6, same-mesh targets, default
    options), all nine cases and true E = 1000 from 1500: every case within the claimed
    0.1 % and converged; the nine cases' iterations within 10 % of the count the README
    documents for this DOLFINx (138 on 0.5.2, 161 on 0.9, 151 on 0.11) and the E = 1000
    case's within 10 % of its 17. (About 20 s serially.)

    Also: table1.json, the histories, the markdown beside the paper's and the plot."""
    comm = MPI.COMM_WORLD
    true_E = [*README_TABLE1, 1000]
    initial_E = [v[0] for v in README_TABLE1.values()] + [README_E1000[0]]
    rows = table1(comm, mesh_size=README_TABLE1_H, true_E=true_E, initial_E=initial_E,
                  outdir=shared_tmp)
    assert [r["true_E"] for r in rows] == [float(e) for e in true_E]
    # (true E, error %, iterations): measured, then documented, for the failure messages
    summary = ([(r["true_E"], round(100 * r["rel_error"], 4), r["iterations"]) for r in rows],
               README_TABLE1, README_E1000)
    for r in rows:
        assert r["reason"] == "converged", r
        assert abs(r["rel_error"]) < 1e-3, summary  # the README: each within 0.1 %
        # the error is that of the recovered E, computed here from the truth
        assert r["rel_error"] == pytest.approx(r["recovered_E"] / r["true_E"] - 1,
                                               rel=1e-12, abs=1e-15)
    nine = sum(r["iterations"] for r in rows[:9])
    assert abs(nine - README_TABLE1_TOTAL) <= 0.1 * README_TABLE1_TOTAL, summary
    assert abs(rows[9]["iterations"] - README_E1000[2]) <= 0.1 * README_E1000[2], summary
    # scipy runs redundantly on every rank: the same recovered E everywhere
    for r in rows:
        assert comm.allgather(r["recovered_E"]) == [r["recovered_E"]] * comm.size

    comm.Barrier()
    data = json.loads((shared_tmp / "table1.json").read_text())
    assert data["mesh_size"] == README_TABLE1_H and data["ranks"] == comm.size
    assert [c["true_E"] for c in data["cases"]] == [float(e) for e in true_E]
    for c, r in zip(data["cases"], rows, strict=True):
        assert c["recovered_E"] == pytest.approx(r["recovered_E"], rel=1e-12)
        assert c["iterations"] == r["iterations"]
    assert data["paper"] == PAPER_TABLE1
    # per-case estimation histories (outdir/case_E<true>/history.jsonl): one record per
    # iteration after the initial one, ending at the recovered E
    for r in (rows[1], rows[9]):
        hist = _read_jsonl(shared_tmp / f"case_E{r['true_E']:g}" / "history.jsonl")
        assert [h["iteration"] for h in hist] == list(range(r["iterations"] + 1))
        assert hist[0]["E"]["inner"] == r["initial_E"]
        assert hist[-1]["E"]["inner"] == pytest.approx(r["recovered_E"], rel=1e-12)

    # the markdown: our rows as computed, the totals summed here, the paper's table
    md_text = table1_markdown(rows, PAPER_TABLE1)
    ours, paper = md_text.split("The paper (Table 1):")
    for r in rows:
        line = (f"| {r['true_E']:g} | {r['initial_E']:g} | {r['recovered_E']:.3f} | "
                f"{100 * r['rel_error']:+.3f}% | {r['iterations']} |")
        assert ours.count(line) == 1, (line, ours)
    worst = max(abs(r["rel_error"]) for r in rows)
    total = sum(r["iterations"] for r in rows)
    assert f"Total iterations {total}; largest |error| {100 * worst:.3f}%." in ours
    assert "| 450 | 500 | 369.07 | -18.0% | 4 | - |" in paper
    assert "Total iterations 176; largest |error| 18.0%." in paper  # 100+33+11+8+5+6+4+5+4
    png = shared_tmp / "table1.png"
    table1_plot(png, rows, PAPER_TABLE1, comm)
    assert _bcast_exists(png)
    if comm.rank == 0:
        assert png.stat().st_size > 5000


#: the alternation's nine cases (mode="alternating" with its defaults) at the README's
#: settings, per DOLFINx minor version: 147 on 0.5.2 (worst −0.028 %), 0.9 and 0.11 (−0.031 %)
README_ALTERNATION_TOTALS = {"0.5": 147, "0.9": 147, "0.11": 147}
README_ALTERNATION_TOTAL = README_ALTERNATION_TOTALS[
    ".".join(compat.DOLFINX_VERSION.split(".")[:2])]


@pytest.mark.serial
def test_table1_alternating_as_the_readme_claims():
    """Issue 11's goal for the alternation: Table 1 at the README's settings, every case
    within 0.1 % and converged, in no more than 1.5× the joint mode's documented
    iterations, and within 10 % of the count the README documents for the alternation on
    this DOLFINx. (About 50 s; serial only, for CI time: the alternation on 2 ranks is
    covered by test_alternating_mode_records_blocks; cases 50 and 450 measured on 2 ranks:
    the same iterations, E to 1e-10.)"""
    comm = MPI.COMM_WORLD
    rows = table1(comm, mesh_size=README_TABLE1_H, true_E=list(README_TABLE1),
                  initial_E=[v[0] for v in README_TABLE1.values()],
                  options=EstimateOptions(mode="alternating"))
    summary = [(r["true_E"], round(100 * r["rel_error"], 4), r["iterations"]) for r in rows]
    for r in rows:
        assert r["reason"] == "converged", (r, summary)
        assert abs(r["rel_error"]) < 1e-3, summary
    total = sum(r["iterations"] for r in rows)
    assert total <= 1.5 * README_TABLE1_TOTAL, (total, README_TABLE1_TOTAL, summary)
    assert abs(total - README_ALTERNATION_TOTAL) <= 0.1 * README_ALTERNATION_TOTAL, summary


def _serial_on_rank0(fn):
    """fn() on rank 0 only (COMM_SELF work: nothing collective on COMM_WORLD), broadcast."""
    comm = MPI.COMM_WORLD
    out = fn() if comm.rank == 0 else None
    return comm.bcast(out, root=0)


@pytest.mark.mpi
def test_serial_equals_parallel_pressure_targets(sphere_msh, md):
    """Pressure targets, zero initial forces (no prescribed-displacement solve): the
    recovered E on COMM_WORLD equals a COMM_SELF run on the same .msh to 1e-8."""
    opts = EstimateOptions(initial_forces="zero")

    def run(meshdata):
        rf = _make_rf(meshdata, true_E=100.0, initial_E=200.0, pressure=1.0)
        res = estimate(rf, opts)
        out = {"E": res.E["inner"], "iterations": res.iterations, "phi": res.phi,
               "dofs": rf.fp.dofs}
        rf.fp.destroy()
        return out

    par = run(md)
    ser = _serial_on_rank0(lambda: run(meshmod.load(sphere_msh(H), MPI.COMM_SELF)))
    assert par["dofs"] == ser["dofs"] and par["iterations"] == ser["iterations"]
    assert abs(par["E"] - ser["E"]) <= 1e-8 * abs(ser["E"]), (par, ser)
    assert par["phi"] == pytest.approx(ser["phi"], rel=1e-5, abs=1e-12)
    assert abs(par["E"] - 100.0) < 1.0


@pytest.mark.mpi
def test_serial_equals_parallel(sphere_msh, md):
    """The paper's setup: the recovered E on COMM_WORLD equals a serial (COMM_SELF) run on
    the same .msh. (With solve_prescribed given a ghosted right-hand side, 2 ranks gave
    99.95951424397 against 99.95951424178 serial here: 2e-11 relative.)"""
    comm = MPI.COMM_WORLD
    opts = EstimateOptions()
    rec_par, res_par, rf = table1_case(md, true_E=100.0, initial_E=200.0, mesh_size=H,
                                       options=opts)
    rf.fp.destroy()
    serial = None
    if comm.rank == 0:  # COMM_SELF work on rank 0 only: nothing collective on COMM_WORLD
        md_self = meshmod.load(sphere_msh(H), MPI.COMM_SELF)
        rec_ser, res_ser, rf_s = table1_case(md_self, true_E=100.0, initial_E=200.0,
                                             mesh_size=H, options=opts)
        rf_s.fp.destroy()
        serial = {"E": rec_ser["recovered_E"], "iterations": rec_ser["iterations"],
                  "phi": res_ser.phi, "dofs": rec_ser["dofs"]}
    serial = comm.bcast(serial, root=0)
    assert rec_par["dofs"] == serial["dofs"]
    assert rec_par["iterations"] == serial["iterations"]
    assert abs(rec_par["recovered_E"] - serial["E"]) <= 1e-8 * abs(serial["E"]), (rec_par, serial)
    assert res_par.phi == pytest.approx(serial["phi"], rel=1e-5, abs=1e-12)


@pytest.mark.mpi
def test_serial_equals_parallel_noisy_polynomial(sphere_msh, md):
    """Noisy targets (seeded: the same noise on every rank), denoised and PN-smoothed (the
    CLI's default with denoising), polynomial force basis, with the noise floor: the
    recovered E on COMM_WORLD equals a serial run on the same .msh to 1e-6 relative, the
    bound README states, and that bound is below 1e-3 of the reported standard deviation.

    Measured: 1e-12 … 1e-11 on 0.5.2, 0.9 and 0.11 over six noise draws (the same iterates
    to rounding). On faceted noisy targets (no smoothing) the misfit is rough: the closest
    facet of each vertex switches, L-BFGS-B crawls along a kinked valley for 30+ iterations
    while E wanders over about ±1 σ, the rounding differences of 1 and 2 ranks grow about
    1.3× per evaluation (1e-12 at evaluation 25, 1e-3 at 110), and the two runs stopped up
    to 0.1–0.45 σ apart (1.2e-3 on 0.9: the failure this test had)."""
    opts = EstimateOptions(force_basis="polynomial", force_degree=3, noise_fraction=0.1)

    def run(meshdata):
        rec, res, rf = table1_case(meshdata, true_E=100.0, initial_E=200.0, mesh_size=H,
                                   options=opts, noise=0.0375, seed=3, denoise=1.2, smooth=2)
        rf.fp.destroy()
        return {"E": rec["recovered_E"], "iterations": rec["iterations"], "dofs": rec["dofs"],
                "std": res.lnE_std["inner"], "reason": rec["reason"]}

    par = run(md)
    ser = _serial_on_rank0(lambda: run(meshmod.load(sphere_msh(H), MPI.COMM_SELF)))
    assert par["dofs"] == ser["dofs"]
    assert par["reason"] == ser["reason"] == "converged", (par, ser)
    assert abs(math.log(par["E"] / ser["E"])) <= 1e-6, (par, ser)
    # the reported σ to 1e-3 (loose: when its Gauss–Newton Jacobian took each vertex's
    # closest facet normal, a vertex above a facet edge could pick the neighbour, measured
    # under mpirun on 0.9 in 2 of 57 runs 5e-6 and 1.4e-5 apart; now m mᵀ, tie-free)
    assert par["std"] == pytest.approx(ser["std"], rel=1e-3)
    assert 1e-6 < 1e-3 * ser["std"], ser  # the bound is small against the uncertainty


@pytest.mark.serial
def test_noisy_polynomial_estimate_is_continuous_in_its_start(md):
    """The noisy polynomial case of the serial = parallel test, started from initial E 200
    and from 200 (1 − 1e-9) and 200 (1 + 1e-12) (perturbations of the size that 1 and 2
    ranks' rounding reaches after some iterations): the recovered E agree to 1e-6.

    When the residual Jacobian was the closest target triangle's n nᵀ, the start
    200 (1 − 1e-9) ended 4.4e-5 away (200 (1 + 1e-12): 6.3e-7), on 0.5.2: one moving vertex
    above a target edge switched between the edge's two triangles (normals 4.5° apart), the
    profiled Gauss–Newton model's valley step changed by 3 %, and E after it by that much —
    the 2-rank CI run's failure of the serial = parallel test (4.4e-5). The Jacobian is now
    m mᵀ with m = d/|d|, which does not depend on which triangle the search reports."""
    opts = EstimateOptions(force_basis="polynomial", force_degree=3, noise_fraction=0.1)
    E = {}
    for k in (0.0, -1e-9, 1e-12):
        rec, _, rf = table1_case(md, true_E=100.0, initial_E=200.0 * (1.0 + k), mesh_size=H,
                                 options=opts, noise=0.0375, seed=3, denoise=1.2, smooth=2)
        rf.fp.destroy()
        assert rec["reason"] == "converged", rec
        E[k] = rec["recovered_E"]
    for k in (-1e-9, 1e-12):
        assert abs(math.log(E[k] / E[0.0])) <= 1e-6, E


def test_profiled_lnE_model(md):
    """The profiled Gauss–Newton model of ln E on a noisy case with a polynomial basis:
    its Jᵀr equals the adjoint gradient (the same derivatives by another route: re-solves
    per variable instead of one adjoint solve), its E–E curvature is the F-fixed curvature
    of lnE_gauss_newton_steps, profiling the forces out can only lower the curvature of
    ln E (Schur complement), and the result reports the profiled standard deviation."""
    scene = meshmod.two_spheres_scene(E_inner=150.0, mesh_size=H)
    targets = synthetic_targets(scene, md, E_true={"inner": 100.0}, inward=0.75,
                                noise=0.0375, seed=1, denoise=1.2, smooth=1)
    rf = ReducedFunctional(ForwardProblem(scene, md), targets)
    x = rf.join([150.0], initial_forces(rf))  # sets the forward problem's E to 150
    dtn = rf.fp.dirichlet_to_neumann()
    B = rf.polynomial_force_basis(2)
    D = np.stack([dtn.apply(b) for b in B.T], axis=1)
    prof = rf.profiled_lnE(x, D)
    n = 1 + B.shape[1] + rf.n_c
    assert prof.hessian.shape == (n, n) and prof.gradient.shape == (n,)
    # the residual Jacobian is m mᵀ with m = d/|d| (also where the closest point is on a
    # target edge or corner, which the closest facet's n nᵀ was off by 7e-3 of the largest
    # component), so Jᵀr is the gradient to the solves' rounding; a wrong column (sign, a
    # missing S, a rigid mode) is off by the size of the gradient
    # (measured 6e-16 relative)
    assert np.allclose(prof.jtr, prof.gradient, rtol=0, atol=1e-10 * np.abs(prof.gradient).max())
    _, curv = rf.lnE_gauss_newton_steps(x, with_curvature=True)
    assert prof.hessian[0, 0] == pytest.approx(curv[0], rel=1e-10)
    assert 1.0 / prof.inverse_curvature[0] < prof.hessian[0, 0]
    assert prof.std(0.01)[0] == pytest.approx(0.01 * math.sqrt(prof.inverse_curvature[0]))
    # the E part of the joint step solves the joint normal equations
    full = np.linalg.solve(prof.hessian, -prof.gradient)
    assert prof.step[0] == pytest.approx(full[0], rel=1e-8)
    dtn.destroy()
    res = estimate(rf, EstimateOptions(force_basis="polynomial", force_degree=2,
                                       noise_fraction=0.1))
    assert res.lnE_std is not None and 0.001 < res.lnE_std["inner"] < 0.1, res.lnE_std
    rf.fp.destroy()


def test_lnE_std_with_nodal_forces(md):
    """Nodal forces: a profiled standard deviation is reported (under the force prior of
    ``profiled_nodal``), with the final RMS as its noise level unless one is given, in
    which case it scales with it."""
    rf = _make_rf(md, true_E=100.0, initial_E=200.0)
    res = estimate(rf, EstimateOptions(max_iterations=2))
    assert res.lnE_std is not None and res.as_dict()["lnE_std"] == res.lnE_std
    assert res.noise_source == "final RMS" and res.noise_level == pytest.approx(res.rms_error)
    res2 = estimate(rf, EstimateOptions(max_iterations=2, noise=0.05))
    rf.fp.destroy()
    assert res2.noise_source == "given" and res2.noise_level == 0.05
    assert res2.lnE_std["inner"] > res.lnE_std["inner"], (res.lnE_std, res2.lnE_std)


# --- history, checkpoint, resume -----------------------------------------------------------------

def test_history_checkpoint_and_resume(md, shared_tmp):
    """A run stopped after 5 iterations ("killed") keeps its history and checkpoint; resuming
    continues the numbering and ends where an uninterrupted run ends.

    The resumed run starts with an empty L-BFGS memory and a Dirichlet-to-Neumann scaling
    taken at the resumed E, so it does not retrace the uninterrupted path exactly: the final E
    is compared to the uninterrupted one only loosely (both within 0.1 % of the truth).
    """
    comm = MPI.COMM_WORLD
    full_dir, run_dir = shared_tmp / "full", shared_tmp / "run"

    rf = _make_rf(md, true_E=100.0, initial_E=200.0)
    full = estimate(rf, EstimateOptions(), outdir=full_dir)
    rf.fp.destroy()
    assert full.reason == "converged"
    full_hist = _read_jsonl(full_dir / "history.jsonl")
    assert _no_wall(full_hist) == _no_wall(full.history)  # what is on disk is the history
    assert [r["iteration"] for r in full_hist] == list(range(full.iterations + 1))
    keys = {"iteration", "trial", "block", "phi", "grad_E_norm", "grad_F_norm", "E", "E_ratio",
            "rms_error", "wall_s"}
    assert all(keys <= set(r) for r in full_hist)
    assert full_hist[0]["block"] == "initial" and full_hist[0]["E"]["inner"] == 200.0
    assert all(r["block"] == "EF" for r in full_hist[1:])
    assert all(r["E_ratio"]["inner"] == pytest.approx(r["E"]["inner"] / 10.0) for r in full_hist)
    walls = [r["wall_s"] for r in full_hist]
    assert walls == sorted(walls)

    # "killed" after 5 iterations
    rf = _make_rf(md, true_E=100.0, initial_E=200.0)
    killed = estimate(rf, EstimateOptions(max_iterations=5), outdir=run_dir)
    rf.fp.destroy()
    assert killed.reason == "max_iterations" and killed.iterations == 5
    assert _bcast_exists(run_dir / "state.npz")
    first = _read_jsonl(run_dir / "history.jsonl")
    assert [r["iteration"] for r in first] == [0, 1, 2, 3, 4, 5]
    for a, b in zip(first, full_hist):  # deterministic: the same first iterates
        assert a["E"]["inner"] == pytest.approx(b["E"]["inner"], rel=1e-10)
    comm.Barrier()
    if comm.rank == 0:
        with np.load(run_dir / "state.npz") as z:
            assert int(z["iteration"]) == 5
            assert z["x"][0] == pytest.approx(first[-1]["E"]["inner"], rel=1e-14)

    # a new process would rebuild everything: a fresh forward problem and functional
    rf = _make_rf(md, true_E=100.0, initial_E=200.0)
    resumed = estimate(rf, EstimateOptions(), outdir=run_dir, resume=True)
    rf.fp.destroy()
    assert resumed.reason == "converged"
    hist = _read_jsonl(run_dir / "history.jsonl")
    assert [r["iteration"] for r in hist] == list(range(resumed.iterations + 1))
    assert hist[:6] == first  # the killed run's records are kept as they were
    assert "initial" not in {r["block"] for r in hist[6:]}  # no restart record
    assert _no_wall(resumed.history) == _no_wall(hist)
    assert resumed.timings["total_s"] >= first[-1]["wall_s"]
    E_full, E_res = full.E["inner"], resumed.E["inner"]
    assert abs(E_full - 100.0) < 0.1 and abs(E_res - 100.0) < 0.1, (E_full, E_res)
    assert abs(E_res - E_full) / E_full < 1e-3


def test_resume_without_checkpoint_raises(md, shared_tmp):
    rf = _make_rf(md, true_E=100.0, initial_E=200.0, pressure=1.0)
    with pytest.raises(FemregError, match="checkpoint"):
        estimate(rf, EstimateOptions(), outdir=shared_tmp / "nothing_here", resume=True)
    rf.fp.destroy()


# --- modes and options ---------------------------------------------------------------------------

def _runs(blocks: list[str]) -> list[tuple[str, int]]:
    out: list[tuple[str, int]] = []
    for b in blocks:
        if out and out[-1][0] == b:
            out[-1] = (b, out[-1][1] + 1)
        else:
            out.append((b, 1))
    return out


@pytest.mark.parametrize("hold", ["forces", "displacement"])
def test_alternating_mode_records_blocks(md, hold):
    """The alternation: F and E blocks of at most block_iterations, alternating; E is
    constant during F blocks. Holding forces (the paper's) the F block comes first and the
    forces are constant during E blocks; holding displacements the E block comes first and
    the force-node displacements are constant during E blocks (the forces are not). Φ falls
    and E moves from 200 towards the true 100 (holding displacements: within 1 %)."""
    opts = EstimateOptions(mode="alternating", block_iterations=3, max_iterations=12, hold=hold)
    rec, res, rf = table1_case(md, true_E=100.0, initial_E=200.0, mesh_size=H, options=opts)
    assert res.history[0]["block"] == "initial"
    blocks = [r["block"] for r in res.history[1:]]
    assert set(blocks) == {"F", "E"}
    runs = _runs(blocks)
    assert runs[0][0] == ("F" if hold == "forces" else "E")
    assert all(n <= 3 for _, n in runs), runs
    assert all(a[0] != b[0] for a, b in zip(runs, runs[1:]))
    for prev, r in zip(res.history, res.history[1:]):
        if r["block"] == "F":
            assert r["E"]["inner"] == prev["E"]["inner"]
        elif hold == "forces":
            assert r["F_norm"] == pytest.approx(prev["F_norm"], rel=1e-12)
    if hold == "displacement":  # E moved and the forces followed
        e_runs = [r for r in res.history[1:] if r["block"] == "E"]
        assert any(r["F_norm"] != pytest.approx(res.history[0]["F_norm"], rel=1e-6)
                   for r in e_runs)
    phis = [r["phi"] for r in res.history]
    assert all(b <= a * (1 + 1e-12) for a, b in zip(phis, phis[1:]))
    assert phis[-1] < 0.5 * phis[0]
    if hold == "forces":  # slowly: not converged after 12 iterations
        assert 100.0 < res.E["inner"] < 200.0
    else:  # the first E block already takes E from the initial forces' boundary motion
        assert abs(res.E["inner"] / 100.0 - 1) < 0.01, res.E
    rf.fp.destroy()


def test_held_displacement_gradient_and_motion(md):
    """The E block's variables when holding displacements: along a change of E the
    force-node displacements stay those of the starting point (to solver precision, up to
    the rigid motion a floating scene's solution convention adds), and
    the total gradient in E (∂Φ/∂E + (∂f/∂E)ᵀ ∂Φ/∂f, one Dirichlet-to-Neumann derivative
    solve) is that of Φ(E) along that path: a Taylor test with second-order remainders."""
    from femreg_fenicsx.optimizer import (
        _DtNAtCurrent,
        _held_gradient,
        _HeldDisplacements,
        _RememberingDtN,
        initial_forces,
    )

    rf = _make_rf(md, true_E=100.0, initial_E=160.0)
    fp = rf.fp
    x0 = rf.initial_controls(initial_forces(rf))
    dtns = _DtNAtCurrent(rf, _RememberingDtN(fp.dirichlet_to_neumann()))
    held = _HeldDisplacements(rf, dtns, x0)
    w0 = fp.restrict_to_forces(rf.evaluate(x0).u)
    assert np.array_equal(held.controls(x0), x0)  # f(E_base) = f_base exactly

    def at(lnE: float) -> np.ndarray:
        x = x0.copy()
        x[rf.E_slice] = np.exp(lnE)
        return held.controls(x)

    l0 = float(np.log(x0[rf.E_slice][0]))
    x1 = at(l0 + 0.2)
    w1 = fp.restrict_to_forces(rf.evaluate(x1).u)
    # held up to a rigid motion of the body (a floating scene's solution has none): the
    # change is a + b × X at the force nodes X to solver precision, and small
    X = fp.forces.coords
    d = (w1 - w0).reshape(-1, 3)
    A = np.zeros((X.shape[0], 3, 6))
    A[:, :, :3] = np.eye(3)
    A[:, 0, 4], A[:, 0, 5] = X[:, 2], -X[:, 1]  # b × X
    A[:, 1, 3], A[:, 1, 5] = -X[:, 2], X[:, 0]
    A[:, 2, 3], A[:, 2, 4] = X[:, 1], -X[:, 0]
    p, *_ = np.linalg.lstsq(A.reshape(-1, 6), d.ravel(), rcond=None)
    assert np.max(np.abs(A.reshape(-1, 6) @ p - d.ravel())) <= 1e-8 * np.max(np.abs(w0))
    assert np.max(np.abs(d)) <= 1e-3 * np.max(np.abs(w0))
    assert not np.allclose(x1[rf.F_slice], x0[rf.F_slice], rtol=1e-3)
    xa = at(l0)
    g = _held_gradient(rf, dtns.at(xa).dtn, xa, rf.gradient(xa))
    dphi = float(g[rf.E_slice][0] * np.exp(l0))  # dΦ/d ln E
    phi0 = rf(xa)
    rem = []
    for h in (0.04, 0.02, 0.01):
        rem.append(abs(rf(at(l0 + h)) - phi0 - h * dphi))
    rates = np.log2(np.array(rem[:-1]) / np.array(rem[1:]))
    assert np.all(rates > 1.8), (rem, rates)
    dtns.destroy()
    fp.destroy()


def test_profiled_response_gradient_and_whitening(box_mesh):
    """With a force basis, holding displacements: along the E block's response path the
    total gradient in ln E matches Φ's (Taylor remainders of second order), the path starts
    exactly at the block's controls, and the F block's whitening T makes the Gauss–Newton
    Hessian of the basis coefficients the identity wherever it is above its floor."""
    from femreg_fenicsx.optimizer import (
        _ProfiledResponse,
        _RememberingDtN,
        _whitening,
        initial_forces,
    )

    scene = meshmod.layered_box_scene(E_top=20.0)
    targets = synthetic_targets(scene, box_mesh, E_true={"top": 30.0}, pressure=1.0)
    rf = ReducedFunctional(ForwardProblem(scene, box_mesh), targets)
    fp = rf.fp
    x0 = rf.initial_controls(initial_forces(rf))
    dtn = _RememberingDtN(fp.dirichlet_to_neumann())
    basis = rf.polynomial_force_basis(2)
    w = dtn.displacement_of(x0[rf.F_slice])
    s_f = float(np.sqrt(np.mean(w**2)))
    x0[rf.F_slice] = dtn.apply(basis @ (basis.T @ w))
    dirs = np.stack([dtn.apply(s_f * b) for b in basis.T], axis=1)
    resp = _ProfiledResponse(rf, x0, dirs)
    assert np.array_equal(resp.controls(x0), x0)

    def at(lnE: float) -> np.ndarray:
        x = x0.copy()
        x[rf.E_slice] = np.exp(lnE)
        return resp.controls(x)

    l0 = float(np.log(20.0))
    g = resp.gradient(x0, rf.gradient(x0))
    dphi = float(g[rf.E_slice][0] * 20.0)
    phi0 = rf(x0)
    rem = [abs(rf(at(l0 + h)) - phi0 - h * dphi) for h in (0.02, 0.01, 0.005)]
    rates = np.log2(np.array(rem[:-1]) / np.array(rem[1:]))
    assert np.all(rates > 1.8), (rem, rates)
    assert resp.curvature[0] > 0

    s_phi = 1.0
    T = _whitening(rf, x0, dirs, s_phi)
    m = basis.shape[1]
    H = rf.profiled_lnE(x0, dirs).hessian[rf.n_E:rf.n_E + m, rf.n_E:rf.n_E + m] / s_phi
    lam = np.linalg.eigvalsh(0.5 * (H + H.T))
    keep = lam >= 1e-4 * lam.max()
    W = T.T @ H @ T  # diag(λ / max(λ, floor)) in H's eigenbasis
    d = np.diag(W)
    assert np.allclose(W, np.diag(d), atol=1e-8)
    assert np.allclose(d[keep], 1.0, atol=1e-8) and np.all(d <= 1 + 1e-8)
    assert keep.sum() >= 2
    dtn.destroy()
    fp.destroy()


def test_hold_default_follows_the_force_basis():
    """The alternation holds force-node displacements with nodal forces and the forces with
    a force basis unless told (measured: see EstimateOptions.hold)."""
    assert EstimateOptions().hold == "displacement"
    assert EstimateOptions(force_basis="polynomial").hold == "forces"
    assert EstimateOptions(force_basis="polynomial", hold="displacement").hold == "displacement"
    assert EstimateOptions(hold="forces").hold == "forces"


@pytest.mark.parametrize("variables", ["scaled", "raw"])
def test_alternating_mode_in_scaled_variables(sphere_mesh, variables):
    """The alternation with its defaults (blocks of 3, holding displacements): in scaled
    variables Table 1's case 100 (from 200, mesh size 0.6) converges within 0.1 % in no
    more than 1.5× the joint mode's iterations (measured −0.012 % in 17 against joint's 23);
    in the paper's raw variables it is still far off after 70."""
    opts = EstimateOptions(mode="alternating", variables=variables, max_iterations=70)
    assert opts.block_iterations == 3 and opts.hold == "displacement"
    _, res, rf = table1_case(sphere_mesh(0.6), true_E=100.0, initial_E=200.0, mesh_size=0.6,
                             options=opts)
    rf.fp.destroy()
    err = abs(res.E["inner"] / 100.0 - 1)
    if variables == "scaled":
        _, joint, rf = table1_case(sphere_mesh(0.6), true_E=100.0, initial_E=200.0,
                                   mesh_size=0.6)
        rf.fp.destroy()
        assert res.reason == "converged", res.reason
        assert res.iterations <= 1.5 * joint.iterations, (res.iterations, joint.iterations)
        assert err <= 1e-3, res.E
    else:
        assert err > 10 * 1e-3, res.E  # the paper's raw alternation: not there yet


def test_paper_stopping_rule(md):
    """stopping="paper": |∂Φ/∂E| < 1e-7 |E| and |∂Φ/∂F| < 1e-4 |F| at the last iterate;
    a looser rule than the scaled one here, still within 1 %."""
    opts = EstimateOptions(stopping="paper", max_iterations=100)
    rec, res, rf = table1_case(md, true_E=100.0, initial_E=200.0, mesh_size=H, options=opts)
    rf.fp.destroy()
    assert res.reason == "converged"
    assert abs(rec["rel_error"]) < 0.01
    last = res.history[-1]
    assert last["grad_E_norm"] < 1e-7 * last["E"]["inner"]
    assert last["grad_F_norm"] < 1e-4 * last["F_norm"]
    # not met one iteration earlier (else it would have stopped there)
    prev = res.history[-2]
    assert not (prev["grad_E_norm"] < 1e-7 * prev["E"]["inner"]
                and prev["grad_F_norm"] < 1e-4 * prev["F_norm"])


def test_two_trial_records_two_trials(md):
    """two_trial: a second trial from the recovered E with fresh initial forces."""
    opts = EstimateOptions(two_trial=True, lnE_step_tol=1e-3, f_step_tol=1e-2)  # quicker
    rec, res, rf = table1_case(md, true_E=100.0, initial_E=200.0, mesh_size=H, options=opts)
    rf.fp.destroy()
    assert [t["trial"] for t in res.trials] == [1, 2]
    assert sum(t["iterations"] for t in res.trials) == res.iterations
    assert {r["trial"] for r in res.history} == {1, 2}
    starts = [r for r in res.history if r["block"] == "initial"]
    assert [r["trial"] for r in starts] == [1, 2]
    # trial 2 starts from trial 1's E, at trial 1's last iteration number (not advanced)
    end1 = [r for r in res.history if r["trial"] == 1][-1]
    assert starts[1]["E"]["inner"] == pytest.approx(res.trials[0]["E"]["inner"], rel=1e-12)
    assert starts[1]["iteration"] == end1["iteration"]
    assert res.trials[1]["E"]["inner"] == res.E["inner"]
    assert abs(rec["rel_error"]) < 0.01


@pytest.mark.parametrize("kwargs, name", [
    ({"mode": "paper"}, "mode"),
    ({"stopping": "gradient"}, "stopping"),
    ({"block_iterations": 0}, "block_iterations"),
    ({"hold": "nodes"}, "hold"),
    ({"max_iterations": -3}, "max_iterations"),
    ({"max_iterations": 2.5}, "max_iterations"),
    ({"maxcor": 0}, "maxcor"),
    ({"e_gradient_tol": 0.0}, "e_gradient_tol"),
    ({"f_gradient_tol": -1e-4}, "f_gradient_tol"),
    ({"lnE_step_tol": float("nan")}, "lnE_step_tol"),
    ({"f_step_tol": float("inf")}, "f_step_tol"),
    ({"E_min_ratio": "small"}, "E_min_ratio"),
    ({"initial_forces": "pressure"}, "initial_forces"),
    ({"force_variables": "strain"}, "force_variables"),
    ({"force_basis": "spline"}, "force_basis"),
    ({"noise_fraction": -0.5}, "noise_fraction"),
    ({"force_degree": -1}, "force_degree"),
    ({"force_basis": "polynomial", "variables": "raw"}, "force_basis"),
    ({"variables": "unscaled"}, "variables"),
    ({"force_basis": "polynomial", "force_variables": "force"}, "force_basis"),
    ({"force_basis": "polynomial", "stopping": "paper"}, "force_basis"),
])
def test_bad_options_raise_scene_error(kwargs, name):
    with pytest.raises(SceneError, match=name) as info:
        EstimateOptions(**kwargs)
    assert any(repr(v)[:4] in str(info.value) for v in kwargs.values())


def test_zero_initial_forces_pressure_targets(md):
    """initial_forces="zero" in joint mode with pressure targets: no prescribed solve
    anywhere, so this is the estimation test that runs on several ranks. (Regression: the
    force scale of all-zero forces used to read an unassigned variable, fixed in dce522e.)
    The first iteration cannot move E (u = 0, so ∂Φ/∂E = 0); the scaled rule then stops
    within 0.4 % here, looser than with the paper's initial forces."""
    rf = _make_rf(md, true_E=100.0, initial_E=200.0, pressure=1.0)
    res = estimate(rf, EstimateOptions(initial_forces="zero"))
    rf.fp.destroy()
    assert res.reason == "converged"
    assert res.history[0]["F_norm"] == 0.0 and res.history[0]["grad_E_norm"] == 0.0
    assert abs(res.E["inner"] - 100.0) / 100.0 < 0.01, res.E
    assert res.history[-1]["phi"] < 1e-3 * res.history[0]["phi"]
    comm = MPI.COMM_WORLD
    assert comm.allgather(res.E["inner"]) == [res.E["inner"]] * comm.size


def test_resume_parallel_safe(md, shared_tmp):
    """Checkpoint and resume with pressure targets and zero initial forces (runs on any
    rank count): stopped at 3, resumed to 6; the numbering continues and the first records
    are kept."""
    run_dir = shared_tmp / "run"
    opts = {"initial_forces": "zero"}
    rf = _make_rf(md, true_E=100.0, initial_E=200.0, pressure=1.0)
    first = estimate(rf, EstimateOptions(max_iterations=3, **opts), outdir=run_dir)
    rf.fp.destroy()
    on_disk = _read_jsonl(run_dir / "history.jsonl")
    assert [r["iteration"] for r in on_disk] == [0, 1, 2, 3]
    rf = _make_rf(md, true_E=100.0, initial_E=200.0, pressure=1.0)
    res = estimate(rf, EstimateOptions(max_iterations=6, **opts), outdir=run_dir, resume=True)
    rf.fp.destroy()
    assert res.iterations == 6 and res.reason == "max_iterations"
    hist = _read_jsonl(run_dir / "history.jsonl")
    assert [r["iteration"] for r in hist] == list(range(7))
    assert hist[:4] == on_disk
    assert _no_wall(on_disk) == _no_wall(first.history)
    assert _no_wall(res.history) == _no_wall(hist)


# --- the command line ----------------------------------------------------------------------------

def _scene_toml(path: Path, msh: Path) -> Path:
    """The shipped spheres.toml, but on the coarse test mesh."""
    text = (femreg_fenicsx_root() / "meshes" / "spheres.toml").read_text()
    text = text.replace('file = "spheres.msh"', f'file = "{msh}"')
    assert str(msh) in text
    if MPI.COMM_WORLD.rank == 0:
        path.write_text(text)
    MPI.COMM_WORLD.Barrier()
    return path


def femreg_fenicsx_root() -> Path:
    return Path(femreg_fenicsx.__file__).resolve().parents[1]


def _subcommand_has(command: str, option: str) -> bool:
    """Whether ``femreg COMMAND`` accepts ``option``."""
    import argparse  # noqa: PLC0415

    parser = cli.build_parser()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction) and command in action.choices:
            return option in action.choices[command]._option_string_actions
    return False


def test_cli_table1_outputs(shared_tmp, capsys):
    """femreg table1 cut to 3 iterations a case (and to two cases where --cases exists):
    json, markdown beside the paper's, plot."""
    out = shared_tmp / "t1"
    args = ["table1", "-o", str(out), "--mesh-size", str(H), "--max-iterations", "3",
            "--valley-steps", "1"]
    cases = PAPER_TABLE1["true_E"], PAPER_TABLE1["initial_E"]
    if _subcommand_has("table1", "--cases"):  # a newer option: only two cases then
        args += ["--cases", "100,450"]
        cases = [100, 450], [200, 500]
    assert cli.main(args) == 0
    comm = MPI.COMM_WORLD
    comm.Barrier()
    data = json.loads((out / "table1.json").read_text())
    assert [c["true_E"] for c in data["cases"]] == list(cases[0])
    assert [c["initial_E"] for c in data["cases"]] == list(cases[1])
    assert all(c["iterations"] <= 3 for c in data["cases"])
    assert all(set(c) >= {"recovered_E", "rel_error", "seconds"} for c in data["cases"])
    assert data["options"]["max_iterations"] == 3 and data["ranks"] == comm.size
    assert data["options"]["valley_steps"] == 1
    text = (out / "table1.md").read_text()
    assert f"mesh size {H}" in text and "The paper (Table 1):" in text
    assert text.count("\n| 450 | 500 |") == 2  # our row and the paper's
    for c in data["cases"]:  # our rows are the json's cases, not just a header
        assert (f"| {c['true_E']:g} | {c['initial_E']:g} | {c['recovered_E']:.3f} | "
                f"{100 * c['rel_error']:+.3f}% | {c['iterations']} |") in text, (c, text)
        assert c["rel_error"] == pytest.approx(c["recovered_E"] / c["true_E"] - 1, rel=1e-12)
    assert (out / "table1.png").stat().st_size > 5000
    if comm.rank == 0:
        assert "Table 1: two spheres" in capsys.readouterr().out


def test_cli_estimate_outputs_and_resume(sphere_msh, shared_tmp, capsys):
    """femreg estimate: stopped after 4 iterations, then --resume to convergence."""
    comm = MPI.COMM_WORLD
    scene = _scene_toml(shared_tmp / "spheres_coarse.toml", sphere_msh(H))
    out = shared_tmp / "est"
    args = ["estimate", str(scene), "-o", str(out), "--synthetic-inward", "0.75",
            "--true-E", "inner=150"]
    # stopped by the iteration cap: written, but flagged and exit status 3, not success
    assert cli.main(args + ["--max-iterations", "4"]) == 3
    comm.Barrier()
    r4 = json.loads((out / "result.json").read_text())
    assert r4["iterations"] == 4 and r4["reason"] == "max_iterations"
    assert r4["trusted"] is False and "max_iterations" in r4["warnings"][0]
    assert len(_read_jsonl(out / "history.jsonl")) == 5

    assert cli.main(args + ["--resume"]) == 0
    comm.Barrier()
    res = json.loads((out / "result.json").read_text())
    for key in ("E", "E_ratio", "iterations", "phi", "rms_error", "history", "timings", "dofs",
                "ranks", "dolfinx_version"):
        assert key in res, key
    assert res["reason"] == "converged" and res["iterations"] > 4
    assert res["trusted"] is True and res["warnings"] == []
    assert res["ranks"] == comm.size and res["dofs"] > 1000
    assert res["E"]["outer"] == 10.0
    assert abs(res["E"]["inner"] - 150.0) / 150.0 < 0.01, res["E"]
    assert res["E_ratio"]["inner"] == pytest.approx(res["E"]["inner"] / 10.0)
    assert res["options"]["force_basis"] == "nodal" and res["options"]["max_iterations"] == 300
    assert set(res["targets"]) == {"inner_surface", "outer_surface"}
    assert res["history"][:5] == r4["history"]
    assert [h["iteration"] for h in res["history"]] == list(range(res["iterations"] + 1))
    assert _read_jsonl(out / "history.jsonl") == res["history"]
    for name in ("displacement.xdmf", "displacement.h5", "convergence.png"):
        assert (out / name).stat().st_size > 0, name
    if comm.rank == 0:
        printed = capsys.readouterr().out
        assert "converged after" in printed and "E[inner] = " in printed


@pytest.mark.parametrize("extra, message", [
    (["--synthetic-inward", "0.75", "--true-E", "inner=150", "--max-iterations", "0"],
     "max_iterations"),
    (["--synthetic-inward", "0.75", "--true-E", "nosuch=150"], "nosuch"),
    (["--synthetic-inward", "0.75", "--true-E", "inner"], "NAME=VALUE"),
    ([], "no targets"),
    (["--synthetic-inward", "0.75", "--target", "inner_surface=x.stl"], "not both"),
])
def test_cli_estimate_errors_write_nothing(sphere_msh, shared_tmp, capsys, extra, message):
    scene = _scene_toml(shared_tmp / "s.toml", sphere_msh(H))
    out = shared_tmp / "never"
    assert cli.main(["estimate", str(scene), "-o", str(out), *extra]) == 2
    assert not _bcast_exists(out)
    if MPI.COMM_WORLD.rank == 0:
        printed = capsys.readouterr().out
        assert "femreg: error:" in printed and message in printed, printed


def test_cli_table1_noisy_targets_options(shared_tmp, capsys):
    """femreg table1 with noise, denoising and the polynomial force basis: the settings are
    recorded in table1.json and named in the markdown's title."""
    out = shared_tmp / "t1_noise"
    assert cli.main(["table1", "-o", str(out), "--mesh-size", str(H), "--cases", "100",
                     "--noise", "0.0375", "--seed", "7", "--denoise-targets", "1.2",
                     "--force-basis", "polynomial", "--force-degree", "3",
                     "--max-iterations", "3"]) == 0
    MPI.COMM_WORLD.Barrier()
    data = json.loads((out / "table1.json").read_text())
    assert data["noise"] == 0.0375 and data["seed"] == 7 and data["denoise_targets"] == 1.2
    assert data["options"]["force_basis"] == "polynomial"
    assert data["options"]["force_degree"] == 3
    assert data["options"]["noise_fraction"] == 0.1  # on by default with --noise
    assert data["cases"][0]["iterations"] <= 3
    text = (out / "table1.md").read_text()
    assert "noise 0.0375 (seed 7)" in text and "denoised (radius 1.2)" in text
    assert "polynomial force basis of degree 3" in text


@pytest.mark.parametrize("extra, message", [
    (["--denoise-targets", "-1"], "--denoise-targets = -1"),
    (["--noise", "-0.1"], "--noise = -0.1"),
    (["--force-degree", "-2"], "force_degree"),
    (["--force-basis", "polynomial", "--variables", "raw"], "force_basis"),
    (["--noise-fraction", "-1"], "noise_fraction"),
])
def test_cli_table1_bad_noise_options_write_nothing(shared_tmp, capsys, extra, message):
    out = shared_tmp / "never_noise"
    assert cli.main(["table1", "-o", str(out), "--mesh-size", str(H), *extra]) == 2
    assert not _bcast_exists(out)
    if MPI.COMM_WORLD.rank == 0:
        printed = capsys.readouterr().out
        assert "femreg: error:" in printed and message in printed, printed


def test_cli_bad_scene_and_mesh_size_write_nothing(shared_tmp, capsys):
    out = shared_tmp / "never"
    assert cli.main(["estimate", str(shared_tmp / "missing.toml"), "-o", str(out),
                     "--synthetic-inward", "0.75"]) == 2
    assert cli.main(["table1", "-o", str(out), "--mesh-size", "-1"]) == 2
    assert cli.main(["table1", "-o", str(out), "--block-iterations", "0"]) == 2
    assert not _bcast_exists(out)
    if MPI.COMM_WORLD.rank == 0:
        printed = capsys.readouterr().out
        assert "missing.toml" in printed and "--mesh-size = -1" in printed
        assert "block_iterations" in printed


# --- smooth force basis, noisy targets -----------------------------------------------------------

def test_polynomial_basis_orthonormal_with_affine_fields():
    """Orthonormal columns; every affine field (translation, rotation, uniform stretch: the
    true force-node displacement of Table 1) lies in the span; on a sphere the monomials
    that vanish there (x²+y²+z²−1, …) are dropped: 3·25 columns at degree 4."""
    rng = np.random.default_rng(3)
    d = rng.standard_normal((400, 3))
    X = 3.75 * d / np.linalg.norm(d, axis=1)[:, None]
    B = polynomial_basis(X, 4)
    assert B.shape == (1200, 75)
    np.testing.assert_allclose(B.T @ B, np.eye(75), atol=1e-10)
    A, b = rng.standard_normal((3, 3)), rng.standard_normal(3)
    w = (X @ A.T + b).ravel()  # node-major, three components per node
    assert np.linalg.norm(w - B @ (B.T @ w)) < 1e-10 * np.linalg.norm(w)
    w_rough = rng.standard_normal(1200)  # nodal noise is mostly outside the span
    assert np.linalg.norm(B.T @ w_rough) < 0.5 * np.linalg.norm(w_rough)
    assert polynomial_basis(X, 0).shape == (1200, 3)
    cube = rng.uniform(-1, 1, (400, 3))
    assert polynomial_basis(cube, 2).shape == (1200, 30)  # no dependency off a quadric
    with pytest.raises(SceneError, match="degree"):
        polynomial_basis(X, -1)


def test_polynomial_force_basis_per_force_boundary(md):
    """Two force boundaries (the inner and outer sphere here): each gets its own polynomial
    space, so a load that is a different affine field on each lies in the span; a floating
    scene loses only the six rigid motions of the whole body."""
    base = meshmod.two_spheres_scene(E_inner=100.0, mesh_size=H)
    scene = dataclasses.replace(base, boundaries=tuple(
        dataclasses.replace(b, role="force") for b in base.boundaries))
    targets = synthetic_targets(base, md, E_true={"inner": 100.0}, inward=0.75)
    rf = ReducedFunctional(ForwardProblem(scene, md), targets)
    B = rf.polynomial_force_basis(2)
    assert B.shape == (rf.n_F, 2 * 3 * 9 - 6)  # 9 harmonics of degree <= 2 per sphere
    # bit-identical on every rank (degenerate singular vectors once differed between ranks
    # under mpirun and broke the gradient of the optimizer's variables)
    assert all(np.array_equal(B, other) for other in MPI.COMM_WORLD.allgather(B))
    np.testing.assert_allclose(B.T @ B, np.eye(B.shape[1]), atol=1e-10)
    X = rf.fp.forces.coords
    inner = np.linalg.norm(X, axis=1) < 3.4
    w = np.where(inner[:, None], X @ np.diag([0.1, -0.2, 0.3]), X @ np.diag([-0.3, 0.0, 0.1]))
    w = rf.project_forces(w.ravel())  # without its rigid part (the controls c carry that)
    assert np.linalg.norm(w - B @ (B.T @ w)) < 1e-10 * np.linalg.norm(w)
    rf.fp.destroy()


def test_force_basis_variables_gradient(md):
    """The optimizer's variables z = [ln E, θ/s, c/s] with forces f = S B θ: the gradient it
    hands L-BFGS-B is the derivative of Φ(x(z)) (central differences, 1e-5 relative)."""
    rf = _make_rf(md, true_E=100.0, initial_E=150.0)
    x = rf.initial_controls()
    dtn = rf.fp.dirichlet_to_neumann()
    B = rf.polynomial_force_basis(3)
    assert B.shape == (rf.n_F, 3 * 16 - 6)  # 16 harmonics of degree <= 3; no rigid motions
    var = _Variables(rf, "EF", True, 0.3, 0.05, dtn, B)
    assert var.size == rf.n_E + B.shape[1] + rf.n_c
    z = var.z_of(x) + 1e-3 * np.random.default_rng(0).standard_normal(var.size)
    xz = var.x_of(z, x)
    g = var.grad_z(xz, rf.gradient(xz))
    dz = np.random.default_rng(1).standard_normal(var.size)
    eps = 1e-4
    fd = (rf(var.x_of(z + eps * dz, x)) - rf(var.x_of(z - eps * dz, x))) / (2 * eps)
    assert fd == pytest.approx(float(g @ dz), rel=1e-5)
    # z -> x -> z is the identity (forces stay in the basis; z_of needs the DtN's E)
    rf.fp.set_E(dtn.E0)
    np.testing.assert_allclose(var.z_of(xz), z, rtol=1e-8, atol=1e-10)
    dtn.destroy()
    rf.fp.destroy()


def test_noisy_targets_recovered_with_polynomial_forces(md):
    """Gaussian noise of 1 % of the outer radius on every target vertex, same mesh: with a
    polynomial force basis of degree 4, true E = 100 comes out within 5 % and the run
    converges. (Nodal forces have more unknowns than the misfit has residuals, so noise
    leaves E undetermined to first order: +3 … +41 % in the benchmarks.)"""
    scene = meshmod.two_spheres_scene(E_inner=200.0, mesh_size=H)
    targets = synthetic_targets(scene, md, E_true={"inner": 100.0}, inward=0.75,
                                noise=0.0375, seed=1)
    rf = ReducedFunctional(ForwardProblem(scene, md), targets)
    res = estimate(rf, EstimateOptions(force_basis="polynomial", force_degree=4))
    assert res.reason == "converged", res.reason
    assert abs(res.E["inner"] / 100.0 - 1) < 0.05, res.E
    # 209 measured since the objective is scaled by its value at rest (unit-free; before:
    # < 150, E 0.8 % further from the truth): in this flat noisy valley the count moves with
    # any constant factor on Φ, so only convergence before the cap is asserted
    assert res.iterations < 300
    # the noise floor of the stopping rule stops sooner, at an E the data cannot tell apart:
    # within half the standard deviation of ln E the residuals leave (1.8 % here). Measured
    # |ln(floored / converged)| ≤ 0.45 % = 0.25 std over five runs on 2 ranks, where the
    # converged E itself spreads by 0.24 % from run to run (the valley is that flat; the
    # earlier fixed bound of 0.5 % failed once there at 0.52 %)
    floored = estimate(rf, EstimateOptions(force_basis="polynomial", force_degree=4,
                                           noise_fraction=0.1))
    assert floored.reason == "converged"
    assert floored.iterations < res.iterations
    assert abs(np.log(floored.E["inner"] / res.E["inner"])) < 0.5 * res.lnE_std["inner"], (
        floored.E, res.E, res.lnE_std)
    rf.fp.destroy()
