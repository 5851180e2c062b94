"""Exact resume (issue 11): a run killed after k iterations and resumed replays its trial
from the recorded evaluations (evaluations.log) and ends at the uninterrupted run's E to
1e-10 with the same iteration count; joint, two-trial and alternating modes; any rank count
(the 2-rank test compares the same thing under COMM_WORLD)."""

import femreg_fenicsx  # noqa: F401, I001  (first: the PyPI wheel must initialise before petsc4py)

import dataclasses
import json
import contextlib
import logging

from mpi4py import MPI

import numpy as np

import pytest

from femreg_fenicsx import compat
from femreg_fenicsx import mesh as meshmod
from femreg_fenicsx.experiments import synthetic_targets
from femreg_fenicsx.forward import DirichletToNeumann, ForwardProblem
from femreg_fenicsx.optimizer import EstimateOptions, estimate
from femreg_fenicsx.reduced import ReducedFunctional

H = 0.8


@pytest.fixture(scope="module")
def md(sphere_mesh):
    return sphere_mesh(H)


#: (true E, initial E) of the runs: Table 1's case 100 from 200 unless a test says otherwise
CASE = (100.0, 200.0)


def _rf(md, case=CASE) -> ReducedFunctional:
    """A Table 1 case (inward 0.75), as table1_case builds it."""
    scene = meshmod.two_spheres_scene(E_inner=case[1], mesh_size=H)
    targets = synthetic_targets(scene, md, E_true={"inner": case[0]}, inward=0.75)
    return ReducedFunctional(ForwardProblem(scene, md), targets)


class _Killed(Exception):
    pass


def _kill_after(k: int):
    def on_iteration(r):
        if r["iteration"] >= k:
            raise _Killed(k)
    return on_iteration


def _history(path):
    MPI.COMM_WORLD.Barrier()
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _strip(records):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in records]


def _run(md, opts, case=CASE, **kw):
    rf = _rf(md, case)
    try:
        return estimate(rf, opts, **kw), rf.n_forward
    finally:
        rf.fp.destroy()


def _checkpoint_x(d) -> np.ndarray:
    comm = MPI.COMM_WORLD
    comm.Barrier()
    x = None
    if comm.rank == 0:
        with np.load(d / "state.npz") as z:
            x = z["x"].copy()
    return comm.bcast(x, root=0)


def _pure_replay(md, opts, d, k, x_ckpt, before, case=CASE):
    """Resumed with max_iterations = k from a checkpoint at k: the replay alone must land
    on the checkpoint (E bitwise; forces through a fresh DtN solve, to 1e-12)."""
    at, _ = _run(md, dataclasses.replace(opts, max_iterations=k), case, outdir=d,
                 resume=True)
    assert at.iterations == k and at.reason == "max_iterations"
    n_e = len(at.E) - 1
    assert np.array_equal(at.x[:n_e], x_ckpt[:n_e]), (k, at.x[:n_e], x_ckpt[:n_e])
    assert np.linalg.norm(at.x - x_ckpt) <= 1e-12 * np.linalg.norm(x_ckpt)
    assert _history(d / "history.jsonl") == before


def _check_kills(md, shared_tmp, opts, kills, *, cut_by="exception", case=CASE):
    """Kill at each k, check the pure replay (resumed to k: the killed run's checkpoint,
    without diverging), then resume to the end and compare with the uninterrupted run: to
    1e-10 and the same iteration count where the uninterrupted run is reproducible (two
    runs bitwise equal: 0.5.2 and 0.11 serially); else to 100 × the spread of two
    uninterrupted runs (at least 2e-4, the stopping rule's scale). Where a run is not bitwise reproducible (DOLFINx 0.9, several ranks),
    the forward solves differ in the last bits from run to run and the rigid coefficients'
    Gauss–Newton curvatures (closest-triangle ties at target vertices) by ~1e-3, so the
    uninterrupted path itself is only defined to that spread."""
    full, _ = _run(md, opts, case, outdir=shared_tmp / "full")
    again, _ = _run(md, opts, case, outdir=shared_tmp / "again")
    spread = max(abs(again.E[n] / e - 1) for n, e in full.E.items())
    exact = spread == 0 and again.iterations == full.iterations
    tol = 1e-10 if exact else max(100 * spread, 2e-4)
    full_hist = _history(shared_tmp / "full" / "history.jsonl")
    for k in kills:
        assert k < full.iterations, (k, full.iterations)
        d = shared_tmp / f"killed{k}"
        if cut_by == "exception":
            with pytest.raises(_Killed):
                _run(md, opts, case, outdir=d, on_iteration=_kill_after(k))
        else:  # the iteration cap
            cut, _ = _run(md, dataclasses.replace(opts, max_iterations=k), case, outdir=d)
            assert cut.iterations == k and cut.reason == "max_iterations"
        before = _history(d / "history.jsonl")
        assert before[-1]["iteration"] == k
        x_ckpt = _checkpoint_x(d)
        # pure replay: resumed to the checkpoint's own iteration (not inside the first of
        # two trials: a run stopped there by the cap goes on to start the second)
        if not (opts.two_trial and k <= full.trials[0]["iterations"]):
            _pure_replay(md, opts, d, k, x_ckpt, before, case)
        res, _ = _run(md, opts, case, outdir=d, resume=True)
        assert res.reason == full.reason
        if exact:
            assert res.iterations == full.iterations, (k, res.iterations, full.iterations)
        else:
            assert abs(res.iterations - full.iterations) <= 3, (k, res.iterations)
        for name, e in full.E.items():
            assert res.E[name] == pytest.approx(e, rel=tol, abs=0), (k, name, res.E, full.E)
        hist = _history(d / "history.jsonl")
        assert hist[:len(before)] == before  # the killed run's records kept as written
        its = [r["iteration"] for r in hist]
        assert its == sorted(its) and its[-1] == res.iterations
        if exact:
            assert its == [r["iteration"] for r in full_hist]
        if exact:  # the resumed iterates are the uninterrupted ones
            for a, b in zip(_strip(hist), _strip(full_hist)):
                for name in b["E"]:
                    assert a["E"][name] == pytest.approx(b["E"][name], rel=1e-10, abs=0)
        assert _strip(res.history) == _strip(json.loads(json.dumps(hist)))
    return exact


@pytest.mark.serial
def test_exact_resume_joint(md, shared_tmp):
    """Killed (an exception from on_iteration) after 3, 7 and 12 iterations."""
    _check_kills(md, shared_tmp, EstimateOptions(), (3, 7, 12))


@pytest.mark.serial
def test_exact_resume_iteration_cap(md, shared_tmp):
    """Stopped by max_iterations, resumed with the default cap."""
    _check_kills(md, shared_tmp, EstimateOptions(), (5,), cut_by="max_iterations")


@pytest.mark.serial
def test_exact_resume_two_trial(md, shared_tmp):
    """Killed in the first trial and in the second."""
    full, _ = _run(md, EstimateOptions(two_trial=True), outdir=shared_tmp / "probe")
    first = full.trials[0]["iterations"]
    _check_kills(md, shared_tmp, EstimateOptions(two_trial=True), (3, first + 2))


@pytest.mark.serial
def test_exact_resume_alternating(md, shared_tmp):
    """The alternation (blocks of 2) killed inside and at the end of a block."""
    opts = EstimateOptions(mode="alternating", max_iterations=80)
    _check_kills(md, shared_tmp, opts, (3, 8))


@pytest.mark.serial
def test_exact_resume_through_a_valley_step(md, shared_tmp):
    """Case 150 from 200 (joint, defaults) takes a valley step (measured at iteration 10 of
    32 on 0.5.2: the step, then the forces fitted anew): killed in the iterations before it
    and inside that fit, it resumes to the uninterrupted run's E. (A cap at the converged
    iteration or one after it leaves no room for the step: that run ends 'converged'
    there, valley flagged, so those kills have no pure replay to the cap.)"""
    opts = EstimateOptions()
    full, _ = _run(md, opts, (150.0, 200.0))
    at = [r["iteration"] for r in full.history if r["block"] == "valley"]
    assert at, "no valley step: the case this test is about"
    _check_kills(md, shared_tmp, opts, (at[0] - 3, at[0] + 1, at[0] + 4), case=(150.0, 200.0))


@pytest.mark.serial
def test_pure_replay_exact_when_solves_differ_in_last_bits(md, shared_tmp, monkeypatch):
    """On several ranks the Dirichlet-to-Neumann solves differ from run to run in the last
    bits, so a resumed run's map does not reproduce the recorded starting forces and maps
    them to its variables by a fresh solve (CI, 2 ranks: the replayed E then differed from
    the checkpoint's at 1e-16). Simulated serially: the resumed run's map perturbed by
    2e-14 relative; its replay must still land on the checkpoint's E
    bitwise (a block's starting z is recorded) and never diverge."""
    d = shared_tmp / "killed"
    with pytest.raises(_Killed):
        _run(md, EstimateOptions(), outdir=d, on_iteration=_kill_after(4))
    before = _history(d / "history.jsonl")
    x_ckpt = _checkpoint_x(d)
    original = DirichletToNeumann.displacement_of
    rng = np.random.default_rng(0)
    monkeypatch.setattr(DirichletToNeumann, "displacement_of", lambda self, f: (
        lambda w: w * (1.0 + 2e-14 * rng.standard_normal(w.shape)))(original(self, f)))
    _pure_replay(md, EstimateOptions(), d, 4, x_ckpt, before)


@contextlib.contextmanager
def _captured(caplog, level):
    """caplog on the optimizer's logger itself: femreg's CLI, run in-process by other test
    files, stops the package logger from propagating to the root, where caplog listens."""
    logger = logging.getLogger("femreg_fenicsx.optimizer")
    logger.addHandler(caplog.handler)
    try:
        with caplog.at_level(level, logger="femreg_fenicsx.optimizer"):
            yield
    finally:
        logger.removeHandler(caplog.handler)


def test_exact_resume_any_ranks(md, shared_tmp, caplog):
    """Under COMM_WORLD (run with mpirun -n 2): killed after 4 iterations. On several ranks
    the forward problem is not bitwise reproducible (PETSc sums off-rank contributions in
    message arrival order: two uninterrupted 2-rank runs of this case ended 1.5e-5 apart in
    E, in 34 and 35 iterations), so there the pure replay is exact and the rest is
    compared to the run-to-run spread (see _check_kills); the replay must never diverge."""
    with _captured(caplog, logging.INFO):
        exact = _check_kills(md, shared_tmp, EstimateOptions(), (4,))
    assert not [r for r in caplog.records if "diverged" in r.getMessage()]
    if MPI.COMM_WORLD.size == 1 and compat.DOLFINX_VERSION.startswith(("0.5.", "0.11.")):
        assert exact  # measured: bitwise reproducible serially on these two stacks


@pytest.mark.serial
def test_cut_log_tail_still_resumes(md, shared_tmp):
    """A run killed while writing an evaluation (a cut last frame) still resumes exactly."""
    full, _ = _run(md, EstimateOptions(), outdir=shared_tmp / "full")
    d = shared_tmp / "cut"
    with pytest.raises(_Killed):
        _run(md, EstimateOptions(), outdir=d, on_iteration=_kill_after(6))
    log = d / "evaluations.log"
    data = log.read_bytes()
    log.write_bytes(data + data[:37])  # half a frame
    res, _ = _run(md, EstimateOptions(), outdir=d, resume=True)
    assert res.iterations == full.iterations
    assert res.E["inner"] == pytest.approx(full.E["inner"], rel=1e-10, abs=0)


@pytest.mark.serial
def test_replay_skips_the_solves(md, shared_tmp):
    """A resume at iteration 10 costs fewer forward solves than the iterations replayed
    would: the replay returns recorded values."""
    d = shared_tmp / "run"
    _, n_first = _run(md, EstimateOptions(max_iterations=10), outdir=d)
    _, n_replay = _run(md, EstimateOptions(max_iterations=10), outdir=d, resume=True)
    assert n_replay < n_first / 2, (n_replay, n_first)


@pytest.mark.serial
def test_resume_without_log_falls_back(md, shared_tmp, caplog):
    """A checkpoint without evaluations.log (an older femreg) still resumes, inexactly:
    L-BFGS-B restarts at the checkpoint (the earlier behaviour), with a warning."""
    d = shared_tmp / "run"
    _run(md, EstimateOptions(max_iterations=5), outdir=d)
    (d / "evaluations.log").unlink()
    with _captured(caplog, logging.WARNING):
        res, _ = _run(md, EstimateOptions(), outdir=d, resume=True)
    assert any("not an exact resume" in r.getMessage() for r in caplog.records)
    assert res.reason == "converged" and res.E["inner"] == pytest.approx(100.0, rel=1e-3)
    hist = _history(d / "history.jsonl")
    assert [r["iteration"] for r in hist] == list(range(res.iterations + 1))
