"""calibration.design: the candidates' Fisher information against the fit, and the greedy choice."""

import numpy as np
import pandas as pd
import pytest

from analysis.models import Gaussian, ModelSet
from calibration import design, fit_runs
from calibration.synthetic import simulate
from lab import calibrate as dp
from calibration import design_state
from rig import poses


@pytest.fixture(scope="module")
def fitted():
    """A Gaussian-noise fit to the first round's poses, 3 matrices each, from the published truth."""
    truth = ModelSet.published()
    table = poses.first_round()[["range_cm", "theta_deg", "phi_deg", "power"]].copy()
    table["sweep"] = poses.first_round()["kind"]
    frame = simulate(truth, table, np.random.default_rng(18), sigma=2.0, repeats=3)
    frame["run"] = "design"
    rep = fit_runs([frame], stand_ins=False, observation="gaussian")
    return truth, table, rep


def _samples(rep, poses):
    return design.candidate_samples(rep.samples.platform, range_cm=poses["range_cm"].to_numpy(),
                                    theta_rad=np.deg2rad(poses["theta_deg"].to_numpy()),
                                    phi_rad=np.deg2rad(poses["phi_deg"].to_numpy()),
                                    power=poses["power"].to_numpy())


def test_candidate_jacobian_matches_finite_differences_of_the_fit(fitted):
    _, poses, rep = fitted
    sub = poses.iloc[::4].reset_index(drop=True)
    s = _samples(rep, sub)
    info = design.information(rep.joint, rep.fit.values, s, rep.observation, rep.ceiling.value)
    jm = design.joint_at(rep.joint, s)
    th = rep.fit.values
    w, _ = design.entry_weights(jm.predict(th), rep.observation, rep.ceiling.value)
    P = th.size
    U = info.U.reshape(-1, P)
    rows = np.flatnonzero(info.keep.reshape(-1) & (np.abs(w) > 0))
    assert rows.size > 100
    for k in range(P):
        h = 1e-4 * max(1.0, abs(th[k]))
        up, dn = th.copy(), th.copy()
        up[k] += h
        dn[k] -= h
        fd = (jm.predict(up) - jm.predict(dn)) / (2 * h)
        got = U[rows, k] / w[rows]
        scale = np.max(np.abs(fd[rows])) + 1e-12
        assert np.max(np.abs(got - fd[rows])) < 2e-3 * scale, rep.joint.names[k]


def test_predicted_information_inverse_is_the_fitted_covariance(fitted, monkeypatch):
    # the design's safety margin below the ceiling off: the same entries as the fit's cuts
    monkeypatch.setattr(design, "CEILING_SAFETY", 0.0)
    _, poses, rep = fitted
    s = _samples(rep, poses)
    info = design.information(rep.joint, rep.fit.values, s, rep.observation, rep.ceiling.value)
    M = info.matrix(np.full(len(poses), 3))
    se_pred = np.sqrt(np.diag(design.covariance(M)))
    ratio = rep.fit.stderr / se_pred
    assert np.all((ratio > 0.8) & (ratio < 1.25)), str(dict(zip(rep.fit.names, np.round(ratio, 3).tolist())))
    # entries predicted at the ceiling carry nothing
    lam = info.lam.reshape(-1)
    assert not info.keep.reshape(-1)[lam > rep.ceiling.value].any()
    assert np.all(info.U.reshape(-1, M.shape[0])[~info.keep.reshape(-1)] == 0)


def test_greedy_spends_the_budget_on_information_and_reaches_a_target(fitted):
    _, poses, rep = fitted
    s = _samples(rep, poses)
    info = design.information(rep.joint, rep.fit.values, s, rep.observation, rep.ceiling.value)
    a, b, r = design.informative_ranges(s, info)
    preds = design.predictions(rep.joint, rep.fit.values, alpha_max=a, beta_max=b, r_ranges=r)
    held = np.linalg.inv(rep.fit.cov)
    before = design.precision(design.covariance(held), preds)

    def moves(i, idx):
        return np.full(len(idx), 5.0 if i is None else 2.0)

    ch = design.greedy(prior=held, info=info, preds=preds, budget_s=120.0, seconds_per_matrix=0.57,
                       move_from=moves, block=4)
    assert ch.stopped == "budget" and ch.cost_s <= 120.0
    assert ch.precision < before
    # the greedy's cost: the matrices, the move from the start, one move to each further pose
    n_pos = int((ch.repeats > 0).sum())
    assert ch.cost_s == pytest.approx(ch.repeats.sum() * 0.57 + 5.0 + 2.0 * (n_pos - 1))
    # the information it says it added is that of the repeats it chose
    np.testing.assert_allclose(ch.added, info.matrix(ch.repeats), rtol=1e-9, atol=1e-9)
    # a target already met costs nothing
    done = design.greedy(prior=held, info=info, preds=preds, budget_s=120.0,
                         seconds_per_matrix=0.57, move_from=moves, target=before * 1.01)
    assert done.stopped == "target" and not done.picks


def _design_inputs(rep, poses):
    s = _samples(rep, poses)
    info = design.information(rep.joint, rep.fit.values, s, rep.observation, rep.ceiling.value)
    a, b, r = design.informative_ranges(s, info)
    preds = design.predictions(rep.joint, rep.fit.values, alpha_max=a, beta_max=b, r_ranges=r)
    return info, preds, np.linalg.inv(rep.fit.cov)


def test_balancing_weights_follow_each_points_variance(fitted):
    _, poses, rep = fitted
    _, preds, held = _design_inputs(rep, poses)
    cov = design.covariance(held)
    var = np.einsum("kp,pq,kq->k", preds.G, cov, preds.G)
    w = preds.balancing_weights(cov)
    assert w.sum() == pytest.approx(1.0)
    powered = var ** (design.BALANCE_POWER - 1)
    np.testing.assert_allclose(w, powered / powered.sum())
    # the criterion under them is the gradient of sum var^p / p: a point twice as uncertain
    # weighs 2^(p-1) as much
    B = preds.point_weight(w)
    np.testing.assert_allclose(B, (preds.G * w[:, None]).T @ preds.G)
    # nothing known: each curve's points share an equal weight of the curve's
    flat = preds.balancing_weights(np.full_like(cov, np.inf))
    for g in preds.groups:
        assert flat[preds.group == g].sum() == pytest.approx(1.0 / len(preds.groups))


def test_shortlist_keeps_each_curves_best_candidates(fitted):
    _, poses, rep = fitted
    info, preds, held = _design_inputs(rep, poses)
    P = held.shape[0]
    F = np.einsum("cmp,cmq->cpq", info.U, info.U)
    active = np.flatnonzero(np.einsum("cpp->c", F) > 0)
    scale = np.ones(P)
    cost = np.full(active.size, 1.0)
    M = held + 1e-9 * np.eye(P)
    short = design._shortlist(M, F, active, preds, scale, cost, 1, 12)
    assert short.size == 12 and len(set(short.tolist())) == 12
    Minv = np.linalg.inv(M)
    for g in preds.groups:
        Bg = preds.weight({h: float(h == g) for h in preds.groups})
        best = active[int(np.argmax(design._gains(M, F[active], Bg, Minv)))]
        assert best in short, g
    # the low power's curve gets its own candidates: only low-power poses inform it
    powers = poses["power"].to_numpy()
    assert (powers[short] == 250).any() and (powers[short] == 255).any()


@pytest.mark.parametrize("role", ["sensor", "emitter"])
def test_kink_gradient_is_the_error_where_the_breakpoint_moves(role):
    # the published S and E: two branches meeting at a breakpoint b; move the parameters so
    # that b moves out, and the fit's value at its own b is on the inner branch while the
    # truth's is already on the outer one
    from calibration.families import emitter_component, sensor_component
    truth = ModelSet.published()
    model = truth.sensor_model if role == "sensor" else truth.emitter_model
    comp = sensor_component() if role == "sensor" else emitter_component()
    v0 = np.array([model.params[k] for k in comp.free])
    row = design._kink_gradient(comp, v0, np.pi / 2)
    assert row is not None and row.shape == (1, v0.size)
    b0 = comp.build(v0).breakpoint
    grad_b = np.array([(comp.build(v0 + 1e-7 * np.eye(v0.size)[k]).breakpoint - b0) / 1e-7
                       for k in range(v0.size)])
    step = 2e-4 * grad_b / np.linalg.norm(grad_b)
    v1 = v0 + step
    b1 = comp.build(v1).breakpoint
    assert b1 > b0
    err = float(np.real(comp.build(v1)(b1) - comp.build(v0)(b1)))
    assert err == pytest.approx(float(row[0] @ step), rel=0.02)
    # the gradient of the curve at b alone misses most of it: the slope jumps there
    d_at_b, _ = design._component_gradient(comp, v0, np.array([b0 * (1 - 1e-7)]))
    assert abs(float(d_at_b[0] @ step)) < 0.5 * abs(err)
    # no breakpoint within the range judged: no row
    assert design._kink_gradient(comp, v0, 0.5 * b0) is None


def test_the_dry_runs_prior_saturates_where_the_paper_says():
    # the paper: aligned at full power, "the sensors became saturated for R < 12cm"
    import dataclasses

    from analysis.forward import brightness
    truth = ModelSet.published()
    assert truth.adc_ceiling is None
    top = design_state.saturation_level(truth)
    t = poses.PSI_DEG[0]

    def aligned(R):
        return float(np.max(brightness(truth, np.array([R]), np.deg2rad([t]),
                                       np.deg2rad([t + 180.0 - poses.PSI_DEG[0]]), 255)))
    assert aligned(11.0) > top > aligned(13.0)
    assert top == pytest.approx(aligned(12.0))
    # an entry the prior puts at that level carries nothing; a measured ceiling is kept as it is
    _, keep = design.entry_weights(np.array([0.5 * top, top]), truth.noise, top)
    assert keep.tolist() == [True, False]
    assert design_state.saturation_level(dataclasses.replace(truth, adc_ceiling=179.0)) == 179.0


def _path_s(kin, machine, order):
    here, total = np.zeros(3), 0.0
    for k in order:
        total += float(poses.move_times(kin, here, machine[k:k + 1])[0])
        here = machine[k]
    return total


def test_tour_visits_every_position_once_and_shortens_the_nearest_neighbours_path():
    from rig.config import RigConfig
    from rig.kinematics import Kinematics
    cfg = RigConfig()
    kin = Kinematics(cfg.mount, cfg.gantry.settings)
    machine = poses.machine_positions(kin, poses.first_round())
    order = poses.tour(kin, machine)
    assert sorted(order) == list(range(len(machine)))
    stops = np.vstack([np.zeros(3), machine])
    D = np.stack([poses.move_times(kin, a, stops) for a in stops])
    nearest = _path_s(kin, machine, poses._nearest_neighbour(D))
    improved = _path_s(kin, machine, order)
    assert improved < 0.95 * nearest          # round 0: 238 s of moves -> 199 s
    # no single reversal of the path shortens it further (2-opt's fixed point)
    stops = np.vstack([np.zeros(3), machine[order]])
    rng = np.random.default_rng(4)
    for i, j in rng.integers(1, len(stops), size=(200, 2)):
        i, j = min(i, j), max(i, j)
        if i == j:
            continue
        trial = np.concatenate([stops[:i], stops[i:j + 1][::-1], stops[j + 1:]])
        assert _path_s(kin, trial[1:], range(len(trial) - 1)) >= improved - 1e-6
    # a handful of positions: a permutation too
    few = machine[:2]
    assert sorted(poses.tour(kin, few)) == [0, 1]


def test_sensor_facing_away_carries_nothing():
    truth = ModelSet.published()
    s = design.candidate_samples(truth.platform, range_cm=[20.0], theta_rad=[0.0], phi_rad=[0.0],
                                 power=[255])
    obs = Gaussian(2.0)
    lam = np.zeros(36)
    w, keep = design.entry_weights(lam, obs, 179.0)
    assert not keep.any() and np.all(w == 0)
    assert s.n_entries == 36


@pytest.mark.parametrize("text,value", [("0.25%", 0.0025), ("0.01", 0.01)])
def test_target_parsing(text, value):
    assert dp.parse_precision(text) == pytest.approx(value)


@pytest.mark.parametrize("text", ["0%", "150%", "x", "-1%"])
def test_bad_targets_are_input_errors(text):
    from analysis.errors import InputError
    with pytest.raises(InputError, match="--target"):
        dp.parse_precision(text)


@pytest.mark.parametrize("argv,msg", [
    (["calibrate", "--emulate", "--out", "{d}", "--budget", "soon"], "--budget"),
    (["calibrate", "--emulate", "--out", "{d}", "--target", "7 %%"], "--target"),
    (["calibrate", "--emulate"], "--out"),
    (["calibrate", "--out", "{d}"], "--emulate"),
    (["calibrate", "--emulate", "--gantry", "/dev/null", "--out", "{d}"], "--emulate"),
    (["calibrate", "--emulate", "--out", "{d}", "--resume"], "no design.json"),
    (["calibrate", "--emulate", "--out", "{d}", "--world", "/nonexistent.toml"], "no such world"),
    (["calibrate", "--emulate", "--out", "{d}", "--budget", "1m"], "first round"),
])
def test_cli_bad_input_is_one_line_error(tmp_path, capsys, argv, msg):
    from lab.cli import main
    d = tmp_path / "cal"
    rc = main([a.replace("{d}", str(d)) for a in argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("droplet-rig: error: ") and msg in err[0], err


def test_points_plan_keeps_its_order_and_refuses_bad_rows():
    from analysis.errors import InputError
    from rig.plans import make_plan
    pts = [[20.0, 0.0, 180.0, 255, 3, "sensor"], [10.0, -30.0, 150.0, 250, 1, "amplitude-low"]]
    plan = make_plan("points", points=pts)
    got = [(p.pose.range_cm, p.power, p.repeats, p.metadata["sweep"]) for p in plan.points()]
    assert got == [(20.0, 255, 3, "sensor"), (10.0, 250, 1, "amplitude-low")]
    with pytest.raises(InputError, match=r"points\[1\]"):
        make_plan("points", points=[pts[0], [10.0, 0.0, 0.0, 300, 1, "x"]])
    with pytest.raises(InputError, match="points"):
        make_plan("points")


def test_later_rounds_are_held_to_the_rigs_own_pace(monkeypatch):
    """A round that took longer than its dry run (retries for unheard requests) makes the next
    round's dry run smaller by the same factor, so the rounds together keep to the budget."""
    assert dp.pace([]) == 1.0
    assert dp.pace([{"predicted_rig_s": 600.0}]) == 1.0               # not measured yet
    rounds = [{"predicted_rig_s": 600.0, "rig_time_s": 690.0},
              {"predicted_rig_s": 400.0, "rig_time_s": 520.0}]
    assert dp.pace(rounds) == pytest.approx(1210.0 / 1000.0)
    assert dp.pace([{"predicted_rig_s": 100.0, "rig_time_s": 900.0}]) == 2.0   # clipped
    seen = []

    def choose(state, *, budget_s, kin, target):
        seen.append(budget_s)
        return {"points": [], "predicted_rig_s": 0.0, "stopped": "budget"}

    monkeypatch.setattr(dp, "choose", choose)
    for p in (1.0, 1.25):
        dp._plan_round(1, None, budget_left=1000.0, budget=2000.0, kin=None, target=None,
                       rig_pace=p)
    assert seen == [pytest.approx(500.0), pytest.approx(400.0)]


def test_information_products_match_their_definitions():
    rng = np.random.default_rng(4)
    U = rng.normal(size=(7, 5, 3))
    info = design.Information(U, np.zeros(7), np.zeros((7, 5)), np.ones((7, 5), bool))
    k = np.array([0, 2, 0, 1, 0, 0, 3])
    assert np.allclose(info.matrix(k), np.einsum("c,cmp,cmq->pq", k, U, U))
    assert np.array_equal(info.matrix(np.zeros(7)), np.zeros((3, 3)))
    assert np.allclose(info.diagonal(), np.einsum("cmp,cmq->pq", U, U).diagonal())
    assert np.allclose(info.per_candidate(), np.einsum("cmp,cmq->cpq", U, U))
    M = np.eye(3) * 2.0
    B = np.diag([1.0, 2.0, 3.0])
    F = info.per_candidate()
    want = [np.trace(np.linalg.inv(M) @ B) - np.trace(np.linalg.inv(M + f) @ B) for f in F]
    assert np.allclose(design._gains(M, F, B, np.linalg.inv(M), chunk=3), want)


def test_the_low_rank_gains_are_the_full_inverses_gains():
    # a candidate's entries the cuts drop are zero rows of U_c: Woodbury through the others
    rng = np.random.default_rng(5)
    U = rng.normal(size=(9, 6, 4))
    U[rng.random((9, 6)) < 0.5] = 0.0
    U[2] = 0.0                                                  # a candidate with nothing
    info = design.Information(U, np.zeros(9), np.zeros((9, 6)), np.ones((9, 6), bool))
    W = info.rows()
    assert W.shape[1] == int(np.any(U != 0, axis=2).sum(axis=1).max())
    assert np.allclose(np.einsum("crp,crq->cpq", W, W), info.per_candidate())
    A = rng.normal(size=(4, 4))
    M = A @ A.T + np.eye(4)
    Bs = np.stack([(lambda G: G.T @ G)(rng.normal(size=(3, 4))) for _ in range(2)])
    Minv = np.linalg.inv(M)
    got = design._gains_low_rank(Minv, W, Bs, chunk=4)
    for g, B in enumerate(Bs):
        assert np.allclose(got[g], design._gains(M, info.per_candidate(), B, Minv))
    assert got[:, 2] == pytest.approx([0.0, 0.0])
