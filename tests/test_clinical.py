"""The clinical pipeline's pieces that need no phantom run: landmark files, the CLI's refusals
before anything is written. (The whole phantom case runs in tests/test_notebooks.py, the
phantom in tests/test_phantom.py, labels → scene in tests/test_segment.py.)"""

import femreg_fenicsx  # noqa: F401, I001  (first: the PyPI wheel must initialise before petsc4py)

import json
from pathlib import Path

import numpy as np
import pytest

from femreg_fenicsx.clinical import read_landmarks, report_markdown, write_landmarks
from femreg_fenicsx.cli import main
from femreg_fenicsx.exceptions import ImageError

@pytest.mark.serial
def test_landmark_files_round_trip(tmp_path):
    P = np.array([[0.7, 0.9, -3.2], [-0.8, 0.8, -2.8]])
    T = P + [[0.03, -0.1, -0.48], [0.0, -0.1, -0.47]]
    write_landmarks(tmp_path / "lm.json", ["a", "b"], P, T, [0.15, 0.25])
    names, P2, T2 = read_landmarks(tmp_path / "lm.json")
    assert names == ["a", "b"] and np.array_equal(P2, P) and np.array_equal(T2, T)
    write_landmarks(tmp_path / "p.json", ["a", "b"], P)
    assert read_landmarks(tmp_path / "p.json")[2] is None
    (tmp_path / "lm.csv").write_text("name,xp,yp,zp,xt,yt,zt\n"
                                     + "".join(f"{n},{','.join(map(str, p))},{','.join(map(str, t))}\n"
                                               for n, p, t in zip("ab", P, T, strict=True)))
    names, P3, T3 = read_landmarks(tmp_path / "lm.csv")
    assert names == ["a", "b"] and np.allclose(P3, P) and np.allclose(T3, T)


@pytest.mark.serial
@pytest.mark.parametrize("text, msg", [
    ('{"units": "mm", "landmarks": [{"name": "a", "planning": [1, 2, 3]}]}', "units"),
    ('{"landmarks": []}', "at least one landmark"),
    ('{"landmarks": [{"name": "a"}]}', "planning"),
    ('{"landmarks": [{"name": "a", "planning": [1, "x", 3]}]}', "could not convert|lm.json"),
    ("not json", "lm.json"),
])
def test_bad_landmark_files_are_refused_naming_the_file(tmp_path, text, msg):
    (tmp_path / "lm.json").write_text(text)
    with pytest.raises(ImageError, match=msg):
        read_landmarks(tmp_path / "lm.json")
    with pytest.raises(ImageError, match="no such file"):
        read_landmarks(tmp_path / "missing.json")


@pytest.mark.serial
def test_report_markdown_has_the_tables():
    rows = [{"method": "identity", "landmarks": ["a"], "errors": [0.5], "average": 0.5,
             "max": 0.5}]
    r = {"patient": "p", "E_ratio": {"true": 12.0, "estimated": 12.5, "relative_error": 0.5 / 12},
         "iterations": 3, "dofs": 10, "reason": "converged", "trusted": True, "warnings": [],
         "surfaces": {"before": {"prostate": {"rms": 0.4, "max": 0.6}},
                      "after": {"prostate": {"rms": 0.02, "max": 0.05}}},
         "voxel": [0.1, 0.1, 0.3], "landmarks": {"k": {"markdown": "| TABLE |", "rows": rows}},
         "products": {}, "timings": {"meshing": 1.0, "estimation": 2.0}, "total_seconds": 3.0}
    text = report_markdown(r)
    assert "**12.5** (true 12, +4.17 %)" in text
    r["E_ratio"].update(std=0.61, noise_level=0.0171, noise_source="final RMS")
    assert ("**12.5** ± 0.61 (1σ, linearized, noise 0.0171 cm final RMS) (true 12, +4.17 %)"
            in report_markdown(r))
    assert "| prostate | 0.4000 | 0.6000 | 0.0200 | 0.0500 |" in text
    assert "| TABLE |" in text and "| **total** | **3.0** |" in text


@pytest.mark.serial
def test_estimate_refuses_bad_image_inputs_before_writing(tmp_path, capsys):
    """Label targets without a label map, two kinds of targets, images on other grids:
    refused with a message naming the input, and nothing written."""
    sitk = pytest.importorskip("SimpleITK")
    from femreg_fenicsx.imaging import io

    scene = tmp_path / "s.toml"
    spheres = Path(__file__).parents[1] / "meshes" / "spheres.toml"
    scene.write_text(spheres.read_text().replace('file = "spheres.msh"',
                                                 'builder = "two_spheres"'))
    a = io.grid((0, 0, 0), (0.1, 0.1, 0.3), (8, 8, 8))
    b = io.grid((0, 0, 0), (0.2, 0.2, 0.3), (8, 8, 8))
    io.write_image(sitk.Cast(a, sitk.sitkUInt8), tmp_path / "a.nii.gz")
    io.write_image(sitk.Cast(b, sitk.sitkFloat32), tmp_path / "b.nii.gz")
    out = tmp_path / "out"
    cases = [
        (["--target-labels", str(tmp_path / "a.nii.gz")], "label map"),
        (["--target-labels", str(tmp_path / "a.nii.gz"), "--synthetic-inward", "0.5"],
         "one kind of targets, not both"),
        (["--synthetic-inward", "0.5", "--true-E", "inner=50", "--moving-image",
          str(tmp_path / "b.nii.gz"), "--moving-labels", str(tmp_path / "a.nii.gz"),
          "--labels", "inner=1"], "grid|spacing"),
        (["--synthetic-inward", "0.5", "--true-E", "inner=50", "--landmarks",
          str(tmp_path / "none.json")], "no such file"),
        (["--synthetic-inward", "0.5", "--labels", "inner=0"], "positive label value"),
    ]
    for extra, msg in cases:
        code = main(["estimate", str(scene), "-o", str(out), *extra])
        text = capsys.readouterr().out
        assert code == 2, text
        assert any(m in text for m in msg.split("|")), text
        assert not out.exists()


def _label_day(sitk, inflate: float):
    """A small label scene that is not the phantom: an ellipsoidal body (soft, label 1) with
    an estimated organ (2), a hollow sac (wall 3 around a cavity 4, the force hole) and a
    fixed bar (5); the treatment day's sac inflated by ``inflate`` cm. 0.1 × 0.1 × 0.3 cm."""
    h, n = np.array([0.1, 0.1, 0.3]), np.array([70, 56, 20])
    origin = -0.5 * (n - 1) * h
    X = origin + np.indices(n).transpose(1, 2, 3, 0) * h
    a = np.zeros(n, np.uint8)
    a[np.sum((X / [3.2, 2.5, 2.7]) ** 2, axis=-1) <= 1] = 1
    sac = np.array([1.0, 0.0, 0.0])
    a[np.linalg.norm(X - sac, axis=-1) <= 1.0 + inflate] = 3
    a[np.linalg.norm(X - sac, axis=-1) <= 0.55 + inflate] = 4
    a[np.linalg.norm(X - [-1.2 - 0.5 * inflate, 0.0, 0.0], axis=-1) <= 0.7] = 2
    a[(np.abs(X[..., 0]) <= 1.5) & (np.abs(X[..., 1] + 1.7) <= 0.3) & (np.abs(X[..., 2]) <= 0.6)] = 5
    img = sitk.GetImageFromArray(np.ascontiguousarray(a.transpose(2, 1, 0)))
    img.SetSpacing(h.tolist())
    img.SetOrigin(origin.tolist())
    return img


def test_labels_in_cli_on_a_small_scene(shared_tmp, capsys):
    """scene-from-labels then estimate --target-labels with a moving image and landmarks, on
    a small label scene that is not the phantom (on 1 or 2 ranks): the scene records its label
    map, and the estimate writes the warped image, the displacement field, Fig. 8 and the
    landmark errors; the mapped landmark moves the way the sac pushes it (-x)."""
    sitk = pytest.importorskip("SimpleITK")
    from mpi4py import MPI

    from femreg_fenicsx.imaging import ct, io
    from femreg_fenicsx.scene import Scene

    labels = "soft=1,organ=2,sac=3,sac_cavity=4,bar=5"
    lab = {"soft": 1, "organ": 2, "sac": 3, "sac_cavity": 4, "bar": 5}
    if MPI.COMM_WORLD.rank == 0:
        p, t = _label_day(sitk, 0.0), _label_day(sitk, 0.12)
        io.write_image(p, shared_tmp / "p.nii.gz")
        io.write_image(t, shared_tmp / "t.nii.gz")
        hu = {"soft": 40.0, "organ": 60.0, "sac": 30.0, "sac_cavity": 0.0, "bar": 700.0}
        io.write_image(ct.ct_image(p, lab, intensities=hu, noise_sd=5.0), shared_tmp / "ct.nii.gz")
        write_landmarks(shared_tmp / "lm.json", ["organ_centre"], [[-1.2, 0.0, 0.0]],
                        [[-1.26, 0.0, 0.0]])
    MPI.COMM_WORLD.Barrier()
    scene_toml = shared_tmp / "scene" / "scene.toml"
    code = main(["scene-from-labels", str(shared_tmp / "p.nii.gz"), "-o", str(scene_toml),
                 "--labels", labels, "--reference", "soft", "--estimate", "organ",
                 "--holes", "sac_cavity,bar", "--fixed", "bar", "--force", "sac_cavity",
                 "--organ-size", "0.3", "--far-size", "0.8"])
    assert code == 0, capsys.readouterr().out
    scene = Scene.from_toml(scene_toml)
    assert dict(scene.labels) == lab
    assert {b.name: b.role for b in scene.boundaries} == {
        "organ": "free", "sac": "free", "sac_cavity": "force", "bar": "fixed", "body": "free"}
    out = shared_tmp / "est"
    code = main(["estimate", str(scene_toml), "-o", str(out), "--target-labels",
                 str(shared_tmp / "t.nii.gz"), "--moving-image", str(shared_tmp / "ct.nii.gz"),
                 "--moving-labels", str(shared_tmp / "p.nii.gz"), "--landmarks",
                 str(shared_tmp / "lm.json"), "--max-iterations", "40"])
    text = capsys.readouterr().out
    assert code in (0, 3), text
    result = json.loads((out / "result.json").read_text())
    assert result["options"]["noise_fraction"] == 0.1  # the default with label targets
    # the stds' noise level: the labels' voxel quantization (no --noise-level given)
    assert result["noise_source"] == "voxel quantization" and result["noise_level"] > 0, result
    sac = result["surfaces"]
    for name in ("sac", "sac_cavity"):
        assert sac["after"][name]["rms"] < 0.7 * sac["before"][name]["rms"], sac
    for name in ("warped.nii.gz", "displacement_field.nii.gz", "fig8.png"):
        assert (out / name).is_file(), name
    lm = result["images"]["landmarks"]
    assert lm["names"] == ["organ_centre"] and lm["mapped"][0][0] < -1.2
    assert "landmark errors (cm): organ_centre" in text or MPI.COMM_WORLD.rank != 0
    warped = io.read_image(out / "warped.nii.gz")
    assert warped.GetSize() == (70, 56, 20)


@pytest.mark.serial
def test_scene_from_surfaces_cli(tmp_path, capsys):
    """One closed STL per organ (a body sphere and an inner organ sphere) → a scene whose
    boundaries follow the naming rule; a missing file is refused naming it, nothing written."""
    meshio = pytest.importorskip("meshio")
    from femreg_fenicsx.scene import Scene

    def icosphere(R, level=3):
        t = (1 + 5 ** 0.5) / 2
        V = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                      [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]],
                     float)
        F = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9],
                      [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2],
                      [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10],
                      [8, 6, 7], [9, 8, 1]])
        for _ in range(level):
            edges = {}
            Vl, Fn = list(V), []
            for tri in F:
                m = []
                for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
                    key = (min(a, b), max(a, b))
                    if key not in edges:
                        edges[key] = len(Vl)
                        Vl.append(0.5 * (V[a] + V[b]))
                    m.append(edges[key])
                Fn += [[tri[0], m[0], m[2]], [tri[1], m[1], m[0]], [tri[2], m[2], m[1]],
                       [m[0], m[1], m[2]]]
            V, F = np.array(Vl), np.array(Fn)
        return R * V / np.linalg.norm(V, axis=1)[:, None], F

    for name, R in (("body", 3.0), ("organ", 1.0)):
        V, F = icosphere(R)
        meshio.write(tmp_path / f"{name}.stl", meshio.Mesh(V, [("triangle", F)]))
    out = tmp_path / "s" / "scene.toml"
    code = main(["scene-from-surfaces", f"tissue={tmp_path / 'body.stl'}",
                 f"organ={tmp_path / 'missing.stl'}", "-o", str(out), "--estimate", "organ"])
    assert code == 2 and "missing.stl" in capsys.readouterr().out
    assert not out.exists()
    code = main(["scene-from-surfaces", f"tissue={tmp_path / 'body.stl'}",
                 f"organ={tmp_path / 'organ.stl'}", "-o", str(out), "--estimate", "organ",
                 "--force", "body", "--organ-size", "0.4", "--far-size", "0.8"])
    assert code == 0, capsys.readouterr().out
    scene = Scene.from_toml(out)
    assert [s.name for s in scene.subdomains] == ["tissue", "organ"]
    assert {b.name: b.role for b in scene.boundaries} == {"organ": "free", "body": "force"}
