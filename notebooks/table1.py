# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # The paper's Table 1 on femreg_fenicsx
#
# Two concentric spheres, outer E = 10 (the reference). Targets are made by a forward run
# with the true inner E and an inward radial displacement of 0.75 on the outer surface;
# the estimation then starts from the paper's initial E and the paper's initial forces
# (reactions of a Dirichlet solve that moves the outer surface onto its target), and
# recovers the inner E and the nodal forces jointly with L-BFGS-B.
#
# Run as `python notebooks/table1.py` (or under `mpirun -n 2`). Under `CI` or
# `FEMREG_QUICK` only three cases on a coarse mesh (size 0.7) are run; otherwise all nine at
# `FEMREG_MESH_SIZE` (default 0.6).

# %%
import femreg_fenicsx  # noqa: F401, I001  (first: the PyPI wheel must initialise before petsc4py)

import os
from pathlib import Path

from mpi4py import MPI

import numpy as np

from femreg_fenicsx.experiments import PAPER_TABLE1, table1
from femreg_fenicsx.optimizer import EstimateOptions
from femreg_fenicsx.report import table1_markdown, table1_plot

comm = MPI.COMM_WORLD
QUICK = any(os.environ.get(k, "") not in ("", "0") for k in ("CI", "FEMREG_QUICK"))
mesh_size = 0.7 if QUICK else float(os.environ.get("FEMREG_MESH_SIZE", "0.6"))
cases = [0, 4, 8] if QUICK else list(range(9))  # quick: true E 50, 250, 450
true_E = [PAPER_TABLE1["true_E"][i] for i in cases]
initial_E = [PAPER_TABLE1["initial_E"][i] for i in cases]
out = Path(os.environ.get("FEMREG_NOTEBOOK_OUT", "out/notebooks"))


def say(*args):
    if comm.rank == 0:
        print(*args, flush=True)


# %%
options = EstimateOptions()  # joint mode, scale-aware stopping
rows = table1(comm, mesh_size=mesh_size, true_E=true_E, initial_E=initial_E, options=options)
say(f"mesh size {mesh_size}: {rows[0]['dofs']} dofs on {comm.size} rank(s)\n")
say(table1_markdown(rows, PAPER_TABLE1))

# %% [markdown]
# ## Against the paper
# The paper's errors grow with E (up to −18 % at true E 450): Φ becomes insensitive to a
# large inner E (see the sensitivity notebook). Here every case is converged by a stopping
# rule that measures the remaining step in ln E, so the recovery stays within a fraction of
# a percent.

# %%
errors = np.array([r["rel_error"] for r in rows])
max_err = float(np.max(np.abs(errors)))
total_it = sum(r["iterations"] for r in rows)
paper_err = max(abs(PAPER_TABLE1["rel_error_pct"][i]) for i in cases) / 100
say(f"largest |error| {100 * max_err:.4f} % (the paper's on these cases: "
    f"{100 * paper_err:.1f} %), {total_it} iterations in all")
assert all(r["reason"] == "converged" for r in rows), [r["reason"] for r in rows]
assert max_err < 0.01, errors

# %%
if comm.rank == 0:
    out.mkdir(parents=True, exist_ok=True)
table1_plot(out / "table1.png", rows, PAPER_TABLE1, comm)
say(f"wrote {out / 'table1.png'}")

# %%
say(f"RESULT max_rel_error={max_err:.6e} cases={len(rows)} iterations={total_it} "
    f"dofs={rows[0]['dofs']}")
