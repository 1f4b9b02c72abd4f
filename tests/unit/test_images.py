"""Image input/output for CIV: formats, sequences, videos, and clear errors for bad files."""

from __future__ import annotations

import numpy as np
import pytest
import tifffile

from grainfall.io.images import (
    Camera,
    FrameSequence,
    ImageError,
    frame_pairs,
    open_frames,
    read_image,
    to_float_frame,
    write_image,
    write_image_sequence,
    write_multipage_tiff,
    write_video,
)

RNG = np.random.default_rng(7)


def gray8(shape=(40, 52)):
    return RNG.integers(0, 256, shape).astype(np.uint8)


@pytest.mark.parametrize("suffix", ["png", "bmp", "tif"])
def test_8bit_roundtrip(tmp_path, suffix):
    img = gray8()
    p = write_image(tmp_path / f"a.{suffix}", img)
    out = read_image(p)
    assert out.dtype == np.uint8
    np.testing.assert_array_equal(out, img)


def test_16bit_tiff_and_png(tmp_path):
    img = RNG.integers(0, 65536, (30, 20)).astype(np.uint16)
    for suffix in ("tif", "png"):
        out = read_image(write_image(tmp_path / f"a.{suffix}", img))
        assert out.dtype == np.uint16
        np.testing.assert_array_equal(out, img)
    f = to_float_frame(img)
    assert f.dtype == np.float32 and f.max() <= 255.0
    np.testing.assert_allclose(f, img / 257.0, rtol=1e-6)


def test_multipage_tiff_sequence(tmp_path):
    frames = [gray8((24, 30)) for _ in range(4)]
    p = write_multipage_tiff(tmp_path / "stack.tif", frames)
    seq = FrameSequence([p])
    assert len(seq) == 4 and seq.shape == (24, 30)
    for k in range(4):
        np.testing.assert_array_equal(seq[k], frames[k])
    assert "frame 2" in str(seq.ref(2))


def test_directory_and_pairs(tmp_path):
    frames = [gray8((16, 16)) for _ in range(6)]
    write_image_sequence(tmp_path / "seq", frames, fmt="png")
    seq = open_frames(tmp_path / "seq")
    assert len(seq) == 6
    np.testing.assert_array_equal(seq[5], frames[5])
    assert frame_pairs(6) == [(0, 1), (1, 2), (2, 3), (3, 4), (4, 5)]
    assert frame_pairs(6, stride=2, gap=2) == [(0, 2), (2, 4)]
    assert frame_pairs(6, stride=3, start=1) == [(1, 2), (4, 5)]
    with pytest.raises(ValueError):
        frame_pairs(6, stride=0)


def test_video_roundtrip_lossless(tmp_path):
    frames = [gray8((32, 48)) for _ in range(5)]
    p = write_video(tmp_path / "v.mp4", frames, fps=25.0)
    seq = FrameSequence([p])
    assert len(seq) == 5 and seq.shape == (32, 48)
    # lossless gray H.264: bit-exact frames, random and sequential access
    np.testing.assert_array_equal(seq[3], frames[3])
    np.testing.assert_array_equal(seq[1], frames[1])
    np.testing.assert_array_equal(seq[4], frames[4])
    seq.close()


def test_colour_image_is_refused_with_file_name(tmp_path):
    rgb = RNG.integers(0, 256, (20, 20, 3)).astype(np.uint8)
    p = write_image(tmp_path / "colour.png", rgb)
    with pytest.raises(ImageError, match=r"colour\.png.*3-channel"):
        read_image(p)
    lum = read_image(p, gray="luminance")
    assert lum.shape == (20, 20)
    same = np.repeat(gray8((20, 20))[..., None], 3, axis=2)  # gray stored as RGB is fine
    assert read_image(write_image(tmp_path / "g.png", same)).shape == (20, 20)


def test_corrupt_and_truncated_files(tmp_path):
    bad = tmp_path / "corrupt.png"
    bad.write_bytes(b"not an image at all")
    with pytest.raises(ImageError, match="corrupt.png"):
        read_image(bad)
    good = write_image(tmp_path / "t.tif", gray8((64, 64)))
    trunc = tmp_path / "truncated.tif"
    trunc.write_bytes(good.read_bytes()[:200])
    with pytest.raises(ImageError, match="truncated.tif"):
        read_image(trunc)
    png = write_image(tmp_path / "p.png", gray8((64, 64)))
    tpng = tmp_path / "truncated.png"
    tpng.write_bytes(png.read_bytes()[:-100])
    with pytest.raises(ImageError, match="truncated.png"):
        read_image(tpng)
    with pytest.raises(ImageError, match="missing.png"):
        read_image(tmp_path / "missing.png")
    vid = tmp_path / "bad.mp4"
    vid.write_bytes(b"\x00" * 100)
    with pytest.raises(ImageError, match="bad.mp4"):
        FrameSequence([vid])


def test_mismatched_shape_names_the_file(tmp_path):
    a = write_image(tmp_path / "a.png", gray8((20, 20)))
    b = write_image(tmp_path / "b.png", gray8((20, 22)))
    seq = FrameSequence([a, b])
    seq[0]
    with pytest.raises(ImageError, match=r"b\.png.*differs"):
        seq[1]


def test_wrong_dimensions(tmp_path):
    p = tmp_path / "vol.tif"
    data = RNG.integers(0, 255, (8, 8, 5)).astype(np.uint8)  # five samples per pixel
    tifffile.imwrite(p, data, photometric="minisblack", planarconfig="contig")
    with pytest.raises(ImageError, match="vol.tif"):
        FrameSequence([p])[0]


def test_camera_conversions():
    cam = Camera(1e-4, 1000.0, (100, 50), origin=(0.01, 0.02))
    # pixel centres
    assert cam.x_of_col(0) == pytest.approx(0.01 + 0.5e-4)
    assert cam.y_of_row(99) == pytest.approx(0.02 + 0.5e-4)  # bottom row
    assert cam.y_of_row(0) == pytest.approx(0.02 + 99.5e-4)  # top row
    assert cam.row_of_y(cam.y_of_row(17)) == pytest.approx(17.5)
    assert cam.col_of_x(cam.x_of_col(3)) == pytest.approx(3.5)
    ux, uy = cam.velocity(np.array(2.0), np.array(-1.0))
    assert ux == pytest.approx(-0.1) and uy == pytest.approx(-0.2)
    dr, dc = cam.displacement(ux, uy, 1e-3)
    assert dr == pytest.approx(2.0) and dc == pytest.approx(-1.0)
    full = Camera.covering(0.05, 0.08, 1e-4)
    assert full.shape == (800, 500) and full.origin == (0.0, 0.0)
    paper = Camera.covering(0.05, 0.08, 1e-4, shape=(1024, 512))
    assert paper.origin == pytest.approx((-0.0006, -0.0112))
    with pytest.raises(ValueError):
        Camera(0.0, 1000.0, (10, 10))


def test_corrupt_tiff_in_a_sequence_fails_only_when_read(tmp_path):
    good = write_image(tmp_path / "a.tif", gray8((16, 16)))
    bad = tmp_path / "b.tif"
    bad.write_bytes(b"II*\x00" + b"\xff" * 20)
    seq = FrameSequence([good, bad])
    assert len(seq) == 2
    seq[0]
    with pytest.raises(ImageError, match="b.tif"):
        seq[1]
