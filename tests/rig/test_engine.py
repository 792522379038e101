"""The run engine against fake devices: retries, failures, spurious flags, missed steps,
alarms, lost ports, clean stop and resume."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rig.config import RigConfig, Measure, Run
from rig.droplet import RnbFailed
from rig.result_line import ParseError, RnbResult
from rig.engine import Engine
from rig.protocols import GantryDevice, RnbDevice
from rig.recovery import EngineError
from rig.serial_devices import SerialDroplet, SerialGantry
from rig.gantry import GrblAlarm, Status
from rig.kinematics import Kinematics, MachinePos
from rig.link import Link, LinkLost, LinkTimeout
from rig.plans import PSI_DEG, make_plan
from rig.runstore import INTENSITY_COLUMNS, RunStore, load_run, read_events

KIN = Kinematics()


class FakeGantry:
    """A gantry that goes where it is told, except where the script says otherwise."""

    def __init__(self, missed=(), alarms=(), lost=()):
        self.pos = MachinePos(0.0, 0.0, 0.0)
        self.moves = 0
        self.homes = 0
        self.recovers = 0
        self.reconnects = 0
        self.missed, self.alarms, self.lost = set(missed), set(alarms), set(lost)
        self.enc_error = 0.0

    def start(self):
        return {"banner": "Grbl 1.1h ['$' for help]", "build": "fake"}

    def settings(self):
        return dict(KIN.settings)

    def home(self):
        self.homes += 1
        self.pos = MachinePos(0.0, 0.0, 0.0)
        self.enc_error = 0.0

    def move(self, target, timeout):
        self.moves += 1
        if self.moves in self.lost:
            raise LinkLost("gantry: read failed")
        if self.moves in self.alarms:
            raise GrblAlarm(1, "move")
        self.pos = target
        self.enc_error = 3.0 if self.moves in self.missed else 0.0
        return self.status()

    def status(self):
        return Status("Idle", None, self.pos.as_tuple(), self.pos.x_mm + self.enc_error)

    def recover(self):
        self.recovers += 1
        self.home()

    def reconnect(self, total_s):
        self.reconnects += 1


def matrix_towards(theta_rad, peak=150):
    """A plausible L[sensor, emitter]: sensors facing theta bright."""
    psi = np.radians(PSI_DEG)
    s = np.clip(np.cos(psi - theta_rad), 0, None)
    return np.clip(np.round(np.outer(s, np.ones(6)) * peak) + 10, 0, 255).astype(np.int64)


class FakeDroplet:
    """Outcomes from a script ("ok", "fail", "parse", "timeout", "bg", "spur", "lost", "id"),
    then "ok" forever; matrices point at the gantry's real theta."""

    def __init__(self, gantry, script=()):
        self.g = gantry
        self.script = list(script)
        self.t = 0.0
        self.calls = 0
        self.reconnects = 0

    def start(self):
        return {"id": "0001", "checksum": True, "clock": True}

    def _one(self, kind):
        theta = KIN.pose_of(*self.g.pos.as_tuple()).theta
        self.t += 0.52
        if kind == "ok":
            return RnbResult(20.0, math.degrees(theta), 0.0, 1, matrix_towards(theta))
        if kind == "id":
            return RnbResult(20.0, 0.0, 0.0, 99, matrix_towards(theta))
        if kind == "id0":   # the 264557f rnb_c path never sets the id
            return RnbResult(20.0, math.degrees(theta), 0.0, 0, matrix_towards(theta))
        if kind == "spur":
            return RnbResult(20.0, 0.0, 0.0, 1, matrix_towards(theta + math.pi, peak=20))
        if kind == "bg":
            return RnbResult(0.0, 0.0, 0.0, 1, np.full((6, 6), 5, dtype=np.int64))
        if kind == "fail":
            return RnbFailed("ERROR: Gave up hearing from other droplet.")
        if kind == "parse":
            return ParseError("checksum mismatch")
        if kind == "noise":   # a line of the result line's shape, damaged on the wire
            exc = ParseError("checksum mismatch")
            exc.noise = True
            return exc
        if kind == "timeout":
            return LinkTimeout("droplet: no reply")
        raise AssertionError(kind)

    def measure(self, count, power):
        self.calls += 1
        out = []
        for _ in range(count):
            kind = self.script.pop(0) if self.script else "ok"
            if kind == "lost":
                raise LinkLost("droplet: read failed")
            out.append(self._one(kind))
        return out

    def clock(self):
        return self.t

    def reconnect(self, total_s):
        self.reconnects += 1


def grid_plan(n=3, repeats=2):
    return make_plan("grid", grid={"range_cm": [10.0 + k for k in range(n)],
                                   "theta_deg": [30.0], "phi_deg": [180.0]}, repeats=repeats)


def run(tmp_path, plan, gantry=None, script=(), config=None, name="run", progress=None):
    g = gantry or FakeGantry()
    d = FakeDroplet(g, script)
    store = RunStore.create(tmp_path / name, {"plan": {"name": plan.name, "params": plan.params}})
    eng = Engine(gantry=g, droplet=d, store=store, config=config or RigConfig(), kin=KIN,
                 progress=progress)
    counts = eng.run(plan)
    store.finish("interrupted" if eng.stop_requested else "complete", counts.as_dict())
    return load_run(tmp_path / name), counts, g, d, eng


def test_protocols_are_runtime_checkable():
    g = FakeGantry()
    assert isinstance(g, GantryDevice) and isinstance(FakeDroplet(g), RnbDevice)
    link = Link("loop://")
    assert isinstance(SerialGantry(link, RigConfig()), GantryDevice)
    assert isinstance(SerialDroplet(link, RigConfig()), RnbDevice)
    assert not isinstance(object(), GantryDevice)
    link.close()


def test_clean_run_writes_every_pair_once(tmp_path):
    df, counts, g, d, _ = run(tmp_path, grid_plan(3, 2))
    assert list(zip(df.point, df["repeat"])) == [(p, r) for p in range(3) for r in range(2)]
    assert (df.status == "ok").all() and (df.attempts == 1).all() and not df.spurious.any()
    assert df.req_range_cm.tolist() == [10.0, 10.0, 11.0, 11.0, 12.0, 12.0]
    assert df.cmd_x_mm.tolist()[0] == pytest.approx(-210.0)
    assert df.theta_deg.iloc[0] == pytest.approx(29.7)    # 30 deg lands on a whole 0.9 deg step
    assert df.sweep.unique().tolist() == ["grid"]
    assert d.calls == 3 and g.homes == 1 and counts.ok == 6


def test_retries_are_counted_and_background_is_a_failure(tmp_path):
    df, counts, *_ = run(tmp_path, grid_plan(1, 2), script=["fail", "ok", "parse", "bg"])
    # batch 1: rep0 fail, rep1 ok; batch 2: rep0 parse error; batch 3: rep0 background; then ok
    assert df.attempts.tolist() == [4, 1]
    assert (df.status == "ok").all() and counts.retries == 3


def test_five_failed_attempts_write_a_failed_row(tmp_path):
    df, counts, *_ = run(tmp_path, grid_plan(1, 1), script=["bg", "timeout", "fail", "bg", "fail"])
    row = df.iloc[0]
    assert row.status == "failed" and row.attempts == 5 and counts.failed == 1
    assert df[INTENSITY_COLUMNS].iloc[0].isna().all()    # a failed row's matrix is null
    assert math.isnan(row.fw_range_cm)


def test_attempts_lost_to_line_noise_have_their_own_budget_scaled_to_the_noise_seen(tmp_path):
    # 12 damaged lines in a row, then a good one: the noise rate seen (13/14) asks for far
    # more than 5 tries, so the repeat gets through instead of failing at the fifth
    df, counts, *_ = run(tmp_path, grid_plan(1, 1), script=["noise"] * 12 + ["ok"])
    assert df.status.tolist() == ["ok"] and df.attempts.tolist() == [13]
    assert counts.rejected_lines == 12 and counts.rejected_syntax == 12
    # noise and other failures mixed: the other failures still end the repeat at 5
    df, *_ = run(tmp_path, grid_plan(1, 1), name="mixed",
                 script=["noise", "fail", "noise", "bg", "fail", "noise", "timeout", "fail"])
    assert df.status.tolist() == ["failed"] and df.attempts.tolist() == [8]


def test_the_noise_budget_is_capped_and_a_clean_line_keeps_five(tmp_path):
    cfg = RigConfig(measure=Measure(max_noisy_attempts=9))
    df, counts, *_ = run(tmp_path, grid_plan(1, 1), script=["noise"] * 40, config=cfg)
    assert df.status.tolist() == ["failed"] and df.attempts.tolist() == [9]
    *_, eng = run(tmp_path, grid_plan(4, 5), name="clean")
    assert eng.noisy_attempts_allowed() == 5    # no noise seen: (1/22)**5 < 1e-3 already
    eng._tries, eng._noisy_tries = 1000, 500    # half the lines damaged: 10 for 1e-3
    assert eng.noisy_attempts_allowed() == 10


def test_spurious_points_are_kept_and_flagged(tmp_path):
    cfg = RigConfig(measure=Measure(tx_id=1))
    df, counts, *_ = run(tmp_path, grid_plan(1, 3), script=["ok", "spur", "id"], config=cfg)
    assert df.status.tolist() == ["ok"] * 3
    assert df.spurious.tolist() == [False, True, True] and counts.spurious == 2


def test_id_0_and_8_bit_ids_are_not_spurious(tmp_path):
    cfg = RigConfig(measure=Measure(tx_id=0x101))    # "ok" rows carry id 1: 0x101's low byte
    df, counts, *_ = run(tmp_path, grid_plan(1, 4), script=["ok", "id0", "id", "id0"], config=cfg)
    assert df.spurious.tolist() == [False, False, True, False] and counts.spurious == 1


def test_missed_steps_rehome_and_measure_again(tmp_path):
    g = FakeGantry(missed={2})
    df, counts, g, d, _ = run(tmp_path, grid_plan(3, 2), gantry=g)
    assert len(df) == 6 and df.groupby("point").size().tolist() == [2, 2, 2]
    assert counts.missed_steps == 1 and g.homes == 2
    assert (df.enc_x_mm - df.cmd_x_mm).abs().max() < 1e-9   # no row from the bad position
    ev = [e for e in read_events(tmp_path / "run") if e["event"] == "missed_steps"]
    assert ev[0]["point"] == 1 and ev[0]["enc_x_mm"] - ev[0]["cmd_x_mm"] == pytest.approx(3.0)


def test_alarm_is_cleared_and_the_point_redone(tmp_path):
    g = FakeGantry(alarms={1})
    df, counts, g, *_ = run(tmp_path, grid_plan(2, 2), gantry=g)
    assert len(df) == 4 and counts.alarms == 1 and g.recovers == 1


def test_vanished_ports_reconnect_and_resume_the_point(tmp_path):
    g = FakeGantry(lost={2})
    df, counts, g, d, _ = run(tmp_path, grid_plan(3, 3), gantry=g, script=["ok", "lost"])
    assert list(zip(df.point, df["repeat"])) == [(p, r) for p in range(3) for r in range(3)]
    assert counts.reconnects == 2 and g.reconnects == 1 and d.reconnects == 1
    assert (df.status == "ok").all()


def test_a_point_whose_recoveries_run_out_is_written_failed_and_the_sweep_goes_on(tmp_path):
    g = FakeGantry(alarms={1, 2, 3})               # point 0: the move alarms three times
    cfg = RigConfig(run=Run(max_recoveries=2))
    df, counts, g, *_ = run(tmp_path, grid_plan(3, 2), gantry=g, config=cfg)
    assert list(zip(df.point, df["repeat"])) == [(p, r) for p in range(3) for r in range(2)]
    assert df.status.tolist() == ["failed"] * 2 + ["ok"] * 4
    assert df[INTENSITY_COLUMNS].iloc[:2].isna().all().all()
    assert counts.points_given_up == 1 and counts.alarms == 2 and counts.failed == 2
    ev = [e for e in read_events(tmp_path / "run") if e["event"] == "point_given_up"]
    assert ev[0]["point"] == 0 and "gave up after 2 recoveries" in ev[0]["error"]


def test_points_given_up_in_a_row_stop_the_run(tmp_path):
    g = FakeGantry(alarms=set(range(1, 100)))
    cfg = RigConfig(run=Run(max_recoveries=2, max_points_given_up=2))
    with pytest.raises(EngineError, match="2 points in a row given up"):
        run(tmp_path, grid_plan(4, 1), gantry=g, config=cfg)


def test_garbled_gantry_replies_reset_and_redo_the_point(tmp_path):
    from rig.gantry import GrblProtocolError

    class Garbled(FakeGantry):
        def status(self):
            self.polls = getattr(self, "polls", 0) + 1
            if self.polls in (2, 5):
                raise GrblProtocolError("bad Enc in status report '<Idle|Enc:-1x0>'")
            return super().status()

    g = Garbled()
    df, counts, g, *_ = run(tmp_path, grid_plan(3, 2), gantry=g)
    assert list(zip(df.point, df["repeat"])) == [(p, r) for p in range(3) for r in range(2)]
    assert (df.status == "ok").all() and counts.garbled_replies == 2 and g.recovers == 2


def test_a_refusal_of_a_garbled_command_is_one_failed_attempt_twice_the_same_stops(tmp_path):
    from rig.droplet import CommandRefused

    class Refusing(FakeDroplet):
        def __init__(self, g, refusals):
            super().__init__(g)
            self.refusals = list(refusals)

        def measure(self, count, power):
            if self.refusals:
                return [CommandRefused(f"droplet: ERROR: {self.refusals.pop(0)}")] * count
            return super().measure(count, power)

    g = FakeGantry()
    d = Refusing(g, ["bad argument ( 2 :55 )", "no amplitude table for power 25"])
    store = RunStore.create(tmp_path / "a", {"plan": {}})
    eng = Engine(gantry=g, droplet=d, store=store, kin=KIN)
    counts = eng.run(grid_plan(2, 2))
    assert counts.ok == 4 and counts.garbled_commands == 4 and counts.retries == 4
    g = FakeGantry()
    d = Refusing(g, ["no amplitude table for power 255"] * 9)
    store = RunStore.create(tmp_path / "b", {"plan": {}})
    with pytest.raises(EngineError, match="refuses the request: .*power 255"):
        Engine(gantry=g, droplet=d, store=store, kin=KIN).run(grid_plan(2, 2))


def test_lines_never_accepted_stop_the_run_instead_of_failing_every_row(tmp_path):
    with pytest.raises(EngineError, match="15 result lines in a row rejected"):
        run(tmp_path, grid_plan(5, 4), script=["parse"] * 100)


def test_on_row_gets_every_row_as_stored(tmp_path):
    plan = grid_plan(2, 2)
    g = FakeGantry()
    store = RunStore.create(tmp_path / "run", {"plan": {}})
    seen = []
    eng = Engine(gantry=g, droplet=FakeDroplet(g, ["bg"] * 10), store=store, kin=KIN,
                 on_row=seen.append)
    eng.run(plan)
    store.finish("complete", eng.tally.as_dict())
    df = load_run(tmp_path / "run")
    assert [(r["point"], r["repeat"], r["status"]) for r in seen] == \
        list(zip(df.point, df["repeat"], df.status))
    assert seen[0]["status"] == "failed" and seen[0]["l_s0_e0"] is None
    assert seen[2]["status"] == "ok" and seen[2]["l_s2_e3"] == df.l_s2_e3.iloc[2] > 0


def test_stop_request_finishes_the_point_then_resume_fills_the_rest(tmp_path):
    plan = grid_plan(4, 3)
    seen = []

    def progress(p):
        seen.append(p.positions_done)
        if p.positions_done == 2:
            eng_box[0].request_stop()

    g = FakeGantry()
    d = FakeDroplet(g)
    store = RunStore.create(tmp_path / "run", {"plan": {"name": plan.name, "params": plan.params}})
    eng = Engine(gantry=g, droplet=d, store=store, kin=KIN, progress=progress)
    eng_box = [eng]
    eng.run(plan)
    store.finish("interrupted", eng.tally.as_dict())
    store.close()                                  # one writer at a time: release the lock
    first = load_run(tmp_path / "run")
    assert sorted(set(first.point)) == [0, 1] and len(first) == 6
    store2 = RunStore.open(tmp_path / "run")
    eng2 = Engine(gantry=g, droplet=FakeDroplet(g), store=store2, kin=KIN)
    counts = eng2.run(plan)
    assert counts.rows == 6
    df = load_run(tmp_path / "run")
    assert list(zip(df.point, df["repeat"])) == [(p, r) for p in range(4) for r in range(3)]


def test_out_of_travel_plan_is_refused_before_moving(tmp_path):
    from analysis.errors import InputError
    plan = make_plan("grid", grid={"range_cm": [10.0, 50.0]})
    g = FakeGantry()
    with pytest.raises(InputError, match="out of travel"):
        run(tmp_path, plan, gantry=g)
    assert g.moves == 0 and g.homes == 0


def test_one_broken_batch_is_one_rejected_line_for_the_stop_rule(tmp_path):
    class BatchBreaks(FakeDroplet):
        def measure(self, count, power):
            self.calls += 1
            if self.calls <= 3:        # the batch's summary was garbled: every repeat failed
                return [ParseError("batch ended after 0 of 20 lines")] * count
            return super().measure(count, power)

    g = FakeGantry()
    store = RunStore.create(tmp_path / "run", {"plan": {}})
    counts = Engine(gantry=g, droplet=BatchBreaks(g), store=store, kin=KIN).run(grid_plan(1, 20))
    assert counts.ok == 20 and counts.rejected_lines == 60
