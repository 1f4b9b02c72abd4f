"""``grainfall civ``, ``grainfall render`` and ``grainfall civ-test`` (Sec. II, Figs. 2-4, 10)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from grainfall.commands._checks import (
    debug_requested,
    non_negative,
    open_run_checked,
    positive,
    run_data,
)
from grainfall.errors import GrainfallError


def _parse_shape(text: str | None) -> tuple[int, int] | None:
    """``"1024x512"`` (rows x cols) -> (1024, 512)."""
    if not text:
        return None
    try:
        rows, cols = (int(v) for v in text.lower().split("x"))
    except ValueError:
        msg = f"frame size must look like ROWSxCOLS (e.g. 1024x512): {text!r}"
        raise typer.BadParameter(msg, param_hint="--frame") from None
    if rows < 1 or cols < 1:
        msg = f"frame size must be at least 1x1 pixels: {text!r}"
        raise typer.BadParameter(msg, param_hint="--frame")
    return rows, cols


def _parse_windows(text: str) -> int | tuple[int, ...]:
    """``"3"`` -> 3, ``"8,5,3"`` -> (8, 5, 3): the zone half-size ``i`` of each pass [pixels]."""
    try:
        vals = tuple(int(v) for v in text.replace(" ", "").split(",") if v)
    except ValueError:
        vals = ()
    if not vals or min(vals) < 1:
        msg = f"give one integer >= 1, or one per pass separated by commas (8,5,3): {text!r}"
        raise typer.BadParameter(msg, param_hint="--half-window")
    return vals[0] if len(vals) == 1 else vals


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    return text or type(err).__name__


def _first_failure(report: object) -> str:
    """The first failed pair of a :class:`~grainfall.civ.BatchReport`, on one line."""
    f = report.failed[0]
    pair = f"pair {tuple(f['pair'])}: " if f.get("pair") else ""
    error = " ".join(str(f.get("error", "?")).split())
    kind = str(f.get("type", ""))
    head, sep, rest = error.partition(": ")
    if kind and sep and head.endswith("." + kind):  # "grainfall.io.images.ImageError: ..."
        error = f"{kind}: {rest}"
    return pair + error


def _check_frame_size(seq: object, half_window: int, search: int) -> None:
    """Refuse frames too small for the correlation before any output is written."""
    from grainfall.io.images import ImageError

    try:
        shape = seq.shape
    except ImageError:
        return  # an unreadable first frame: the batch reports its pairs as failed
    need = 2 * (half_window + search)
    if min(shape) <= need:
        raise ImageError(
            str(seq.ref(0)),
            f"frame {shape[0]}x{shape[1]} is too small for --half-window {half_window} and "
            f"--search {search}: CIV needs more than {need} pixels in each direction; lower them",
        )


def register(app: typer.Typer) -> None:
    """Add ``civ``, ``render`` and ``civ-test`` to the CLI."""

    @app.command("civ")
    def civ_cmd(
        frames: list[Path] = typer.Argument(
            ..., help="image files (PNG, BMP, TIFF incl. multi-page), videos, or a directory"
        ),
        pixel_size: float = typer.Option(
            1e-4, callback=positive, help="pixel size in the cell plane [m]"
        ),
        fps: float = typer.Option(1000.0, callback=positive, help="camera frame rate [1/s]"),
        out: Path = typer.Option(Path("civ"), "--out", "-o", help="output directory"),
        stride: int = typer.Option(1, min=1, help="frames between successive pairs"),
        gap: int = typer.Option(1, min=1, help="frames between the two frames of a pair"),
        grid_stride: int = typer.Option(
            1, min=1, help="output every n-th pixel of the dense field"
        ),
        half_window: str = typer.Option(
            "3", help="i: correlation zones are (2i+1)^2 pixels; one per pass: 8,5,3"
        ),
        search: int = typer.Option(6, min=0, help="l: largest shift tried [pixels]"),
        subpixel: bool = typer.Option(False, help="sub-pixel peak fit (not in the paper)"),
        zero_mean: bool = typer.Option(False, help="zero-mean correlation (not in the paper)"),
        passes: int = typer.Option(
            1, min=1, help="1: the paper's method; N: N - 1 window-deformation passes after it"
        ),
        refine_search: int = typer.Option(
            1, min=1, help="shifts tried around zero in the later passes [pixels]"
        ),
        smooth: int = typer.Option(
            1, min=0, help="half-size of the smoothing after each later pass [pixels]; 0: off"
        ),
        tolerance: float | None = typer.Option(
            None, callback=positive, help="stop the passes below this rms correction [pixels]"
        ),
        min_std: float | None = typer.Option(
            None, callback=non_negative, help="mask zones below this gray-level std"
        ),
        outliers: float | None = typer.Option(
            None,
            callback=positive,
            help="normalised median test threshold (e.g. 2); outliers get zero weight",
        ),
        fmt: str = typer.Option("nc", help="combined output: nc or zarr"),
        on_error: str = typer.Option("skip", help="bad frames: skip (report) or raise"),
        figures: bool = typer.Option(True, help="quiver/colour map of the first pair"),
    ) -> None:
        """Correlation image velocimetry of frame pairs (Eqs. 1-7) -> OUT/civ.nc, report.json."""
        from grainfall.civ import CivOptions, civ_batch
        from grainfall.io.images import ImageError, frame_pairs, open_frames

        if fmt not in ("nc", "zarr"):
            raise typer.BadParameter(f"{fmt!r}: allowed: nc, zarr", param_hint="--fmt")
        if on_error not in ("skip", "raise"):
            raise typer.BadParameter(f"{on_error!r}: allowed: skip, raise", param_hint="--on-error")
        if Path(out).exists() and not Path(out).is_dir():
            raise GrainfallError(f"--out {out}: is a file; give a directory for the CIV results")
        # every flag given explicitly: the fingerprint of the pair files stays the one of before
        # (the multi-pass options enter it only when they are not at their defaults)
        options = CivOptions(
            grid_stride=grid_stride,
            half_window=_parse_windows(half_window),
            search=search,
            subpixel=subpixel,
            zero_mean=zero_mean,
            min_std=min_std,
            outlier_threshold=outliers,
            passes=passes,
            refine_search=refine_search,
            smooth_half_window=smooth,
            tolerance=tolerance,
        )
        seq = open_frames(frames)  # ImageError (missing, unreadable): one line, exit status 2
        with seq:
            pairs = frame_pairs(len(seq), stride=stride, gap=gap)
            if not pairs:
                what = str(frames[0]) + (f" and {len(frames) - 1} more" if len(frames) > 1 else "")
                raise ImageError(
                    what,
                    f"{len(seq)} frame(s), a pair needs {gap + 1} (--gap {gap}); give more frames",
                )
            _check_frame_size(seq, options.half_windows[0], options.search)
            typer.echo(f"{len(seq)} frames, pairs every {stride} frame(s), gap {gap}")
            report_file = Path(out) / "report.json"
            try:
                report = civ_batch(
                    seq, pixel_size, fps, out, pairs=pairs, on_error=on_error, fmt=fmt,
                    progress=True, options=options,
                )  # fmt: skip
            except Exception as err:  # --on-error raise: the pairs done so far are saved
                if on_error != "raise" or debug_requested():
                    raise
                raise GrainfallError(
                    f"{_one_line(err)}; the pairs done so far are in {out}, the report is "
                    f"{report_file} (--on-error skip goes on past bad pairs)"
                ) from err
        n_all = len(report.done) + len(report.failed)
        if not report.done:
            raise GrainfallError(
                f"CIV failed for all {n_all} pair(s) (first: {_first_failure(report)}); "
                f"details in {report_file}"
            )
        typer.echo(f"{len(report.done)} pairs done in {report.seconds:.1f} s -> {report.dataset}")
        if figures and report.dataset is not None:
            import xarray as xr

            from grainfall.plotting import plot_velocity_field

            opener = xr.open_zarr if fmt == "zarr" else xr.open_dataset
            with opener(report.dataset) as ds:
                plot_velocity_field(ds.load(), Path(out) / "figures" / "civ_first_pair")
        if report.failed:
            typer.secho(
                f"error: {len(report.failed)} of {n_all} pair(s) failed (first: "
                f"{_first_failure(report)}); details in {report_file}; the others are in "
                f"{report.dataset}",
                fg="red",
                err=True,
            )
            raise typer.Exit(1)

    @app.command("render")
    def render_cmd(
        run: Path = typer.Argument(..., help="run directory"),
        out: Path | None = typer.Option(None, "--out", "-o", help="default RUN/frames"),
        video: bool = typer.Option(False, help="also write frames.mp4 (lossless gray H.264)"),
        layers: bool = typer.Option(False, help="also coloured-layer pictures (Fig. 10)"),
        time: list[float] = typer.Option([], "--time", "-t", help="only snapshots nearest these"),
        pixel_size: float = typer.Option(1e-4, callback=positive, help="pixel size [m]"),
        frame: str | None = typer.Option(None, help="frame ROWSxCOLS, e.g. 1024x512 (paper)"),
        fmt: str = typer.Option("png", help="png or tif"),
        blur: float = typer.Option(0.0, callback=non_negative, help="Gaussian blur [pixels]"),
        noise: float = typer.Option(
            0.0, callback=non_negative, help="Gaussian noise [gray levels]"
        ),
        background: float = typer.Option(
            60.0, min=0.0, max=255.0, help="background gray level (240: back-lit)"
        ),
    ) -> None:
        """Camera-like 8-bit frames of a run's snapshots (grains as disks, 10 % dark tracers)."""
        from grainfall.io.render import render_run

        if fmt.lower().lstrip(".") not in ("png", "tif", "tiff"):
            raise typer.BadParameter(f"{fmt!r}: allowed: png, tif", param_hint="--fmt")
        shape = _parse_shape(frame)
        r = open_run_checked(run)
        with run_data(run, "rendering"):
            written = render_run(
                r, out, times=time or None, fmt=fmt.lower().lstrip("."), video=video,
                layers=layers, pixel_size=pixel_size, frame_shape=shape, blur=blur, noise=noise,
                background=background,
            )  # fmt: skip
        for kind, paths in written.items():
            if paths:
                typer.echo(f"{kind}: {len(paths)} file(s) in {paths[0].parent}")

    @app.command("civ-test")
    def civ_test_cmd(
        run: Path = typer.Argument(..., help="run directory"),
        time: float | None = typer.Option(None, help="time of the pair [s] (default: middle)"),
        out: Path | None = typer.Option(None, "--out", "-o", help="default RUN/analysis/civ_test"),
        half_window: str = typer.Option("3", help="i [pixels]; one per pass: 8,5,3"),
        search: int = typer.Option(6, min=0, help="l [pixels]"),
        subpixel: bool = typer.Option(False, help="also run with sub-pixel fitting"),
        passes: int = typer.Option(
            1, min=1, help="N > 1: also run multi-pass window deformation with N passes"
        ),
        pixel_size: float = typer.Option(1e-4, callback=positive, help="pixel size [m]"),
    ) -> None:
        """The CIV test of Figs. 3-4: sigma_u and alpha vs the simulation (paper: 0.19, 6.07)."""
        from grainfall.civ import civ_test_run

        r = open_run_checked(run, min_snapshots=2)  # a CIV pair needs two snapshots
        with run_data(run, "testing CIV on"):
            target = Path(out) if out is not None else Path(r.analysis_dir) / "civ_test"
            windows = _parse_windows(half_window)
            first = windows if isinstance(windows, int) else windows[0]
            variants = [("paper", {"half_window": first})]
            if subpixel:
                variants.append(("subpixel", {"half_window": first, "subpixel": True}))
            if passes > 1:
                variants.append(("multipass", {"half_window": windows, "passes": passes}))
            summary = {}
            for name, kw in variants:
                res = civ_test_run(r, time=time, search=search, pixel_size=pixel_size, **kw)
                res.save(target / name)
                summary[name] = res.summary()
                typer.echo(
                    f"{name}: sigma_u = {res.sigma_u:.3f}, alpha = {res.alpha_deg:.2f} deg over "
                    f"{res.n_points} points (paper: 0.19, 6.07 deg); times {res.params['times']}"
                )
            (target / "summary.json").write_text(json.dumps(summary, indent=2))
