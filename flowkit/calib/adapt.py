"""Fit a calibration made at another resolution, or before a crop, to the recording's images.

A dVRK calibration is often made on the full sensor frame (e.g. 1280x1024) while the recording is a crop
of it, a resize of it, or both. ``flowkit extract --calibration-crop X,Y,W,H --calibration-scale S`` says
so: the crop is applied first, in pixels of the calibrated image, then the resize. Pure functions; the
runner calls :func:`fit_calibration` on every episode's calibration before the size check.
"""

from __future__ import annotations

import math

from flowkit.calib.stereo import StereoCalibration, calibration_error, size_mismatch_hint
from flowkit.errors import ConfigError

CropPx = tuple[int, int, int, int]
"""``(x, y, width, height)`` of a crop, pixels of the calibrated image: top-left corner and size."""


def parse_crop(text: str) -> CropPx:
    """``"X,Y,W,H"`` (``--calibration-crop``) as four integers; ``ConfigError`` naming the flag otherwise."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        values = tuple(int(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != 4 or values[0] < 0 or values[1] < 0 or values[2] <= 0 or values[3] <= 0:
        raise ConfigError(
            f"--calibration-crop is {text!r}; give X,Y,W,H in pixels of the calibrated image (the crop's "
            "top-left corner X,Y >= 0 and its size W,H > 0), e.g. --calibration-crop 0,32,1280,960"
        )
    return values  # type: ignore[return-value]


def check_crop_and_scale(crop_px: CropPx | None, scale: float | None) -> None:
    """Raise ``ConfigError`` for a crop that is not four integers (x, y >= 0; w, h > 0) or a scale <= 0."""
    if crop_px is not None:
        ok = len(crop_px) == 4 and all(isinstance(v, int) and not isinstance(v, bool) for v in crop_px)
        if not ok or crop_px[0] < 0 or crop_px[1] < 0 or crop_px[2] <= 0 or crop_px[3] <= 0:
            raise ConfigError(
                f"calibration_crop is {crop_px!r}; give (x, y, width, height) as integers, pixels of the "
                "calibrated image, with x, y >= 0 and width, height > 0"
            )
    if scale is not None and not (isinstance(scale, int | float) and math.isfinite(scale) and scale > 0):
        raise ConfigError(f"calibration_scale is {scale!r}; give a positive factor, e.g. 0.5")


def adapt_calibration(
    calib: StereoCalibration, *, crop_px: CropPx | None = None, scale: float | None = None
) -> StereoCalibration:
    """``calib`` cropped to ``crop_px`` (:meth:`StereoCalibration.cropped`), then resized by ``scale``
    (:meth:`StereoCalibration.scaled_by`); ``calib`` itself when both are None."""
    if crop_px is not None:
        calib = calib.cropped(*crop_px)
    if scale is not None:
        calib = calib.scaled_by(scale)
    return calib


def calibration_size_before(
    image_size: tuple[int, int], *, crop_px: CropPx | None = None, scale: float | None = None
) -> tuple[int, int]:
    """The calibrated image size that :func:`adapt_calibration` turns into ``image_size``, for a file that
    gives none: ``image_size / scale``, and with a crop the smallest image that holds it,
    ``(x + width, y + height)``."""
    w, h = image_size
    if scale is not None:
        w, h = round(w / scale), round(h / scale)
    if crop_px is not None:
        x, y, cw, ch = crop_px
        w, h = x + cw, y + ch
    return (int(w), int(h))


def describe_flags(crop_px: CropPx | None, scale: float | None) -> str:
    """The ``flowkit extract`` flags for ``crop_px`` and ``scale``, e.g. ``--calibration-crop 0,32,1280,960``."""
    flags = []
    if crop_px is not None:
        flags.append("--calibration-crop " + ",".join(str(v) for v in crop_px))
    if scale is not None:
        flags.append(f"--calibration-scale {scale:g}")
    return " ".join(flags)


def fit_calibration(
    calib: StereoCalibration,
    image_size: tuple[int, int],
    *,
    crop_px: CropPx | None = None,
    scale: float | None = None,
    what: str = "video",
) -> StereoCalibration:
    """:func:`adapt_calibration`, then check that the result is ``image_size`` (width, height) px.

    Without a crop or a scale this is ``calib.check_image_size``, whose error suggests the flags that
    would fit. With them, a mismatch names the flags given, the size they produce and the flags that
    would fit the calibration as it is in the file.
    """
    check_crop_and_scale(crop_px, scale)
    w, h = int(image_size[0]), int(image_size[1])
    if crop_px is None and scale is None:
        calib.check_image_size(w, h, what=what)
        return calib
    fitted = adapt_calibration(calib, crop_px=crop_px, scale=scale)
    if fitted.image_size == (w, h):
        return fitted
    fw, fh = fitted.image_size
    hint = size_mismatch_hint(calib.image_size, (w, h))
    raise calibration_error(
        calib.source,
        "image_size",
        f"{what} is {w}x{h} but the {calib.width}x{calib.height} calibration with {describe_flags(crop_px, scale)} "
        f"is {fw}x{fh}",
        (hint if hint else "check the crop and the scale against how the video was made")
        + "; the crop is in pixels of the calibrated image and is applied before the scale",
    )
