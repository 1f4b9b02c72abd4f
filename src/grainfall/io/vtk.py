"""ParaView export through meshio: grains as VTK points (radius, layer, tracer, velocity) and the
fluid grid as quad cells, one ``.vtu`` per snapshot plus ``.pvd`` time-series indexes."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["export_vtk"]


def _pvd(path: Path, entries: list[tuple[float, str]]) -> None:
    lines = ['<?xml version="1.0"?>', '<VTKFile type="Collection" version="0.1">', "<Collection>"]
    lines += [f'  <DataSet timestep="{t:.9g}" file="{f}"/>' for t, f in entries]
    lines += ["</Collection>", "</VTKFile>"]
    path.write_text("\n".join(lines) + "\n")


def export_vtk(run: str | Path, out: str | Path | None = None) -> list[Path]:
    """Write RUN's snapshots as VTK unstructured grids into ``out`` (default RUN/vtk).

    Coordinates in m, velocities in m/s. Returns the written files.
    """
    import meshio

    from grainfall.io.rundir import open_run

    r = open_run(run)
    out = Path(out) if out is not None else r.path / "vtk"
    out.mkdir(parents=True, exist_ok=True)
    p = r.particles
    radius = p["radius"].values
    layer = p["layer"].values.astype(np.int32)
    tracer = p["tracer"].values.astype(np.int32)
    n = radius.size
    files: list[Path] = []
    entries = []
    for k, t in enumerate(p.time.values):
        s = p.isel(time=k)
        pts = np.zeros((n, 3))
        pts[:, 0] = s["x"].values
        pts[:, 1] = s["y"].values
        vel = np.zeros((n, 3))
        vel[:, 0] = s["vx"].values
        vel[:, 1] = s["vy"].values
        mesh = meshio.Mesh(
            pts,
            [("vertex", np.arange(n).reshape(-1, 1))],
            point_data={"radius": radius, "layer": layer, "tracer": tracer, "velocity": vel},
        )
        f = out / f"grains_{k:05d}.vtu"
        mesh.write(f)
        files.append(f)
        entries.append((float(t), f.name))
    _pvd(out / "grains.pvd", entries)
    fl = r.fluid
    if fl is not None:
        x = fl.x.values
        y = fl.y.values
        dx = x[1] - x[0] if x.size > 1 else 1.0
        dy = y[1] - y[0] if y.size > 1 else 1.0
        xe = np.concatenate([x - dx / 2, [x[-1] + dx / 2]])
        ye = np.concatenate([y - dy / 2, [y[-1] + dy / 2]])
        X, Y = np.meshgrid(xe, ye)
        pts = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
        nxp = xe.size
        j, i = np.meshgrid(np.arange(y.size), np.arange(x.size), indexing="ij")
        a = (j * nxp + i).ravel()
        quads = np.column_stack([a, a + 1, a + 1 + nxp, a + nxp])
        fentries = []
        for k, t in enumerate(fl.time.values):
            s = fl.isel(time=k)
            cd = {name: [s[name].values.ravel()] for name in s.data_vars}
            mesh = meshio.Mesh(pts, [("quad", quads)], cell_data=cd)
            f = out / f"fluid_{k:05d}.vtu"
            mesh.write(f)
            files.append(f)
            fentries.append((float(t), f.name))
        _pvd(out / "fluid.pvd", fentries)
    return files
