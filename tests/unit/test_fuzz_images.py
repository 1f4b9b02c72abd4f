"""Fuzzing the image readers and ``grainfall civ`` (Hypothesis, issue 15).

Over image files (PNG, BMP, TIFF incl. multi-page, videos) of random sizes (0 and 1 pixel
included, frames of different sizes in one sequence), dtypes (uint8, uint16, int16, float32 with
NaN and inf), colour, truncated or overwritten bytes, the only outcomes allowed are a valid 2-D
frame or an :class:`ImageError` (a :class:`GrainfallError`) naming the file; ``grainfall civ``
on them ends with results or one error line, and a re-run gives the same answer.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from grainfall.errors import GrainfallError
from grainfall.io.images import (
    ImageError,
    open_frames,
    read_image,
    write_image,
    write_multipage_tiff,
    write_video,
)

pytestmark = pytest.mark.filterwarnings("ignore:.*writing zero-size array:UserWarning")

FUZZ = settings(
    max_examples=80,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)

# what each writer can write: dtypes, smallest side, channel counts (None = gray 2-D)
FORMATS = {
    "png": (["uint8", "uint16"], 1, [None, None, 3, 4]),
    "bmp": (["uint8"], 1, [None, None, 3]),
    "tif": (["uint8", "uint16", "int16", "float32"], 0, [None, None, None, 3]),
}
MUTATIONS = ["none", "none", "truncate", "flip", "random", "empty"]


@st.composite
def pixels(draw, fmt: str, side: tuple[int, int] = (0, 24)) -> np.ndarray:
    """A random image array that ``fmt``'s writer accepts."""
    dtypes, smallest, channels = FORMATS[fmt]
    dtype = np.dtype(draw(st.sampled_from(dtypes)))
    rows = draw(st.integers(max(smallest, side[0]), side[1]))
    cols = draw(st.integers(max(smallest, side[0]), side[1]))
    chans = draw(st.sampled_from(channels)) if dtype == np.uint8 else None  # 8-bit colour only
    shape = (rows, cols) if chans is None else (rows, cols, chans)
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    if dtype.kind == "f":
        a = (rng.normal(100.0, 50.0, shape)).astype(dtype)
        if a.size and draw(st.booleans()):
            a.flat[draw(st.integers(0, a.size - 1))] = draw(st.sampled_from([np.nan, np.inf]))
    else:
        info = np.iinfo(dtype)
        a = rng.integers(max(info.min, -1000), info.max, shape, endpoint=True).astype(dtype)
    if chans is not None and draw(st.booleans()):
        a[..., 1:3] = a[..., :1]  # a gray image stored as colour: accepted
    return a


@st.composite
def damage(draw) -> tuple[str, float, int]:
    return (
        draw(st.sampled_from(MUTATIONS)),
        draw(st.floats(0.0, 1.0)),
        draw(st.integers(0, 2**16)),
    )


def apply_damage(path: Path, how: tuple[str, float, int]) -> None:
    """Truncate, flip bytes of, overwrite with random bytes or empty ``path``."""
    kind, frac, seed = how
    data = path.read_bytes()
    rng = np.random.default_rng(seed)
    if kind == "truncate":
        data = data[: int(len(data) * frac)]
    elif kind == "flip" and data:
        buf = bytearray(data)
        for _ in range(1 + int(8 * frac)):
            buf[int(rng.integers(len(buf)))] ^= 0xFF
        data = bytes(buf)
    elif kind == "random":
        data = rng.bytes(int(400 * frac))
    elif kind == "empty":
        data = b""
    path.write_bytes(data)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz-images")


def fresh_dir(root: Path) -> Path:
    return Path(tempfile.mkdtemp(dir=root))


def expected_error(a: np.ndarray) -> str | None:
    """What a reader must say about an undamaged array, or None if it must read it back."""
    if a.ndim == 3 and not np.all(a[..., :1] == a[..., 1:3]):
        return "colour"
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        return "NaN"
    if min(a.shape[:2]) < 1:
        return "empty"
    return None


def read_all(path: Path) -> list[np.ndarray]:
    """Every frame of ``path`` through :func:`open_frames` (a sequence of one file)."""
    with open_frames([path]) as seq:
        return [seq[k] for k in range(len(seq))]


def check_frame(frame: np.ndarray) -> None:
    assert isinstance(frame, np.ndarray) and frame.ndim == 2 and min(frame.shape) >= 1
    assert frame.dtype.kind in "uif"
    if frame.dtype.kind == "f":
        assert np.all(np.isfinite(frame))


def check_error(err: BaseException, *names: str) -> None:
    assert isinstance(err, ImageError) and isinstance(err, GrainfallError)
    assert any(n in str(err) for n in names), (names, str(err))
    assert "\n" not in str(err)


@FUZZ
@given(
    fmt=st.sampled_from(sorted(FORMATS)).flatmap(lambda f: st.tuples(st.just(f), pixels(f))),
    how=damage(),
)
def test_single_image_files(root, fmt, how):
    fmt, a = fmt
    path = fresh_dir(root) / f"frame.{fmt}"
    write_image(path, a)
    apply_damage(path, how)
    for reader in (read_image, lambda p: read_all(p)[0]):
        try:
            frame = reader(path)
        except ImageError as err:
            check_error(err, str(path))
            if how[0] == "none":
                reason = expected_error(a)
                assert reason is not None, str(err)
                assert reason in str(err), (reason, str(err))
            event(f"{fmt}: ImageError")
            continue
        check_frame(frame)
        event(f"{fmt}: frame")
        if how[0] == "none":
            assert expected_error(a) is None
            np.testing.assert_array_equal(frame, a if a.ndim == 2 else a[..., 0])


@st.composite
def sequences(draw) -> list[tuple[str, np.ndarray, tuple]]:
    n = draw(st.integers(2, 4))
    same = draw(st.booleans())
    fmt0 = draw(st.sampled_from(sorted(FORMATS)))
    first = draw(pixels(fmt0, side=(1, 12)))
    out = [(fmt0, first, ("none", 0.0, 0))]
    for _ in range(n - 1):
        fmt = draw(st.sampled_from(sorted(FORMATS)))
        a = draw(pixels(fmt, side=(1, 12)))
        if same and fmt in ("tif", "png") and first.ndim == 2:
            a = np.resize(a, first.shape[:2]).astype(a.dtype)  # same size, different pixels
        out.append((fmt, a, draw(damage())))
    return out


@FUZZ
@given(sequences())
def test_sequences_of_files(root, frames):
    d = fresh_dir(root)
    paths = []
    for k, (fmt, a, how) in enumerate(frames):
        p = write_image(d / f"img_{k}.{fmt}", a)
        apply_damage(p, how)
        paths.append(p)
    with open_frames(d) as seq:  # a directory: its image files, sorted
        assert [Path(seq.ref(k).path).name for k in range(len(seq))] == [p.name for p in paths]
        shape = None
        for k in range(len(seq)):
            try:
                frame = seq[k]
            except ImageError as err:
                check_error(err, paths[k].name)
                event("frame refused")
                continue
            check_frame(frame)
            shape = shape or frame.shape
            assert frame.shape == shape  # a frame of another size is refused, naming its file
            event("frame read")


@FUZZ
@given(
    st.lists(pixels("tif", side=(0, 10)), min_size=1, max_size=4),
    st.booleans(),
    damage(),
)
def test_multipage_tiff(root, pages, same_size, how):
    if same_size:  # one page size (and dtype) for the whole stack
        pages = [np.roll(pages[0], k) for k in range(len(pages))]
    path = write_multipage_tiff(fresh_dir(root) / "stack.tif", pages)
    apply_damage(path, how)
    try:
        frames = read_all(path)
    except ImageError as err:
        check_error(err, str(path))
        event("refused")
        return
    for f in frames:
        check_frame(f)
    assert len({f.shape for f in frames}) == 1
    event("read")


@settings(FUZZ, max_examples=8)
@given(
    n=st.integers(1, 4),
    rows=st.integers(1, 20),
    cols=st.integers(1, 20),
    how=damage(),
    suffix=st.sampled_from([".mp4", ".avi"]),
)
def test_videos(root, n, rows, cols, how, suffix):
    rng = np.random.default_rng(n * 1000 + rows * 10 + cols)
    frames = [rng.integers(0, 255, (rows, cols), dtype=np.uint8) for _ in range(n)]
    path = fresh_dir(root) / f"movie{suffix}"
    if suffix == ".mp4":
        write_video(path, frames, fps=10.0)
    else:  # not a video at all: random bytes with a video extension
        path.write_bytes(rng.bytes(64))
    apply_damage(path, how)
    try:
        got = read_all(path)
    except ImageError as err:
        check_error(err, str(path))
        event("refused")
        return
    for f in got:
        check_frame(f)
    event("read")


# grainfall civ on such frames ------------------------------------------------------------------
@st.composite
def civ_inputs(draw) -> list[tuple[str, np.ndarray, tuple]]:
    n = draw(st.integers(2, 3))
    if draw(st.booleans()):  # clean frames of one size and format: CIV must run
        fmt = draw(st.sampled_from(["png", "tif", "bmp"]))
        rng = np.random.default_rng(draw(st.integers(0, 2**16)))
        shape = (draw(st.integers(12, 30)), draw(st.integers(12, 30)))
        base = rng.integers(0, 255, (shape[0] + 8, shape[1] + 8), dtype=np.uint8)
        moved = [base[k : k + shape[0], 2 : 2 + shape[1]] for k in range(n)]  # 1 px per frame
        return [(fmt, np.ascontiguousarray(m), ("none", 0.0, 0)) for m in moved]
    side = draw(st.sampled_from([1, 5, 24, 24, 24]))
    out = []
    for _ in range(n):
        fmt = draw(st.sampled_from(["png", "tif", "bmp"]))
        a = draw(pixels(fmt, side=(side, side + draw(st.sampled_from([0, 0, 3])))))
        out.append((fmt, a, draw(damage())))
    return out


@settings(FUZZ, max_examples=25)
@given(civ_inputs())
def test_civ_command_on_fuzzed_frames(root, frames):
    from grainfall.cli import app

    d = fresh_dir(root)
    paths = []
    for k, (fmt, a, how) in enumerate(frames):
        p = write_image(d / f"img_{k}.{fmt}", a)
        apply_damage(p, how)
        paths.append(str(p))
    out = d / "civ"
    args = ["civ", *paths, "--out", str(out), "--no-figures", "--half-window", "2"]
    args += ["--search", "2"]
    results = [CliRunner().invoke(app, args, env={"GRAINFALL_DEBUG": ""}) for _ in range(2)]
    for res in results:
        assert isinstance(res.exception, SystemExit | None), res.exception  # never a traceback
        assert "Traceback" not in res.output
        if res.exit_code == 0:
            assert res.stderr == ""
            report = json.loads((out / "report.json").read_text())
            assert report["done"] and not report["failed"]
            assert (out / "civ.nc").exists()
            event("civ: done")
            continue
        assert res.exit_code in (1, 2), res.output
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
        assert any(Path(p).name in lines[0] for p in paths) or str(out) in lines[0], lines[0]
        event(f"civ: exit {res.exit_code}")
    # a re-run over the output of the first gives the same answer (no partial output in the way)
    assert results[1].exit_code == results[0].exit_code
    assert results[1].stderr == results[0].stderr
