"""The femreg command line: versions, forward, demo, mesh; errors return 2."""

import femreg_fenicsx  # noqa: F401, I001

import json

from mpi4py import MPI
from petsc4py import PETSc

import dolfinx
import numpy as np
import pytest
from conftest import REPO

from femreg_fenicsx import CompositeSphere
from femreg_fenicsx import mesh as meshmod
from femreg_fenicsx.cli import main
from femreg_fenicsx.scene import Scene

COMM = MPI.COMM_WORLD


def test_version(capsys):
    assert main(["--version"]) == 0
    out = capsys.readouterr().out
    if COMM.rank == 0:
        assert f"femreg_fenicsx {femreg_fenicsx.__version__}" in out
        assert f"DOLFINx {dolfinx.__version__}" in out
        assert "PETSc " + ".".join(str(v) for v in PETSc.Sys.getVersion()) in out
        assert "MPI " in out and "mpi4py" in out
    else:
        assert out == ""


def test_no_command_prints_help(capsys):
    """No command: exit 2 and the usage with every subcommand (not just the exit status)."""
    assert main([]) == 2
    out = capsys.readouterr().out
    assert out.startswith("usage: femreg"), out
    for command in ("forward", "mesh", "demo", "estimate", "table1"):
        assert command in out, (command, out)


def test_forward_shipped_scene(shared_tmp, capsys):
    out = shared_tmp / "fwd"
    assert main(["forward", str(REPO / "meshes" / "spheres.toml"), "-o", str(out)]) == 0
    res = json.loads((out / "result.json").read_text())
    assert (out / "displacement.xdmf").is_file() and (out / "displacement.h5").is_file()
    assert res["scene"] == "two_spheres" and res["ranks"] == COMM.size
    assert res["load"] == {"pressure": 1.0}
    assert res["E"] == {"inner": 100.0, "outer": 10.0}
    # dofs: 3 × the number of mesh nodes in the shipped .msh
    md = meshmod.load(REPO / "meshes" / "spheres.msh", COMM)
    n_vertices = md.mesh.topology.index_map(0).size_global
    assert res["dofs"] == 3 * n_vertices
    # the mean radial displacements match the analytic composite sphere within 5 %
    exact = CompositeSphere(100.0, 0.4, 10.0, 0.35, pressure=1.0)
    for name, R in (("inner_surface", 3.0), ("outer_surface", 3.75)):
        s = res["surfaces"][name]
        assert s["vertices"] > 0
        ex = float(exact.radial_displacement(R))
        assert abs(s["mean_radial_u"] - ex) <= 0.05 * abs(ex), (name, s, ex)
    if COMM.rank == 0:
        printed = capsys.readouterr().out
        assert "outer_surface" in printed and "result.json" in printed


def test_forward_inward(shared_tmp):
    out = shared_tmp / "inward"
    assert main(["forward", str(REPO / "meshes" / "spheres.toml"), "-o", str(out),
                 "--inward", "0.75"]) == 0
    res = json.loads((out / "result.json").read_text())
    assert res["load"]["inward_displacement"] == 0.75
    # |u| = 0.75 exactly at every outer vertex; radial about the vertex centroid (≈ 0)
    assert res["surfaces"]["outer_surface"]["mean_abs_u"] == pytest.approx(0.75, rel=1e-12)
    assert res["surfaces"]["outer_surface"]["mean_radial_u"] == pytest.approx(-0.75, rel=1e-3)
    exact = CompositeSphere(100.0, 0.4, 10.0, 0.35, u_outer=-0.75)
    ex = float(exact.radial_displacement(3.0))
    assert res["surfaces"]["inner_surface"]["mean_radial_u"] == pytest.approx(ex, rel=0.05)


def test_forward_errors_return_2(shared_tmp, capsys):
    toml = str(REPO / "meshes" / "spheres.toml")
    out = shared_tmp / "never"
    assert main(["forward", str(shared_tmp / "missing.toml"), "-o", str(out)]) == 2
    assert main(["forward", toml, "-o", str(out), "--pressure", "1", "--inward", "1"]) == 2
    assert not out.exists()
    printed = capsys.readouterr().out
    if COMM.rank == 0:
        assert printed.count("femreg: error:") == 2
        assert "does not exist" in printed and "at most one of --pressure and --inward" in printed


def test_demo(shared_tmp, capsys):
    out = shared_tmp / "demo"
    assert main(["demo", "-o", str(out), "--mesh-size", "0.6"]) == 0
    printed = capsys.readouterr().out
    data = json.loads((out / "demo.json").read_text())
    assert data["mesh_size"] == 0.6 and data["ranks"] == COMM.size
    cases = data["cases"]
    assert len(cases) == 8  # 2 ratios × 2 loads × 2 surfaces
    assert {(c["E_ratio"], c["load"], c["surface"]) for c in cases} == {
        (r, load, s) for r in (10.0, 100.0) for load in ("pressure 1", "inward 0.75")
        for s in ("inner_surface", "outer_surface")}
    for c in cases:
        E_in = 10.0 * c["E_ratio"]
        kw = {"pressure": 1.0} if c["load"] == "pressure 1" else {"u_outer": -0.75}
        exact = CompositeSphere(E_in, 0.40, 10.0, 0.35, **kw)
        R = 3.0 if c["surface"] == "inner_surface" else 3.75
        assert c["exact"] == pytest.approx(float(exact.radial_displacement(R)), rel=1e-12)
        assert c["abs_error"] <= 0.05 * abs(c["exact"]), c  # coarse mesh: a few per cent
    if COMM.rank == 0:
        lines = [ln for ln in printed.splitlines() if ln.startswith("|")]
        assert lines[0].startswith("| E ratio | load | surface |")
        assert len(lines) == 2 + 8
        assert (out / "demo.md").read_text().strip() in printed


def test_mesh_command(shared_tmp, capsys):
    scene_file = shared_tmp / "box.toml"
    msh = shared_tmp / "box.msh"
    if COMM.rank == 0:
        meshmod.layered_box_scene(mesh_size=0.8).to_toml(scene_file)
    COMM.Barrier()
    assert main(["mesh", str(scene_file), "-o", str(msh)]) == 0
    COMM.Barrier()
    assert msh.is_file()
    scene = Scene.from_toml(scene_file)
    md = meshmod.load(msh, COMM)
    meshmod.check_tags(scene, md)  # raises if a tag is missing
    cells = set().union(*COMM.allgather(set(np.unique(md.cell_tags.values).tolist())))
    facets = set().union(*COMM.allgather(set(np.unique(md.facet_tags.values).tolist())))
    assert cells == {1, 2} and facets == {3, 4, 5, 6}
    # a scene that reads its mesh from a file has nothing to mesh
    assert main(["mesh", str(REPO / "meshes" / "spheres.toml"), "-o", str(msh)]) == 2


def _spheres_scene_file(path):
    """The two-sphere scene at mesh size 0.8 written to ``path`` on rank 0. Collective."""
    if COMM.rank == 0:
        meshmod.two_spheres_scene(mesh_size=0.8).to_toml(path)
    COMM.Barrier()
    return path


def test_estimate_with_a_basis_check(shared_tmp):
    """estimate --basis-check with the polynomial basis: the re-estimate with degree 6 from
    the answer is in result.json (measured 1.2 standard deviations on Table 1's case 150 at
    h 0.8: below the warning's 3), and the run is trusted (exit 0)."""
    path = _spheres_scene_file(shared_tmp / "spheres08_bc.toml")
    out = shared_tmp / "est_basis_check"
    rc = main(["estimate", str(path), "-o", str(out), "--synthetic-inward", "0.75",
               "--true-E", "inner=150", "--force-basis", "polynomial", "--basis-check",
               "--overwrite"])
    data = json.loads((out / "result.json").read_text())
    assert rc == 0, data["warnings"]
    bc = data["basis_check"]
    assert bc["basis"] == "polynomial d=4" and bc["richer"] == "polynomial d=6", bc
    assert bc["in_std"]["inner"] < 3.0 and abs(bc["E"]["inner"] / 150.0 - 1) < 1e-3, bc


def test_estimate_with_a_discretization_check(shared_tmp):
    """estimate --discretization-check auto: P1 on the same-mesh synthetic targets recovers
    E = 150 (inverse crime) and the re-estimate on P2 reports how far the element moves it
    (measured −3.2 % at mesh size 0.8); result.json records the element and the check."""
    path = _spheres_scene_file(shared_tmp / "spheres08.toml")
    out = shared_tmp / "est_check"
    rc = main(["estimate", str(path), "-o", str(out), "--synthetic-inward", "0.75",
               "--true-E", "inner=150", "--discretization-check", "auto", "--overwrite"])
    assert rc == 0
    data = json.loads((out / "result.json").read_text())
    assert data["discretization"] == "P1" and data["law"] == "linear"
    check = data["discretization_check"]
    assert check["element"] == "P2" and check["reason"] == "converged", check
    assert -0.06 < check["relative_change"]["inner"] < -0.01, check
    assert abs(data["E"]["inner"] / 150.0 - 1) < 1e-3
    # per-surface distances before and after: the outer surface starts 0.75 off its target
    # (the prescribed inward motion), and both end on theirs
    before, after = data["surfaces"]["before"], data["surfaces"]["after"]
    assert before["outer_surface"]["rms"] == pytest.approx(0.75, rel=0.01), before
    assert before["outer_surface"]["max"] >= before["outer_surface"]["rms"]
    for name in ("inner_surface", "outer_surface"):
        assert after[name]["rms"] < 1e-3 * before[name]["rms"], (name, before, after)
        assert after[name]["vertices"] == before[name]["vertices"] > 0


def test_estimate_with_open_target_files(shared_tmp):
    """The layered box's top face and interface are open surfaces: their targets, read from
    files, are taken as open (the rim mode of ``--target-rim`` applies to them), result.json
    records each target's source, that it is open and the rim mode, and E comes back from
    these same-mesh targets of a uniform top pressure (true 30, from 20; polynomial basis:
    the pressure's force-node displacements are not in it exactly: measured −0.3 %, mesh
    size 0.5)."""
    from femreg_fenicsx.experiments import synthetic_targets  # noqa: PLC0415

    scene = meshmod.layered_box_scene(E_top=20.0, mesh_size=0.5)
    path = shared_tmp / "box05.toml"
    if COMM.rank == 0:
        scene.to_toml(path)
    md = meshmod.for_scene(scene, COMM)
    targets = synthetic_targets(scene, md, E_true={"top": 30.0}, pressure=1.0)
    files = {name: shared_tmp / f"box05_{name}.stl" for name in targets}
    if COMM.rank == 0:
        for name, t in targets.items():
            assert not t.closed, name
            t.write(files[name])
    COMM.Barrier()
    out = shared_tmp / "est_open"
    argv = ["estimate", str(path), "-o", str(out), "--force-basis", "polynomial",
            "--target-rim", "closest", "--overwrite"]
    for name, f in files.items():
        argv += ["--target", f"{name}={f}"]
    rc = main(argv)
    data = json.loads((out / "result.json").read_text())
    assert rc == 0, data["warnings"]
    for name, f in files.items():
        rec = data["targets"][name]
        assert rec["source"] == str(f) and rec["kind"] == "triangles", rec
        assert rec["open"] and rec["rim_edges"] > 0 and rec["rim"] == "closest", rec
    assert abs(data["E"]["top"] / 30.0 - 1) < 0.02, data["E"]
