"""The sweep benchmarks: whole sweeps over the emulator's ptys (the host and the emulated
rig in separate processes), their throughput, CPU and how wall time grows with points."""

from __future__ import annotations

import numpy as np

from benchmarks.common import Results, loglog_slope


def _rusage():
    import resource

    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_utime + s.ru_stime, c.ru_utime + c.ru_stime


def _emulated_sweep(plan, batch: bool = True, seed: int = 1, world=None) -> dict:
    """Run ``plan`` on an embedded emulator (real ptys, virtual time) into a temporary directory.

    Returns the end-to-end wall time (emulator start, reset, homing included), the steady-state
    rate (first to last point, from the progress callback), CPU seconds of the host and of the
    emulator process, and the rig time the real rig would have needed (virtual seconds)."""
    import dataclasses
    import shutil
    import tempfile
    import time
    from pathlib import Path

    from rig.config import RigConfig
    from lab.rigs import run_emulated

    cfg = RigConfig()
    cfg = dataclasses.replace(cfg, measure=dataclasses.replace(cfg.measure, batch=batch))
    marks: list[tuple[float, int, int]] = []

    def progress(p):
        marks.append((time.perf_counter(), p.measurements_done, p.positions_done))

    tmp = Path(tempfile.mkdtemp(prefix="bench-sweep-"))
    try:
        cpu0 = _rusage()
        t0 = time.perf_counter()
        out = run_emulated(plan, tmp / "run", world=world, seed=seed, config=cfg,
                           progress=progress, handle_sigint=False)
        wall = time.perf_counter() - t0
        cpu1 = _rusage()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    (ta, ma, pa), (tb, mb, pb) = marks[0], marks[-1]
    rows = out.tally.rows
    return {"rows": rows, "positions": pb, "wall_s": wall, "rate_e2e": rows / wall,
            "rate_steady": (mb - ma) / (tb - ta) if tb > ta else float("nan"),
            "s_per_position": (tb - ta) / (pb - pa) if pb > pa else float("nan"),
            "host_cpu_s": cpu1[0] - cpu0[0], "emu_cpu_s": cpu1[1] - cpu0[1],
            "rig_time_s": out.tally.rig_time_s, "status": out.status,
            "failed": out.tally.failed}


def _grid(n_ranges: int, repeats: int, *, theta=(0.0,), phi=(180.0,)):
    from rig.plans import make_plan

    rs = [float(r) for r in np.linspace(12.0, 28.0, n_ranges)]
    return make_plan("grid", grid={"range_cm": rs, "theta_deg": list(theta), "phi_deg": list(phi)},
                     repeats=repeats)


def _extended_world(tmp) -> str:
    """The default world on the extended console (rnb_n, sim_clock, checksums), as a TOML path."""
    from firmware_sim.world import default_world_path

    text = default_world_path().read_text(encoding="utf-8")
    path = tmp / "droplet-2013-extended.toml"
    path.write_text(text.replace('firmware = "264557f"', 'firmware = "extended"', 1), encoding="utf-8")
    return str(path)


def sweep(res: Results, quick: bool = False) -> None:
    """End to end over real ptys in virtual time (move, measure, parse, journal): matrices a
    second with rnb_n (N a command, the extended console) beside rnb_c (one a command) on the
    default world's exact 264557f console and on the extended one, and a sweep of the paper's
    shape (5 matrices a position), with the CPU each side spends per matrix."""
    import shutil
    import tempfile
    from pathlib import Path

    tmp = Path(tempfile.mkdtemp(prefix="bench-worlds-"))
    try:
        _sweep_figures(res, quick, _extended_world(tmp))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _sweep_figures(res: Results, quick: bool, extended: str) -> None:
    from rig.plans import make_plan

    big = _grid(10 if quick else 20, 250)                        # 2500 / 5000 matrices, rnb_n
    r = _emulated_sweep(big, batch=True, world=extended)
    res.add(f"sweep rnb_n, {r['positions']} positions x 250, steady", r["rate_steady"],
            "matrices/s", ">= 2000", r["rate_steady"] >= 2000,
            note=f"end to end {r['rate_e2e']:.0f}/s incl. start-up; {r['failed']} failed")
    res.add("sweep rnb_n: host CPU per matrix", 1e6 * r["host_cpu_s"] / r["rows"], "us",
            note="engine + link + parser + run store (start-up included)")
    res.add("sweep rnb_n: emulator CPU per matrix", 1e6 * r["emu_cpu_s"] / r["rows"], "us",
            note="pty server + Droplet + noise pipeline (start-up included)")
    res.add("sweep rnb_n: rig time the real rig would need", r["rig_time_s"], "s",
            note=f"virtual; {r['rig_time_s'] / r['wall_s']:.0f}x faster than real")
    grid = _grid(4 if quick else 10, 50 if quick else 100)
    c = _emulated_sweep(grid, batch=False, world=extended)
    res.add(f"sweep rnb_c, {c['positions']} positions x {c['rows'] // c['positions']}, steady",
            c["rate_steady"], "matrices/s", note=f"end to end {c['rate_e2e']:.0f}/s (extended console)")
    res.add("sweep rnb_n / rnb_c (steady)", r["rate_steady"] / c["rate_steady"], "x",
            note="one round trip and one echo a batch instead of a matrix")
    e = _emulated_sweep(grid, batch=True)
    res.add(f"sweep 264557f console (default world), {e['positions']} positions x "
            f"{e['rows'] // e['positions']}, steady", e["rate_steady"], "matrices/s",
            note=f"end to end {e['rate_e2e']:.0f}/s; one rnb_c a matrix (no rnb_n); "
                 f"host {1e6 * e['host_cpu_s'] / e['rows']:.0f} + emulator "
                 f"{1e6 * e['emu_cpu_s'] / e['rows']:.0f} us CPU a matrix")
    s = _emulated_sweep(make_plan("sensor", scale=0.05 if quick else 0.2, repeats=5), world=extended)
    res.add(f"sweep sensor plan, {s['positions']} positions x 5, steady", s["rate_steady"],
            "matrices/s", note=f"{1e3 * s['s_per_position']:.2f} ms a position "
                               "(move, 2 status polls, rnb_n, sim_clock; extended console)")
    t = _emulated_sweep(make_plan("sensor", scale=0.05 if quick else 0.2, repeats=5))
    res.add(f"sweep sensor plan on 264557f, {t['positions']} positions x 5, steady",
            t["rate_steady"], "matrices/s", note=f"{1e3 * t['s_per_position']:.2f} ms a position "
                                                 "(move, 2 status polls, 5 rnb_c)")


def sweep_scaling(res: Results, quick: bool = False) -> None:
    """How a sweep's wall time grows with its number of points (5 matrices each, the paper's
    shape): per-point time at the smallest and largest size, and the log-log slope."""
    sizes = [25, 50, 100] if quick else [50, 100, 200, 400, 800]
    walls, steady = [], []
    for n in sizes:
        thetas = list(np.linspace(-180.0, 180.0, n, endpoint=False))
        r = _emulated_sweep(_grid(1, 5, theta=thetas, phi=(180.0,)))
        walls.append(r["wall_s"])
        steady.append(r["s_per_position"])
    res.add("sweep: fixed cost (emulator start, reset, homing)",
            float(np.polyfit(sizes, walls, 1)[1]), "s", note="intercept of wall = a + b * points")
    res.add("sweep: cost per point (fit)", 1e3 * float(np.polyfit(sizes, walls, 1)[0]), "ms",
            note="slope of wall = a + b * points")
    res.add(f"sweep: ms/point at {sizes[0]} / at {sizes[-1]} points (steady)",
            steady[0] / steady[-1], "ratio", note=f"{1e3 * steady[0]:.2f} vs {1e3 * steady[-1]:.2f} ms")
    res.add("sweep: log-log slope of steady time vs points",
            loglog_slope(sizes, [s * n for s, n in zip(steady, sizes)]), "", note="1 = linear")
