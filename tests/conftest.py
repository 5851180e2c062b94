"""Shared fixtures and helpers of the femreg_fenicsx test suite.

Run serially (``python -m pytest tests``) and on two ranks
(``mpirun -n 2 python -m pytest tests -m "not serial"``). Every rank runs the same tests in
the same order, so session fixtures (meshes) are created collectively at the same point.

Markers: ``serial`` (skipped when COMM_WORLD has more than one rank), ``mpi`` (compares a
COMM_SELF run with a COMM_WORLD run: skipped on one rank, where the two are the same
communicator size and the comparison would pass trivially), ``slow`` (skipped unless
``FEMREG_SLOW=1``).
"""

import femreg_fenicsx  # noqa: F401, I001  (first: the PyPI wheel must initialise before petsc4py)

import gc
import os
import shutil
import tempfile
from pathlib import Path

from mpi4py import MPI

import numpy as np
import pytest

from femreg_fenicsx import mesh as meshmod

REPO = Path(__file__).resolve().parents[1]
SLOW = os.environ.get("FEMREG_SLOW", "") not in ("", "0")
# Test files by serial duration, longest first (measured on 0.5.2; only the order of the
# parallel serial stage depends on it, never a result).
LONG_FILES_FIRST = ("test_notebooks.py", "test_discretization.py", "test_estimate.py",
                    "test_bad_input.py", "test_resume.py", "test_verification.py",
                    "test_controls.py", "test_cli.py", "test_compare.py", "test_nonlinear.py")


def pytest_collection_modifyitems(config, items):
    """Skip ``slow`` tests unless FEMREG_SLOW=1, ``serial`` tests on several ranks and ``mpi``
    tests (serial = parallel comparisons) on one rank, so that the serial stage does not count
    a run compared with itself as a pass.

    The decisions are the same on every rank, so all ranks run the same tests in order.
    """
    if os.environ.get("PYTEST_XDIST_WORKER"):
        # pytest-xdist (--dist loadfile) hands the files out in collection order: the longest
        # first, so that no worker starts a long file at the end while the others idle.
        rank = {name: i for i, name in enumerate(LONG_FILES_FIRST)}
        items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
    size = MPI.COMM_WORLD.size
    skip_slow = pytest.mark.skip(reason="slow: set FEMREG_SLOW=1 to run")
    skip_serial = pytest.mark.skip(reason=f"serial: runs on one rank only (COMM_WORLD has {size})")
    skip_mpi = pytest.mark.skip(reason="mpi: compares a 1-rank with a multi-rank run, which "
                                       "are the same on one rank: run under mpirun -n 2")
    for item in items:
        if "slow" in item.keywords and not SLOW:
            item.add_marker(skip_slow)
        if "serial" in item.keywords and size > 1:
            item.add_marker(skip_serial)
        if "mpi" in item.keywords and size == 1:
            assert "serial" not in item.keywords, f"{item.nodeid}: both serial and mpi"
            item.add_marker(skip_mpi)


@pytest.fixture(autouse=True)
def _collective_teardown():
    """Free PETSc objects at the same point on every rank (their destruction is collective)."""
    yield
    gc.collect()
    MPI.COMM_WORLD.Barrier()


# --- directories shared by all ranks ----------------------------------------------------------

@pytest.fixture(scope="session")
def session_dir():
    """A directory made on rank 0 and known to every rank (removed at the end).

    Not pytest's tmp_path: each rank is its own pytest session with its own basetemp, and
    collective writers (XDMF, gmsh on rank 0) need one path on all ranks.
    """
    comm = MPI.COMM_WORLD
    path = tempfile.mkdtemp(prefix="femreg-tests-") if comm.rank == 0 else None
    path = Path(comm.bcast(path, root=0))
    yield path
    comm.Barrier()
    if comm.rank == 0:
        shutil.rmtree(path, ignore_errors=True)


def _test_dir(session_dir: Path, request, kind: str) -> Path:
    name = "".join(c if c.isalnum() or c in "-_." else "_" for c in request.node.name)
    return session_dir / "tests" / name / kind


@pytest.fixture
def shared_tmp(session_dir, request):
    """Per-test directory, the same path on every rank (created by rank 0)."""
    comm = MPI.COMM_WORLD
    path = _test_dir(session_dir, request, "shared")
    if comm.rank == 0:
        path.mkdir(parents=True, exist_ok=True)
    comm.Barrier()
    return path


@pytest.fixture
def rank_tmp(session_dir, request):
    """Per-test, per-rank directory (for files that every rank writes for itself)."""
    path = _test_dir(session_dir, request, f"rank{MPI.COMM_WORLD.rank}")
    path.mkdir(parents=True, exist_ok=True)
    return path


# --- meshes (session scope: each built once) ----------------------------------------------------

@pytest.fixture(scope="session")
def sphere_msh(session_dir):
    """``sphere_msh(h)``: path of the two-sphere .msh of mesh size h (written once). Collective."""
    cache: dict[float, Path] = {}

    def get(h: float) -> Path:
        if h not in cache:
            cache[h] = meshmod.cached_msh("two_spheres", directory=session_dir, mesh_size=h)
        return cache[h]

    return get


@pytest.fixture(scope="session")
def sphere_mesh(sphere_msh):
    """``sphere_mesh(h)``: the two-sphere MeshData on COMM_WORLD (loaded once). Collective."""
    cache: dict[float, meshmod.MeshData] = {}

    def get(h: float) -> meshmod.MeshData:
        if h not in cache:
            cache[h] = meshmod.load(sphere_msh(h), MPI.COMM_WORLD)
        return cache[h]

    return get


BOX_H = 0.5


@pytest.fixture(scope="session")
def box_msh(session_dir):
    """Path of the layered-box .msh (mesh size BOX_H). Collective."""
    return meshmod.cached_msh("layered_box", directory=session_dir, mesh_size=BOX_H)


@pytest.fixture(scope="session")
def box_mesh(box_msh):
    """The layered-box MeshData on COMM_WORLD. Collective."""
    return meshmod.load(box_msh, MPI.COMM_WORLD)


@pytest.fixture(scope="session")
def box_scene():
    return meshmod.layered_box_scene(mesh_size=BOX_H)


# --- helpers ------------------------------------------------------------------------------------

def taylor(rf, x, dx, eps0, n=5, probe=None):
    """(r0, r1): first- and second-order Taylor remainders for ε = eps0 / 2^k, k < n.
    ``probe(y)`` is called right after each Φ(y) (while rf still caches y)."""
    phi, g = rf.value_and_gradient(x)
    gd = float(g @ dx)
    eps = eps0 / 2.0 ** np.arange(n)
    phis = []
    for e in eps:
        phis.append(rf(x + e * dx))
        if probe is not None:
            probe(x + e * dx)
    r0 = np.abs(np.array(phis) - phi)
    r1 = np.abs(np.array(phis) - phi - eps * gd)
    return r0, r1


def rates(r):
    return np.log2(r[:-1] / r[1:])


def check_rates(r0, r1):
    """Rates ≥ 1.9 over all halvings, and the gradient term resolved: at the smallest ε it
    removes ≥ 95 % of Φ(x + εδ) − Φ(x), so a gradient off by more than a few percent along
    δ would spoil the rates."""
    assert np.min(rates(r1)) >= 1.9, (r1, rates(r1))
    assert r1[-1] <= 0.05 * r0[-1], (r0, r1)



def rel_diff(a, b) -> float:
    """|a - b| / |b| (Frobenius) of two global numpy arrays (not collective)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    nb = np.linalg.norm(b)
    return float(np.linalg.norm(a - b) / (nb if nb > 0 else 1.0))


def vec_rel_diff(x, y) -> float:
    """|x - y| / |y| of two PETSc Vecs with the same layout. Collective."""
    d = x.copy()
    d.axpy(-1.0, y)
    out = d.norm() / y.norm()
    d.destroy()
    return float(out)


def owned_dof_coords(fp) -> np.ndarray:
    """(n_owned_blocks, 3) coordinates of this rank's owned vertices (block dofs)."""
    n = fp.V.dofmap.index_map.size_local
    return fp.V.tabulate_dof_coordinates()[:n, :3]


def match_points(a: np.ndarray, b: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Index array p with b[p] == a (same point sets, any order). Not collective."""
    assert a.shape == b.shape
    key = lambda x: np.lexsort(np.round(x / tol).astype(np.int64).T[::-1])  # noqa: E731
    ia, ib = key(a), key(b)
    p = np.empty(len(a), dtype=np.int64)
    p[ia] = ib
    np.testing.assert_allclose(b[p], a, atol=10 * tol)
    return p


def write_permuted_msh(src: Path, dst: Path, seed: int = 0) -> Path:
    """Copy of a .msh file with its node tags randomly permuted (same geometry and elements).

    Runs gmsh on rank 0 of COMM_WORLD; collective (barrier).
    """
    import gmsh  # noqa: PLC0415

    comm = MPI.COMM_WORLD
    if comm.rank == 0:
        gmsh.initialize()
        gmsh.option.setNumber("General.Terminal", 0)
        try:
            gmsh.open(str(src))
            ents = gmsh.model.getEntities()
            nodes = {e: gmsh.model.mesh.getNodes(*e, includeBoundary=False,
                                                 returnParametricCoord=False)[:2] for e in ents}
            elems = {e: gmsh.model.mesh.getElements(*e) for e in ents}
            groups = [(d, t, gmsh.model.getPhysicalName(d, t),
                       list(gmsh.model.getEntitiesForPhysicalGroup(d, t)))
                      for d, t in gmsh.model.getPhysicalGroups()]
            all_tags = np.concatenate([np.asarray(n[0]) for n in nodes.values()])
            ntot = int(all_tags.max())
            assert len(all_tags) == ntot  # contiguous 1..N
            perm = np.zeros(ntot + 1, dtype=np.int64)
            perm[1:] = np.random.default_rng(seed).permutation(ntot) + 1
            gmsh.model.add("permuted")
            for e in sorted(ents):
                gmsh.model.addDiscreteEntity(*e)
            for e in sorted(ents):
                tags, xyz = nodes[e]
                if len(tags):
                    gmsh.model.mesh.addNodes(*e, perm[np.asarray(tags, dtype=np.int64)].tolist(),
                                             list(xyz))
            for e in sorted(ents):
                types, etags, enodes = elems[e]
                if len(types):
                    gmsh.model.mesh.addElements(
                        *e, list(types), [list(t) for t in etags],
                        [perm[np.asarray(n, dtype=np.int64)].tolist() for n in enodes])
            for d, t, name, members in groups:
                gmsh.model.addPhysicalGroup(d, members, t)
                if name:
                    gmsh.model.setPhysicalName(d, t, name)
            gmsh.option.setNumber("Mesh.MshFileVersion", 4.1)
            gmsh.write(str(dst))
        finally:
            gmsh.finalize()
    comm.Barrier()
    return dst


# --- formerly known package bugs -----------------------------------------------------------------

# solve_prescribed passed a non-ghosted right-hand side to apply_lifting (heap corruption on
# more than one rank); fixed in commit e366738. tests/test_estimate.py still imports these
# names, so they stay, as a no-op decorator, until that file drops them.


# --- child MPI jobs -----------------------------------------------------------------------------

def mpi_launcher() -> list[str] | None:
    """The launcher matching this Python's MPI library (see PLATFORM.md), or None."""
    import sys  # noqa: PLC0415

    lib = MPI.Get_library_version()
    venv = Path(sys.executable).parent / "mpiexec"
    if "Open MPI" in lib:
        exe = shutil.which("mpirun.openmpi") or "/usr/bin/mpirun"
        if not Path(exe).is_file():
            return None
        cmd = [exe, "--oversubscribe"]
        if os.geteuid() == 0:
            cmd.append("--allow-run-as-root")
        return cmd
    if venv.is_file():
        return [str(venv)]
    return None


def clean_mpi_env() -> dict[str, str]:
    """os.environ without the variables of this (singleton) MPI process, with one BLAS
    thread per rank (as scripts/run-tests.sh launches ranks: two ranks on two cores must
    not start two OpenBLAS threads each)."""
    drop = ("OMPI_", "PMIX_", "PMI_", "MPIR_", "HYDRA_", "OPAL_", "PRTE_")
    env = {k: v for k, v in os.environ.items() if not k.startswith(drop)}
    env.setdefault("OPENBLAS_NUM_THREADS", "1")
    env.setdefault("OMP_NUM_THREADS", "1")
    return env
