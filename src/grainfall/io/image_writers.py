"""Writing frames: single images, image sequences, multi-page TIFF and lossless video.

The writing half of the image boundary (:mod:`grainfall.io.images` reads); every name here is also
importable from :mod:`grainfall.io.images`. Writes go to a temporary file that is renamed into
place, so a reader never sees a half-written image.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

__all__ = [
    "TIFF_SUFFIXES",
    "write_image",
    "write_image_sequence",
    "write_multipage_tiff",
    "write_video",
]

TIFF_SUFFIXES = (".tif", ".tiff")


def write_image(path: str | os.PathLike, img: np.ndarray) -> Path:
    """Write one image (gray 2-D or RGB ``(rows, cols, 3)``, uint8 or uint16); format by suffix."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.stem + ".tmp" + p.suffix)
    try:
        if p.suffix.lower() in TIFF_SUFFIXES:
            import tifffile

            tifffile.imwrite(tmp, img)
        else:
            import imageio.v3 as iio

            iio.imwrite(tmp, img)
        os.replace(tmp, p)
    except BaseException:
        tmp.unlink(missing_ok=True)  # no half-written temporary file left behind
        raise
    return p


def write_image_sequence(
    directory: str | os.PathLike,
    frames: Sequence[np.ndarray] | Iterator[np.ndarray],
    fmt: str = "png",
    prefix: str = "frame",
) -> list[Path]:
    """Write frames as ``DIR/prefix_00000.fmt, ...`` (fmt ``png``, ``tif``, ``bmp``)."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    return [write_image(d / f"{prefix}_{k:05d}.{fmt}", f) for k, f in enumerate(frames)]


def write_multipage_tiff(path: str | os.PathLike, frames: Sequence[np.ndarray]) -> Path:
    """Write frames as one multi-page TIFF."""
    import tifffile

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    with tifffile.TiffWriter(p) as tif:
        for f in frames:
            tif.write(np.asarray(f))
    return p


def write_video(
    path: str | os.PathLike,
    frames: Sequence[np.ndarray] | Iterator[np.ndarray],
    fps: float,
    lossless: bool = True,
) -> Path:
    """Write 8-bit gray or RGB frames as an H.264 video (mp4) with imageio-ffmpeg.

    ``lossless=True`` encodes gray frames losslessly (``-qp 0``, gray pixel format) so that CIV
    on the video gives the same result as on the frames; RGB frames use yuv444p at ``-qp 0``.
    Odd frame sizes are padded by one row/column (edge values) for the encoder.
    """
    import imageio_ffmpeg

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    writer = None
    try:
        for f in frames:
            f = np.asarray(f)
            if f.dtype != np.uint8:
                raise ValueError("write_video needs uint8 frames")
            pad = [(0, f.shape[0] % 2), (0, f.shape[1] % 2)] + [(0, 0)] * (f.ndim - 2)
            f = np.pad(f, pad, mode="edge")
            if writer is None:
                rgb = f.ndim == 3
                params = ["-qp", "0"] if lossless else ["-crf", "18"]
                writer = imageio_ffmpeg.write_frames(
                    str(p),
                    size=(f.shape[1], f.shape[0]),
                    fps=fps,
                    pix_fmt_in="rgb24" if rgb else "gray",
                    pix_fmt_out=("yuv444p" if lossless else "yuv420p") if rgb else "gray",
                    codec="libx264",
                    macro_block_size=1,
                    quality=None,
                    output_params=params,
                    ffmpeg_log_level="error",
                )
                writer.send(None)
            writer.send(np.ascontiguousarray(f))
    finally:
        if writer is not None:
            writer.close()
    return p
