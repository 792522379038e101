"""The Droplet client on a noisy line, byte by byte (rig.testing.expected_protocol): what a
damaged exchange costs, and that nothing it keeps is unproven."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from rig.droplet import DropletClient, RnbFailed
from rig.result_line import ParseError
from rig.result_line import firmware_range_cm, format_result_line
from rig.testing import expected_protocol

L0 = np.array([[3, 2, 87, 29, 3, 3], [3, 3, 4, 2, 3, 1], [2, 3, 4, 2, 2, 1],
               [3, 4, 3, 2, 2, 4], [4, 3, 2, 4, 4, 2], [1, 4, 65, 5, 4, 2]]).T
L1 = L0 + np.eye(6, dtype=int)


def line(L=L0, power=255) -> bytes:
    """What the 264557f firmware prints after measuring L at `power`."""
    return format_result_line(L, firmware_range_cm(L, power), None, None, 0)


def first(L=L0) -> list[tuple[bytes, bytes]]:
    """A clean measurement: it proves the printed estimate and range are the 2013 firmware's."""
    return [(b"rnb_c 255\n", b"rnb_c 255\r\n" + line(L) + b"\r\n")]


def client(pairs):
    return expected_protocol(DropletClient, pairs, line_timeout=0.5, measure_timeout=0.5)


def test_a_damaged_result_line_is_repaired_once_the_check_is_proven():
    damaged = line(L1).replace(b"Bearing", b"Bearng").replace(b"},{", b"}l{", 1)
    with client(first() + [(b"rnb_c 255\n", b"rnb_c 255\r\n" + damaged + b"\r\n")]) as c:
        assert np.array_equal(c.measure(255).L, L0)
        assert np.array_equal(c.measure(255).L, L1)
    assert c.repaired_lines == 1 and c.diagnostics["repaired line"] == 1


def test_before_any_line_proved_the_check_a_damaged_line_is_rejected():
    damaged = line().replace(b"Bearing", b"Bearng")
    with client([(b"rnb_c 255\n", b"rnb_c 255\r\n" + damaged + b"\r\n")]) as c:
        with pytest.raises(Exception, match="not a result line"):
            c.measure(255)
    assert c.repaired_lines == 0


def test_an_echo_without_its_line_end_gets_a_bare_line_end():
    # the command's "\n" was lost on the way in: the console echoed the text and waits
    pairs = [(b"rnb_c 255\n", b"rnb_c 255"), (b"\n", b"\r\n" + line() + b"\r\n")]
    with client(pairs) as c:
        assert np.array_equal(c.measure(255).L, L0)
    assert c.terminators_sent == 1 and c.last_echo == "ok"


def test_a_garbled_gave_up_is_the_outcome_not_a_line_to_wait_past():
    pairs = [(b"rnb_c 255\n", b"rnb_c 255\r\nERROR: Gave up hearing fzom other drplet.\r\n")]
    with client(pairs) as c:
        with pytest.raises(RnbFailed):
            c.measure(255)
    assert c.diagnostics["garbled outcome"] == 1


def test_a_damaged_echo_is_kept_only_when_the_range_proves_the_power():
    pairs = first() + [
        (b"rnb_c 255\n", b"rnb_c 2\xb55\r\n" + line(L1) + b"\r\n"),          # echo damaged back
        (b"rnb_c 255\n", b"rnb_c 257\r\n" + line(L1, power=1) + b"\r\n")]    # ran at 257 & 0xFF
    with client(pairs) as c:
        c.measure(255)
        assert np.array_equal(c.measure(255).L, L1)
        with pytest.raises(ParseError, match="range disagrees|unverified power"):
            c.measure(255)            # the range of another power: never kept
    assert c.diagnostics["echo damaged, power proven by the range"] == 1


def test_a_printed_range_that_is_not_the_matrix_s_is_rejected_once_proven():
    bad = line(L1).replace(b"Range-> 1", b"Range-> 2", 1)      # a digit of the range flipped
    with client(first() + [(b"rnb_c 255\n", b"rnb_c 255\r\n" + bad + b"\r\n")]) as c:
        c.measure(255)
        with pytest.raises(Exception, match="printed range disagrees"):
            c.measure(255)


def test_damaged_echoes_are_counted_and_only_the_first_of_a_kind_is_a_warning(caplog):
    ok = line()
    pairs = first() + [(b"rnb_c 255\n", b"rnb_x 255\r\n" + ok + b"\r\n"),     # echo garbled
                       (b"rnb_c 255\n", b"rnb_c 2x5\r\n" + ok + b"\r\n"),     # and again
                       (b"rnb_c 255\n", b"rnb_c 25\r\n" + ok + b"\r\n")]      # and again
    with caplog.at_level(logging.DEBUG, logger="rig.droplet"):
        with client(pairs) as c:
            for _ in range(4):
                try:
                    c.measure(255)
                except Exception:
                    pass
    assert c.echoes_damaged == 3 and c.diagnostics["echo mismatch"] == 3
    warned = [r for r in caplog.records if r.levelno == logging.WARNING and "echo of" in r.message]
    assert len(warned) == 1 and "counted, not logged" in warned[0].message
    assert sum("echo of" in r.message for r in caplog.records) == 3      # the rest at DEBUG
