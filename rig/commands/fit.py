"""`droplet-rig fit`: the sensor, emitter, amplitude and noise models from sweep runs."""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

from analysis.errors import InputError
from analysis.files import check_output_file

NAME = "fit"
HELP = "fit the sensor, emitter, amplitude and noise models (and per-unit gains) to sweep runs"
DESCRIPTION = (
    "Fit the paper's model families (S, E and one A per emitter power) and per-unit gains and "
    "sensor offsets jointly to every entry of every matrix of the given run directories "
    "(sensor, emitter, amplitude, amplitude-low sweeps), with saturated, tiny and outlying "
    "entries cut, then the noise model and the stand-ins (cos, sqrt(cos), cos^m, 1/r^2, exp). "
    "Writes models.json for every estimator's --models option."
)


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
                   help="fit no per-unit gains or sensor offsets (all units identical)")
    p.add_argument("--offset-gauge", choices=("free", "mean-zero"), default="free",
                   help="per-sensor offsets: all free (default; S is even, so a common offset is "
                        "observable) or constrained to mean zero")
    p.add_argument("--no-stand-ins", action="store_true", help="skip the stand-in comparison")


def _reader():
    """rig.load_run when the rig provides it, else calibration's own parquet reader."""
    import rig
    return getattr(rig, "load_run", None)


def run(args) -> int:
    from calibration import fit_report_text, fit_runs, load_runs, save_models

    out = Path(args.output)
    targets = [out] + ([Path(args.report)] if args.report else [])
    for t in targets:
        check_output_file(t, force=args.force)
    if args.figures and Path(args.figures).exists() and not Path(args.figures).is_dir():
        raise InputError(f"{args.figures}: not a directory")
    if args.adc_ceiling is not None and not args.adc_ceiling > 0:
        raise InputError(f"--adc-ceiling must be > 0, got {args.adc_ceiling:g}")

    def progress(msg):
        print(msg, file=sys.stderr, flush=True)

    frames = load_runs(args.runs, reader=_reader())
    _check_sweeps(frames)
    progress(f"fit: read {sum(len(f) for f in frames)} rows from {len(frames)} run(s)")
    report = fit_runs(frames, adc_ceiling=args.adc_ceiling, fit_units=not args.no_units,
                      offset_gauge=args.offset_gauge, stand_ins=not args.no_stand_ins, progress=progress)
    text = fit_report_text(report)
    try:
        save_models(report, out, force=args.force)
        progress(f"fit: wrote {out}")
        if args.report:
            _write_text(Path(args.report), text)
            progress(f"fit: wrote {args.report}")
        if args.figures:
            from calibration.figures import save_figures
            paths = save_figures(report, args.figures)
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


def _write_text(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)
