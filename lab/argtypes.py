"""argparse value types and options the commands share (an ``argparse.ArgumentTypeError``
becomes the parser's one-line usage error, exit 2)."""

from __future__ import annotations

import argparse


def positive_int(text: str) -> int:
    """A whole number >= 1."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def add_fleet_option(p: argparse.ArgumentParser) -> None:
    """``--fleet FLEET.json``, as `estimate` and `predict` take it (``analysis.fleet``)."""
    p.add_argument("--fleet", metavar="FLEET.json",
                   help="`fleet calibrate`'s fleet.json: the fleet's shapes, and each row's "
                        "rx_robot's sensor and tx_robot's emitter factors (a robot it lacks: "
                        "the fleet's median, flagged in fleet_flag); leave out --models")
