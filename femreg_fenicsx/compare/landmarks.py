"""Landmark errors like the paper's Table 2, and bright-spot (calcification) centroids.

Landmarks are points inside the prostate (calcifications) known on both days, world frame, cm.
A method predicts each landmark's treatment-day position from its planning-day position
(``Registration.map_points``, our FEM displacement, or the planning position itself for the
"identity" row: bones aligned, no deformation); the error is the Euclidean distance to the true
treatment-day position.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from scipy import ndimage

from femreg_fenicsx.compare import _sitk, index_to_physical, physical_to_index
from femreg_fenicsx.exceptions import ImageError


def landmark_errors(methods: Mapping[str, np.ndarray], truth, names: Sequence[str]) -> list[dict]:
    """Distance (cm) between each method's predicted and the true treatment-day landmarks.

    Args:
        methods: method name → (n, 3) predicted treatment-day positions (cm, world frame), in
            the order of ``names``; include ``"identity"`` → the planning-day positions for the
            rigid (bones aligned) row.
        truth: (n, 3) true treatment-day positions (cm).
        names: the n landmark names.

    Returns:
        One row per method, in the mapping's order: ``{"method", "landmarks" (names),
        "errors" (n floats, cm), "average" (mean, cm), "max" (cm)}``.

    Raises:
        ValueError: shapes that do not match ``names``.
    """
    T = np.asarray(truth, dtype=float).reshape(-1, 3) if np.size(truth) else np.zeros((0, 3))
    names = [str(n) for n in names]
    if len(names) != len(T) or not names:
        raise ValueError(f"{len(names)} landmark names for {len(T)} true positions "
                         "(at least one landmark expected)")
    rows = []
    for method, pred in methods.items():
        P = np.asarray(pred, dtype=float)
        if P.shape != T.shape:
            raise ValueError(f"method {method!r}: predicted positions of shape {P.shape}, "
                             f"expected {T.shape} (one row per landmark {names})")
        err = np.linalg.norm(P - T, axis=1)
        rows.append({"method": str(method), "landmarks": list(names),
                     "errors": err.tolist(), "average": float(err.mean()),
                     "max": float(err.max())})
    return rows


def landmark_table_markdown(rows: Sequence[dict], seconds: Mapping[str, float | None] | None = None,
                            *, digits: int = 4, layout: str = "landmark_rows") -> str:
    """One markdown table of landmark errors like the paper's Table 2, with wall times.

    Not collective (pure Python).

    Args:
        rows: from :func:`landmark_errors` (all over the same landmarks), in the column order
            wanted (e.g. identity, ours, demons, bspline).
        seconds: method name → wall time (s); a method absent or None shows "–".
        digits: decimals of the distances.
        layout: ``"landmark_rows"`` (default): a row per landmark, then "Average" and
            "Time (s)" rows, a column per method; ``"method_rows"``: the paper's orientation, a
            row per method and columns per landmark, "Average (cm)" and "Time (s)".

    Returns:
        The table (GitHub markdown), ending with a newline.

    Raises:
        ValueError: no rows, rows over different landmarks, or an unknown layout.
    """
    if layout not in ("landmark_rows", "method_rows"):
        raise ValueError(f"layout must be 'landmark_rows' or 'method_rows', got {layout!r}")
    if not rows:
        raise ValueError("no rows to tabulate")
    names = list(rows[0]["landmarks"])
    for r in rows:
        if list(r["landmarks"]) != names:
            raise ValueError(f"row {r['method']!r} has landmarks {r['landmarks']}, expected "
                             f"{names}")
    seconds = dict(seconds or {})

    def t_str(method):
        t = seconds.get(method)
        return "–" if t is None else f"{float(t):.1f}"

    def line(cells):
        return "| " + " | ".join(str(c) for c in cells) + " |"

    if layout == "method_rows":
        head = ["Method", *[f"{n} (cm)" for n in names], "Average (cm)", "Time (s)"]
        body = [[r["method"], *[f"{e:.{digits}f}" for e in r["errors"]],
                 f"{r['average']:.{digits}f}", t_str(r["method"])] for r in rows]
    else:
        head = ["Landmark (error, cm)", *[r["method"] for r in rows]]
        body = [[n, *[f"{r['errors'][i]:.{digits}f}" for r in rows]]
                for i, n in enumerate(names)]
        body.append(["Average", *[f"{r['average']:.{digits}f}" for r in rows]])
        body.append(["Time (s)", *[t_str(r["method"]) for r in rows]])
    lines = [line(head), "|" + "---|" * len(head), *(line(b) for b in body)]
    return "\n".join(lines) + "\n"


def landmark_centroid(image, center, radius: float, *, background: float | None = None,
                      threshold_sigmas: float = 3.0, iterations: int = 5,
                      tolerance: float = 1e-4) -> np.ndarray:
    """Intensity-weighted centroid (cm, world frame) of a bright spot near ``center``.

    Not collective (numpy/SciPy on one process).

    The background b and its spread σ (1.4826 × median absolute deviation: the tissue's
    texture and noise) come from the shell radius < r <= 1.5 radius around the first guess.
    Within the ball of ``radius`` around the current centre, the spot is the connected set of
    voxels brighter than b + ``threshold_sigmas`` σ that holds the brightest voxel, grown by
    one voxel for the partial-volume rim; its centroid with weights max(I - b, 0) is the
    estimate. Texture elsewhere in the ball therefore does not pull the centroid towards the
    guess. The ball is re-centred on the estimate and the step repeated (up to
    ``iterations`` times, until it moves less than ``tolerance``).

    Args:
        image: 3D scalar SimpleITK image (cm, any direction).
        center: (3,) first guess of the spot's centre (cm, world frame), within ``radius``
            of it.
        radius: search radius (cm): larger than the spot (e.g. its diameter), smaller than
            the distance to the next bright structure.
        background: the intensity around the spot (then σ is still estimated from the
            shell); default the shell's median.
        threshold_sigmas: the spot's voxels are brighter than b + threshold_sigmas σ.
        iterations: re-centring steps (1: one centroid over the ball around ``center``).
        tolerance: stop when the centroid moves less than this (cm).

    Returns:
        (3,) the centroid.

    Raises:
        ImageError: not a 3D scalar image, the ball misses the image, or holds nothing
            brighter than the background.
        ValueError: radius <= 0, threshold_sigmas < 0 or iterations < 1.
    """
    sitk = _sitk()
    if not hasattr(image, "GetDimension") or image.GetDimension() != 3 or \
            image.GetNumberOfComponentsPerPixel() != 1:
        raise ImageError("landmark_centroid: a 3D scalar SimpleITK image is expected")
    c = np.asarray(center, dtype=float).reshape(3)
    if not radius > 0:
        raise ValueError(f"radius must be > 0 cm, got {radius}")
    if threshold_sigmas < 0 or iterations < 1:
        raise ValueError(f"threshold_sigmas must be >= 0 and iterations >= 1, got "
                         f"{threshold_sigmas} and {iterations}")
    spacing = np.asarray(image.GetSpacing(), dtype=float)
    size = np.asarray(image.GetSize())
    arr = sitk.GetArrayViewFromImage(image)  # (z, y, x)

    def block(centre, reach):
        """Values, points and distances to ``centre`` of the sub-block around a ball, 3D."""
        ci = physical_to_index(image, centre[None])[0]
        half = np.ceil(reach / spacing).astype(int) + 1  # rotation-safe: |D^T v| <= |v|
        i0 = np.clip(np.floor(ci).astype(int) - half, 0, size)
        i1 = np.clip(np.ceil(ci).astype(int) + half + 1, 0, size)
        if np.any(i1 <= i0):
            raise ImageError(f"landmark ball at {centre.tolist()} cm (radius {radius}) misses "
                             f"the image (origin {image.GetOrigin()}, size {tuple(size)})")
        vals = np.transpose(np.asarray(arr[i0[2]:i1[2], i0[1]:i1[1], i0[0]:i1[0]],
                                       dtype=float), (2, 1, 0))
        grids = np.meshgrid(*(np.arange(a, b) for a, b in zip(i0, i1)), indexing="ij")
        x = index_to_physical(image, np.stack([g.ravel() for g in grids], axis=1))
        x = x.reshape(vals.shape + (3,))
        return vals, x, np.linalg.norm(x - centre, axis=-1)

    vals, x, r = block(c, 1.5 * radius)
    shell = (r > radius) & (r <= 1.5 * radius)
    if not shell.any():
        raise ImageError(f"landmark ball at {c.tolist()} cm: no voxels around it to estimate "
                         "the background")
    if background is None:
        background = float(np.median(vals[shell]))
    spread = 1.4826 * float(np.median(np.abs(vals[shell] - np.median(vals[shell]))))
    threshold = background + threshold_sigmas * spread
    for _ in range(int(iterations)):
        vals, x, r = block(c, radius)
        ball = r <= radius
        bright = ball & (vals > threshold)
        if not bright.any() or np.max(vals[ball]) <= background:
            raise ImageError(f"landmark ball at {c.tolist()} cm (radius {radius}): nothing "
                             f"brighter than the background {background:.4g} + "
                             f"{threshold_sigmas:g} x {spread:.3g}")
        labels, _ = ndimage.label(bright)
        peak = np.unravel_index(np.argmax(np.where(bright, vals, -np.inf)), vals.shape)
        spot = labels == labels[peak]
        w = np.clip(vals[spot] - background, 0.0, None)
        new = (w[:, None] * x[spot]).sum(axis=0) / w.sum()
        moved = float(np.linalg.norm(new - c))
        c = new
        if moved < tolerance:
            break
    return c
