"""A models.json as C for the 2013 firmware: the four model functions of Range_Algorithms.c.

cu-droplet 264557f's estimator calls ``sensor_model``, ``emitter_model`` and
``inverse_amplitude_model`` (and defines ``amplitude_model``). `c_source` writes a C file
that defines exactly these four, with the source's signatures, computed from a ModelSet:
one branch per power the models hold, closed forms for the parametric families and
program-memory tables (linear interpolation, as `TableCurve` evaluates them) for a
tabulated curve, and PCHIP tables (knots, values, slopes; `firmware_pchip`) for the flexible
curve-angular and curve-amplitude models. Each function is the float32 program of
``analysis.estimators.firmware_functions``, so ``estimate --method firmware-2013 --models``
computes what the rebuilt firmware does.

The file carries the shapes and the amplitudes only: the firmware's estimator has no place
for per-channel gains or sensor offsets, so those are left out (the file says so).
"""

from __future__ import annotations

from pathlib import Path

from analysis.estimators.firmware_functions import TableCurve, exported
from analysis.estimators.firmware_pchip import PchipAmplitudeCurve, PchipAngularCurve

__all__ = ["c_source", "write", "FUNCTIONS", "LEFT_OUT_NOTE"]

#: The four definitions the file holds (264557f's Range_Algorithms.h signatures).
FUNCTIONS = (
    "float sensor_model(float alpha)",
    "float emitter_model(float beta)",
    "float amplitude_model(float r, uint8_t power)",
    "float inverse_amplitude_model(float ADC_val, uint8_t power)",
)

LEFT_OUT_NOTE = ("the shapes and amplitudes only: the per-unit sensor/emitter gains and "
                 "sensor offsets of the calibration are left out (the firmware's estimator "
                 "has no place for them)")

_PRELUDE = """\
#include <float.h>
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#ifdef __AVR__
#include <avr/pgmspace.h>
#define RNB_PROGMEM PROGMEM
#define RNB_READ(p) pgm_read_float(p)
#else
#define RNB_PROGMEM
#define RNB_READ(p) (*(p))
#endif
"""


def _function(signature: str, body: list[str]) -> list[str]:
    return [signature, "{"] + ["\t" + line for line in body] + ["}", ""]


def _angular(signature: str, arg: str, curve, table: str) -> tuple[list[str], list[str]]:
    """(file-scope tables, the function) of an angular curve; NaN passes through."""
    if isinstance(curve, (TableCurve, PchipAngularCurve)):
        body = curve.c_body(arg, table)
        return curve.c_tables(table), _function(signature, body)
    return [], _function(signature, [f"if ({arg} != {arg}) return {arg};"] + curve.c_body(arg))


def _amplitude_tables(curves: dict) -> list[str]:
    """The program-memory tables of the PCHIP amplitude curves (``amplitude_<power>_*``)."""
    out = []
    for power, curve in curves.items():
        if isinstance(curve, PchipAmplitudeCurve):
            out += curve.c_tables(f"amplitude_{power}")
    return out


def _per_power(signature: str, arg: str, curves: dict, which: str) -> list[str]:
    body = []
    for power, curve in curves.items():
        if isinstance(curve, PchipAmplitudeCurve):
            lines = getattr(curve, which)(arg, f"amplitude_{power}")
        else:
            lines = getattr(curve, which)(arg)
        body += [f"if (power == {power}) {{"] + ["\t" + line for line in lines] + ["}"]
    # as the 264557f definitions do at a power they do not know
    body += ['printf("ERROR: Unexpected power: %hhu\\r\\n", power);', "return 0;"]
    return _function(signature, body)


def c_source(models, source_name: str = "models.json") -> str:
    """The C file for `models` (InputError naming a model kind it cannot hold)."""
    fns = exported(models)
    tables_s, sensor = _angular(FUNCTIONS[0], "alpha", fns.sensor_curve, "sensor_table")
    tables_e, emitter = _angular(FUNCTIONS[1], "beta", fns.emitter_curve, "emitter_table")
    units = [name for name in ("sensor_gain", "emitter_gain", "sensor_offset_rad", "emitter_offset_rad")
             if getattr(models, name, None) is not None]
    left_out = (f"This calibration's {', '.join(units)} are NOT in this file"
                if units else "This calibration has no per-unit factors")
    header = [
        "/* rnb_models.c: sensor_model, emitter_model, amplitude_model and",
        " * inverse_amplitude_model for cu-droplet 264557f's Range_Algorithms.c,",
        f" * written by `droplet-rig firmware-models` from {source_name}.",
        f" * Powers: {', '.join(str(p) for p in fns.powers)}.",
        " *",
        " * The shapes and the amplitudes only. The firmware's estimator has no place for",
        " * per-channel gains or sensor offsets, so the calibration's per-unit factors are",
        f" * left out. {left_out}.",
        " *",
        " * To use: delete those four functions from Range_Algorithms.c, add this file",
        " * to the build, rebuild and flash. Single precision throughout (avr-gcc's",
        " * double is 32-bit); the branch tests use fabsf and the models' own breakpoints.",
        " */",
        "",
    ]
    lines = header + [_PRELUDE]
    tables = tables_s + tables_e + _amplitude_tables(fns.amplitude_curves)
    if tables:
        lines += tables + [""]
    lines += sensor + emitter
    lines += _per_power(FUNCTIONS[2], "r", fns.amplitude_curves, "c_forward")
    lines += _per_power(FUNCTIONS[3], "ADC_val", fns.amplitude_curves, "c_inverse")
    return "\n".join(lines).rstrip() + "\n"


def write(models, path: str | Path, source_name: str = "models.json") -> str:
    """Write `c_source` to `path`; returns the text."""
    text = c_source(models, source_name)
    Path(path).write_text(text, encoding="ascii")
    return text
