# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Sensitivity of the two-sphere scene to the inner E and to the force (the paper's Figs. 3–4)
#
# Two concentric spheres (radii 3 and 3.75): inner E varies, outer E = 10 (the reference);
# Poisson's ratios 0.40 (inner) and 0.35 (outer). A nodal force of a given magnitude
# points towards the centre at every outer-surface node. We look at the mean deformed
# radius of the inner and the outer surface
#
# * against the inner E at a fixed force (Fig. 3), and
# * against the force magnitude at a few fixed inner E (Fig. 4).
#
# The paper's reading: the radii depend strongly on E where E is small and hardly at all
# where E is large (so a large E is hard to recover from surface motion), while they are
# linear in the force (linear elasticity).
#
# Run as `python notebooks/sensitivity.py` (or `mpirun -n 2 python notebooks/sensitivity.py`);
# under `CI` or `FEMREG_QUICK` a coarser mesh is used. Note that the load is a force *per
# node*: the total load grows with the number of outer-surface nodes, so the radii depend on
# the mesh size; the trends do not.

# %%
import femreg_fenicsx  # noqa: F401, I001  (first: the PyPI wheel must initialise before petsc4py)

import os
from pathlib import Path

from mpi4py import MPI

import numpy as np

from femreg_fenicsx.experiments import sensitivity_study

comm = MPI.COMM_WORLD
QUICK = any(os.environ.get(k, "") not in ("", "0") for k in ("CI", "FEMREG_QUICK"))
mesh_size = 0.7 if QUICK else 0.4
E_inner = [20, 50, 100, 200, 400, 700, 1000]
forces = [0.25, 0.5, 1.0, 1.5, 2.0]
out = Path(os.environ.get("FEMREG_NOTEBOOK_OUT", "out/notebooks"))


def say(*args):
    if comm.rank == 0:
        print(*args, flush=True)


# %%
s = sensitivity_study(comm, mesh_size=mesh_size, E_inner=E_inner, forces=forces,
                      force_for_E=1.0, E_for_force=(50.0, 100.0, 400.0))
r_in = np.array(s["inner_radius_vs_E"])
r_out = np.array(s["outer_radius_vs_E"])
say(f"mesh size {mesh_size}, force {s['force_for_E']} per outer node, {comm.size} rank(s)")
say("inner E | inner radius | outer radius")
for E, a, b in zip(E_inner, r_in, r_out):
    say(f"{E:7g} | {a:12.6f} | {b:12.6f}")

# %% [markdown]
# ## Fig. 3: radii against the inner E
# Both radii grow towards their undeformed values (3 and 3.75) as the inner sphere stiffens,
# quickly at small E, barely at large E.

# %%
assert np.all(np.diff(r_in) > 0) and np.all(np.diff(r_out) > 0), "radii must grow with E"
assert np.all(r_in < 3.0) and np.all(r_out < 3.75), "the spheres must be compressed"
E = np.array(E_inner, dtype=float)
slope_in = np.diff(r_in) / np.diff(E)  # dr/dE between neighbouring E
slope_out = np.diff(r_out) / np.diff(E)
ratio_in = slope_in[0] / slope_in[-1]
ratio_out = slope_out[0] / slope_out[-1]
say(f"dr_inner/dE: {slope_in[0]:.3e} at E {E[0]:g}-{E[1]:g}, {slope_in[-1]:.3e} at "
    f"E {E[-2]:g}-{E[-1]:g} (ratio {ratio_in:.0f})")
say(f"dr_outer/dE: {slope_out[0]:.3e} at low E, {slope_out[-1]:.3e} at high E "
    f"(ratio {ratio_out:.0f})")
assert np.all(np.diff(slope_in) < 0), "dr/dE must fall as E grows"
assert ratio_in > 50 and ratio_out > 50, "dr/dE must be much larger at low E"

# %% [markdown]
# ## Fig. 4: radii against the force magnitude
# Linear in the force: the radius change is proportional to the force (zero force, zero
# change); a stiffer inner sphere changes less.

# %%
F = np.array(forces)
lin_err = 0.0
for key, R0, table in (("inner", 3.0, s["inner_radius_vs_force"]),
                       ("outer", 3.75, s["outer_radius_vs_force"])):
    for E_fix, radii in table.items():
        dr = np.array(radii) - R0
        assert np.all(np.diff(radii) < 0), f"{key} radius must fall with the force (E {E_fix})"
        per_force = dr / F
        lin_err = max(lin_err, float(np.ptp(per_force) / abs(per_force).mean()))
    changes = [abs(table[k][-1] - R0) for k in sorted(table, key=float)]
    assert np.all(np.diff(changes) < 0), f"{key}: a stiffer inner sphere must deform less"
say(f"largest relative spread of (r - R) / force: {lin_err:.2e}")
# the mean radius is a nonlinear function of the vertex positions (a norm), so the
# proportionality holds only to second order in the displacement / radius (~1e-3 here)
assert lin_err < 0.02, lin_err

# %%
if comm.rank == 0:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    out.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ax[0].plot(E, r_in, "o-", label="inner surface")
    ax[0].plot(E, r_out, "s-", label="outer surface")
    ax[0].set_xlabel("inner E (outer E = 10)")
    ax[0].set_ylabel("mean deformed radius")
    ax[0].set_title(f"Fig. 3: force {s['force_for_E']} per node")
    ax[0].legend()
    for E_fix, radii in s["inner_radius_vs_force"].items():
        ax[1].plot(F, radii, "o-", label=f"inner, E {float(E_fix):g}")
    for E_fix, radii in s["outer_radius_vs_force"].items():
        ax[1].plot(F, radii, "s--", label=f"outer, E {float(E_fix):g}")
    ax[1].set_xlabel("force per outer node")
    ax[1].set_ylabel("mean deformed radius")
    ax[1].set_title("Fig. 4")
    ax[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "sensitivity.png", dpi=110)
    plt.close(fig)
    say(f"wrote {out / 'sensitivity.png'}")

# %%
say(f"RESULT slope_ratio_inner={ratio_in:.6g} slope_ratio_outer={ratio_out:.6g} "
    f"linearity_error={lin_err:.3e}")
