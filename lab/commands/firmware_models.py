"""`droplet-rig firmware-models`: a models.json as the 2013 firmware's four model functions."""

from __future__ import annotations

from pathlib import Path

from analysis.errors import InputError
from analysis.files import check_output_file, write_atomic
from lab.progress import Progress

NAME = "firmware-models"
HELP = "write a models.json as C: the model functions of the 2013 firmware's Range_Algorithms.c"
DESCRIPTION = (
    "Write a C source file defining exactly sensor_model, emitter_model, amplitude_model and "
    "inverse_amplitude_model with the signatures of cu-droplet 264557f's Range_Algorithms.c, "
    "computed in single precision from the models file: every power it holds, closed forms "
    "for the parametric families, program-memory tables for tabulated ones. The shapes and "
    "amplitudes only: the per-unit gains and sensor offsets are left out (the firmware's "
    "estimator has no place for them). Delete those four functions from Range_Algorithms.c, "
    "add the file, rebuild. `estimate --method firmware-2013 --models MODELS` computes what "
    "the rebuilt firmware does."
)

EXAMPLES = """\
examples:
  droplet-rig firmware-models models.json -o rnb_models.c
  droplet-rig firmware-models models.json -o src/rnb_models.c --force
"""


def add_arguments(p) -> None:
    p.add_argument("models", metavar="MODELS", help="models.json from `droplet-rig fit`")
    p.add_argument("-o", "--output", required=True, metavar="FILE",
                   help="C file to write (refused if it exists, unless --force)")
    p.add_argument("--force", action="store_true", help="overwrite an existing FILE")


def run(args) -> int:
    from analysis.models import ModelSet
    from calibration.firmware_export import LEFT_OUT_NOTE, c_source

    out = check_output_file(args.output, force=args.force)
    models = ModelSet.load(args.models)
    text = c_source(models, Path(args.models).name)
    try:
        write_atomic(out, text)
    except OSError as exc:
        raise InputError(f"{out}: cannot write: {exc.strerror or exc}") from None
    powers = ", ".join(str(p) for p in models.powers)
    Progress.for_args(args).line(f"wrote {out} (powers {powers}): {LEFT_OUT_NOTE}")
    return 0
