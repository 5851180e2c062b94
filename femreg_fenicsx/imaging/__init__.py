"""Everything about images, nothing about FEM (no dolfinx, petsc4py or mpi4py here).

Modules: ``io`` (NIfTI/NRRD in and out, in cm), ``rasterize`` (closed surfaces → label
image), ``ct`` (CT-like phantom images), ``warp`` (displacement fields: extension, inversion,
pull-back), ``segment`` (label images → surfaces → conforming scene). Import the submodules
directly (``from femreg_fenicsx.imaging import io``); this package imports none of them.

Conventions: lengths in cm; images are ``SimpleITK.Image`` in the world (LPS-like, FEM mesh)
frame; numpy arrays exchanged between functions are indexed (i, j, k) = (x, y, z), vector
fields (nx, ny, nz, 3).
"""
