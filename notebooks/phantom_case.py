# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # The paper's clinical case on a pelvis phantom: labels in, registration and Table 2 out
#
# A radiotherapy researcher has two CT scans of one pelvis (planning day and treatment day),
# each segmented (prostate, bladder, rectum, bone). This notebook walks the whole path of the
# paper's section 4.2 on a phantom whose truth is known:
#
# 1. build the phantom's two days (a forward run with a hidden load: fuller bladder, rectal
#    gas; true prostate E ratio 12) as the files a user would have: label and CT-like images
#    on the paper's 0.1 × 0.1 × 0.3 cm grid, and the calcification landmarks;
# 2. look at the images;
# 3. mesh the planning labels (a different mesh from the phantom's: no inverse crime), take
#    the treatment labels' boundaries as targets, estimate the prostate's E and the forces;
# 4. inspect the Fig. 8 overlay and the landmark table against identity, Demons and a
#    B-spline registration (the paper's Table 2).
#
# The same steps on your own files are two commands:
# `femreg scene-from-labels planning_labels.nii.gz --labels prostate=2,... -o scene.toml`, then
# `femreg estimate scene.toml --target-labels treatment_labels.nii.gz --moving-image
# planning_ct.nii.gz --moving-labels planning_labels.nii.gz --landmarks landmarks.json -o out`.
# Run as `python notebooks/phantom_case.py`; under `CI` or `FEMREG_QUICK` coarser meshes and
# short competitor settings are used.

# %%
import femreg_fenicsx  # noqa: F401, I001  (first: the PyPI wheel must initialise before petsc4py)

import os
from pathlib import Path

from mpi4py import MPI

import numpy as np

from femreg_fenicsx import clinical
from femreg_fenicsx.optimizer import EstimateOptions

quick = bool(os.environ.get("CI") or os.environ.get("FEMREG_QUICK"))
out = Path(os.environ.get("FEMREG_NOTEBOOK_OUT", "out/notebook_phantom"))
# the paper's grid in both modes: on 0.2 x 0.2 x 0.4 cm voxels the segmentation error lets
# the nodal forces trade off against E (measured: E ratio 6.0 instead of 12 after 150
# iterations, still drifting); quick mode has coarser meshes and short competitor settings
spacing = (0.1, 0.1, 0.3)
phantom_mesh = {"organ_size": 0.3, "far_size": 3.0} if quick else {}
registration_mesh = {"organ_size": 0.3, "far_size": 2.0} if quick else {}

# %% [markdown]
# ## 1. The phantom's two days
# `make_phantom_case` writes NIfTI files (mm on disk, like a scanner's) and `landmarks.json`
# (calcification centres in both days, cm), and keeps the truth apart in `truth.json`.

# %%
case = clinical.make_phantom_case(out / "case", patient="patient1", mesh_params=phantom_mesh,
                                  spacing=spacing, overwrite=True, progress=False)
print({k: p.name for k, p in case.files.items()})
print("true prostate E ratio:", case.truth["E_ratio"]["prostate"],
      "; largest displacement (cm):", round(case.truth["max_displacement"], 3))

# %% [markdown]
# ## 2. The images
# An axial slice through the prostate on both days: the bladder (urine, dark grey) above, the
# rectum (gas, black) behind, the bone ring bright, calcifications as bright dots.

# %%
from femreg_fenicsx.imaging import io  # noqa: E402

if MPI.COMM_WORLD.rank == 0:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names, P, T = clinical.read_landmarks(case.files["landmarks"])
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, role in zip(axes, ("planning_ct", "treatment_ct"), strict=True):
        img = io.read_image(case.files[role])
        a = io.array_xyz(img)
        k = int(round(io.physical_to_index(img, P[:1])[0, 2]))
        ax.imshow(a[:, :, k].T, cmap="gray", vmin=-200, vmax=300, origin="lower")
        ax.set_title(f"{role.replace('_', ' ')}, slice {k}")
    fig.savefig(out / "slices.png", dpi=80)

# %% [markdown]
# ## 3–4. Labels in → estimate → overlays and the landmark table
# `run_phantom_case` does what the two commands above do, then runs Demons and a B-spline
# registration on the same image pairs (with the calcifications in the images, as the paper
# did, and with them removed) and writes `report.md`.

# %%
opts = EstimateOptions(max_iterations=150 if quick else 300, noise_fraction=0.1)
report = clinical.run_phantom_case(case.directory, out / "registration", options=opts,
                                   quick=quick, overwrite=True, **registration_mesh)

# %%
rows = {r["method"]: r for r in report["landmarks"]["with calcifications"]["rows"]}
ours, ident = rows["ours (FEM)"], rows["identity"]
best_other = min(rows[m]["average"] for m in rows if m not in ("ours (FEM)", "identity"))
after = report["surfaces"]["after"]
rms_after = float(np.sqrt(np.mean([s["rms"] ** 2 for s in after.values()])))
print(f"RESULT E_ratio={report['E_ratio']['estimated']:.6g} "
      f"E_error={abs(report['E_ratio']['relative_error']):.6g} rms_after={rms_after:.6g} "
      f"voxel={max(spacing):.6g} ours={ours['average']:.6g} identity={ident['average']:.6g} "
      f"best_other={best_other:.6g} seconds={report['total_seconds']:.6g} "
      f"fig8={int((out / 'registration' / 'fig8.png').is_file())}")
