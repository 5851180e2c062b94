"""Bad input and faults: every case is refused with exit status 2 and a message that names the
input and what was expected, before anything is written, and nothing of an earlier run is
lost; untrustworthy answers are flagged (exit status 3), never reported as success.

Every case runs in-process on every rank (so under ``mpirun -n 2`` each refusal is also
shown to happen on all ranks together: a refusal on rank 0 alone would hang this file). The
MPI-relevant ones — the rank-0 file steps and a one-rank failure — also run as ``mpirun -n 2``
child jobs with a timeout, so that a hang fails the test instead of the suite
(``test_*_under_mpirun``).
"""

import femreg_fenicsx  # noqa: F401, I001  (first: the PyPI wheel must initialise before petsc4py)

import hashlib
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

from mpi4py import MPI

import numpy as np
import pytest

from conftest import REPO, clean_mpi_env, mpi_launcher
from femreg_fenicsx import cli
from femreg_fenicsx import mesh as meshmod
from femreg_fenicsx.exceptions import FemregError, SceneError, TargetError
from femreg_fenicsx.experiments import synthetic_targets
from femreg_fenicsx.forward import ForwardProblem
from femreg_fenicsx.misfit import DistanceMap, TargetSurface
from femreg_fenicsx.optimizer import EstimateOptions, estimate, trust_warnings
from femreg_fenicsx.reduced import ReducedFunctional
from femreg_fenicsx.scene import Subdomain

H = 0.8
comm = MPI.COMM_WORLD
JUNK = np.random.default_rng(0).bytes(4000)  # the same bytes on every rank


# --- helpers ---------------------------------------------------------------------------------

def on_rank0(fn):
    """fn() on rank 0, its result on every rank (after a barrier)."""
    comm.Barrier()
    out = fn() if comm.rank == 0 else None
    return comm.bcast(out, root=0)


def snapshot(root: Path) -> dict[str, str]:
    """Relative path → content hash of every file under root (rank 0's view)."""
    def take():
        if not root.exists():
            return {}
        return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in sorted(root.rglob("*")) if p.is_file()}
    return on_rank0(take)


def write(path: Path, data: bytes | str) -> Path:
    def w():
        path.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(data, bytes):
            path.write_bytes(data)
        else:
            path.write_text(data)
    on_rank0(w)
    return path


def refused(capsys, argv: list[str], *needles: str, status: int = 2) -> str:
    """Run femreg in-process: the exit status and every needle in the printed message."""
    try:
        rc = cli.main(argv)
    except SystemExit as exc:  # argparse
        rc = exc.code
    out = capsys.readouterr()
    text = out.out + out.err
    assert rc == status, (rc, text[-2000:])
    if comm.rank == 0:
        for n in needles:
            assert n in text, (n, text[-2000:])
    return text


@pytest.fixture(scope="module")
def case(sphere_msh, session_dir):
    """A scene TOML on the coarse two-sphere mesh and good target files (true inner E 150)."""
    d = session_dir / "bad_input"
    msh = sphere_msh(H)
    text = (REPO / "meshes" / "spheres.toml").read_text().replace(
        'file = "spheres.msh"', f'file = "{msh}"')
    scene_path = write(d / "spheres.toml", text)
    md = meshmod.load(msh, comm)
    scene = meshmod.two_spheres_scene(E_inner=100.0, mesh_size=H)
    targets = synthetic_targets(scene, md, E_true={"inner": 150.0}, inward=0.75)
    files = {}
    for name, t in targets.items():
        files[name] = d / f"{name}.stl"
        on_rank0(lambda t=t, name=name: t.write(files[name]))
    return {"dir": d, "scene": scene_path, "msh": msh, "files": files, "targets": targets,
            "md": md}


def estimate_args(case, out: Path, *extra: str, files=None) -> list[str]:
    files = files or case["files"]
    args = ["estimate", str(case["scene"]), "-o", str(out)]
    for name, path in files.items():
        args += ["--target", f"{name}={path}"]
    return args + list(extra)


# --- scene and mesh --------------------------------------------------------------------------

def test_scene_file_missing(capsys, shared_tmp):
    out = shared_tmp / "o"
    refused(capsys, ["forward", str(shared_tmp / "nope.toml"), "-o", str(out)], "nope.toml")
    assert not out.exists()


def test_scene_path_is_a_directory(capsys, shared_tmp):
    refused(capsys, ["forward", str(shared_tmp), "-o", str(shared_tmp / "o")], str(shared_tmp))
    assert snapshot(shared_tmp) == {}


def test_scene_toml_syntax_error(capsys, shared_tmp):
    bad = write(shared_tmp / "bad.toml", "name = 'x'\n[mesh\n")
    refused(capsys, ["forward", str(bad), "-o", str(shared_tmp / "o")], "bad.toml")
    assert sorted(snapshot(shared_tmp)) == ["bad.toml"]


@pytest.mark.parametrize("entry, needle", [("E = 100.0", "E = nan"), ("nu = 0.4", "nu = 0.5")])
def test_scene_bad_material(capsys, shared_tmp, case, entry, needle):
    text = Path(case["scene"]).read_text().replace(entry, needle, 1)
    bad = write(shared_tmp / "s.toml", text)
    msg = "finite number" if "nan" in needle else "outside (-1, 0.5)"
    refused(capsys, ["forward", str(bad), "-o", str(shared_tmp / "o")], "inner", msg)
    assert not (shared_tmp / "o").exists()


def _scene_on(case, shared_tmp: Path, msh: Path) -> Path:
    text = Path(case["scene"]).read_text().replace(str(case["msh"]), str(msh))
    return write(shared_tmp / "s.toml", text)


def test_mesh_file_missing(capsys, shared_tmp, case):
    scene = _scene_on(case, shared_tmp, shared_tmp / "missing.msh")
    refused(capsys, ["forward", str(scene), "-o", str(shared_tmp / "o")], "missing.msh",
            "does not exist")
    assert not (shared_tmp / "o").exists()


@pytest.mark.parametrize("content, needle", [
    (JUNK, "gmsh cannot read it"),
    (b"", "gmsh cannot read it"),
    ("$MeshFormat\n4.1 0 8\n$EndMeshFormat\n", "no volume"),
], ids=["random-bytes", "empty", "header-only"])
def test_mesh_file_unreadable(capsys, shared_tmp, case, content, needle):
    msh = write(shared_tmp / "bad.msh", content)
    scene = _scene_on(case, shared_tmp, msh)
    refused(capsys, ["forward", str(scene), "-o", str(shared_tmp / "o")], "bad.msh", needle)
    assert not (shared_tmp / "o").exists()


def _write_msh_with(path: Path, *, tag_volumes: bool, tag_surface: bool = True,
                    save_all: bool = False) -> None:
    """A unit box meshed by gmsh with chosen physical groups (rank 0)."""
    import gmsh  # noqa: PLC0415

    def w():
        gmsh.initialize()
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("box")
        gmsh.model.occ.addBox(0, 0, 0, 1, 1, 1)
        gmsh.model.occ.addBox(1, 0, 0, 1, 1, 1)
        gmsh.model.occ.fragment([(3, 1)], [(3, 2)])
        gmsh.model.occ.synchronize()
        if tag_volumes:
            gmsh.model.addPhysicalGroup(3, [1], 1)  # volume 2 left untagged
        if tag_surface:
            gmsh.model.addPhysicalGroup(2, [1], 3)
        gmsh.option.setNumber("Mesh.MeshSizeMax", 0.5)
        gmsh.option.setNumber("Mesh.SaveAll", 1 if save_all else 0)
        gmsh.model.mesh.generate(3)
        gmsh.option.setNumber("Mesh.MshFileVersion", 4.1)
        gmsh.write(str(path))
        gmsh.finalize()
    on_rank0(w)


@pytest.mark.parametrize("kwargs, needle", [
    ({"tag_volumes": False}, "no physical volume groups"),
    ({"tag_volumes": True, "save_all": True}, "in no physical volume group"),
])
def test_mesh_file_with_untagged_volumes(capsys, shared_tmp, case, kwargs, needle):
    msh = shared_tmp / "box.msh"
    _write_msh_with(msh, **kwargs)
    scene = _scene_on(case, shared_tmp, msh)
    refused(capsys, ["forward", str(scene), "-o", str(shared_tmp / "o")], "box.msh", needle)
    assert not (shared_tmp / "o").exists()


# --- targets ---------------------------------------------------------------------------------

def _target_file(case, shared_tmp: Path, name: str, transform) -> Path:
    t = case["targets"][name]
    moved = TargetSurface(name=name, vertices=transform(t.vertices), triangles=t.triangles)
    path = shared_tmp / f"{name}_bad.stl"
    on_rank0(lambda: moved.write(path))
    return path


def test_target_file_missing(capsys, shared_tmp, case):
    files = dict(case["files"], inner_surface=shared_tmp / "none.stl")
    refused(capsys, estimate_args(case, shared_tmp / "o", files=files), "inner_surface",
            "none.stl", "does not exist")
    assert not (shared_tmp / "o").exists()


def test_target_is_a_directory(capsys, shared_tmp, case):
    files = dict(case["files"], inner_surface=shared_tmp)
    refused(capsys, estimate_args(case, shared_tmp / "o", files=files), "inner_surface")
    assert not (shared_tmp / "o").exists()


def test_target_random_bytes(capsys, shared_tmp, case):
    bad = write(shared_tmp / "junk.stl", JUNK)
    files = dict(case["files"], inner_surface=bad)
    refused(capsys, estimate_args(case, shared_tmp / "o", files=files), "inner_surface",
            "junk.stl")
    assert not (shared_tmp / "o").exists()


def test_target_name_given_twice(capsys, shared_tmp, case):
    args = estimate_args(case, shared_tmp / "o") + [
        "--target", f"inner_surface={case['files']['outer_surface']}"]
    refused(capsys, args, "'inner_surface' given twice")
    assert not (shared_tmp / "o").exists()


def test_target_name_without_file(capsys, shared_tmp, case):
    refused(capsys, estimate_args(case, shared_tmp / "o", "--target", "inner_surface="),
            "inner_surface=", "NAME=VALUE")


def test_target_for_no_moving_surface(capsys, shared_tmp, case):
    files = dict(case["files"], bladder=case["files"]["inner_surface"])
    refused(capsys, estimate_args(case, shared_tmp / "o", files=files), "bladder",
            "match no moving surface")
    assert not (shared_tmp / "o").exists()


def test_moving_surface_without_target(capsys, shared_tmp, case):
    files = {"outer_surface": case["files"]["outer_surface"]}
    refused(capsys, estimate_args(case, shared_tmp / "o", files=files), "inner_surface",
            "have no target")
    assert not (shared_tmp / "o").exists()


def test_target_in_wrong_units(capsys, shared_tmp, case):
    bad = _target_file(case, shared_tmp, "outer_surface", lambda V: 10.0 * V)
    files = dict(case["files"], outer_surface=bad)
    refused(capsys, estimate_args(case, shared_tmp / "o", files=files), "outer_surface",
            "64 times that of the moving surface", "wrong units")
    assert not (shared_tmp / "o").exists()


def test_target_with_a_hole(capsys, shared_tmp, case):
    """An open target file is read as open (the target of an open moving surface may be),
    and refused for a closed moving surface, naming the file and the count of rim edges."""
    t = case["targets"]["outer_surface"]
    holed = TargetSurface(name="outer_surface", vertices=t.vertices, triangles=t.triangles[1:],
                          closed=False)
    path = shared_tmp / "outer_holed.stl"
    on_rank0(lambda: holed.write(path))
    files = dict(case["files"], outer_surface=path)
    refused(capsys, estimate_args(case, shared_tmp / "o", files=files), str(path),
            "is open (3 boundary edges) but its moving surface 'outer_surface' is closed")
    assert not (shared_tmp / "o").exists()


def test_tiny_target_far_away(capsys, shared_tmp, case):
    bad = _target_file(case, shared_tmp, "inner_surface", lambda V: 0.5 * V + 100.0)
    files = dict(case["files"], inner_surface=bad)
    refused(capsys, estimate_args(case, shared_tmp / "o", files=files), "inner_surface")
    assert not (shared_tmp / "o").exists()


def test_self_intersecting_target(capsys, shared_tmp, case):
    def fold(V):
        V = V.copy()
        top = int(np.argmax(V[:, 2]))
        V[top] = [0.1, 0.05, V[:, 2].min() - 0.5]  # through the opposite side
        return V
    bad = _target_file(case, shared_tmp, "outer_surface", fold)
    files = dict(case["files"], outer_surface=bad)
    refused(capsys, estimate_args(case, shared_tmp / "o", files=files), "outer_surface",
            "intersects itself")
    assert not (shared_tmp / "o").exists()


def test_far_target_of_an_open_surface(box_scene, box_mesh):
    """Open moving surfaces get the distance check (no area check)."""
    from femreg_fenicsx.misfit import sphere_target  # noqa: PLC0415

    far = sphere_target("top_face", 2.0, (2.0, 2.0, 40.0), subdivisions=2)
    near = sphere_target("interface", 6.0, (2.0, 2.0, 0.95 - 6.0), subdivisions=3)
    fp = ForwardProblem(box_scene, box_mesh)
    with pytest.raises(TargetError, match=r"target 'top_face': the moving surface 'top_face' is"):
        ReducedFunctional(fp, {"top_face": far, "interface": near})
    ReducedFunctional(fp, {"top_face": sphere_target("top_face", 6.0, (2.0, 2.0, 8.1),
                                                     subdivisions=3), "interface": near})
    fp.destroy()


def test_swapped_targets(box_scene, box_mesh):
    """Two surfaces each much closer to the other's target than to their own are refused.
    (On the concentric spheres a swap is a deformation the model can produce: not refused.)"""
    from femreg_fenicsx.misfit import sphere_target  # noqa: PLC0415

    R = 6.0
    top = sphere_target("top_face", R, (2.0, 2.0, 2.1 + R), subdivisions=3)
    inter = sphere_target("interface", R, (2.0, 2.0, 0.95 - R), subdivisions=3)
    fp = ForwardProblem(box_scene, box_mesh)
    ReducedFunctional(fp, {"top_face": top, "interface": inter})
    with pytest.raises(TargetError, match=r"targets 'interface' and 'top_face' look swapped"):
        ReducedFunctional(fp, {"top_face": inter, "interface": top})
    fp.destroy()


@pytest.mark.parametrize("kwargs, needle", [
    ({"krylov_refactor_budget": -1}, r"krylov_refactor_budget = -1, expected an integer >= 0"),
    ({"krylov_refactor_budget": 2.5}, r"krylov_refactor_budget = 2.5, expected an integer"),
    ({"krylov_refactor_its": True}, r"krylov_refactor_its = True, expected an integer >= 0"),
    ({"krylov_max_it": 0}, r"krylov_max_it = 0, expected an integer >= 1"),
    ({"krylov_rtol": float("nan")}, r"krylov_rtol = nan, expected a number in \(0, 1\)"),
    ({"krylov_rtol": 1.0}, r"krylov_rtol = 1.0, expected a number in \(0, 1\)"),
])
def test_bad_krylov_reuse_settings(box_scene, box_mesh, kwargs, needle):
    """The kept-factorization CG's settings are checked before anything is assembled."""
    with pytest.raises(SceneError, match=needle):
        ForwardProblem(box_scene, box_mesh, reuse="krylov", **kwargs)


def test_no_refactor_budget_is_accepted(box_scene, box_mesh):
    """None is the documented 'no limit' of the budget (and numpy integers are integers)."""
    fp = ForwardProblem(box_scene, box_mesh, reuse="krylov", krylov_refactor_budget=None,
                        krylov_max_it=np.int64(20))
    fp.destroy()


# --- options ---------------------------------------------------------------------------------

@pytest.mark.parametrize("argv, needles", [
    (["forward", "{scene}", "-o", "{out}", "--pressure", "nan"], ["--pressure", "finite"]),
    (["forward", "{scene}", "-o", "{out}", "--inward", "inf"], ["--inward", "finite"]),
    (["forward", "{scene}", "-o", "{out}", "--inward", "1", "--center", "0", "nan", "0"],
     ["--center", "finite"]),
    (["forward", "{scene}", "-o", "{out}", "--pressure", "1", "--inward", "1"], ["at most one"]),
    (["table1", "-o", "{out}", "--noise", "nan"], ["--noise", "finite"]),
    (["table1", "-o", "{out}", "--noise", "-1"], ["--noise", ">= 0"]),
    (["table1", "-o", "{out}", "--mesh-size", "0"], ["--mesh-size", "> 0"]),
    (["table1", "-o", "{out}", "--target-mesh-size", "0"], ["--target-mesh-size", "> 0"]),
    (["table1", "-o", "{out}", "--cases", "7"], ["--cases", "not Table 1 cases"]),
    (["table1", "-o", "{out}", "--cases", "fifty"], ["--cases", "comma-separated"]),
    (["table1", "-o", "{out}", "--smooth-targets", "-1"], ["--smooth-targets", ">= 0"]),
    (["demo", "-o", "{out}", "--mesh-size", "-1"], ["--mesh-size", "> 0"]),
    (["estimate", "{scene}", "-o", "{out}", "--synthetic-inward", "0.75", "--true-E",
      "inner=abc"], ["--true-E inner", "number"]),
    (["estimate", "{scene}", "-o", "{out}", "--synthetic-inward", "0.75",
      "--denoise-targets", "-1"], ["--denoise-targets", ">= 0"]),
    (["estimate", "{scene}", "-o", "{out}", "--synthetic-inward", "0.75",
      "--max-iterations", "0"], ["max_iterations", "positive integer"]),
    (["estimate", "{scene}", "-o", "{out}", "--synthetic-inward", "0.75",
      "--force-degree", "-1"], ["force_degree", "integer >= 0"]),
    (["estimate", "{scene}", "-o", "{out}", "--synthetic-inward", "0.75",
      "--valley-steps", "-1"], ["valley_steps", "integer >= 0"]),
    (["estimate", "{scene}", "-o", "{out}", "--synthetic-inward", "0.75",
      "--noise-fraction", "inf"], ["--noise-fraction", "finite"]),
    (["estimate", "{scene}", "-o", "{out}", "--synthetic-inward", "0.75",
      "--resume", "--overwrite"], ["--resume", "--overwrite"]),
    (["estimate", "{scene}", "-o", "{out}", "--synthetic-inward", "0.75", "--variables",
      "raw", "--force-basis", "polynomial"], ["force_basis", "variables"]),
    (["table1", "-o", "{out}", "--mode", "profiled", "--cases", "50"],
     ["mode = 'profiled'", "needs a force basis"]),
    (["estimate", "{scene}", "-o", "{out}", "--synthetic-inward", "0.75", "--basis-check"],
     ["basis_check", "needs a force basis", "nodal"]),
])
def test_bad_options(capsys, shared_tmp, case, argv, needles):
    out = shared_tmp / "o"
    argv = [a.format(scene=case["scene"], out=out) for a in argv]
    refused(capsys, argv, *needles)
    assert not out.exists()


# --- output directory ------------------------------------------------------------------------

def test_output_is_a_file(capsys, shared_tmp, case):
    f = write(shared_tmp / "file", "keep")
    refused(capsys, ["forward", str(case["scene"]), "-o", str(f)], str(f), "not a directory")
    assert (shared_tmp / "file").read_text() == "keep"


def test_output_not_writable(capsys, case):
    refused(capsys, ["forward", str(case["scene"]), "-o", "/proc/femreg-x"], "/proc/femreg-x",
            "No such file or directory")


def test_earlier_run_is_kept(capsys, shared_tmp, case):
    """A second run into a finished run's directory is refused, byte for byte intact, and
    --overwrite replaces it."""
    out = shared_tmp / "run"
    args = ["forward", str(case["scene"]), "-o", str(out)]
    assert cli.main(args) == 0
    capsys.readouterr()
    before = snapshot(out)
    assert "result.json" in before
    refused(capsys, args, str(out), "earlier run", "--overwrite")
    assert snapshot(out) == before
    assert cli.main(args + ["--overwrite", "--pressure", "2"]) == 0
    assert snapshot(out)["result.json"] != before["result.json"]


def test_killed_estimate_is_not_wiped(capsys, shared_tmp, case):
    """A run without --resume into a killed run's directory (history + checkpoint, no
    result) is refused, and its checkpoint is intact."""
    out = shared_tmp / "est"
    assert cli.main(estimate_args(case, out, "--max-iterations", "2")) == 3  # flagged
    capsys.readouterr()
    on_rank0(lambda: (out / "result.json").unlink())  # as if killed before the end
    before = snapshot(out)
    refused(capsys, estimate_args(case, out), "earlier run", "--resume")
    assert snapshot(out) == before


def test_directory_in_use(capsys, shared_tmp, case):
    """A live lock (another run writing there) refuses; a stale one is taken over."""
    out = shared_tmp / "locked"
    live = f"{os.getppid()} {os.uname().nodename}"  # a process that exists
    write(out / cli.LOCK_NAME, live)
    refused(capsys, ["forward", str(case["scene"]), "-o", str(out)], "in use by another",
            cli.LOCK_NAME)
    assert snapshot(out) == {cli.LOCK_NAME: hashlib.sha256(live.encode()).hexdigest()}
    write(out / cli.LOCK_NAME, f"999999999 {os.uname().nodename}")  # no such process
    assert cli.main(["forward", str(case["scene"]), "-o", str(out)]) == 0
    assert on_rank0(lambda: sorted(p.name for p in out.iterdir())) == [
        "displacement.h5", "displacement.xdmf", "result.json"]  # lock released


def test_mesh_command_keeps_an_existing_file(capsys, shared_tmp):
    target = write(shared_tmp / "m.msh", "keep")
    scene = write(shared_tmp / "b.toml", (REPO / "meshes" / "spheres.toml").read_text()
                  .replace('file = "spheres.msh"', 'builder = "two_spheres"'))
    refused(capsys, ["mesh", str(scene), "-o", str(target)], "m.msh", "--overwrite")
    assert target.read_text() == "keep"


# --- checkpoint ------------------------------------------------------------------------------

def _killed_run(case, out: Path, capsys) -> None:
    assert cli.main(estimate_args(case, out, "--max-iterations", "3")) == 3
    capsys.readouterr()
    on_rank0(lambda: (out / "result.json").unlink())


def test_resume_without_checkpoint(capsys, shared_tmp, case):
    refused(capsys, estimate_args(case, shared_tmp / "o", "--resume"), "no checkpoint",
            "state.npz")


@pytest.mark.parametrize("damage, needle", [
    (b"", "cannot be read"),
    (JUNK[:500], "cannot be read"),
    ("keys", "lacks"),
], ids=["empty", "random-bytes", "missing-keys"])
def test_resume_damaged_checkpoint(capsys, shared_tmp, case, damage, needle):
    out = shared_tmp / "est"
    _killed_run(case, out, capsys)
    if damage == "keys":
        on_rank0(lambda: np.savez(out / "state.npz", x=np.zeros(3)))
    else:
        write(out / "state.npz", damage)
    before = snapshot(out)
    refused(capsys, estimate_args(case, out, "--resume"), "state.npz", needle)
    assert snapshot(out) == before


def test_resume_cut_last_history_line(capsys, shared_tmp, case):
    """A run killed while writing its last history line resumes (the line is dropped)."""
    out = shared_tmp / "est"
    _killed_run(case, out, capsys)

    def cut():
        text = (out / "history.jsonl").read_text()
        (out / "history.jsonl").write_text(text + text.splitlines()[-1][:40])
    on_rank0(cut)
    assert cli.main(estimate_args(case, out, "--resume")) == 0
    hist = on_rank0(lambda: [json.loads(x) for x in (out / "history.jsonl").read_text().split("\n")
                             if x])
    assert [r["iteration"] for r in hist] == list(range(len(hist)))


def test_resume_damaged_history(capsys, shared_tmp, case):
    out = shared_tmp / "est"
    _killed_run(case, out, capsys)

    def damage():
        lines = (out / "history.jsonl").read_text().splitlines()
        lines[1] = lines[1][:30]
        (out / "history.jsonl").write_text("\n".join(lines) + "\n")
    on_rank0(damage)
    before = snapshot(out)
    refused(capsys, estimate_args(case, out, "--resume"), "history.jsonl", "line 2")
    assert snapshot(out) == before


@pytest.mark.parametrize("change, needle", [
    (["--force-basis", "polynomial"], "options"),
    ("targets", "targets"),
])
def test_resume_another_problem(capsys, shared_tmp, case, change, needle):
    out = shared_tmp / "est"
    _killed_run(case, out, capsys)
    before = snapshot(out)
    if change == "targets":
        bad = _target_file(case, shared_tmp, "inner_surface", lambda V: 1.01 * V)
        args = estimate_args(case, out, "--resume", files=dict(case["files"],
                                                               inner_surface=bad))
    else:
        args = estimate_args(case, out, "--resume", *change)
    refused(capsys, args, "belongs to another problem", needle)
    assert snapshot(out) == before


# --- Python API ------------------------------------------------------------------------------

def test_api_accepts_numpy_scalars():
    sd = Subdomain(tag=np.int64(1), name="a", E=np.float32(150.0), nu=np.float64(0.3))
    assert (sd.tag, sd.E, sd.nu) == (1, 150.0, 0.3) and type(sd.E) is float
    opts = EstimateOptions(max_iterations=np.int64(5), noise_fraction=np.float32(0.1),
                           force_degree=np.int32(3))
    assert opts.max_iterations == 5 and type(opts.max_iterations) is int
    with pytest.raises(SceneError, match=r"E must be a finite number, got (np.float64\()?nan"):
        Subdomain(tag=1, name="a", E=np.float64("nan"), nu=0.3)
    with pytest.raises(SceneError, match="two_trial"):
        EstimateOptions(two_trial="yes")


def test_api_refuses_an_earlier_run(case, shared_tmp):
    scene = meshmod.two_spheres_scene(E_inner=100.0, mesh_size=H)
    rf = ReducedFunctional(ForwardProblem(scene, case["md"]), case["targets"])
    out = shared_tmp / "api"
    estimate(rf, EstimateOptions(max_iterations=2), outdir=out)
    before = snapshot(out)
    with pytest.raises(FemregError, match="earlier run .*overwrite=True"):
        estimate(rf, EstimateOptions(max_iterations=2), outdir=out)
    assert snapshot(out) == before
    res = estimate(rf, EstimateOptions(max_iterations=2), outdir=out, overwrite=True)
    assert res.iterations == 2
    rf.fp.destroy()


def test_distance_map_outside_on_some_ranks(case):
    """Points outside a distance map's grid (on whichever ranks own them) raise on every
    rank together."""
    scene = meshmod.two_spheres_scene(E_inner=100.0, mesh_size=H)
    t = case["targets"]["outer_surface"]
    small = TargetSurface(name=t.name, vertices=t.vertices * [1.0, 1.0, 0.6],
                          triangles=t.triangles)  # the grid misses the sphere's poles
    dmap = DistanceMap.from_surface(small, 0.5, padding=0.3)
    rf = ReducedFunctional(ForwardProblem(scene, case["md"]),
                           {"inner_surface": case["targets"]["inner_surface"],
                            "outer_surface": dmap})
    with pytest.raises(TargetError, match="outside the grid"):
        rf(rf.join([100.0], np.zeros(rf.n_F)))
    rf.fp.destroy()


# --- untrustworthy answers -------------------------------------------------------------------

def test_trust_warnings(case):
    scene = meshmod.two_spheres_scene(E_inner=100.0, mesh_size=H)
    rf = ReducedFunctional(ForwardProblem(scene, case["md"]), case["targets"])
    x = rf.join([150.0], np.zeros(rf.n_F))
    assert trust_warnings(rf, x, "converged", 1e-3, E_min=1e-5) == []
    w = trust_warnings(rf, rf.join([1e-5], np.zeros(rf.n_F)), "no descent direction", 5.0,
                       E_min=1e-5, lnE_std={"inner": 0.8})
    assert len(w) == 4, w
    assert "'no descent direction'" in w[0] and "lower bound" in w[1]
    assert "exceeds the moving surfaces' mean edge length" in w[2] and "80 %" in w[3]
    w = trust_warnings(rf, rf.join([1e9], np.zeros(rf.n_F)), "converged", 1e-3, E_min=1e-5)
    assert len(w) == 1 and "beyond 1e+06" in w[0]
    # run down near the bound (the curved tube under bending ended at 1.55e-5, bound 1e-5)
    w = trust_warnings(rf, rf.join([1.55e-5], np.zeros(rf.n_F)), "converged", 1e-3, E_min=1e-5)
    assert len(w) == 1 and "within a factor 10 of its lower bound" in w[0], w
    assert trust_warnings(rf, rf.join([1.1e-4], np.zeros(rf.n_F)), "converged", 1e-3,
                          E_min=1e-5) == []
    rf.fp.destroy()


# --- the same faults under mpirun -n 2, with a timeout -------------------------------------------

CHILD = """
import sys
from femreg_fenicsx.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _child_env() -> dict[str, str]:
    """The environment of a child femreg job: no MPI singleton variables, the repo first."""
    env = clean_mpi_env()
    env["PYTHONPATH"] = str(REPO) + ((":" + env["PYTHONPATH"]) if env.get("PYTHONPATH") else "")
    return env


def _mpirun(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    launcher = mpi_launcher()
    assert launcher is not None, f"no MPI launcher for {MPI.Get_library_version()!r}"
    env = _child_env()
    try:
        return subprocess.run([*launcher, "-n", "2", sys.executable, "-c", CHILD, *args],
                              env=env, capture_output=True, text=True, timeout=240, cwd=str(cwd))
    except subprocess.TimeoutExpired as err:
        pytest.fail(f"mpirun -n 2 femreg {' '.join(args)} hung (killed after 240 s): "
                    f"{(err.stdout or b'')[-1500:]!r}")


@pytest.mark.serial
def test_rank0_faults_under_mpirun(case, shared_tmp):
    """Each rank-0 step that can fail — the output directory, the .msh reader, the
    checkpoint reader — ends both ranks with exit status 2 and the message, no hang."""
    bad_msh = write(shared_tmp / "bad.msh", JUNK)
    bad_scene = _scene_on(case, shared_tmp, bad_msh)
    out = shared_tmp / "est"
    _run_killed = estimate_args(case, out, "--max-iterations", "2")
    r = _mpirun(_run_killed, shared_tmp)
    assert r.returncode == 3, r.stdout[-2000:] + r.stderr[-2000:]
    (out / "result.json").unlink()
    (out / "state.npz").write_bytes(b"garbage")
    cases = [
        (["estimate", str(case["scene"]), "-o", "/proc/femreg-x", "--synthetic-inward", "0.75",
          "--true-E", "inner=150"], "No such file or directory"),
        (["forward", str(bad_scene), "-o", str(shared_tmp / "o")], "gmsh cannot read it"),
        (estimate_args(case, out, "--resume"), "cannot be read"),
        (estimate_args(case, out), "earlier run"),
    ]
    for args, needle in cases:
        r = _mpirun(args, shared_tmp)
        assert r.returncode == 2, (args, r.returncode, r.stdout[-2000:], r.stderr[-2000:])
        assert needle in r.stdout, (args, r.stdout[-2000:])
    assert not (shared_tmp / "o").exists()


@pytest.mark.serial
def test_one_rank_fault_under_mpirun(case, shared_tmp):
    """A distance map that misses points owned by one rank only: both ranks raise."""
    script = shared_tmp / "dmap.py"
    script.write_text(textwrap.dedent(f"""
        import femreg_fenicsx
        from mpi4py import MPI
        import numpy as np
        from femreg_fenicsx import mesh as meshmod
        from femreg_fenicsx.exceptions import TargetError
        from femreg_fenicsx.experiments import synthetic_targets
        from femreg_fenicsx.forward import ForwardProblem
        from femreg_fenicsx.misfit import DistanceMap
        from pathlib import Path
        from femreg_fenicsx.reduced import ReducedFunctional
        md = meshmod.load({str(case['msh'])!r}, MPI.COMM_WORLD)
        scene = meshmod.two_spheres_scene(E_inner=100.0, mesh_size={H})
        t = synthetic_targets(scene, md, E_true={{"inner": 150.0}}, inward=0.75)
        full = DistanceMap.from_surface(t["outer_surface"], 0.5, padding=0.2)
        keep = full.values.shape[0] // 2  # the grid's x > 0 half only
        dmap = DistanceMap(origin=full.origin + [keep * full.spacing[0], 0.0, 0.0],
                           spacing=full.spacing, values=full.values[keep:], name="outer_surface")
        rf = ReducedFunctional(ForwardProblem(scene, md), {{"inner_surface": t["inner_surface"],
                                                            "outer_surface": dmap}})
        try:
            rf(rf.join([100.0], np.zeros(rf.n_F)))
        except TargetError as e:
            # one file per rank: two ranks' prints can interleave within a line of stdout
            Path(f"raised_{{MPI.COMM_WORLD.rank}}.txt").write_text(str(e))
    """))
    for k in range(2):
        (shared_tmp / f"raised_{k}.txt").unlink(missing_ok=True)
    launcher = mpi_launcher()
    env = _child_env()
    try:
        r = subprocess.run([*launcher, "-n", "2", sys.executable, str(script)], env=env,
                           capture_output=True, text=True, timeout=240, cwd=str(shared_tmp))
    except subprocess.TimeoutExpired:
        pytest.fail("a one-rank distance-map fault hung mpirun -n 2")
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    for k in range(2):  # every rank raised the same error
        f = shared_tmp / f"raised_{k}.txt"
        assert f.is_file(), (k, r.stdout[-2000:])
        assert f.read_text().startswith("distance map 'outer_surface'"), f.read_text()


# --- kills at several points, then --resume -------------------------------------------------------

@pytest.mark.serial
def test_killed_runs_resume_to_the_uninterrupted_E(case, shared_tmp):
    """femreg estimate killed by SIGINT, SIGTERM and SIGKILL after 2, 5 and 9 iterations
    (each a real child process); every --resume finishes, with a consistent history, at the
    uninterrupted run's E to 2e-3 relative (a resumed L-BFGS-B starts with an empty memory,
    so it does not retrace the path exactly; measured 3e-5 … 1.3e-4)."""
    import signal  # noqa: PLC0415
    import time  # noqa: PLC0415

    env = _child_env()

    def femreg(*args: str) -> list[str]:
        return [sys.executable, "-c", CHILD, *args]

    full = shared_tmp / "full"
    r = subprocess.run(femreg(*estimate_args(case, full)), env=env, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    E_full = json.loads((full / "result.json").read_text())["E"]["inner"]
    n_full = json.loads((full / "result.json").read_text())["iterations"]
    assert n_full > 12, n_full
    for sig, after in ((signal.SIGINT, 2), (signal.SIGTERM, 5), (signal.SIGKILL, 9)):
        out = shared_tmp / f"killed_{sig.name}"
        p = subprocess.Popen(femreg(*estimate_args(case, out)), env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        hist = out / "history.jsonl"
        t0 = time.monotonic()
        while time.monotonic() - t0 < 240 and p.poll() is None:
            if hist.is_file() and hist.read_text().count("\n") > after:
                p.send_signal(sig)
                break
            time.sleep(0.005)
        text, _ = p.communicate(timeout=120)
        assert p.returncode != 0, f"{sig.name}: the run finished before the kill"
        if sig == signal.SIGINT:
            assert p.returncode == 130 and "interrupted" in text, text[-1500:]
        assert not (out / "result.json").exists()
        r = subprocess.run(femreg(*estimate_args(case, out, "--resume")), env=env,
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, (sig.name, r.stdout[-2000:], r.stderr[-2000:])
        res = json.loads((out / "result.json").read_text())
        assert [h["iteration"] for h in res["history"]] == list(range(res["iterations"] + 1))
        assert abs(res["E"]["inner"] / E_full - 1) < 2e-3, (sig.name, res["E"], E_full)
