"""Opening a rig: the embedded emulator on ptys, or a gantry and a Droplet on real ports.

``check_rig_options`` is the one check of the port options every command shares (``--emulate``
or ``--gantry PORT --droplet PORT``, ``--world``/``--seed``/``--fault`` only with the emulator).
``open_rig`` yields an ``OpenRig``: the two ports, the rig's clock (the emulator's virtual
seconds, None on real hardware) and the emulator's record for start.json. ``run_emulated`` is
``rig.session.run_sweep`` on an emulator that it starts; the run's lock is taken before the
emulator starts, so a second writer is refused at once.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

import firmware_sim
from analysis.errors import InputError
from rig.plans import Plan
from rig.recovery import EngineError
from rig.runstore import RunStore
from rig.session import SweepResult, run_sweep


def check_rig_options(*, emulate: bool, gantry: str | None, droplet: str | None,
                      world: str | None = None, seed: int | None = None,
                      faults: Any = None, need_ports: bool = True) -> None:
    """One line for each way the port options can disagree (``InputError``, exit 2).
    ``need_ports``: real hardware needs both ports here (a resume may read them from its run)."""
    if emulate:
        if gantry or droplet:
            raise InputError("--emulate starts its own ports; leave out --gantry/--droplet")
        if world is not None and not Path(world).is_file():
            raise InputError(f"{world}: no such world file")
        return
    if faults:
        raise InputError("--fault injects faults into the emulator: give --emulate")
    if world is not None or seed is not None:
        raise InputError("--world and --seed are for the emulated rig; leave them out with "
                         "real ports")
    if need_ports and not (gantry and droplet):
        raise InputError("give --emulate, or --gantry PORT and --droplet PORT")


@dataclass
class OpenRig:
    """A rig ready for the run engine."""

    gantry_port: str
    droplet_port: str
    clock: Callable[[], float | None] | None = None
    emulator: dict[str, Any] | None = None     # world, seed, faults, speedup (start.json)
    handle: Any = None                          # the emulator (EmulatorHandle: mount, clock)

    @property
    def ports(self) -> tuple[str, str]:
        return self.gantry_port, self.droplet_port


def _emulator_error(exc: firmware_sim.EmulatorError, world: str | None) -> Exception:
    """The emulator's refusal of its input (a bad world file or --fault) as one input line;
    anything else as a rig failure."""
    if exc.returncode == 2:
        reason = exc.reason.removeprefix("python -m firmware_sim: error: ")
        return InputError(f"{world}: {reason}" if world and reason.startswith("[")
                          else reason or str(exc))
    return EngineError(str(exc).splitlines()[0])


@contextmanager
def open_rig(*, gantry: str | None = None, droplet: str | None = None,
             world: str | None = None, seed: int | None = None,
             faults: dict[str, Any] | list[str] | None = None, speedup: float | None = None,
             starter: Callable[..., Any] | None = None,
             mount: tuple[int, int] | None = None) -> Iterator[OpenRig]:
    """Real ports when both are given, else the embedded emulator (``starter``, by default
    ``firmware_sim.start_emulator``) with ``world``, ``seed``, ``faults``, ``speedup`` and
    ``mount`` (RX id, TX id of the world's robots on the rig)."""
    if gantry is not None and droplet is not None:
        yield OpenRig(gantry, droplet)
        return
    record = {"world": world, "seed": seed, "faults": faults, "speedup": speedup}
    start = starter or firmware_sim.start_emulator
    try:
        kwargs = {k: v for k, v in record.items() if v is not None or k in ("world", "seed")}
        if mount is not None:
            kwargs["mount"] = mount
        emu = start(**kwargs)
    except firmware_sim.EmulatorError as exc:
        raise _emulator_error(exc, world) from None
    with emu:
        yield OpenRig(emu.gantry_port, emu.droplet_port, getattr(emu, "clock", None), record, emu)


def run_emulated(plan: Plan | None, out_dir: str | Path, *, world: str | Path | None = None,
                 seed: int | None = None, speedup: float | None = None,
                 faults: dict[str, Any] | list[str] | None = None,
                 resume: bool = False, starter: Callable[..., Any] | None = None,
                 mount: tuple[int, int] | None = None, **kwargs: Any) -> SweepResult:
    """``run_sweep`` on an embedded emulator.

    On a resume, ``world``, ``seed`` and ``faults`` left None are taken from start.json (the
    emulator the run was started with); given ones must match it unless ``force_resume``."""
    world = str(Path(world).resolve()) if world else None   # a resume may start elsewhere
    given = {"world": world, "seed": seed, "faults": faults}
    store = RunStore.open(out_dir) if resume else None
    try:
        rec = (store.start.get("emulator") or {}) if store is not None else {}
        record = {k: v if v is not None else rec.get(k) for k, v in given.items()}
        record["speedup"] = speedup if speedup is not None else rec.get("speedup")
        if store is not None and record["world"] and not Path(record["world"]).is_file():
            raise InputError(f"{record['world']}: no such world file "
                             f"(recorded in {out_dir}/start.json)")
        if mount is None and store is not None and store.start.get("rx_robot") is not None \
                and store.start.get("tx_robot") is not None:    # resume on the same robots
            mount = (int(store.start["rx_robot"]), int(store.start["tx_robot"]))
        with open_rig(starter=starter, mount=mount, **record) as r:
            return run_sweep(plan, r.gantry_port, r.droplet_port, out_dir,
                             seed=record["seed"], resume=resume, store=store, rig_clock=r.clock,
                             emulator=given if resume else record, **kwargs)
    finally:
        if store is not None:
            store.close()
