"""The benchmark sections: each measures its figures and adds them to the Results."""

from __future__ import annotations

import numpy as np

from benchmarks.calibration_truth import calibration_truth
from benchmarks.design import design_targets
from benchmarks.common import Results, best_time, loglog_slope
from benchmarks.observation import observation_targets
from benchmarks.sweeps import sweep, sweep_scaling


def _poses(rng, N, rmin=6.0, rmax=30.0):
    return rng.uniform(rmin, rmax, N), rng.uniform(-np.pi, np.pi, N), rng.uniform(-np.pi, np.pi, N)


def paper_estimator(res: Results, quick: bool = False) -> None:
    """The paper's estimator: vectorised batches 1e3..1e6 against a per-matrix Python loop."""
    from analysis.estimators import paper
    from analysis.forward import brightness
    from analysis.models import ModelSet

    m = ModelSet.published()
    rng = np.random.default_rng(1)
    sizes = [10 ** 3, 10 ** 4, 10 ** 5] + ([] if quick else [10 ** 6])
    L_all = brightness(m, *_poses(rng, sizes[-1]))
    rates = {}
    for N in sizes:
        L = L_all[:N]
        t = best_time(lambda: paper.estimate(L, m), repeat=3)
        rates[N] = N / t
        res.add(f"paper estimator, batch {N:.0e}", N / t, "matrices/s",
                ">= 1e6" if N == sizes[-1] else "", (N / t >= 1e6) if N == sizes[-1] else None)
    n_loop = 300 if quick else 2000
    t_loop = best_time(lambda: [paper.estimate(L_all[k], m) for k in range(n_loop)], repeat=1)
    loop_rate = n_loop / t_loop
    res.add("paper estimator, per-matrix Python loop", loop_rate, "matrices/s")
    ratio = rates[sizes[-1]] / loop_rate
    res.add("paper estimator, vectorised / loop", ratio, "x", ">= 20", ratio >= 20)
    # scaling: time per matrix across batch sizes (linear cost = flat per-matrix time)
    per = [1e9 / rates[N] for N in sizes]
    res.add("paper estimator, ns/matrix at 1e3 vs largest", per[0] / per[-1], "ratio",
            note="> 1: fixed per-call overhead dominates small batches")


def forward_model(res: Results, quick: bool = False) -> None:
    """The forward model (eqs. 1-4): brightness matrices a second."""
    from analysis.forward import brightness
    from analysis.models import ModelSet

    m = ModelSet.published()
    rng = np.random.default_rng(2)
    N = 10 ** 5 if quick else 10 ** 6
    R, th, ph = _poses(rng, N)
    t = best_time(lambda: brightness(m, R, th, ph), repeat=3)
    res.add(f"forward model, batch {N:.0e}", N / t, "matrices/s")


def _scaling(res: Results, label: str, sizes, seconds, unit: str = "matrix") -> None:
    """Figures for how cost grows: per-item time at the smallest and largest size, the slope."""
    per = [t / n for n, t in zip(sizes, seconds)]
    res.add(f"{label}: us/{unit} at {sizes[0]:g} / at {sizes[-1]:g}", per[0] / per[-1], "ratio",
            note=f"{1e6 * per[0]:.3g} vs {1e6 * per[-1]:.3g} us/{unit}")
    res.add(f"{label}: log-log slope of time vs size", loglog_slope(sizes, seconds), "",
            note="1 = linear")


def forward_scaling(res: Results, quick: bool = False) -> None:
    """The forward model and the paper estimator, time against batch size (10 .. 1e5; the
    ``paper`` and ``forward`` sections measure 1e6)."""
    from analysis.estimators import paper
    from analysis.forward import brightness
    from analysis.models import ModelSet

    m = ModelSet.published()
    rng = np.random.default_rng(3)
    sizes = [10, 100, 10 ** 3, 10 ** 4] + ([] if quick else [10 ** 5])
    R, th, ph = _poses(rng, sizes[-1])
    L = brightness(m, R, th, ph)
    fwd = [best_time(lambda: brightness(m, R[:n], th[:n], ph[:n]), repeat=3, min_time=0.05)
           for n in sizes]
    _scaling(res, "forward model", sizes, fwd)
    est = [best_time(lambda: paper.estimate(L[:n], m), repeat=3, min_time=0.05) for n in sizes]
    _scaling(res, "paper estimator", sizes, est)


def _noisy(m, rng, R, th, ph, sigma=2.0):
    """Matrices with Gaussian noise (sigma counts) on the published models, clipped at 0."""
    from analysis.forward import brightness

    return np.maximum(brightness(m, R, th, ph) + rng.normal(0.0, sigma, (len(R), 6, 6)), 0.0)


def ml_estimator(res: Results, quick: bool = False) -> None:
    """The ML estimator: batched matrices a second (one core) beside a per-matrix loop, how its
    cost grows with the batch, and its RMS error against the Cramer-Rao bound at 13 cm."""
    try:
        from analysis import crlb
        from analysis.estimators import ml, paper
    except ImportError as exc:
        res.add("ML estimator: not available", float("nan"), "", note=str(exc))
        return
    from analysis.models import ModelSet
    from analysis.platform import wrap_angle

    m = ModelSet.published()
    rng = np.random.default_rng(4)
    sizes = [10, 100, 10 ** 3] + ([2000] if quick else [10 ** 4, 3 * 10 ** 4])
    L = _noisy(m, rng, *_poses(rng, sizes[-1]))
    ml.estimate(L[:10], m)                                      # warm up (imports, caches)
    times = []
    for n in sizes:
        t = best_time(lambda: ml.estimate(L[:n], m), repeat=3 if n <= 10 ** 4 else 1)
        times.append(t)
        top = n == sizes[-1]
        res.add(f"ML estimator, batch {n:g}", n / t, "matrices/s", ">= 10000" if top else "",
                (n / t >= 1e4) if top else None)
    n_loop = 50 if quick else 200
    t_loop = best_time(lambda: [ml.estimate(L[k], m) for k in range(n_loop)], repeat=1)
    res.add("ML estimator, per-matrix Python loop", n_loop / t_loop, "matrices/s")
    res.add("ML estimator, batched / loop", (sizes[-1] / times[-1]) / (n_loop / t_loop), "x")
    _scaling(res, "ML estimator", sizes, times)
    _ml_flexible(res, m, quick)

    # efficiency at 13 cm, sigma 2, published models (tests/analysis/estimators/test_ml.py's recipe)
    N = 100 if quick else 1000
    rng = np.random.default_rng(13)
    R = np.full(N, 13.0)
    th, ph = rng.uniform(-np.pi, np.pi, N), rng.uniform(-np.pi, np.pi, N)
    L = _noisy(m, rng, R, th, ph)
    e_ml, e_pp = ml.estimate(L, m), paper.estimate(L, m)
    b = crlb.bound(m, R, th, ph)

    def rms(x):
        return float(np.sqrt(np.nanmean(np.square(x))))

    for what, err_ml, err_pp, sd, unit, k in (
            ("range", e_ml.range_cm - R, e_pp.range_cm - R, b.range_cm, "cm", 1.0),
            ("bearing", wrap_angle(e_ml.bearing - th), wrap_angle(e_pp.bearing - th), b.bearing,
             "deg", np.rad2deg(1.0)),
            ("heading", wrap_angle(e_ml.heading - ph), wrap_angle(e_pp.heading - ph), b.heading,
             "deg", np.rad2deg(1.0))):
        ratio = rms(err_ml) / rms(sd)
        res.add(f"ML {what} RMS / CRLB at 13 cm (sigma 2, {N} poses)", ratio, "ratio", "<= 1.1",
                ratio <= 1.1, note=f"ML {k * rms(err_ml):.3g} {unit}, bound {k * rms(sd):.3g} "
                                   f"{unit}, paper {k * rms(err_pp):.3g} {unit}")


#: The flexible kind's benchmark: the published models tabulated on the knots a fit places.
FLEX_ANGLES_DEG = (0, 10, 20, 30, 40, 50, 60, 70, 80, 90, 100, 120, 140, 160, 180)
FLEX_RANGES_CM = (4, 5, 6, 7, 8, 9, 10, 12, 14, 16, 18, 20, 23, 26, 30, 34, 40)


def _ml_flexible(res: Results, m, quick: bool) -> None:
    """ML with the flexible curves (analysis.curves) beside the paper's families, on the same
    poses, each on matrices of its own models, interleaved and best of several. From 8 cm out:
    closer in the published A has its pole at 3 cm and the curve is held flat inside its first
    knot, so the two worlds differ there (the curve's is ambiguous, and retried more)."""
    import dataclasses

    from analysis.curves import amplitude_curve_of, angular_curve_of
    from analysis.estimators import ml

    c = dataclasses.replace(
        m, sensor_model=angular_curve_of(m.sensor_model, FLEX_ANGLES_DEG),
        emitter_model=angular_curve_of(m.emitter_model, FLEX_ANGLES_DEG),
        amplitude_models={p: amplitude_curve_of(a, FLEX_RANGES_CM) for p, a in m.amplitude_models.items()})
    n = 2000 if quick else 10 ** 4
    poses = _poses(np.random.default_rng(4), n, rmin=8.0)
    data = {"family": (m, _noisy(m, np.random.default_rng(5), *poses)),
            "curves": (c, _noisy(c, np.random.default_rng(5), *poses))}
    best = {k: 0.0 for k in data}
    for _ in range(2 if quick else 5):
        for k, (models, L) in data.items():
            ml.estimate(L[:10], models)
            best[k] = max(best[k], n / best_time(lambda: ml.estimate(L, models), repeat=1))
    res.add(f"ML estimator, batch {n:g}, paper families (8-30 cm)", best["family"], "matrices/s")
    res.add(f"ML estimator, batch {n:g}, flexible curves (8-30 cm)", best["curves"], "matrices/s")
    ratio = best["curves"] / best["family"]
    res.add("ML estimator, flexible curves / families", ratio, "ratio", ">= 0.8", ratio >= 0.8)


# --- the allocator: the entry points' tuning, with and without ----------------------------

_ALLOCATOR_PROBE = r"""
import json, resource, sys, time
import numpy as np
from analysis import allocator

mode, quick = sys.argv[1], sys.argv[2] == "1"
if mode == "tuned":                     # what lab.cli.main and benchmarks.run set
    assert allocator.keep_freed_memory()
elif mode == "top-pad-only":            # what `import analysis` set before, right after numpy
    assert allocator._glibc().mallopt(allocator.M_TOP_PAD, allocator.TOP_PAD_BYTES) == 1
from threadpoolctl import threadpool_limits
from analysis.estimators import ml, paper
from analysis.forward import brightness
from analysis.models import ModelSet

def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt

def best(func, repeat, calls=1):
    # (best CPU time a call, mean page faults a call over all the calls); CPU time of this
    # one-threaded process, kernel time (the faults) included: on a shared machine wall time
    # mostly measures the neighbours
    out, f0 = float("inf"), faults()
    for _ in range(repeat):
        t0 = time.process_time()
        for _ in range(calls):
            func()
        out = min(out, (time.process_time() - t0) / calls)
    return out, (faults() - f0) / (repeat * calls)

res = {}
for kib in (256, 1024, 4096, 16384):
    x = np.ones(kib * 1024 // 8)
    for _ in range(3):
        y = x * 2 + 1
    t, f = best(lambda: x * 2 + 1, 5, calls=max(4, 4096 // kib * 4))
    res[f"numpy {kib}"] = {"s": t, "faults": f}
    del x, y
m = ModelSet.published()
rng = np.random.default_rng(5)
N, M = (10 ** 5, 2000) if quick else (2 * 10 ** 5, 10 ** 4)
R, th, ph = rng.uniform(6, 30, N), rng.uniform(-np.pi, np.pi, N), rng.uniform(-np.pi, np.pi, N)
L = brightness(m, R, th, ph)
Ln = np.maximum(L[:M] + rng.normal(0.0, 2.0, (M, 6, 6)), 0.0)
with threadpool_limits(limits=1, user_api="blas"):
    ml.estimate(Ln[:10], m)
    res["paper"] = dict(zip(("s", "faults"), best(lambda: paper.estimate(L, m), 3)), n=N)
    res["forward"] = dict(zip(("s", "faults"), best(lambda: brightness(m, R, th, ph), 3)), n=N)
    res["ml"] = dict(zip(("s", "faults"), best(lambda: ml.estimate(Ln, m), 2)), n=M)
with open("/proc/self/status") as fh:
    res["peak_rss_mb"] = next(int(l.split()[1]) for l in fh if l.startswith("VmHWM")) / 1024
print(json.dumps(res))
"""


def allocator(res: Results, quick: bool = False) -> None:
    """The entry points' allocator tuning (``analysis.allocator.keep_freed_memory``): the
    estimators' throughput with glibc's defaults, with the tuning, and with the top pad alone
    (what importing ``analysis`` used to set), each in a fresh process; and ordinary numpy
    code (``y = x * 2 + 1`` on 256 KiB-16 MiB arrays), which the tuning must not slow."""
    import json
    import os
    import subprocess
    import sys

    from analysis.allocator import _glibc, user_chose_heap_settings

    if _glibc() is None or user_chose_heap_settings():
        res.add("allocator: not measured", float("nan"), "",
                note="not glibc, or MALLOC_*_ set in the environment")
        return
    runs: dict[str, dict] = {}
    for _round in range(2):                 # alternating, best of two: others share the cores
        for mode in ("defaults", "tuned", "top-pad-only"):
            out = subprocess.run([sys.executable, "-c", _ALLOCATOR_PROBE, mode,
                                  "1" if quick else "0"], capture_output=True, text=True,
                                 env=dict(os.environ))
            if out.returncode != 0:
                res.add(f"allocator: {mode} failed", float(out.returncode), "exit status",
                        passed=False, note=(out.stderr.strip().splitlines() or [""])[-1][:200])
                return
            got = json.loads(out.stdout.strip().splitlines()[-1])
            if mode in runs:
                got = {k: v if not isinstance(v, dict) or v["s"] < runs[mode][k]["s"]
                       else runs[mode][k] for k, v in got.items()}
            runs[mode] = got
    d, t, p = runs["defaults"], runs["tuned"], runs["top-pad-only"]
    for key, label in (("paper", "paper estimator"), ("forward", "forward model"),
                       ("ml", "ML estimator")):
        n = d[key]["n"]
        res.add(f"allocator: {label}, batch {n:g}, tuned", n / t[key]["s"], "matrices/cpu-s",
                note=f"{t[key]['faults']:.0f} page faults a call")
        res.add(f"allocator: {label}, batch {n:g}, glibc defaults", n / d[key]["s"],
                "matrices/cpu-s",
                note=f"{d[key]['faults']:.0f} page faults a call")
        res.add(f"allocator: {label}, tuned / defaults", d[key]["s"] / t[key]["s"], "x",
                note=f"top pad alone: {d[key]['s'] / p[key]['s']:.2f}x")
    for kib in (256, 1024, 4096, 16384):
        k = f"numpy {kib}"
        ratio = t[k]["s"] / d[k]["s"]
        res.add(f"allocator: y = x*2+1, {kib} KiB, CPU tuned / defaults", ratio, "ratio",
                "<= 1.1", ratio <= 1.1,
                note=f"{1e6 * t[k]['s']:.0f} vs {1e6 * d[k]['s']:.0f} us; faults/op "
                     f"{t[k]['faults']:.0f} vs {d[k]['faults']:.0f}")
        res.add(f"allocator: y = x*2+1, {kib} KiB, CPU top pad alone / defaults",
                p[k]["s"] / d[k]["s"], "ratio",
                note=f"{1e6 * p[k]['s']:.0f} us, {p[k]['faults']:.0f} faults/op (the old setting)")
    res.add("allocator: probe peak memory, tuned / defaults", t["peak_rss_mb"] / d["peak_rss_mb"],
            "ratio", note=f"{t['peak_rss_mb']:.0f} vs {d['peak_rss_mb']:.0f} MB (VmHWM)")


# --- calibration fit at the paper's size -------------------------------------------------------

def _paper_frames(m, rng, repeats=(5, 5, 3, 3), stride: int = 1):
    """Synthetic calibration runs with the paper's sweeps and repeats (sensor, emitter,
    amplitude, amplitude-low), every ``stride``-th pose (stride 1: the paper's size)."""
    from calibration.synthetic import amplitude_poses, emitter_poses, sensor_poses, simulate

    psi = np.rad2deg(m.platform.angles)
    poses = [("sensor", sensor_poses(psi)), ("emitter", emitter_poses(psi)),
             ("amplitude", amplitude_poses(psi)),
             ("amplitude-low", amplitude_poses(psi, 8.4, 14.0, 0.2, None, 250, "amplitude-low"))]
    frames = []
    for (name, p), k in zip(poses, repeats):
        f = simulate(m, p.iloc[::stride].reset_index(drop=True), rng, repeats=k)
        f["run"] = name
        frames.append(f)
    return frames


def fit(res: Results, quick: bool = False) -> None:
    """calibration.fit_runs on synthetic runs of the paper's size (and smaller, for the scaling)."""
    import time

    try:
        from calibration import fit_runs
    except ImportError as exc:
        res.add("calibration fit: not available", float("nan"), "", note=str(exc))
        return
    from analysis.models import ModelSet

    m = ModelSet.published()
    strides = [8, 4] if quick else [8, 4, 2, 1]
    rows, secs = [], []
    for stride in strides:
        frames = _paper_frames(m, np.random.default_rng(2013), stride=stride)
        n = sum(len(f) for f in frames)
        t0 = time.perf_counter()
        fit_runs(frames)
        secs.append(time.perf_counter() - t0)
        rows.append(n)
        res.add(f"calibration fit, {n} matrices" + (" (the paper's size)" if stride == 1 else ""),
                secs[-1], "s")
    _scaling(res, "calibration fit", rows, secs, unit="row")


def fit_flexible(res: Results, quick: bool = False) -> None:
    """fit's time with the flexible curves over the paper's families alone (issue 25: at most
    2x), on the datasheet world's four calibration sweeps through its own firmware pipeline:
    as ``reproduce`` plans them (``benchmarks.calibration_truth.protocol_frames``: the data
    ``fit`` is given), the target's figure; and on the coarser sweeps of the calibration
    benchmark (``calibration_frames``: a quarter of the poses, 2 matrices a pose), where a
    point's repeats save the fit less (``calibration.samples.Samples.groups``). The two fits
    alternated, the median of each over the pairs."""
    import time
    from importlib import resources

    from analysis.errors import InputError
    from benchmarks.calibration_truth import calibration_frames, protocol_frames
    from benchmarks.observation import world_models
    from calibration import fit_runs
    from firmware_sim.world import load_world

    world = load_world(resources.files("droplet_data") / "worlds" / "droplet-datasheet.toml")
    truth = world_models(world)
    for label, make, target in (("the protocol's sweeps", protocol_frames, True),
                                ("the coarse sweeps", calibration_frames, False)):
        frames = make(world, truth, np.random.default_rng(25))
        times: dict[bool, list[float]] = {True: [], False: []}
        for _ in range(1 if quick else 3):
            for flexible in (True, False):
                t0 = time.perf_counter()
                try:
                    fit_runs(frames, stand_ins=True, flexible=flexible)
                except InputError:
                    # the families alone fit to their end and then refuse this world's paper
                    # sensor, whose branches never meet: the time is the fit's all the same
                    if flexible:
                        raise
                times[flexible].append(time.perf_counter() - t0)
        flex, fam = (float(np.median(times[k])) for k in (True, False))
        n = sum(len(f) for f in frames)
        res.add(f"fit with the flexible curves, datasheet world, {label} ({n} matrices)", flex, "s")
        res.add(f"fit, the families alone (--no-flexible), {label}", fam, "s")
        ratio = flex / fam
        res.add(f"fit: flexible / families alone, {label}, in one process", ratio, "x")
        if target:
            _fit_commands(res, frames, label, 1 if quick else 3)


def _fit_commands(res: Results, frames, label: str, pairs: int) -> None:
    """``droplet-rig fit`` on ``frames`` written as run directories, with and without
    --no-flexible, alternated: each command's whole time (start, reading the runs, the fit,
    writing models.json), the median of each over the pairs."""
    import subprocess
    import sys
    import tempfile
    import time
    from pathlib import Path

    from benchmarks.calibration_truth import write_runs

    with tempfile.TemporaryDirectory() as tmp:
        runs = [str(p) for p in write_runs(frames, tmp)]
        times: dict[bool, list[float]] = {True: [], False: []}
        for _ in range(pairs):
            for flexible in (True, False):
                cmd = [sys.executable, "-m", "lab.cli", "fit", *runs, "-o",
                       str(Path(tmp) / "models.json"), "--force", "-q"]
                t0 = time.perf_counter()
                done = subprocess.run(cmd + ([] if flexible else ["--no-flexible"]),
                                      capture_output=True, text=True)
                times[flexible].append(time.perf_counter() - t0)
                # the families alone refuse this world's paper sensor (its branches never
                # meet) once fitted: exit 2, after the whole fit
                refused = not flexible and done.returncode == 2 and "never meet" in done.stderr
                if done.returncode != 0 and not refused:
                    raise RuntimeError(f"{' '.join(cmd)}: {done.stderr.strip()}")
    flex, fam = (float(np.median(times[k])) for k in (True, False))
    res.add(f"droplet-rig fit, {label}, the command's whole time", flex, "s")
    res.add(f"droplet-rig fit --no-flexible, {label}, the command's whole time", fam, "s")
    ratio = flex / fam
    res.add(f"droplet-rig fit: flexible / families alone, {label}", ratio, "x", "<= 2",
            ratio <= 2.0)


# --- droplet-rig reproduce at the paper's counts -----------------------------------------------

def _tree_rss_bytes(root: int) -> int:
    """Resident memory of process ``root`` and all its descendants (from /proc)."""
    import os

    children: dict[int, list[int]] = {}
    rss: dict[int, int] = {}
    page = os.sysconf("SC_PAGE_SIZE")
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat", "rb") as fh:
                stat = fh.read()
            with open(f"/proc/{d}/statm", "rb") as fh:
                rss[int(d)] = int(fh.read().split()[1]) * page
        except (OSError, IndexError, ValueError):
            continue
        ppid = int(stat[stat.rindex(b")") + 2:].split()[1])
        children.setdefault(ppid, []).append(int(d))
    total, todo = 0, [root]
    while todo:
        p = todo.pop()
        total += rss.get(p, 0)
        todo += children.get(p, [])
    return total


_MAXRSS_HELPER = (
    "import resource, subprocess, sys\n"
    "rc = subprocess.call(sys.argv[1:], stdout=subprocess.DEVNULL)\n"
    "print(rc, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)\n")


def reproduce(res: Results, quick: bool = False) -> None:
    """``droplet-rig reproduce`` at the paper's counts (``--quick`` with --quick) as a subprocess:
    wall time, peak memory (the whole process tree, sampled from /proc, and the largest single
    process), where the time goes (each sweep, the fit, evaluation + report) and the time the
    real rig would need (virtual seconds, and the dry run's estimate)."""
    import os
    import shutil
    import subprocess
    import sys
    import tempfile
    import threading
    import time
    from pathlib import Path

    try:
        from lab.reproduce import sweeps_table
    except ImportError as exc:
        res.add("reproduce: not available", float("nan"), "", note=str(exc))
        return
    tmp = Path(tempfile.mkdtemp(prefix="bench-reproduce-"))
    out = tmp / "out"
    cmd = [sys.executable, "-m", "lab.cli", "reproduce", "--seed", "2013", "--out", str(out)]
    if quick:
        cmd.append("--quick")
    env = dict(os.environ)                      # the command's own threading and allocator
    lines: list[tuple[float, str]] = []
    peak = [0]
    try:
        t0 = time.perf_counter()
        # a small helper runs the command and prints its children's ru_maxrss: a child forked
        # from this (large) process would count our pages as its own until it execs
        proc = subprocess.Popen([sys.executable, "-c", _MAXRSS_HELPER, *cmd],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True)

        def read_stderr():
            for line in proc.stderr:
                lines.append((time.perf_counter() - t0, line.rstrip()))

        reader = threading.Thread(target=read_stderr, daemon=True)
        reader.start()
        while proc.poll() is None:
            peak[0] = max(peak[0], _tree_rss_bytes(proc.pid))
            time.sleep(0.2)
        wall = time.perf_counter() - t0
        reader.join(5.0)
        helper_out = proc.stdout.read().split()
        big = int(helper_out[-1]) * 1024 if helper_out and helper_out[-1].isdigit() else 0
        rc = int(helper_out[-2]) if len(helper_out) >= 2 else proc.returncode
        if rc != 0:
            tail = "; ".join(text for _, text in lines[-3:])
            res.add("reproduce: failed", float(rc), "exit status", passed=False,
                    note=tail[:200])
            return
        label = "reproduce --quick" if quick else "reproduce (paper's counts)"
        res.add(f"{label}: wall time", wall, "s", "<= 120" if not quick else "",
                (wall <= 120) if not quick else None, note=" ".join(cmd[1:4] + cmd[4:6]))
        res.add(f"{label}: peak memory, process tree", peak[0] / 2 ** 20, "MB",
                "<= 500" if not quick else "", (peak[0] <= 500 * 2 ** 20) if not quick else None,
                note="sum of RSS, sampled every 0.2 s")
        res.add(f"{label}: peak memory, largest process", big / 2 ** 20, "MB",
                "<= 500" if not quick else "", (big <= 500 * 2 ** 20) if not quick else None,
                note="ru_maxrss: the kernel's high-water mark, short spikes included")
        sw = sweeps_table(out)
        res.add(f"{label}: rig time the real rig would need", float(sw["rig_time_s"].sum()) / 3600,
                "h", note=f"virtual; dry-run estimate {float(sw['rig_estimate_s'].sum()) / 3600:.1f} h")
        res.add(f"{label}: matrices measured", float(sw["measurements"].sum() + sw["failed"].sum()),
                "", note=f"{int(sw['positions'].sum())} positions")
        res.add(f"{label}: time in the sweeps", float(sw["wall_time_s"].sum()), "s",
                note=", ".join(f"{r.run} {r.wall_time_s:.1f}" for r in sw.itertuples()))

        def at(prefix):
            return next((t for t, text in lines if text.startswith(prefix)), None)

        t_fit, t_eval, t_end = at("reproduce: fitting"), at("reproduce: evaluating"), \
            at("reproduce: claims")
        if t_fit is not None and t_eval is not None:
            res.add(f"{label}: time in the fit", t_eval - t_fit, "s")
        if t_eval is not None and t_end is not None:
            res.add(f"{label}: time in evaluation + report", t_end - t_eval, "s")
        if t_fit is not None:
            res.add(f"{label}: time before the first sweep and between sweeps",
                    t_fit - float(sw["wall_time_s"].sum()), "s",
                    note="interpreter start, emulator start, per-run setup")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


SECTIONS = {
    "paper": paper_estimator,
    "forward": forward_model,
    "scaling": forward_scaling,
    "ml": ml_estimator,
    "allocator": allocator,
    "sweep": sweep,
    "sweep-scaling": sweep_scaling,
    "fit": fit,
    "fit-flexible": fit_flexible,
    "reproduce": reproduce,
    "observation": observation_targets,
    "calibration-truth": calibration_truth,
    "design": design_targets,
}
