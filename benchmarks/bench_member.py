"""Wall time of a small coupled member (the demo's water cell), this tree against another.

Sweeps and the scale study run many cells of about 2,300 grains, where the fluid update every few
grain steps costs as much as the steps (issue 23, "Small cells"). The script builds the member as
``grainfall run`` does (the preset, ``cell.scale``, the deposition and the flip, the fluid), then
times ``Simulation.step`` over a stretch of the fall (``--from`` .. ``--to`` seconds after the flip,
no writers), split into the compiled grain loop (``engine.advance``) and the fluid updates
(``engine.couple_fluid``: deposit, solve, the Eq. 25 forces, the external force); with
``--profile`` also the parts of each update.

``--before PATH`` runs the same member from the source tree at ``PATH`` (a checkout of an earlier
revision, e.g. ``git worktree add /tmp/before REV``; its ``src`` goes first on ``PYTHONPATH``) in
the same script, alternating with this tree round by round, and prints the ratio of the best
rounds and whether both trees reached the bitwise same state (a SHA-256 of the positions and
velocities at the end). Each tree runs in its own subprocess; the stepping is timed after
Numba's compilation (a warm-up stretch of 200 steps before ``--from``).

Run: ``.venv/bin/python benchmarks/bench_member.py [--preset water] [--scale 0.12] [--from 0.05]
[--to 0.25] [--threads 1] [--rounds 3] [--before PATH] [--profile]``. A benchmark, not a test: no
time is asserted. Take it on a quiet machine.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]

#: the parts of a fluid update timed with --profile: (module, function) of the calls it makes
_PARTS = (
    ("grainfall.fluid.coupling", "deposit"),
    ("grainfall.fluid.coupling", "grain_fluid_forces"),
    ("grainfall.backends.coupling", "host_external"),
    ("grainfall.backends.coupling", "max_speed2"),
)


def _wrap(owner, name: str, key: str, acc: dict, calls: dict) -> None:
    """Replace ``owner.name`` by a wrapper adding its wall time to ``acc[key]`` [s] and one to
    ``calls[key]``."""
    f = getattr(owner, name)

    def timed(*a, **k):
        t0 = time.perf_counter()
        r = f(*a, **k)
        acc[key] += time.perf_counter() - t0
        calls[key] += 1
        return r

    setattr(owner, name, timed)


def child(args: argparse.Namespace) -> None:
    """Build the member, step it, print one JSON line of timings [s] and the end state's hash."""
    import importlib

    import numpy as np

    import grainfall
    from grainfall.simulation import Simulation

    acc: dict[str, float] = defaultdict(float)
    calls: dict[str, int] = defaultdict(int)
    cfg = grainfall.preset(args.preset, **{"cell.scale": args.scale, "run.threads": args.threads})
    t0 = time.perf_counter()
    sim = Simulation(cfg)
    setup = time.perf_counter() - t0
    eng = type(sim.engine)
    _wrap(eng, "advance", "grain_loop", acc, calls)
    _wrap(eng, "couple_fluid", "fluid", acc, calls)
    if args.profile:
        from grainfall.fluid.multigrid import MultigridSolver

        for mod, name in _PARTS:
            _wrap(importlib.import_module(mod), name, name, acc, calls)
        _wrap(MultigridSolver, "set_operator", "set_operator", acc, calls)
        _wrap(MultigridSolver, "solve", "solve", acc, calls)
    n_from = int(round(args.t_from / sim.dt))
    n_to = int(round(args.t_to / sim.dt))
    sim.step(max(n_from - sim.state.step, 200))
    acc.clear()
    calls.clear()
    s0 = sim.state.step
    t0 = time.perf_counter()
    sim.step(n_to - s0)
    wall = time.perf_counter() - t0
    st = sim.state
    h = hashlib.sha256()
    for a in (st.pos, st.vel):
        h.update(np.ascontiguousarray(a).tobytes())
    out = {
        "wall": wall,
        "steps": st.step - s0,
        "grains": st.n,
        "dt": sim.dt,
        "setup": setup,
        "updates": calls["fluid"],
        "sha256": h.hexdigest()[:16],
        **{k: v for k, v in acc.items()},
    }
    print("RESULT " + json.dumps(out))


def run_tree(src: Path, args: argparse.Namespace) -> dict:
    """One round of :func:`child` in a subprocess with ``src`` first on ``PYTHONPATH``."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(src) + (os.pathsep + env["PYTHONPATH"] if "PYTHONPATH" in env else "")
    cmd = [sys.executable, __file__, "--child", "--preset", args.preset, "--scale",
           str(args.scale), "--from", str(args.t_from), "--to", str(args.t_to), "--threads",
           str(args.threads)] + (["--profile"] if args.profile else [])  # fmt: skip
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    for line in p.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    raise SystemExit(f"error: the member in {src} failed:\n{p.stderr[-3000:]}")


def _row(name: str, r: dict) -> str:
    per = r["wall"] / r["steps"] * 1e6
    ns = r["wall"] / (r["steps"] * r["grains"]) * 1e9
    fl = r.get("fluid", 0.0)
    return (f"{name:8s} {r['wall']:8.2f} s  {per:7.1f} us/step  {ns:6.1f} ns/grain-step  "
            f"grain loop {r.get('grain_loop', 0.0):8.2f} s  fluid {fl:7.2f} s "
            f"({fl / max(r['wall'], 1e-12):5.1%})  state {r['sha256']}")  # fmt: skip


def main() -> None:
    """Parse the arguments, run the rounds, print the table (module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="water")
    ap.add_argument("--scale", type=float, default=0.12, help="cell.scale [-]")
    ap.add_argument("--from", dest="t_from", type=float, default=0.05,
                    help="start of the timed stretch, after the flip [s]")  # fmt: skip
    ap.add_argument("--to", dest="t_to", type=float, default=0.25,
                    help="end of the timed stretch [s]")  # fmt: skip
    ap.add_argument("--threads", type=int, default=1, help="run.threads (Numba threads)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--before", type=Path, help="an earlier source tree to compare with")
    ap.add_argument("--profile", action="store_true", help="time the parts of each update")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if not 0.0 <= args.t_from < args.t_to:
        raise SystemExit(f"error: need 0 <= --from < --to, got {args.t_from} and {args.t_to}")
    if args.child:
        child(args)
        return
    trees = [("this", HERE / "src")]
    if args.before is not None:
        src = args.before / "src"
        if not (src / "grainfall").is_dir():
            raise SystemExit(f"error: --before {args.before}: no src/grainfall there")
        trees.insert(0, ("before", src))
    print(f"{args.preset} at cell.scale {args.scale}, t = {args.t_from}..{args.t_to} s after "
          f"the flip, {args.threads} thread(s), {args.rounds} rounds")  # fmt: skip
    best: dict[str, dict] = {}
    for k in range(args.rounds):
        for name, src in trees:
            r = run_tree(src, args)
            print(f"round {k + 1} " + _row(name, r), flush=True)
            if name not in best or r["wall"] < best[name]["wall"]:
                best[name] = r
    print("best:")
    for name, _ in trees:
        print("  " + _row(name, best[name]))
        if args.profile:
            r = best[name]
            parts = [k for k in r if k not in ("wall", "steps", "grains", "dt", "setup",
                                                "updates", "sha256")]  # fmt: skip
            upd = max(r["updates"], 1)
            print("    " + ", ".join(f"{p} {r[p] / upd * 1e6:.1f}" for p in parts)
                  + "  [us per fluid update]")  # fmt: skip
    if "before" in best:
        b, t = best["before"], best["this"]
        same = "yes" if b["sha256"] == t["sha256"] else "NO"
        print(f"this tree / before: {b['wall'] / t['wall']:.2f}x faster (best rounds); "
              f"fluid {b.get('fluid', 0) / max(t.get('fluid', 0), 1e-12):.2f}x, grain loop "
              f"{b.get('grain_loop', 0) / max(t.get('grain_loop', 0), 1e-12):.2f}x; "
              f"bitwise the same state at the end: {same}")  # fmt: skip


if __name__ == "__main__":
    main()
