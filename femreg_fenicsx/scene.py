"""Scenes: what a registration problem is made of, independent of any mesh.

A scene names its subdomains (cell tag, name, Young's modulus E, Poisson ratio ν, whether
E is the fixed reference), its boundaries (facet tag, name, role) and where its mesh comes
from. Roles:

* ``force``: unknown nodal forces act on the vertices of these facets;
* ``fixed``: zero displacement;
* ``free``: neither (traction free).

Any boundary may be a *moving surface* (``moving = true``, the default): its vertices enter
the misfit Φ and need a target surface of the same name.

Scenes are built in Python or read from TOML (format in the README); both validate on
construction and raise :class:`~femreg_fenicsx.exceptions.SceneError` naming the bad entry.
Nothing here is collective.
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
import re
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from femreg_fenicsx.exceptions import SceneError

__all__ = ["Boundary", "ELEMENTS", "LOCKING_NU", "MeshSpec", "Scene", "Subdomain", "ROLES"]

ROLES = ("force", "fixed", "free")
#: Displacement discretizations (see :mod:`femreg_fenicsx.discretization`).
ELEMENTS = ("P1", "P2", "P2-P1")
#: Constitutive laws a scene file can name.
LAWS = ("linear", "saint-venant-kirchhoff", "neo-hookean")
#: Above this Poisson ratio P1 tetrahedra lock (measured on the thick hollow sphere, see
#: the README "Discretizations"): a P1 forward problem warns.
LOCKING_NU = 0.45


def _check_name(where: str, name: Any) -> None:
    if not isinstance(name, str) or not name.strip():
        raise SceneError(f"{where}: name must be a non-empty string, got {name!r}")


def is_real(v: Any) -> bool:
    """A real number, numpy scalars included, not a bool (the validators' notion)."""
    return isinstance(v, numbers.Real) and not isinstance(v, bool | np.bool_)


def is_integer(v: Any) -> bool:
    """An integer, numpy integers included, not a bool."""
    return isinstance(v, numbers.Integral) and not isinstance(v, bool | np.bool_)


def _check_tag(where: str, tag: Any) -> None:
    if not is_integer(tag) or tag < 0:
        raise SceneError(f"{where}: tag must be a non-negative integer, got {tag!r}")


def _finite(where: str, key: str, val: Any) -> float:
    """``val`` as a Python float if it is a finite real number (numpy scalars included)."""
    if not is_real(val) or not math.isfinite(val):
        raise SceneError(f"{where}: {key} must be a finite number, got {val!r}")
    return float(val)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Subdomain:
    """A region of constant material: cells tagged ``tag`` in the mesh.

    Args:
        tag: Cell tag (gmsh physical volume).
        name: Unique name (e.g. ``"prostate"``).
        E: Young's modulus (> 0). For the reference subdomain this value is held fixed;
            for the others it is the initial guess of estimation.
        nu: Poisson ratio in (-1, 0.5).
        reference: Whether E is the fixed reference (only ratios of E are identifiable).
    """

    tag: int
    name: str
    E: float
    nu: float
    reference: bool = False

    def __post_init__(self) -> None:
        where = f"subdomain {self.name!r} (tag {self.tag})"
        _check_name(f"subdomain (tag {self.tag})", self.name)
        _check_tag(where, self.tag)
        object.__setattr__(self, "tag", int(self.tag))
        for key in ("E", "nu"):  # numpy scalars are numbers too: stored as Python floats
            object.__setattr__(self, key, _finite(where, key, getattr(self, key)))
        if not self.E > 0:
            raise SceneError(f"{where}: E = {self.E} must be > 0")
        if not -1.0 < self.nu < 0.5:
            raise SceneError(f"{where}: nu = {self.nu} is outside (-1, 0.5)")
        if not isinstance(self.reference, bool):
            raise SceneError(f"{where}: reference must be true or false, got {self.reference!r}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class Boundary:
    """A tagged surface of the mesh (exterior facets, or an interface between subdomains).

    Args:
        tag: Facet tag (gmsh physical surface).
        name: Unique name; a target surface is matched to it by this name.
        role: ``"force"``, ``"fixed"`` or ``"free"``.
        moving: Whether its vertices enter the misfit (needs a target).
    """

    tag: int
    name: str
    role: str = "free"
    moving: bool = True

    def __post_init__(self) -> None:
        where = f"boundary {self.name!r} (tag {self.tag})"
        _check_name(f"boundary (tag {self.tag})", self.name)
        _check_tag(where, self.tag)
        object.__setattr__(self, "tag", int(self.tag))
        if self.role not in ROLES:
            raise SceneError(f"{where}: role = {self.role!r}, expected one of {ROLES}")
        if not isinstance(self.moving, bool):
            raise SceneError(f"{where}: moving must be true or false, got {self.moving!r}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class MeshSpec:
    """Where a scene's mesh comes from: a gmsh ``.msh`` file, or a named builder.

    Args:
        file: Path of a ``.msh`` file with physical groups (relative to the scene file).
        builder: Name of a builder in :data:`femreg_fenicsx.mesh.BUILDERS`.
        params: Keyword arguments of the builder.
    """

    file: str | None = None
    builder: str | None = None
    params: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        if (self.file is None) == (self.builder is None):
            raise SceneError(
                f"mesh: give exactly one of 'file' or 'builder', got file={self.file!r}, "
                f"builder={self.builder!r}")
        if self.file is not None and not str(self.file).endswith(".msh"):
            raise SceneError(f"mesh: file = {self.file!r}, expected a gmsh '.msh' file")
        if self.builder is not None:
            from femreg_fenicsx.mesh import BUILDERS  # noqa: PLC0415  (mesh imports dolfinx)

            if self.builder not in BUILDERS:
                raise SceneError(f"mesh: builder = {self.builder!r}, expected one of {sorted(BUILDERS)}")
        if not isinstance(self.params, Mapping):
            raise SceneError(f"mesh: params must be a table, got {self.params!r}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class Scene:
    """Subdomains, boundaries and mesh source of a registration problem.

    Args:
        name: Name of the scene.
        subdomains: At least one; tags and names unique; exactly one ``reference``.
        boundaries: Tags and names unique (a tag may not be listed twice, so a boundary
            cannot be both ``fixed`` and ``force``).
        mesh: Mesh source.
        base_dir: Directory that relative mesh paths are resolved against.
        discretization: Displacement discretization, one of :data:`ELEMENTS`: ``"P1"``
            (default, the paper's), ``"P2"``, or ``"P2-P1"`` (mixed u–p, locking-free for
            nearly incompressible subdomains).
        law: ``"linear"`` (default: small-strain isotropic elasticity), or a hyperelastic
            strain energy of :data:`LAWS`: ``"saint-venant-kirchhoff"``, ``"neo-hookean"``
            (Newton; see :mod:`femreg_fenicsx.nonlinear`).
        labels: For a scene made from a label image (``femreg scene-from-labels``): the
            label value of each named region of that image (name → positive integer), so
            that the other day's label image can be read with the same map. Empty otherwise.
    """

    name: str
    subdomains: tuple[Subdomain, ...]
    boundaries: tuple[Boundary, ...]
    mesh: MeshSpec
    base_dir: Path = Path(".")
    discretization: str = "P1"
    law: str = "linear"
    labels: Mapping[str, int] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "subdomains", tuple(self.subdomains))
        object.__setattr__(self, "labels", _check_labels(self.labels))
        object.__setattr__(self, "boundaries", tuple(self.boundaries))
        object.__setattr__(self, "base_dir", Path(self.base_dir))
        _check_name("scene", self.name)
        if not self.subdomains:
            raise SceneError(f"scene {self.name!r}: needs at least one subdomain")
        for kind, items in (("subdomain", self.subdomains), ("boundary", self.boundaries)):
            for attr in ("tag", "name"):
                seen: dict[Any, Any] = {}
                for item in items:
                    key = getattr(item, attr)
                    if key in seen:
                        extra = ""
                        if kind == "boundary" and attr == "tag":
                            extra = f" (as {seen[key].role!r} and {item.role!r})"
                        raise SceneError(
                            f"scene {self.name!r}: {kind} {attr} {key!r} is listed twice{extra}")
                    seen[key] = item
        if self.discretization not in ELEMENTS:
            raise SceneError(f"scene {self.name!r}: discretization = {self.discretization!r}, "
                             f"expected one of {list(ELEMENTS)}")
        if self.law not in LAWS:
            raise SceneError(f"scene {self.name!r}: law = {self.law!r}, expected one of "
                             f"{list(LAWS)}")
        refs = [s.name for s in self.subdomains if s.reference]
        if len(refs) != 1:
            raise SceneError(
                f"scene {self.name!r}: exactly one subdomain must have reference = true "
                f"(its E is held fixed), got {refs or 'none'}")

    # --- queries ------------------------------------------------------------------------------
    @property
    def reference(self) -> Subdomain:
        """The subdomain whose E is held fixed."""
        return next(s for s in self.subdomains if s.reference)

    @property
    def free_subdomains(self) -> tuple[Subdomain, ...]:
        """Subdomains whose E is a control of estimation, in scene order."""
        return tuple(s for s in self.subdomains if not s.reference)

    def boundaries_with(self, role: str) -> tuple[Boundary, ...]:
        """Boundaries of a given role."""
        if role not in ROLES:
            raise SceneError(f"role = {role!r}, expected one of {ROLES}")
        return tuple(b for b in self.boundaries if b.role == role)

    @property
    def moving_boundaries(self) -> tuple[Boundary, ...]:
        """Boundaries that enter the misfit."""
        return tuple(b for b in self.boundaries if b.moving)

    def boundary(self, name: str) -> Boundary:
        """The boundary called ``name``."""
        for b in self.boundaries:
            if b.name == name:
                return b
        raise SceneError(f"scene {self.name!r}: no boundary named {name!r}; "
                         f"have {[b.name for b in self.boundaries]}")

    def subdomain(self, name: str) -> Subdomain:
        """The subdomain called ``name``."""
        for s in self.subdomains:
            if s.name == name:
                return s
        raise SceneError(f"scene {self.name!r}: no subdomain named {name!r}; "
                         f"have {[s.name for s in self.subdomains]}")

    def locking_subdomains(self, discretization: str | None = None) -> list[str]:
        """Subdomains whose ν exceeds :data:`LOCKING_NU` when the displacement is P1 (which
        locks there); empty for the other discretizations."""
        kind = self.discretization if discretization is None else discretization
        if kind != "P1":
            return []
        return [s.name for s in self.subdomains if s.nu > LOCKING_NU]

    @property
    def is_floating(self) -> bool:
        """True when no boundary is fixed: K is singular (six rigid-body modes)."""
        return not self.boundaries_with("fixed")

    def with_E(self, E: Mapping[str, float]) -> Scene:
        """A copy with some subdomains' E replaced (name → value)."""
        unknown = set(E) - {s.name for s in self.subdomains}
        if unknown:
            raise SceneError(f"scene {self.name!r}: unknown subdomains {sorted(unknown)} in E")
        subs = tuple(dataclasses.replace(s, E=float(E.get(s.name, s.E))) for s in self.subdomains)
        return dataclasses.replace(self, subdomains=subs)

    def replace(self, **changes: Any) -> Scene:
        """A validated copy with fields replaced."""
        return dataclasses.replace(self, **changes)

    def mesh_path(self) -> Path | None:
        """Absolute path of the mesh file, if the mesh comes from a file."""
        if self.mesh.file is None:
            return None
        p = Path(self.mesh.file)
        return p if p.is_absolute() else (self.base_dir / p).resolve()

    # --- TOML ---------------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, base_dir: Path | str = ".",
                  source: str = "scene") -> Scene:
        """Build and validate a scene from the TOML layout (see the README)."""
        try:
            return _from_dict(cls, data, Path(base_dir))
        except SceneError as err:
            raise SceneError(f"{source}: {err}") from None

    @classmethod
    def from_toml(cls, path: Path | str) -> Scene:
        """Read and validate a scene file."""
        path = Path(path)
        if not path.is_file():
            raise SceneError(f"scene file {str(path)!r} does not exist")
        try:
            data = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as err:
            raise SceneError(f"{path}: not valid TOML: {err}") from None
        return cls.from_dict(data, base_dir=path.parent.resolve(), source=str(path))

    def to_dict(self) -> dict[str, Any]:
        """The TOML layout as a dict."""
        mesh: dict[str, Any] = {}
        if self.mesh.file is not None:
            mesh["file"] = str(self.mesh.file)
        else:
            mesh["builder"] = self.mesh.builder
            if self.mesh.params:
                mesh["params"] = dict(self.mesh.params)
        out: dict[str, Any] = {"name": self.name}
        if self.discretization != "P1":
            out["discretization"] = self.discretization
        if self.law != "linear":
            out["law"] = self.law
        if self.labels:
            out["labels"] = dict(self.labels)
        out.update({
            "mesh": mesh,
            "subdomain": [dataclasses.asdict(s) for s in self.subdomains],
            "boundary": [dataclasses.asdict(b) for b in self.boundaries],
        })
        return out

    def to_toml(self, path: Path | str | None = None) -> str:
        """The scene as TOML text; also written to ``path`` if given."""
        text = _dump_toml(self.to_dict())
        if path is not None:
            Path(path).write_text(text)
        return text


_SUB_KEYS = {f.name for f in dataclasses.fields(Subdomain)}
_BND_KEYS = {f.name for f in dataclasses.fields(Boundary)}
_MESH_KEYS = {"file", "builder", "params"}
_TOP_KEYS = {"name", "mesh", "subdomain", "boundary", "discretization", "law", "labels"}


def _check_labels(labels: Any) -> dict[str, int]:
    """A scene's label map: names to distinct positive integers."""
    if not isinstance(labels, Mapping):
        raise SceneError(f"labels must be a table of name = value, got {labels!r}")
    out: dict[str, int] = {}
    for name, value in labels.items():
        _check_name("labels", name)
        if not is_integer(value) or int(value) <= 0:
            raise SceneError(f"labels: {name} = {value!r}, expected a positive integer label value")
        if int(value) in out.values():
            raise SceneError(f"labels: value {int(value)} is given to more than one name")
        out[name] = int(value)
    return out


def _check_keys(where: str, got: Iterable[str], allowed: set[str]) -> None:
    extra = sorted(set(got) - allowed)
    if extra:
        raise SceneError(f"{where}: unknown keys {extra}, expected some of {sorted(allowed)}")


def _from_dict(cls: type[Scene], data: Mapping[str, Any], base_dir: Path) -> Scene:
    _check_keys("top level", data, _TOP_KEYS)
    for key in ("name", "mesh", "subdomain"):
        if key not in data:
            raise SceneError(f"missing required key {key!r}")
    if not isinstance(data["mesh"], Mapping):
        raise SceneError("mesh must be a table")
    _check_keys("mesh", data["mesh"], _MESH_KEYS)
    mesh = MeshSpec(**data["mesh"])
    subs = []
    for i, entry in enumerate(data["subdomain"]):
        where = f"subdomain[{i}]"
        if not isinstance(entry, Mapping):
            raise SceneError(f"{where} must be a table")
        _check_keys(where, entry, _SUB_KEYS)
        missing = sorted({"tag", "name", "E", "nu"} - set(entry))
        if missing:
            raise SceneError(f"{where}: missing keys {missing}")
        try:
            subs.append(Subdomain(**entry))
        except SceneError as err:
            raise SceneError(f"{where}: {err}") from None
    bnds = []
    for i, entry in enumerate(data.get("boundary", [])):
        where = f"boundary[{i}]"
        if not isinstance(entry, Mapping):
            raise SceneError(f"{where} must be a table")
        _check_keys(where, entry, _BND_KEYS)
        missing = sorted({"tag", "name"} - set(entry))
        if missing:
            raise SceneError(f"{where}: missing keys {missing}")
        try:
            bnds.append(Boundary(**entry))
        except SceneError as err:
            raise SceneError(f"{where}: {err}") from None
    return cls(name=data["name"], subdomains=tuple(subs), boundaries=tuple(bnds), mesh=mesh,
               base_dir=base_dir, discretization=data.get("discretization", "P1"),
               law=data.get("law", "linear"), labels=data.get("labels", {}))


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string (escapes \n, \t, ...)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise SceneError(f"cannot write {v!r} to TOML")


def _dump_toml(d: Mapping[str, Any]) -> str:
    """Writer for the scene layout (scalars, one level of tables, arrays of tables)."""
    lines = [f"name = {_toml_value(d['name'])}"]
    for key in ("discretization", "law"):
        if key in d:
            lines.append(f"{key} = {_toml_value(d[key])}")
    lines += ["", "[mesh]"]
    mesh = d["mesh"]
    for k, v in mesh.items():
        if k != "params":
            lines.append(f"{k} = {_toml_value(v)}")
    if mesh.get("params"):
        lines += ["", "[mesh.params]"]
        lines += [f"{k} = {_toml_value(v)}" for k, v in mesh["params"].items()]
    if d.get("labels"):
        lines += ["", "[labels]"]
        lines += [f"{k if re.fullmatch(r'[A-Za-z0-9_-]+', k) else json.dumps(k)} = "
                  f"{_toml_value(v)}" for k, v in d["labels"].items()]
    for table in ("subdomain", "boundary"):
        for entry in d[table]:
            lines += ["", f"[[{table}]]"]
            lines += [f"{k} = {_toml_value(v)}" for k, v in entry.items()]
    return "\n".join(lines) + "\n"
