"""The package's errors: catch :class:`FemregError` to catch them all."""

from __future__ import annotations

__all__ = ["FemregError", "ImageError", "LockingWarning", "NewtonError", "SceneError", "LoadError",
           "SegmentationError", "SolverError", "TargetError"]


class FemregError(Exception):
    """Base class of every error raised by femreg_fenicsx."""


class SceneError(FemregError, ValueError):
    """A scene (file or object) is invalid. The message names the entry and what was expected."""


class LoadError(FemregError, ValueError):
    """A load cannot be applied (e.g. forces with a net force or moment on a floating body)."""


class SolverError(FemregError, RuntimeError):
    """A linear solve or factorization failed or is not trustworthy."""


class NewtonError(SolverError):
    """Newton did not converge, or a cell inverted (det F ≤ 0): where, when, and how far."""


class TargetError(FemregError, ValueError):
    """A target surface is invalid (open, degenerate, or matching no moving surface)."""


class ImageError(FemregError, ValueError):
    """An image (file or array) is unusable: unreadable, wrong frame, spacing or units."""


class SegmentationError(ImageError):
    """A segmentation (label image or organ surfaces) is unusable: the message names the file
    and the label (missing, empty, in pieces, overlapping, not watertight, off by 10x)."""


class LockingWarning(UserWarning):
    """A discretization that locks (P1 tetrahedra) on nearly incompressible subdomains."""
