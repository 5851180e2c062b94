"""The Fig. 8 overlay: red fixed-day contours and the blue moving organ where they are."""

import femreg_fenicsx  # noqa: F401, I001

import numpy as np
import pytest

from femreg_fenicsx.exceptions import ImageError

sitk = pytest.importorskip("SimpleITK", reason="SimpleITK (FEMREG_IMAGING_PIP) not installed")
mpimg = pytest.importorskip("matplotlib.image")

pytestmark = pytest.mark.serial

H = (0.1, 0.1, 0.3)
ORIGIN = (-3.0, -2.5, -3.0)
N = (60, 50, 20)


def _img(a: np.ndarray):
    im = sitk.GetImageFromArray(np.transpose(a, (2, 1, 0)))
    im.SetSpacing(H)
    im.SetOrigin(ORIGIN)
    return im


def _sphere(c, r) -> np.ndarray:
    axes = [ORIGIN[d] + H[d] * np.arange(N[d]) for d in range(3)]
    x = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    return (np.linalg.norm(x - np.asarray(c), axis=-1) < r).astype(np.uint8)


def _colour_pixels(png):
    a = mpimg.imread(png)
    red = (a[..., 0] > 0.8) & (a[..., 1] < 0.3) & (a[..., 2] < 0.3)
    blue = (a[..., 2] > 0.8) & (a[..., 0] < 0.3)
    return red, blue


def test_overlay_contours(tmp_path):
    from femreg_fenicsx.imaging.overlay import fig8_overlay, label_centroid

    fixed, moving = 2 * _sphere((0.4, 0, 0), 1.0), 2 * _sphere((0, 0, 0), 1.0)
    ct = {k: _img((40 + 10 * v).astype(np.float32)) for k, v in (("f", fixed), ("m", moving))}
    c = label_centroid(_img(fixed), 2)
    assert c == pytest.approx([0.4, 0.0, 0.0], abs=0.02)  # the voxelized sphere's centroid
    # before: the blue (moving) and red (fixed) spheres are 0.4 cm apart; after a perfect
    # registration the blue contour is drawn over the red one
    p = fig8_overlay(tmp_path / "a.png", before=ct["m"], after=ct["f"], fixed_labels=_img(fixed),
                     moving_labels=_img(moving), warped_labels=_img(fixed), organ=2,
                     half_width=2.0)
    red, blue = _colour_pixels(p)
    w = red.shape[1] // 2
    assert red[:, :w].sum() > 100 and blue[:, :w].sum() > 100  # before: both visible
    assert red[:, w:].sum() < 0.2 * red[:, :w].sum()  # after: red hidden under blue
    with pytest.raises(ImageError, match="not on the fixed labels' grid"):
        small = _img(fixed[:-1])
        fig8_overlay(tmp_path / "b.png", before=ct["m"], after=ct["f"], fixed_labels=_img(fixed),
                     moving_labels=small, warped_labels=_img(fixed), organ=2)
    assert not (tmp_path / "b.png").exists()
    with pytest.raises(ImageError, match="label 3 is empty"):
        label_centroid(_img(fixed), 3)
