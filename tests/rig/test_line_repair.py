"""Damaged result lines: repaired only where the damage is located and the line's own check
proves the repair; never a matrix the firmware did not print."""

from __future__ import annotations

import numpy as np
import pytest

from rig.line_repair import repair_result_line
from rig.result_line import (ParseError, RnbResult, firmware_range_cm, format_result_line,
                             parse_result_line, printed_angles_agree, printed_range_agrees,
                             range_proves_power)

L0 = np.array([[3, 2, 87, 29, 3, 3], [3, 3, 4, 2, 3, 1], [2, 3, 4, 2, 2, 1],
               [3, 4, 3, 2, 2, 4], [4, 3, 2, 4, 4, 2], [1, 4, 65, 5, 4, 2]]).T  # L[sensor, e]


def true_line(L=L0, power=255, checksum=False) -> bytes:
    """The line the 264557f firmware prints: its range, bearing and heading from L."""
    return format_result_line(L, firmware_range_cm(L, power), None, None, 0, checksum=checksum)


def mangle(line: bytes, rng: np.random.Generator, p: float = 1e-2) -> bytes:
    """The emulator's line faults: a bit flipped, then the byte lost, each with probability p."""
    a = np.frombuffer(line, np.uint8).copy()
    hit = rng.random(a.size) < p
    a[hit] ^= (np.uint8(1) << rng.integers(0, 8, int(hit.sum())).astype(np.uint8))
    return a[rng.random(a.size) >= p].tobytes()


def test_damaged_layout_text_is_repaired_to_the_printed_line():
    good = true_line()
    for bad in (good.replace(b"Bearing", b"Bearng"),          # a byte lost from a label
                good.replace(b"Heading", b"Headi\x6eg".replace(b"n", b"l")),  # a bit flipped
                good.replace(b"},{", b"}l{", 1),             # a comma flipped ('l' = ',' ^ 0x40)
                good.replace(b"\\[Lambda]", b"\\Lambda]"),     # a bracket lost
                good.replace(b"{{", b"{", 1)):                # a brace lost
        with pytest.raises(ParseError):
            parse_result_line(bad)
        res = repair_result_line(bad, power=255)
        assert res is not None, bad
        assert np.array_equal(res.L, L0) and res.range_cm == parse_result_line(good).range_cm


def test_a_lost_comma_is_resegmented_and_proven_by_the_printed_angles():
    good = true_line()
    bad = good.replace(b"{3,2,87,29", b"{3,287,29", 1)        # "2,87" -> "287": entry > 255
    res = repair_result_line(bad, power=255)
    assert res is not None and np.array_equal(res.L, L0)


def test_a_damaged_matrix_digit_is_never_guessed_without_checksums():
    good = true_line()
    # "87" -> "8?": '?' is one bit from '7' only, so the flip is located and undone
    res = repair_result_line(good.replace(b",87,", b",8?,", 1), power=255)
    assert res is not None and np.array_equal(res.L, L0)
    # "29" -> ":9" (':' is one bit from '2' and from '8'): located, but which digit it was
    # would be a guess, and a guessed entry can cancel an undetectable flip elsewhere (the
    # angle check sees two directions of the totals only): rejected
    assert repair_result_line(good.replace(b",29,", b",:9,", 1), power=255) is None
    assert repair_result_line(good.replace(b",87,", b",8,", 1), power=255) is None   # digit lost
    # a digit flipped into another digit is not located at all: the angle check rejects it
    flipped = good.replace(b",87,", b",86,", 1)
    assert not printed_angles_agree(parse_result_line(flipped))
    assert repair_result_line(flipped, power=255) is None


def test_with_checksums_a_damaged_digit_is_repaired_by_the_crc():
    good = true_line(checksum=True)
    bad = good.replace(b",29,", b",:9,", 1).replace(b"Range", b"Rage")
    res = repair_result_line(bad, checksum=True)
    assert res is not None and np.array_equal(res.L, L0)
    assert repair_result_line(good.replace(b",87,", b",86,", 1), checksum=True) is None


def test_the_printed_range_is_checked_against_the_matrix_at_the_power_asked():
    res = parse_result_line(true_line())
    assert printed_range_agrees(res, 255)
    wrong = RnbResult(res.range_cm + 1e-4, res.bearing_deg, res.heading_deg, 0, res.L)
    assert not printed_range_agrees(wrong, 255)
    # the range is the only place a garbled power byte shows: 255 is proven, not 250 or 1
    assert range_proves_power(res, 255)
    assert not range_proves_power(res, 250)
    at250 = parse_result_line(true_line(power=250))
    assert range_proves_power(at250, 250) and not range_proves_power(at250, 255)
    at1 = parse_result_line(true_line(power=1))
    assert not range_proves_power(at1, 255)
    assert not range_proves_power(res, 200)      # an unmodelled power proves nothing


@pytest.mark.parametrize("checksum", [False, True])
def test_at_1e2_noise_no_repaired_line_holds_another_matrix(checksum):
    """200 seeded lines of the firmware's shape through 1e-2 flips and 1e-2 drops: every line
    that parses or is repaired holds the printed matrix, and the repair takes several times
    more lines through than the strict parser."""
    rng = np.random.default_rng(30)
    strict = repaired = 0
    for _ in range(200):
        L = rng.integers(0, 6, (6, 6))
        L[rng.integers(6), rng.integers(6)] = rng.integers(20, 180)
        L[rng.integers(6), rng.integers(6)] = rng.integers(7, 90)
        good = true_line(L, checksum=checksum)
        bad = mangle(good, rng)
        try:
            res = parse_result_line(bad, checksum=checksum)
            if checksum or printed_angles_agree(res):
                strict += 1
                continue
        except ParseError:
            pass
        res = repair_result_line(bad, checksum=checksum, power=255)
        if res is not None:
            repaired += 1
            assert np.array_equal(res.L, L), (good, bad)
            assert printed_range_agrees(res, 255)
    assert repaired > 4 * max(strict, 1)
