"""`droplet-rig fit`: the sensor, emitter, amplitude and noise models from sweep runs."""

from __future__ import annotations

from pathlib import Path

from threadpoolctl import threadpool_limits

from analysis.errors import InputError
from analysis.files import check_output_file, write_atomic
from lab.progress import Progress

NAME = "fit"
HELP = "fit the sensor, emitter, amplitude and noise models (and per-unit gains) to sweep runs"
DESCRIPTION = (
    "Fit the paper's model families (S, E and one A per emitter power) and per-unit gains and "
    "sensor and emitter offsets jointly to every entry of every matrix of the given run directories "
    "(sensor, emitter, amplitude, amplitude-low sweeps), with saturated, tiny and outlying "
    "entries cut, then the noise model and the stand-ins (cos, sqrt(cos), cos^m, 1/r^2, exp); "
    "then flexible shape-constrained curves for each factor, each factor's kind chosen by "
    "held-out prediction error over sweep positions (the family stays unless the curve wins). "
    "Writes models.json for every estimator's --models option."
)


EXAMPLES = """\
examples:
  droplet-rig fit runs/sensor runs/emitter runs/amplitude runs/amplitude-low -o models.json
  droplet-rig fit runs/* -o models.json --observation firmware --figures figs --report fit.txt
defaults: the observation model is chosen by AIC (--observation auto); per-unit gains fitted.
"""


def add_arguments(p) -> None:
    p.add_argument("runs", nargs="+", metavar="RUNDIR", help="run directories (parts/*.parquet)")
    p.add_argument("-o", "--output", required=True, metavar="MODELS",
                   help="models.json to write (refused if it exists, unless --force)")
    p.add_argument("--force", action="store_true", help="overwrite existing output files")
    p.add_argument("--report", metavar="FILE", help="also write the plain-text fit report here")
    p.add_argument("--figures", metavar="DIR", help="also write Fig. 4a-c (PNG and SVG) here")
    p.add_argument("--adc-ceiling", type=float, metavar="COUNTS",
                   help="entry counts at which readings saturate (default: estimated from the data)")
    p.add_argument("--no-units", action="store_true",
                   help="fit no per-unit gains or offsets (all units identical)")
    p.add_argument("--offset-gauge", choices=("free", "mean-zero"), default="free",
                   help="per-sensor and per-emitter offsets: all free (default; S and E are even, "
                        "so a common offset is observable) or each set constrained to mean zero")
    p.add_argument("--no-stand-ins", action="store_true", help="skip the stand-in comparison")
    p.add_argument("--no-flexible", action="store_true",
                   help="keep the paper's families without fitting the flexible curves and "
                        "comparing them by held-out prediction error")
    p.add_argument("--observation", choices=("auto", "gaussian", "firmware"), default="auto",
                   help="model of a reported entry: auto (default: the one with the lower AIC), "
                        "gaussian (entry = lambda + noise) or firmware (the 2013 firmware's "
                        "max - min of median-of-3 readings)")


def run(args) -> int:
    from calibration import fit_report_text, fit_runs, load_runs, save_models
    from rig.runstore import load_run

    out = Path(args.output)
    targets = [out] + ([Path(args.report)] if args.report else [])
    for t in targets:
        check_output_file(t, force=args.force)
    if args.figures and Path(args.figures).exists() and not Path(args.figures).is_dir():
        raise InputError(f"{args.figures}: not a directory")
    if args.adc_ceiling is not None and not args.adc_ceiling > 0:
        raise InputError(f"--adc-ceiling must be > 0, got {args.adc_ceiling:g}")

    progress = Progress.for_args(args).line

    frames = load_runs(args.runs, reader=load_run)
    _check_sweeps(frames)
    progress(f"fit: read {sum(len(f) for f in frames)} rows from {len(frames)} run(s)")
    # one BLAS thread: the fit's cost is SVDs of tall, narrow Jacobians, where more threads
    # only contend (about 5x slower on a loaded 2-core machine)
    with threadpool_limits(limits=1, user_api="blas"):
        report = fit_runs(frames, adc_ceiling=args.adc_ceiling, fit_units=not args.no_units,
                          offset_gauge=args.offset_gauge, stand_ins=not args.no_stand_ins,
                          observation=args.observation, flexible=not args.no_flexible,
                          progress=progress)
    text = fit_report_text(report)
    try:
        save_models(report, out, force=args.force)
        progress(f"fit: wrote {out}")
        if args.report:
            try:
                write_atomic(Path(args.report), text, exclusive=not args.force)
            except FileExistsError:
                raise InputError(f"{args.report} exists (use --force to overwrite)") from None
            progress(f"fit: wrote {args.report}")
        if args.figures:
            from calibration.figures import save_figures
            from calibration.choice_figures import save_choice_figures
            paths = save_figures(report, args.figures) + save_choice_figures(report, args.figures)
            progress(f"fit: wrote {len(paths)} figure files to {args.figures}")
    except OSError as exc:
        raise InputError(f"{exc.filename or out}: cannot write: {exc.strerror or exc}") from None
    return 0


#: The calibration sweeps the fit needs (any one of each group): S, E and A are fitted jointly,
#: and each is seen only through the sweep that moves its argument.
NEEDED_SWEEPS = (("sensor",), ("emitter",), ("amplitude", "amplitude-low"))


def _check_sweeps(frames) -> None:
    """An InputError saying which calibration sweeps are missing from the runs given."""
    have = set()
    for f in frames:
        if "sweep" in f.columns:
            have.update(str(s) for s in f["sweep"].unique())
    missing = [" or ".join(g) for g in NEEDED_SWEEPS if not have & set(g)]
    if missing:
        raise InputError("fit needs the calibration sweeps sensor, emitter and amplitude "
                         "(amplitude-low for power 250); missing: " + ", ".join(missing)
                         + f" (the runs given hold: {', '.join(sorted(have)) or 'no sweep column'})")

