"""Run directories (docs/architecture.md, Run directory): start.json, parts/part-NNNNN.parquet, stop.json, events.jsonl.

One writer at a time: a RunStore holds an exclusive lock (``fcntl.flock`` on
``.lock`` in the run directory) from create/open to ``close()``; a second
writer is refused with RunLocked. A part is written to a hidden temporary name
in ``parts/``, fsynced, then linked to its final name only if that name does not
exist yet (never overwriting: a taken name moves on to the next number), and
the directory fsynced, so a crash never leaves a broken part; a leftover
temporary file is ignored by readers and removed when the run is resumed.
Parts are never rewritten. Each part is written with page checksums (CRC-32)
and verified on read (a flipped bit is a one-line error naming the part), and
carries the run's start.json, uid and session in its key-value metadata, so a
part read alone still says what it is. ``done_pairs`` is the set of
(point, repeat) already on disk, which a resumed run skips. The 36 intensity
columns of a failed row are null.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import time
import uuid
from pathlib import Path
from typing import Any, Callable

import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from analysis.errors import InputError
from analysis.files import fsync_dir, refused_write, write_atomic, write_atomic_with
from analysis.jsonsafe import json_safe
from rig.locks import lock_dir, read_lock
from rig.status import RunState, RunStatus

N = 6
INTENSITY_COLUMNS = [f"l_s{i}_e{j}" for i in range(N) for j in range(N)]
PART_RE = re.compile(r"^part-(\d{5,})\.parquet$")

#: The fixed columns and their types; plan metadata columns follow them.
BASE_SCHEMA: list[tuple[str, pa.DataType]] = [
    ("point", pa.int64()), ("repeat", pa.int32()), ("attempts", pa.int32()),
    ("status", pa.string()), ("spurious", pa.bool_()),
    *[(c, pa.uint8()) for c in INTENSITY_COLUMNS],
    ("req_range_cm", pa.float64()), ("req_theta_deg", pa.float64()), ("req_phi_deg", pa.float64()),
    ("range_cm", pa.float64()), ("theta_deg", pa.float64()), ("phi_deg", pa.float64()),
    ("cmd_x_mm", pa.float64()), ("cmd_y_deg", pa.float64()), ("cmd_z_deg", pa.float64()),
    ("cmd_x_steps", pa.int64()), ("cmd_y_steps", pa.int64()), ("cmd_z_steps", pa.int64()),
    ("enc_x_mm", pa.float64()), ("power", pa.int32()),
    ("fw_range_cm", pa.float64()), ("fw_bearing_deg", pa.float64()),
    ("fw_heading_deg", pa.float64()), ("fw_id", pa.int64()),
    ("t_virtual_s", pa.float64()), ("t_wall_s", pa.float64()),
]
BASE_COLUMNS = [name for name, _ in BASE_SCHEMA]
_BASE_SET = frozenset(BASE_COLUMNS)


def _meta_type(v: Any) -> pa.DataType:
    if isinstance(v, bool):
        return pa.bool_()
    if isinstance(v, int):
        return pa.int64()
    if isinstance(v, float):
        return pa.float64()
    return pa.string()


def rows_to_table(rows: list[dict[str, Any]]) -> pa.Table:
    """Rows (dicts with BASE_COLUMNS plus metadata) as a typed Arrow table."""
    fields = [pa.field(n, t) for n, t in BASE_SCHEMA]
    extra: dict[str, pa.DataType] = {}
    for row in rows:
        for k, v in row.items():
            if k not in extra and k not in _BASE_SET and v is not None:
                extra[k] = _meta_type(v)
    fields += [pa.field(k, t) for k, t in extra.items()]
    missing = [c for c in BASE_COLUMNS if c not in rows[0]] if rows else []
    if missing:
        raise ValueError(f"row lacks columns {missing[:5]}")
    return pa.Table.from_pylist(rows, schema=pa.schema(fields))


def _write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    write_atomic(path, json.dumps(json_safe(data), indent=2, sort_keys=True) + "\n")


#: Key-value metadata keys of every part.
META_START, META_UID, META_SESSION = b"droplet_rig.start", b"droplet_rig.uid", b"droplet_rig.session"
def _read_json(path: Path) -> dict[str, Any]:
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except FileNotFoundError:
        raise InputError(f"{path}: missing") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a JSON object")
    return data


def part_files(run_dir: str | Path) -> list[Path]:
    """The finished parts of a run, in order (temporary leftovers excluded)."""
    parts = Path(run_dir) / "parts"
    if not parts.is_dir():
        return []
    found = []
    for p in parts.iterdir():
        m = PART_RE.match(p.name)
        if m:
            found.append((int(m.group(1)), p))
    return [p for _, p in sorted(found)]


def _check_run_dir(path: Path) -> None:
    if not path.is_dir():
        raise InputError(f"{path}: no such run directory")
    if not (path / "start.json").is_file():
        raise InputError(f"{path}: not a run directory (no start.json)")


#: Columns a part must have to be a run part, and the kind of type each needs.
_PART_KINDS: dict[str, Callable[[pa.DataType], bool]] = {
    "point": pa.types.is_integer, "repeat": pa.types.is_integer,
    "attempts": pa.types.is_integer,
    "status": lambda t: pa.types.is_string(t) or pa.types.is_large_string(t),
    **{c: pa.types.is_integer for c in INTENSITY_COLUMNS},
}


def _read_part(p: Path, columns: list[str] | None = None) -> pa.Table:
    try:
        schema = pq.read_schema(p)
    except (pa.ArrowException, OSError) as exc:
        raise InputError(f"{p}: unreadable part: {_first_line(exc)}") from None
    for name in (columns if columns is not None else _PART_KINDS):
        kind = _PART_KINDS.get(name)
        if kind is None:
            continue
        i = schema.get_field_index(name)
        if i < 0:
            raise InputError(f"{p}: not a run part (no column {name!r})")
        if not kind(schema.field(i).type):
            raise InputError(f"{p}: not a run part (column {name!r} is {schema.field(i).type})")
    try:
        return pq.read_table(p, columns=columns, page_checksum_verification=True)
    except (pa.ArrowException, OSError) as exc:
        what = "corrupt part" if "checksum" in str(exc).lower() else "unreadable part"
        raise InputError(f"{p}: {what}: {_first_line(exc)}") from None


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def load_run(path: str | Path) -> pd.DataFrame:
    """All rows of a run directory as a DataFrame, sorted by (point, repeat)."""
    path = Path(path)
    _check_run_dir(path)
    tables = [_read_part(p) for p in part_files(path)]
    if not tables:
        schema = pa.schema([pa.field(n, t) for n, t in BASE_SCHEMA])
        return schema.empty_table().to_pandas()
    table = pa.concat_tables(tables, promote_options="default")
    df = table.to_pandas()
    return df.sort_values(["point", "repeat"], kind="stable").reset_index(drop=True)


class RunStore:
    """Writes one run directory: buffered rows flushed into atomic parts, under the run's lock."""

    def __init__(self, path: Path, start: dict[str, Any], *, lock_fd: int | None = None):
        self.path = path
        self.start = start
        self.parts_dir = path / "parts"
        self.session = uuid.uuid4().hex
        self._lock_fd = lock_fd
        self._rows: list[dict[str, Any]] = []
        self._last_flush = time.monotonic()
        existing = part_files(path)
        self._next = (int(PART_RE.match(existing[-1].name).group(1)) + 1) if existing else 0
        self._meta = self._part_metadata()
        self.rows_written = 0

    # -- creation ------------------------------------------------------------
    @classmethod
    def create(cls, path: str | Path, start: dict[str, Any]) -> "RunStore":
        """Make a new run directory with start.json, locked (refuses an existing path)."""
        path = Path(path)
        if path.exists():
            raise InputError(f"{path}: already exists (use --resume {path} to continue a run)")
        if not path.parent.is_dir():
            raise InputError(f"{path.parent}: no such directory")
        # built under a hidden name and renamed: a crash never leaves a run directory
        # without its start.json (which could be neither resumed nor re-created); the lock
        # is taken before the rename, so no other session can open it in between
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir()
        (tmp / "parts").mkdir()
        _write_json_atomic(tmp / "start.json", start)
        fd = lock_dir(tmp)
        try:
            os.rename(tmp, path)
        except OSError:
            os.close(fd)
            shutil.rmtree(tmp, ignore_errors=True)
            raise InputError(f"{path}: already exists (use --resume {path} to continue a run)") from None
        fsync_dir(path.parent)
        return cls(path, start, lock_fd=fd)

    @classmethod
    def open(cls, path: str | Path) -> "RunStore":
        """Reopen a run directory to resume it: takes its lock (RunLocked when another session
        holds it), then removes leftover temporary files and ends a line cut by a kill."""
        path = Path(path)
        _check_run_dir(path)
        fd = lock_dir(path)
        try:
            start = _read_json(path / "start.json")
            parts = path / "parts"
            parts.mkdir(exist_ok=True)
            for p in list(parts.iterdir()) + list(path.iterdir()):
                if p.name.startswith(".") and ".tmp" in p.name and p.is_file():
                    p.unlink()
            events = path / "events.jsonl"
            if events.exists() and events.stat().st_size:
                with open(events, "rb+") as fh:      # a line cut by a kill: end it, so the
                    fh.seek(-1, os.SEEK_END)         # next event starts on a line of its own
                    if fh.read(1) != b"\n":
                        fh.write(b"\n")
            return cls(path, start, lock_fd=fd)
        except BaseException:
            os.close(fd)
            raise

    def record_resume(self, entry: dict[str, Any]) -> None:
        """Append what this resume was given to start.json ``resumes`` (atomic rewrite) and
        remove the previous session's stop.json: the run is being written again."""
        self.start = {**self.start, "resumes": [*(self.start.get("resumes") or []), entry]}
        _write_json_atomic(self.path / "start.json", self.start)
        self._meta = self._part_metadata()
        (self.path / "stop.json").unlink(missing_ok=True)

    def close(self) -> None:
        """Release the run directory's lock (rows still buffered are not written: flush first)."""
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    def __enter__(self) -> "RunStore":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _part_metadata(self) -> dict[bytes, bytes]:
        start = json.dumps(json_safe(self.start), sort_keys=True)
        return {META_START: start.encode("utf-8"),
                META_UID: str(self.start.get("uid") or "").encode("utf-8"),
                META_SESSION: self.session.encode("ascii")}

    # -- reading -------------------------------------------------------------
    def done_pairs(self) -> set[tuple[int, int]]:
        """(point, repeat) pairs already on disk or buffered."""
        done: set[tuple[int, int]] = set()
        for p in part_files(self.path):
            t = _read_part(p, columns=["point", "repeat"])
            done.update(zip(t.column("point").to_pylist(), t.column("repeat").to_pylist()))
        done.update((r["point"], r["repeat"]) for r in self._rows)
        return done

    # -- writing -------------------------------------------------------------
    def add(self, row: dict[str, Any]) -> None:
        self._rows.append(row)

    def maybe_flush(self, every_rows: int, every_s: float) -> bool:
        """Flush when `every_rows` rows are buffered or `every_s` seconds passed since the last."""
        if self._rows and (len(self._rows) >= every_rows
                           or time.monotonic() - self._last_flush >= every_s):
            self.flush()
            return True
        return False

    def flush(self) -> Path | None:
        """Write the buffered rows as the next part (atomic, never over an existing part);
        None when nothing is buffered."""
        self._last_flush = time.monotonic()
        if not self._rows:
            return None
        table = rows_to_table(self._rows)
        table = table.replace_schema_metadata({**(table.schema.metadata or {}), **self._meta})

        def write(tmp: Path) -> None:
            pq.write_table(table, tmp, compression="zstd", write_page_checksum=True)

        while True:
            final = self.parts_dir / f"part-{self._next:05d}.parquet"
            self._next += 1
            try:
                write_atomic_with(final, write, exclusive=True)
                break
            except FileExistsError:
                continue                      # a name taken (by another writer): the next one
            except OSError as exc:            # a full disk: name the part it was writing
                self._next -= 1
                raise refused_write(exc, final) from exc
        self.rows_written += len(self._rows)
        self._rows.clear()
        return final

    def event(self, kind: str, **info: Any) -> None:
        """Append one line to events.jsonl (homing, missed steps, alarms, reconnects, resumes)."""
        rec = {"t_wall_s": time.time(), "event": kind, **info}
        with open(self.path / "events.jsonl", "a", encoding="utf-8") as fh:
            fh.write(json.dumps(json_safe(rec)) + "\n")
            fh.flush()
            os.fsync(fh.fileno())

    def finish(self, status: str, counts: dict[str, Any]) -> None:
        """Flush and write stop.json (status: complete, interrupted, port_lost or error).
        When the system refuses the rows (a full disk), stop.json is still written if it
        can be (status error, the rows not saved counted: a resume measures them again),
        and the OSError is raised."""
        try:
            self.flush()
        except OSError as exc:
            lost = len(self._rows)
            self._rows.clear()
            what = exc.strerror or " ".join(str(exc).split()) or type(exc).__name__
            _write_json_atomic(self.path / "stop.json", {
                **counts, "status": RunStatus.ERROR, "rows_not_saved": lost,
                "error": counts.get("error") or f"{self.parts_dir}: the system refused a "
                                                 f"write ({what})"})
            raise
        _write_json_atomic(self.path / "stop.json", {"status": status, **counts})


def read_part_metadata(part: str | Path) -> dict[str, Any]:
    """What a part says about itself: ``uid``, ``session`` and the run's ``start`` (start.json
    as it was when the part was written); {} for a part written before parts carried them."""
    p = Path(part)
    try:
        meta = pq.read_schema(p).metadata or {}
    except (pa.ArrowException, OSError) as exc:
        raise InputError(f"{p}: unreadable part: {_first_line(exc)}") from None
    if META_START not in meta:
        return {}
    try:
        start = json.loads(meta[META_START])
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise InputError(f"{p}: its start metadata is not valid JSON") from None
    return {"uid": meta.get(META_UID, b"").decode("utf-8", "replace"),
            "session": meta.get(META_SESSION, b"").decode("utf-8", "replace"), "start": start}


def read_columns(path: str | Path, columns: list[str]) -> dict[str, list[Any]]:
    """Some columns of every part of a run as lists (parts in order; no pandas)."""
    path = Path(path)
    _check_run_dir(path)
    out: dict[str, list[Any]] = {c: [] for c in columns}
    for p in part_files(path):
        t = _read_part(p)
        for c in columns:
            out[c] += t.column(c).to_pylist() if c in t.column_names else [None] * t.num_rows
    return out


def _start_fault(start: dict[str, Any]) -> str | None:
    """What is wrong with start.json's shape, naming the key (None: nothing)."""
    plan = start.get("plan")
    if not isinstance(plan, dict):
        return "plan: missing or not an object"
    if not isinstance(plan.get("name"), str):
        return "plan.name: missing or not a string"
    if not isinstance(plan.get("params"), dict):
        return "plan.params: missing or not an object"
    config = start.get("config", {})
    if not isinstance(config, dict) or not all(isinstance(v, dict) for v in config.values()):
        return "config: not an object of tables"
    emu = start.get("emulator")
    if emu is not None:
        if not isinstance(emu, dict):
            return "emulator: not an object"
        for key, kinds in (("world", (str,)), ("seed", (int,)), ("speedup", (int, float)),
                           ("faults", (list, dict))):
            v = emu.get(key)
            if v is not None and (isinstance(v, bool) or not isinstance(v, kinds)):
                return f"emulator.{key}: not a {kinds[0].__name__} or null"
        faults = emu.get("faults")
        if isinstance(faults, list) and not all(isinstance(f, str) for f in faults):
            return "emulator.faults: not a list of DEVICE.KEY=VALUE strings"
    return None


def read_start(path: str | Path) -> dict[str, Any]:
    """A run's start.json, its shape checked (InputError naming the key)."""
    path = Path(path)
    _check_run_dir(path)
    start = _read_json(path / "start.json")
    bad = _start_fault(start)
    if bad:
        raise InputError(f"{path / 'start.json'}: {bad}")
    return start


def read_stop(path: str | Path) -> dict[str, Any] | None:
    p = Path(path) / "stop.json"
    return _read_json(p) if p.exists() else None


def read_events(path: str | Path) -> list[dict[str, Any]]:
    p = Path(path) / "events.jsonl"
    if not p.exists():
        return []
    out = []
    for n, line in enumerate(p.read_bytes().splitlines(), 1):
        try:
            rec = json.loads(line.decode("utf-8"))
        except UnicodeDecodeError:      # lines are written as ASCII: a cut never makes this
            raise InputError(f"{p}: line {n} is not UTF-8 text") from None
        except json.JSONDecodeError:
            continue  # a line cut by a crash
        if isinstance(rec, dict):
            out.append(rec)
    return out


def _ended_unlogged(events: list[dict[str, Any]], stop: dict[str, Any] | None) -> int:
    """1 when the last session wrote its stop.json but not its session_end event (a disk
    that refused the event after stop.json): it ended, it was not killed. Else 0."""
    kinds = [e.get("event") for e in events if e.get("event") in ("session_start", "session_end")]
    return int(stop is not None and bool(kinds) and kinds[-1] == "session_start")


def killed_rig_time_s(path: str | Path, events: list[dict[str, Any]] | None = None) -> float:
    """The rig time of the sessions that never ended (killed): from each one's ``rig_clock``
    event (the clock when it began) to the latest rig clock (``t_virtual_s``) among the rows
    its parts hold. Rows it measured but had not written are lost with their time."""
    path = Path(path)
    events = read_events(path) if events is None else events
    began: dict[str, float] = {}
    current = None
    for e in events:
        kind = e.get("event")
        if kind == "session_start":
            current = None
        elif kind == "rig_clock" and e.get("session"):
            current = str(e["session"])
            began[current] = float(e.get("clock_s") or 0.0)
        elif kind == "session_end" and current is not None:
            began.pop(current, None)
            current = None
    if not began:
        return 0.0
    latest: dict[str, float] = {}
    for part in part_files(path):
        try:
            session = (pq.read_schema(part).metadata or {}).get(META_SESSION, b"").decode()
            if session not in began:
                continue
            t = pc.max(pq.read_table(part, columns=["t_virtual_s"]).column(0)).as_py()
        except (pa.ArrowException, OSError, KeyError, UnicodeDecodeError):
            continue
        if t is not None and math.isfinite(t):
            latest[session] = max(latest.get(session, t), float(t))
    return float(sum(max(0.0, latest[s] - began[s]) for s in latest))


def summarize(path: str | Path) -> dict[str, Any]:
    """A run's summary: plan, positions, ok/failed/spurious, retries, rig and wall time, state."""
    from rig.plans import plan_from_params  # plans do not depend on the store

    path = Path(path)
    start = read_start(path)
    stop = read_stop(path)
    df = load_run(path)
    events = read_events(path)
    try:
        plan = plan_from_params(start["plan"]["name"], start["plan"]["params"])
        planned = {(pt.index, r) for pt in plan.points() for r in range(pt.repeats)}
        n_positions = len({i for i, _ in planned})
    except (KeyError, TypeError, InputError):
        planned, n_positions = set(), None
    done = set(zip(df["point"].tolist(), df["repeat"].tolist())) if len(df) else set()
    ended = [e for e in events if e.get("event") == "session_end"]
    killed_rig_s = killed_rig_time_s(path, events)
    sessions = sum(1 for e in events if e.get("event") == "session_start")
    ok = df["status"] == "ok" if len(df) else None
    complete = stop is not None and stop.get("status") == RunStatus.COMPLETE and not (planned - done)
    holder = None if complete or _stopped(path, events) else read_lock(path)
    running = None
    if holder is not None:
        running = dict(holder, **_running_so_far(df, events))
    state = (RunState.COMPLETE if complete else
             RunState.RUNNING if running is not None else RunState.RESUMABLE)
    return {
        "run_dir": str(path),
        "uid": start.get("uid"),
        "md": start.get("md") or {},
        "plan": start.get("plan", {}).get("name"),
        # distinct (point, repeat) pairs of the plan on disk, and rows beyond one a pair
        "measured": len(done & planned) if planned else len(done),
        "duplicates": len(df) - len(done),
        "positions_planned": n_positions,
        "positions_measured": int(df["point"].nunique()) if len(df) else 0,
        "measurements_planned": len(planned) if planned else None,
        "ok": int(ok.sum()) if ok is not None else 0,
        "failed": int((~ok).sum()) if ok is not None else 0,
        "spurious": int(df["spurious"].sum()) if len(df) else 0,
        "retries": int((df["attempts"] - 1).sum()) if len(df) else 0,
        "missing": len(planned - done) if planned else None,
        "rig_time_s": sum(float(e.get("rig_time_s") or 0.0) for e in ended) + killed_rig_s,
        "rig_time_killed_s": killed_rig_s,
        "wall_s": sum(float(e.get("wall_s") or 0.0) for e in ended),
        "sessions": sessions,
        # the session writing now is not a killed one, nor one whose end event the disk refused
        "sessions_killed": max(0, sessions - len(ended) - _ended_unlogged(events, stop)
                               - (running is not None)),
        "state": state,
        # the live session (pid, host, since; its rig time and rows on disk so far) or None
        "running": running,
        "stop_status": stop.get("status") if stop else None,
        "stop_error": stop.get("error") if stop else None,
        # failed attempts by cause and recoveries, summed over the sessions that ended
        "faults": {k: sum(int(e.get(k) or 0) for e in ended) for k in FAULT_COUNTS},
    }


def _stopped(path: Path, events: list[dict[str, Any]]) -> bool:
    """Whether the last session wrote its stop.json (it holds the lock only until close)."""
    try:
        stopped_at = (path / "stop.json").stat().st_mtime
    except OSError:
        return False
    starts = [float(e.get("t_wall_s") or 0.0) for e in events if e.get("event") == "session_start"]
    return not starts or stopped_at >= starts[-1]


def _running_so_far(df: pd.DataFrame, events: list[dict[str, Any]]) -> dict[str, Any]:
    """The running session's rig time and rows so far, from the rows already on disk (the
    engine flushes every few seconds): rows stamped after its ``session_start``; rig time
    as the span of their virtual clock, else of their wall clock."""
    starts = [e for e in events if e.get("event") == "session_start"]
    t0 = float(starts[-1].get("t_wall_s") or 0.0) if starts else 0.0
    mine = df[df["t_wall_s"] >= t0] if len(df) and "t_wall_s" in df.columns else df.iloc[:0]
    rig = 0.0
    if len(mine):
        virt = mine["t_virtual_s"].dropna() if "t_virtual_s" in mine.columns else mine.iloc[:0]
        if len(virt) > 1:
            rig = float(virt.max() - virt.min())
        else:
            rig = float(mine["t_wall_s"].max() - t0)
    return {"rig_time_s": rig, "rows": int(len(mine))}


#: Per-session counts (stop.json, session_end events) that `droplet-rig runs` reports.
FAULT_COUNTS = ("rejected_lines", "rejected_syntax", "rejected_checksum", "rejected_estimate",
                "repaired_lines", "garbled_commands", "garbled_replies", "rnb_errors",
                "timeouts", "background", "reconnects", "alarms", "missed_steps",
                "points_given_up", "moves_sent_again", "holds_resumed", "terminators_sent",
                "echoes_damaged")
