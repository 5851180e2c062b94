"""Scenes: TOML round trip, validation errors naming the bad entry, tags against the mesh."""

import femreg_fenicsx  # noqa: F401, I001

import copy
import dataclasses

from mpi4py import MPI

import numpy as np
import pytest
from conftest import REPO

from femreg_fenicsx import SceneError
from femreg_fenicsx import mesh as meshmod
from femreg_fenicsx.cli import main
from femreg_fenicsx.scene import Boundary, MeshSpec, Scene, Subdomain

SPHERES_TOML = REPO / "meshes" / "spheres.toml"


def good_dict() -> dict:
    return {
        "name": "two_spheres",
        "mesh": {"file": "spheres.msh"},
        "subdomain": [
            {"tag": 1, "name": "inner", "E": 100.0, "nu": 0.4},
            {"tag": 2, "name": "outer", "E": 10.0, "nu": 0.35, "reference": True},
        ],
        "boundary": [
            {"tag": 3, "name": "inner_surface", "role": "free"},
            {"tag": 4, "name": "outer_surface", "role": "force"},
        ],
    }


def modified(**edits) -> dict:
    """good_dict() with edits: key 'subdomain.1.nu' = value, or a top-level key."""
    d = copy.deepcopy(good_dict())
    for path, value in edits.items():
        parts = path.split(".")
        node = d
        for p in parts[:-1]:
            node = node[int(p)] if p.isdigit() else node[p]
        node[parts[-1]] = value
    return d


# --- round trip ---------------------------------------------------------------------------------

def test_toml_round_trip_file_scene(rank_tmp):
    scene = Scene.from_dict(good_dict(), base_dir=rank_tmp)
    path = rank_tmp / "scene.toml"
    text = scene.to_toml(path)
    assert path.read_text() == text
    back = Scene.from_toml(path)
    assert back == scene
    assert back.base_dir == rank_tmp.resolve()
    assert back.mesh_path() == (rank_tmp / "spheres.msh").resolve()
    # and once more: the writer is stable
    assert back.to_toml() == text


def test_toml_round_trip_builder_scene_with_params_and_odd_strings(rank_tmp):
    scene = Scene(
        name='box "A" \\ v2',
        subdomains=(Subdomain(tag=1, name="bottom", E=1e-5, nu=-0.25, reference=True),
                    Subdomain(tag=2, name="top", E=12345.678, nu=0.499)),
        boundaries=(Boundary(tag=3, name="interface", role="free"),
                    Boundary(tag=4, name="top_face", role="force"),
                    Boundary(tag=5, name="bottom_face", role="fixed", moving=False)),
        mesh=MeshSpec(builder="layered_box", params={"mesh_size": 0.35, "height": 2}),
        base_dir=rank_tmp)
    scene.to_toml(rank_tmp / "box.toml")
    back = Scene.from_toml(rank_tmp / "box.toml")
    assert back == scene
    assert back.subdomain("bottom").E == 1e-5
    assert back.subdomain("top").nu == 0.499
    assert back.boundary("bottom_face").moving is False
    assert dict(back.mesh.params) == {"mesh_size": 0.35, "height": 2}
    assert back.is_floating is False


def test_label_map_round_trip_and_validation(rank_tmp):
    """A scene made from a label image records its label map (``[labels]``), odd names
    quoted; bad maps are refused naming the entry."""
    labels = {"tissue": 1, "prostate": 2, "my organ": 9}
    scene = Scene.from_dict({**good_dict(), "labels": labels}, base_dir=rank_tmp)
    scene.to_toml(rank_tmp / "s.toml")
    assert '"my organ" = 9' in (rank_tmp / "s.toml").read_text()
    back = Scene.from_toml(rank_tmp / "s.toml")
    assert back == scene and dict(back.labels) == labels
    assert "[labels]" not in Scene.from_dict(good_dict(), base_dir=rank_tmp).to_toml()
    for bad, msg in (({"a": 0}, "positive integer"), ({"a": 1.5}, "positive integer"),
                     ({"a": 1, "b": 1}, "more than one name"), ([1, 2], "table")):
        with pytest.raises(SceneError, match=msg):
            Scene.from_dict({**good_dict(), "labels": bad})


def test_shipped_scene_round_trip(rank_tmp):
    scene = Scene.from_toml(SPHERES_TOML)
    scene.to_toml(rank_tmp / "spheres.toml")
    back = Scene.from_toml(rank_tmp / "spheres.toml")
    assert back == dataclasses.replace(scene, base_dir=rank_tmp.resolve())


# --- validation errors name the entry -----------------------------------------------------------

@pytest.mark.parametrize("nu", [0.5, 0.6, -1.0, -1.5])
def test_nu_out_of_range(nu):
    with pytest.raises(SceneError) as exc:
        Scene.from_dict(modified(**{"subdomain.0.nu": nu}), source="bad.toml")
    msg = str(exc.value)
    for part in ("bad.toml", "subdomain[0]", "'inner'", "nu", "(-1, 0.5)"):
        assert part in msg, msg


@pytest.mark.parametrize("nu", [0.4999, -0.9999, 0.0])
def test_nu_in_range_is_accepted(nu):
    scene = Scene.from_dict(modified(**{"subdomain.0.nu": nu}))
    assert scene.subdomain("inner").nu == nu


@pytest.mark.parametrize("E", [0.0, -10.0])
def test_E_not_positive(E):
    with pytest.raises(SceneError) as exc:
        Scene.from_dict(modified(**{"subdomain.1.E": E}))
    msg = str(exc.value)
    assert "'outer'" in msg and "E" in msg and "> 0" in msg, msg


@pytest.mark.parametrize("E", [float("nan"), float("inf"), "10", True])
def test_E_not_a_finite_number(E):
    with pytest.raises(SceneError, match=r"'outer'.*E must be a finite number"):
        Scene.from_dict(modified(**{"subdomain.1.E": E}))


def test_boundary_listed_as_fixed_and_force():
    d = good_dict()
    d["boundary"].append({"tag": 4, "name": "outer_fixed", "role": "fixed"})
    with pytest.raises(SceneError) as exc:
        Scene.from_dict(d)
    msg = str(exc.value)
    assert "boundary tag 4" in msg and "twice" in msg, msg
    assert "'force'" in msg and "'fixed'" in msg, msg


def test_duplicate_subdomain_tag_and_names():
    d = modified(**{"subdomain.1.tag": 1})
    with pytest.raises(SceneError, match=r"subdomain tag 1 is listed twice"):
        Scene.from_dict(d)
    d = modified(**{"subdomain.1.name": "inner"})
    with pytest.raises(SceneError, match=r"subdomain name 'inner' is listed twice"):
        Scene.from_dict(d)
    d = modified(**{"boundary.1.name": "inner_surface"})
    with pytest.raises(SceneError, match=r"boundary name 'inner_surface' is listed twice"):
        Scene.from_dict(d)


def test_no_reference_subdomain():
    with pytest.raises(SceneError, match=r"exactly one subdomain must have reference = true.*none"):
        Scene.from_dict(modified(**{"subdomain.1.reference": False}))


def test_two_reference_subdomains():
    with pytest.raises(SceneError) as exc:
        Scene.from_dict(modified(**{"subdomain.0.reference": True}))
    msg = str(exc.value)
    assert "exactly one subdomain" in msg and "'inner'" in msg and "'outer'" in msg, msg


@pytest.mark.parametrize("where, key", [("top", "colour"), ("mesh", "size"),
                                        ("subdomain.0", "young"), ("boundary.1", "kind")])
def test_unknown_keys(where, key):
    d = good_dict()
    node = d if where == "top" else (d["mesh"] if where == "mesh" else
                                     d[where.split(".")[0]][int(where.split(".")[1])])
    node[key] = 1
    with pytest.raises(SceneError) as exc:
        Scene.from_dict(d)
    msg = str(exc.value)
    assert "unknown keys" in msg and repr(key) in msg, msg
    expected_where = {"top": "top level", "mesh": "mesh", "subdomain.0": "subdomain[0]",
                      "boundary.1": "boundary[1]"}[where]
    assert expected_where in msg, msg


def test_bad_role():
    with pytest.raises(SceneError) as exc:
        Scene.from_dict(modified(**{"boundary.1.role": "pinned"}))
    msg = str(exc.value)
    assert "boundary[1]" in msg and "'outer_surface'" in msg and "'pinned'" in msg, msg
    assert "force" in msg and "fixed" in msg and "free" in msg, msg


@pytest.mark.parametrize("mesh", [{}, {"file": "a.msh", "builder": "two_spheres"}])
def test_mesh_needs_exactly_one_source(mesh):
    with pytest.raises(SceneError, match=r"mesh: give exactly one of 'file' or 'builder'"):
        Scene.from_dict(modified(mesh=mesh))


def test_mesh_unknown_builder_and_bad_file_suffix():
    with pytest.raises(SceneError, match=r"builder = 'cube'.*layered_box.*two_spheres"):
        Scene.from_dict(modified(mesh={"builder": "cube"}))
    with pytest.raises(SceneError, match=r"file = 'spheres.vtk'"):
        Scene.from_dict(modified(mesh={"file": "spheres.vtk"}))


def test_missing_required_keys():
    d = good_dict()
    del d["subdomain"][0]["nu"]
    with pytest.raises(SceneError, match=r"subdomain\[0\]: missing keys \['nu'\]"):
        Scene.from_dict(d)
    d = good_dict()
    del d["mesh"]
    with pytest.raises(SceneError, match=r"missing required key 'mesh'"):
        Scene.from_dict(d)


def test_scene_error_is_value_error_and_python_construction_validates():
    assert issubclass(SceneError, ValueError)
    with pytest.raises(ValueError, match=r"'soft'.*nu = 0.5 is outside \(-1, 0.5\)"):
        Subdomain(tag=1, name="soft", E=1.0, nu=0.5)
    with pytest.raises(SceneError, match=r"'b'.*role = 'loaded'"):
        Boundary(tag=1, name="b", role="loaded")


def test_invalid_toml_file_and_missing_file(rank_tmp):
    p = rank_tmp / "broken.toml"
    p.write_text("name = \n")
    with pytest.raises(SceneError, match="not valid TOML"):
        Scene.from_toml(p)
    with pytest.raises(SceneError, match="does not exist"):
        Scene.from_toml(rank_tmp / "nope.toml")


# --- scene against mesh (collective) ------------------------------------------------------------

def test_shipped_scene_mesh_has_expected_tags():
    scene = Scene.from_toml(SPHERES_TOML)
    assert [s.name for s in scene.subdomains] == ["inner", "outer"]
    assert scene.reference.name == "outer"
    assert scene.is_floating
    assert [b.name for b in scene.boundaries_with("force")] == ["outer_surface"]
    assert scene.mesh_path() == (REPO / "meshes" / "spheres.msh").resolve()
    md = meshmod.for_scene(scene, MPI.COMM_WORLD)
    comm = md.comm
    cells = set().union(*comm.allgather(set(np.unique(md.cell_tags.values).tolist())))
    facets = set().union(*comm.allgather(set(np.unique(md.facet_tags.values).tolist())))
    assert cells == {1, 2}
    assert facets == {3, 4}
    # inner cells lie in r < 3, outer cells in 3 < r < 3.75 (cell midpoints)
    from femreg_fenicsx.compat import geometry_dofmap  # noqa: PLC0415

    msh = md.mesh
    ncells = msh.topology.index_map(msh.topology.dim).size_local
    x = msh.geometry.x
    mid = x[geometry_dofmap(msh)[:ncells]].mean(axis=1)
    r = np.linalg.norm(mid, axis=1)
    tag_of = np.zeros(ncells, dtype=int)
    owned = md.cell_tags.indices < ncells
    tag_of[md.cell_tags.indices[owned]] = md.cell_tags.values[owned]
    assert np.all(tag_of > 0)
    assert r[tag_of == 1].max() < 3.0
    assert r[tag_of == 2].min() > 3.0 - 0.2 and r[tag_of == 2].max() < 3.75


def test_tag_absent_from_mesh():
    scene = Scene.from_toml(SPHERES_TOML)
    md = meshmod.for_scene(scene, MPI.COMM_WORLD)
    bad_sub = dataclasses.replace(scene, subdomains=(
        scene.subdomains[0], dataclasses.replace(scene.subdomains[1], tag=7)))
    with pytest.raises(SceneError) as exc:
        meshmod.check_tags(bad_sub, md)
    msg = str(exc.value)
    assert "'outer'" in msg and "tag 7" in msg and "absent from the mesh" in msg, msg
    bad_bnd = dataclasses.replace(scene, boundaries=(
        *scene.boundaries, Boundary(tag=9, name="ghost_surface", role="fixed")))
    with pytest.raises(SceneError) as exc:
        meshmod.check_tags(bad_bnd, md)
    msg = str(exc.value)
    assert "'ghost_surface'" in msg and "tag 9" in msg and "absent" in msg, msg
    # a ForwardProblem refuses it too, before building anything
    with pytest.raises(SceneError, match="ghost_surface"):
        femreg_fenicsx.ForwardProblem(bad_bnd, md)


def test_invalid_scene_writes_nothing(shared_tmp, capsys):
    comm = MPI.COMM_WORLD
    bad = shared_tmp / "bad.toml"
    if comm.rank == 0:
        text = SPHERES_TOML.read_text().replace("nu = 0.4\n", "nu = 0.7\n", 1)
        assert "nu = 0.7" in text
        bad.write_text(text)
        # the mesh file next to it, so only the ν error can stop the run
        (shared_tmp / "spheres.msh").write_bytes((REPO / "meshes" / "spheres.msh").read_bytes())
    comm.Barrier()
    out = shared_tmp / "out"
    rc = main(["forward", str(bad), "-o", str(out)])
    assert rc == 2
    assert not out.exists()
    printed = capsys.readouterr().out
    if comm.rank == 0:
        assert "femreg: error:" in printed and "'inner'" in printed and "(-1, 0.5)" in printed
