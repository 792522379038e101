"""Repair of a result line damaged on the wire, accepted only when its own check proves it.

A line fault flips one bit of a byte or loses the byte (``firmware_sim.faults``; a bad cable
does the same); nothing is ever inserted. The result line's layout is fixed
(``rig.result_line``): about half of its bytes are labels, braces and commas whose value is
known, and every other byte is a digit (or the sign and point of a number). So most damage
can be located: a byte that is not what the layout allows at its place was flipped (its
original is one bit away: the flips of a digit are never a comma or a brace, and those of a
comma or a brace never a digit), and a layout that needs more bytes than arrived lost some.

``repair_result_line`` aligns the received bytes with the layout at the least number of such
located faults (a dynamic program over the layout's states; each fault costs one) and
enumerates what the damaged places can have held. A candidate is kept only if it passes the
line's own check: with checksums its CRC-32; without, the printed bearing and heading must be
what the 2013 firmware computes from the printed matrix (``printed_angles_agree``, to 5e-4
deg), and, given the power the matrix was measured at, so must the printed range
(``printed_range_agrees``). The line is accepted only when exactly one candidate passes; when
the damage cannot be located (a digit flipped into another digit, a digit lost from a number
that stays valid) no candidate is the true line, and the check rejects them like any
corrupted line. Fields the check does not cover (the TX id without checksums, and the range
when no power is given) must come out of the alignment with one value, or the line is
rejected.
"""

from __future__ import annotations

import heapq
import itertools
import zlib
from dataclasses import dataclass

import numpy as np

from droplet_firmware import range_algorithms
from rig.result_line import ESTIMATE_TOL_DEG, RnbResult, parse_result_line, ranges_agree

DIGITS = frozenset(b"0123456789")
HEX = frozenset(b"0123456789ABCDEF")
MAX_FAULTS = 12          # located faults beyond which a line is not worth aligning
MAX_PATHS = 64           # alignments of the least cost enumerated
MAX_CANDIDATES = 4096    # candidate lines checked for one received line


@dataclass(frozen=True)
class _Group:
    """`lo`..`hi` bytes from `chars`, belonging to field `field` (None: layout text)."""

    chars: frozenset
    lo: int
    hi: int
    field: str | None


def _layout(n: int, checksum: bool) -> list[_Group]:
    groups: list[_Group] = []

    def text(s: str) -> None:
        groups.extend(_Group(frozenset((b,)), 1, 1, None) for b in s.encode("ascii"))

    def number(name: str, int_digits: int) -> None:
        groups.append(_Group(frozenset(b"-"), 0, 1, name))
        groups.append(_Group(DIGITS, 1, int_digits, name))
        groups.append(_Group(frozenset(b"."), 1, 1, name))
        groups.append(_Group(DIGITS, 6, 6, name))

    text("{Range-> ")
    number("range", 6)
    text(",Bearing-> ")
    number("bearing", 3)
    text(",Heading-> ")
    number("heading", 3)
    text(",ID-> ")
    groups.append(_Group(DIGITS, 1, 5, "id"))
    text(",\\[Lambda]->{")
    for e in range(n):
        text("{")
        for s in range(n):
            groups.append(_Group(DIGITS, 1, 3, f"b{e}_{s}"))
            if s < n - 1:
                text(",")
        text("}" if e == n - 1 else "},")
    text("}}")
    if checksum:
        text(" *")
        groups.append(_Group(HEX, 8, 8, "crc"))
    return groups


_LAYOUTS: dict[tuple[int, bool], list[_Group]] = {}


def _flips(byte: int, chars: frozenset) -> frozenset:
    """The bytes of `chars` one bit away from `byte` (what a flipped `byte` was)."""
    return frozenset(byte ^ (1 << k) for k in range(8)) & chars


def _align(raw: bytes, groups: list[_Group]) -> list[list[tuple[int, frozenset]]]:
    """The least-cost alignments of `raw` with the layout: each a list of (group, the bytes
    that position can hold) in order; [] when none within MAX_FAULTS."""
    end = len(groups)
    # a state is (group, bytes taken in it); layer i holds the states after i received bytes
    # with their least cost and the moves that reach them at that cost
    Back = dict[tuple[int, int], list[tuple[int, tuple[int, int], int, frozenset]]]

    def closure(frontier: dict[tuple[int, int], int], back: Back, i: int) -> None:
        heap = [(c, s) for s, c in frontier.items()]
        heapq.heapify(heap)
        while heap:
            cost, (g, k) = heapq.heappop(heap)
            if cost > frontier.get((g, k), MAX_FAULTS + 1) or g == end:
                continue
            grp = groups[g]
            moves = []
            if k >= grp.lo:
                moves.append(((g + 1, 0), cost, -1, frozenset()))      # the group is complete
            if k < grp.hi:
                moves.append(((g, k + 1), cost + 1, -1, grp.chars))     # a byte lost here
            for nxt, c2, _, what in moves:
                if c2 > MAX_FAULTS:
                    continue
                old = frontier.get(nxt)
                entry = (i, (g, k), g if what else -1, what)
                if old is None or c2 < old:
                    frontier[nxt] = c2
                    back[(i, nxt)] = [entry]
                    heapq.heappush(heap, (c2, nxt))
                elif c2 == old:
                    back[(i, nxt)].append(entry)

    back: Back = {}
    frontier = {(0, 0): 0}
    back[(0, (0, 0))] = []
    closure(frontier, back, 0)
    for i, byte in enumerate(raw):
        nxt: dict[tuple[int, int], int] = {}
        for (g, k), cost in frontier.items():
            if g == end:
                continue
            grp = groups[g]
            if k >= grp.hi:
                continue
            if byte in grp.chars:
                c2, what = cost, frozenset((byte,))
            else:
                what = _flips(byte, grp.chars)
                if not what:
                    continue
                c2 = cost + 1
            if c2 > MAX_FAULTS:
                continue
            state = (g, k + 1)
            entry = (i, (g, k), g, what)
            old = nxt.get(state)
            if old is None or c2 < old:
                nxt[state] = c2
                back[(i + 1, state)] = [entry]
            elif c2 == old:
                back[(i + 1, state)].append(entry)
        if not nxt:
            return []
        best = min(nxt.values())
        frontier = {s: c for s, c in nxt.items() if c <= best + 2}   # a beam: far costlier loses
        closure(frontier, back, i + 1)
    final = (end, 0)
    if final not in frontier:
        return []
    paths: list[list[tuple[int, frozenset]]] = []

    def walk(i: int, state: tuple[int, int], acc: list[tuple[int, frozenset]]) -> None:
        if len(paths) >= MAX_PATHS:
            return
        if (i, state) == (0, (0, 0)):
            paths.append(acc[::-1])
            return
        for pi, pstate, g, what in back.get((i, state), []):
            if g >= 0:
                acc.append((g, what))
            walk(pi, pstate, acc)
            if g >= 0:
                acc.pop()

    walk(len(raw), final, [])
    return paths


def _field_values(path: list[tuple[int, frozenset]], groups: list[_Group]
                  ) -> dict[str, list[bytes]] | None:
    """Every value each field can take along one alignment (the layout text is fixed and
    dropped here); None when one field has more than MAX_CANDIDATES."""
    parts: dict[str, list[frozenset]] = {}
    for g, what in path:
        name = groups[g].field
        if name is not None:
            parts.setdefault(name, []).append(what)
    out: dict[str, list[bytes]] = {}
    for name, sets in parts.items():
        size = 1
        for s in sets:
            size *= len(s)
        if size > MAX_CANDIDATES:
            return None
        out[name] = [bytes(t) for t in itertools.product(*[sorted(s) for s in sets])]
    return out


def _valid_number(v: bytes) -> bool:
    digits = v[1:] if v.startswith(b"-") else v
    whole = digits.split(b".", 1)[0]
    return not (len(whole) > 1 and whole.startswith(b"0"))


def _valid_byte(v: bytes) -> bool:
    return not (len(v) > 1 and v.startswith(b"0")) and int(v) <= 255


def _valid_uint(v: bytes) -> bool:
    return not (len(v) > 1 and v.startswith(b"0"))


def _line(values: dict[str, bytes], n: int, checksum: bool) -> bytes:
    rows = b",".join(b"{" + b",".join(values[f"b{e}_{s}"] for s in range(n)) + b"}"
                     for e in range(n))
    body = (b"{Range-> " + values["range"] + b",Bearing-> " + values["bearing"]
            + b",Heading-> " + values["heading"] + b",ID-> " + values["id"]
            + b",\\[Lambda]->{" + rows + b"}}")
    return body + b" *" + values["crc"] if checksum else body


def repair_result_line(raw: bytes, n: int = 6, checksum: bool = False,
                       power: int | None = None) -> RnbResult | None:
    """The one result line `raw` can be at the least located damage that passes the line's
    check (module docstring), parsed; None when there is none, or more than one."""
    key = (n, checksum)
    groups = _LAYOUTS.get(key)
    if groups is None:
        groups = _LAYOUTS[key] = _layout(n, checksum)
    if not checksum and n != range_algorithms.N:
        return None
    if len(raw) > 2 * len(groups) + 64:
        return None
    found: set[bytes] = set()
    for path in _align(raw, groups):
        fields = _field_values(path, groups)
        if fields is None:
            continue
        ok = {"range": _valid_number, "bearing": _valid_number, "heading": _valid_number,
              "id": _valid_uint}
        for name in list(fields):
            check = ok.get(name, _valid_byte if name.startswith("b") else None)
            if check is not None:
                fields[name] = [v for v in fields[name] if check(v)]
            if not fields[name]:
                break
            # without checksums, a damaged digit of the matrix or of the printed angles is
            # never guessed: the angle check sees only two directions of the 72 totals, and
            # a guessed entry can cancel an undetectable flip elsewhere (opposite sensors'
            # totals cancel exactly). Only the range, which its own check fixes, may vary.
            if not checksum and name != "range" and len(fields[name]) != 1:
                break
        else:
            found |= (_passing_crc(fields, n) if checksum
                      else _passing_estimate(fields, n, power))
        if len(found) > 1:
            return None
    if len(found) != 1:
        return None
    line = found.pop()
    res = parse_result_line(line, n=n, checksum=checksum)   # the strict parser, once more
    return res


def _passing_crc(fields: dict[str, list[bytes]], n: int) -> set[bytes]:
    names = sorted(fields)
    sizes = [len(fields[k]) for k in names]
    if int(np.prod(sizes, dtype=float)) > MAX_CANDIDATES:
        return set()
    out: set[bytes] = set()
    for combo in itertools.product(*[fields[k] for k in names]):
        line = _line(dict(zip(names, combo)), n, True)
        body, crc = line[:-10], line[-8:]
        if b"%08X" % (zlib.crc32(body) & 0xFFFFFFFF) == crc:
            out.add(line)
    return out


def _passing_estimate(fields: dict[str, list[bytes]], n: int, power: int | None) -> set[bytes]:
    """Candidate lines (without checksums) whose printed bearing and heading, and range when
    `power` is given, are what the 2013 firmware computes from their matrix. The id is not
    covered by the check (nor the range without a power): it must have one value."""
    if len(fields["id"]) != 1 or (power is None and len(fields["range"]) != 1):
        return set()
    entries = [f"b{e}_{s}" for e in range(n) for s in range(n)]
    sizes = [len(fields[k]) for k in entries]
    header = len(fields["bearing"]) * len(fields["heading"]) * len(fields["range"])
    if int(np.prod(sizes, dtype=float)) * header > MAX_CANDIDATES:
        return set()
    combos = list(itertools.product(*[fields[k] for k in entries]))
    B = np.array([[int(v) for v in c] for c in combos], dtype=np.uint8).reshape(-1, n, n)
    r = range_algorithms.run(B, 255 if power is None else int(power) & 0xFF)  # [emitter][sensor]
    bearing = np.asarray(range_algorithms.to_degrees(r.bearing), dtype=float)
    heading = np.asarray(range_algorithms.to_degrees(r.heading), dtype=float)
    out: set[bytes] = set()
    for pb, ph, pr in itertools.product(fields["bearing"], fields["heading"], fields["range"]):
        db = np.abs((bearing - float(pb) + 180.0) % 360.0 - 180.0)
        dh = np.abs((heading - float(ph) + 180.0) % 360.0 - 180.0)
        good = (db <= ESTIMATE_TOL_DEG) & (dh <= ESTIMATE_TOL_DEG)
        if power is not None:
            good &= ranges_agree(float(pr), r.range_cm.astype(float))
        for j in np.flatnonzero(good):
            vals = dict(zip(entries, combos[j]))
            vals.update(range=pr, id=fields["id"][0], bearing=pb, heading=ph)
            out.add(_line(vals, n, False))
    return out
