"""The fit's passes: each a declared record, all run by one loop over a shared state.

A ``Pass`` says which entries it fits (``entries``: a mask of the state), how they are
weighted (``weights``: unit weights, the robust noise scale, or the noise model), what it
fits to them (``mean``: lambda itself, or the observation model's mean of a reported entry at
lambda), the robust loss and its scale (in whitened residuals: counts under unit weights,
noise sd otherwise), what it needs set up first (``before``) and what it leaves for the next
pass (``then``: noise scale, outlier rows, cuts, the observation model's parameters).
``run_passes(state, passes)`` runs them in order, each pass starting where the previous one
stopped (parameters shared by name).

``COMMON_PASSES`` find the shapes robustly and the cuts; then each member of the observation
model has its own passes (``MEMBER_PASSES``): the Gaussian member today's weighted pass, the
firmware statistic two passes fitting its mean, its conversion sigma refitted between them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.special import expit

from calibration import cuts, observation_fit
from calibration.fitting import FitResult, fit_least_squares
from calibration.joint import JointModel, Units
from calibration.samples import Samples

INITIAL_MIN_COUNTS = 6.0     # pass 0/1: entries measured below this are left out
START_SCALE_COUNTS = 20.0    # pass 0: robust loss scale from the generic start
SOFT_L1_SCALE_COUNTS = 5.0   # pass 1: robust loss scale before the noise is known
HUBER_SCALE_SD = 3.0         # pass 2: robust loss scale in noise sd
#: An entry this many robust sds off the fit is an outlier (a row: see OUTLIER_ROW_FRACTION).
#: A guard against gross errors, so beyond the entries' own tails: the firmware's statistic
#: (max - min of medians) has a heavy right tail, and at a conversion sigma of 2.4 one entry in
#: a thousand lay beyond 5 robust sds of clean data; cut (with the 28 rows they made outliers),
#: they bent E by 0.2-0.3 % of its peak near its breakpoint.
OUTLIER_SD = 8.0
OUTLIER_ROW_FRACTION = 0.25  # a row with this fraction of outlier entries is an outlier row
#: Unheard rows: a request TX never heard that the firmware took for heard (background noise
#: alone reached its not-heard threshold) is a matrix of background at a known pose. Each row
#: is heard or unheard, a two-component mixture: the heard one the fit at the row's pose, the
#: unheard one the background level in every entry. Its share starts at UNHEARD_PRIOR and is
#: found by EM from the rows (UNHEARD_EM_STEPS); each row's posterior of being heard weights
#: its entries, and a row more likely unheard than heard is left out.
UNHEARD_PRIOR = 0.01
UNHEARD_EM_STEPS = 25
SUBSAMPLE_ENTRIES = 60000    # passes 0 and 1 use every k-th row to stay near this many entries
NEAR_ZERO_ENTRIES = 10000    # the firmware passes use every k-th row's tiny entries, about this many
#: A member whose first pass stopped unconverged goes on where its reduced chi-square is at most
#: this (on a wrong model it is far above: 11-55 on the table worlds' families).
FITS_TO_NOISE_CHI2 = 1.2
#: The firmware passes stop after this many evaluations: on its own data the statistic converges
#: in 4-10; where it is the wrong model (Gaussian readings) it would wander for hundreds. A first
#: pass that stops unconverged ends the member there (no sigma refit, no second pass): its AIC
#: at the stop is what the choice compares.
FIRMWARE_MAX_NFEV = 20
#: The second firmware pass also stops at a step predicted to lower chi2 by less than this (a
#: twentieth of the unit a standard error spans): it runs only where the first found the
#: statistic fits its entries, so its weights are the statistic's own sd. The first pass has no
#: such stop: that it does not converge is how a wrong model shows.
FIRMWARE_GAIN_TOL = 0.05
FIRMWARE_FIRST_NFEV = 15     # the first pass (6-7 evaluations on the worlds measured)
START_SD_COUNTS = 2.0        # the noise sd assumed for the saturation cut before any fit


@dataclass
class FitState:
    """What the passes share: the data, the factors, the masks and noise scales found so far.

    Masks are (N,) bool over ``samples`` (``clean``: entries not in an outlier row;
    ``candidates``: clean, not saturated, not tiny by the robust fit); ``sd`` is the per-entry weight (counts) of the
    current pass; ``values`` the last pass's parameters by name."""

    samples: Samples
    comps: tuple                    # (S, E, {power: A_p}) components
    top: float | None               # the ADC ceiling (counts)
    fit_units: bool
    offset_gauge: str
    noise_fitter: Callable          # (residual counts, lambda) -> a noise fit with .sd_at
    progress: Callable[[str], None] | None = None
    forced: bool = False            # the member is forced: it runs all its passes
    subsample: np.ndarray | None = None
    candidates: np.ndarray | None = None
    clean: np.ndarray | None = None
    used: np.ndarray | None = None
    sat: np.ndarray | None = None
    small: np.ndarray | None = None
    pole: np.ndarray | None = None
    outlier_entries: np.ndarray | None = None
    bad_rows: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    unheard_rows: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    heard: np.ndarray | None = None         # per row: the posterior that its request was heard
    unheard_share: float = 0.0              # the mixture's share of unheard rows
    mad_sd: float = 1.0
    sd: np.ndarray | float = 1.0
    noise: object = None
    observed: np.ndarray | None = None      # the firmware passes' entries (tiny ones included)
    observed_start: np.ndarray | None = None   # every k-th row's of them (the first pass)
    observation: object = None              # the member's observation model (analysis.observation)
    obs_sd: np.ndarray | None = None        # its sd at the fitted intensities (counts)
    values: dict | None = None
    joint: JointModel | None = None
    result: FitResult | None = None
    #: ``fit_pass``'s ``prior`` for every pass (the flexible curves' roughness prior), or None
    prior: Callable | None = None

    def log(self, msg: str) -> None:
        if self.progress is not None:
            self.progress(msg)


@dataclass(frozen=True)
class Pass:
    """One least-squares pass: entries and weights (state attribute names), loss and scale,
    and ``then``, what it derives from its solution for the passes after it."""

    name: str
    entries: str                    # "subsample" | "candidates" | "used" | "observed"
    weights: str                    # "unit" | "mad_sd" | "sd" | "obs_sd"
    loss: str                       # "linear" | "huber" | "soft_l1"
    f_scale: float                  # robust scale, in whitened residuals
    mean: str = "lambda"            # "lambda" | "observation" (the state's observation model)
    max_nfev: int = 200             # residual evaluations at most
    gain_tol: float = 0.0           # stop at a step predicted to lower chi2 by less
    before: Callable[[FitState], None] | None = None
    then: Callable[[FitState], None] | None = None
    when: Callable[[FitState], bool] | None = None   # fit only if true (``then`` runs either way)


def fit_pass(*, samples: Samples, keep: np.ndarray, comps, sd, start: dict | None, loss: str,
             f_scale: float, fit_units: bool, fixed_units: Units | None, offset_gauge: str,
             extra_params: int = 0, observation=None, max_nfev: int = 200,
             row_weight: np.ndarray | None = None, lean: bool | None = None,
             prior=None, gain_tol: float = 0.0) -> tuple[JointModel, FitResult]:
    """One least-squares fit of the joint model to the entries ``keep`` (sd in counts): of
    lambda itself, or of the mean of a reported entry at lambda under ``observation``;
    ``row_weight`` (per row, 0-1) scales each row's weights (its sd by 1 / sqrt(weight));
    ``lean``: the solver (``fitting.fit_least_squares``); ``prior(model, joint)``: a model that
    appends pseudo-entries (``extra_y``, ``extra_sd``) to the fitted ones (a roughness prior);
    ``gain_tol``: stop at a step predicted to lower chi2 by less (``fitting.fit_least_squares``)."""
    S, E, amps = comps
    sub = samples.subset(keep)
    joint = JointModel(sub, S, E, amps, fit_units=fit_units, fixed_units=fixed_units,
                       offset_gauge=offset_gauge)
    model = joint if observation is None else observation_fit.ObservedModel(joint, observation)
    x0 = joint.x0 if start is None else start_for(joint, start)
    sd_sub = np.broadcast_to(np.asarray(sd, dtype=float), samples.y.shape)[keep]
    if row_weight is not None:
        sd_sub = sd_sub / np.sqrt(np.maximum(row_weight[samples.row[keep]], 1e-12))
    y = sub.y
    if prior is not None:
        model = prior(model, joint)
        y, sd_sub = np.concatenate([y, model.extra_y]), np.concatenate([sd_sub, model.extra_sd])
    res = fit_least_squares(model, y, sd_sub, x0, loss=loss, f_scale=f_scale,
                            max_nfev=max_nfev, extra_params=extra_params, lean=lean,
                            gain_tol=gain_tol)
    if prior is not None:       # the statistics of the entries alone (the covariance keeps both)
        n = sub.y.size
        r = res.residuals[:n]
        res = dataclasses.replace(res, n=n, chi2=float(r @ r), residuals=r,
                                  prediction=res.prediction[:n],
                                  rms_counts=float(np.sqrt(np.mean((sub.y - res.prediction[:n]) ** 2))))
    return joint, res


def start_for(joint: JointModel, values_by_name: dict) -> np.ndarray:
    """A start vector for ``joint`` taking every parameter it shares by name from a previous fit."""
    x = joint.x0.copy()
    for k, name in enumerate(joint.names):
        if name in values_by_name:
            x[k] = values_by_name[name]
    return np.clip(x, joint.lower, joint.upper)


def by_name(joint: JointModel, res: FitResult) -> dict:
    return dict(zip(joint.names, res.values))


def run_passes(state: FitState, passes) -> FitState:
    """Run ``passes`` in order on ``state`` (the loop of the fit)."""
    for p in passes:
        if p.when is not None and not p.when(state):
            state.log(f"fit: pass {p.name} skipped")
            if p.then is not None:
                p.then(state)
            continue
        if p.before is not None:
            p.before(state)
        keep = getattr(state, p.entries)
        sd = 1.0 if p.weights == "unit" else getattr(state, p.weights)
        state.joint, state.result = fit_pass(
            samples=state.samples, keep=keep, comps=state.comps, sd=sd, start=state.values,
            loss=p.loss, f_scale=p.f_scale, fit_units=state.fit_units, fixed_units=None,
            offset_gauge=state.offset_gauge, max_nfev=p.max_nfev,
            observation=state.observation if p.mean == "observation" else None,
            row_weight=None if p.weights == "unit" else state.heard, prior=state.prior,
            lean=True if state.prior is not None else None, gain_tol=p.gain_tol)
        state.values = by_name(state.joint, state.result)
        if p.then is not None:
            p.then(state)
    return state


# -- what each pass leaves for the next ------------------------------------------------------

def mad_sd(e: np.ndarray) -> float:
    return float(1.4826 * np.median(np.abs(e - np.median(e))))


def outlier_rows(samples: Samples, z: np.ndarray, considered: np.ndarray) -> np.ndarray:
    """Rows where at least OUTLIER_ROW_FRACTION of the considered entries are beyond OUTLIER_SD."""
    n_rows = len(samples.rows)
    total = np.bincount(samples.row[considered], minlength=n_rows)
    bad = np.bincount(samples.row[considered & (np.abs(z) > OUTLIER_SD)], minlength=n_rows)
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(total > 0, bad / np.maximum(total, 1), 0.0)
    return np.flatnonzero((bad >= 1) & (frac >= OUTLIER_ROW_FRACTION))


def background_level(y: np.ndarray, lam: np.ndarray) -> float:
    """What an entry reads with no signal (counts): the median of the entries the fit expects
    none in (lambda < 0.5 counts); about 0.4 sd for rounded Gaussian readings clipped at 0, the
    statistic's 2-5 counts on the 2013 firmware."""
    quiet = lam < 0.5
    return float(np.median(y[quiet])) if quiet.any() else 0.0


def heard_posterior(samples: Samples, lam: np.ndarray, sd: float, top: float | None,
                    background: float) -> tuple[np.ndarray, float]:
    """Per row, the posterior that its request was heard (the mixture described at
    ``UNHEARD_PRIOR``), and the unheard share the EM found. The evidence is the row's entries where the fit expects
    signal (lambda >= 3 sd), their prediction capped at the ceiling ``top``: 2 x the
    log-likelihood ratio of background over the fit is the sum of the entries'
    ((y - lambda)^2 - (y - background)^2) / sd^2. A row without such an entry has no evidence
    (posterior 1: its entries are what background reads under either component).
    ``background``: what an entry reads with no signal (``background_level``)."""
    y = samples.y
    bright = lam >= cuts.SD_MARGIN * sd
    pred = lam[bright] if top is None else np.minimum(lam[bright], top)
    yb = y[bright]
    gain = ((yb - pred) ** 2 - (yb - background) ** 2) / (sd * sd)
    n_rows = len(samples.rows)
    half_lr = 0.5 * np.bincount(samples.row[bright], weights=gain, minlength=n_rows)
    seen = np.bincount(samples.row[bright], minlength=n_rows) > 0
    heard = np.ones(n_rows)
    share = UNHEARD_PRIOR
    if not seen.any():
        return heard, 0.0
    for _ in range(UNHEARD_EM_STEPS):
        p = expit(np.log(share / (1.0 - share)) + half_lr[seen])
        share = float(np.clip(p.mean(), 1e-6, 0.5))
    heard[seen] = 1.0 - expit(np.log(share / (1.0 - share)) + half_lr[seen])
    return heard, share


def _clean_rows(st: FitState, lam: np.ndarray, z: np.ndarray, sd: float, pole: np.ndarray) -> None:
    """Outlier rows (their entries disagree with the fit wherever signal is expected), unheard
    rows (background only where the fit expects signal) and the clean mask of the other rows."""
    expected_sat = cuts.saturated(np.zeros_like(lam), lam, st.top, sd) | pole
    small = cuts.tiny(lam, sd)
    background = background_level(st.samples.y, lam)
    # an entry the fit expects (almost) nothing in is far off when it is far from what no signal
    # reads, not from lambda: the firmware's statistic reads 2-5 counts there
    z = np.where(small, (st.samples.y - np.maximum(lam, background)) / sd, z)
    considered = ~expected_sat & (~small | (np.abs(z) > OUTLIER_SD))
    st.heard, st.unheard_share = heard_posterior(st.samples, lam, sd, st.top, background)
    st.unheard_rows = np.flatnonzero(st.heard < 0.5)
    st.bad_rows = np.union1d(outlier_rows(st.samples, z, considered), st.unheard_rows)
    st.clean = ~np.isin(st.samples.row, st.bad_rows)


def after_robust(st: FitState) -> None:
    """After the soft_l1 passes: the noise scale (MAD), outlier rows, entries by fitted intensity."""
    res = st.result
    y = st.samples.y
    lam = st.joint.predict(res.values, st.samples)
    st.mad_sd = max(mad_sd(res.residuals[np.abs(res.residuals) < 10 * SOFT_L1_SCALE_COUNTS]), 0.1)
    st.log(f"fit: pass 1 (soft_l1): noise sd ~ {st.mad_sd:.2f} counts (MAD)")
    pole = cuts.near_pole(st.samples.r, st.samples.power, st.joint.models(res.values)[2])
    _clean_rows(st, lam, (y - lam) / st.mad_sd, st.mad_sd, pole)
    sat = cuts.saturated(y, lam, st.top, st.mad_sd) | pole
    st.candidates = st.clean & ~sat & ~cuts.tiny(lam, st.mad_sd)


def after_huber(st: FitState) -> None:
    """After the Huber pass: outlier rows again, outlier entries, the noise model of the inliers,
    and the entries of the weighted pass (cuts at that noise)."""
    res, s, sd1 = st.result, st.samples, st.mad_sd
    y = s.y
    lam = st.joint.predict(res.values, s)
    z = (y - lam) / sd1
    st.log(f"fit: pass 2 (huber, {res.n} entries): rms {res.rms_counts:.2f} counts, "
           f"{res.nfev} evaluations")
    pole = cuts.near_pole(s.r, s.power, st.joint.models(res.values)[2])
    _clean_rows(st, lam, z, sd1, pole)
    clean = st.clean
    keep = clean & ~cuts.saturated(y, lam, st.top, sd1) & ~cuts.tiny(lam, sd1)
    sat = cuts.saturated(y, lam, st.top, sd1) & ~pole
    far_off = np.abs(z) > OUTLIER_SD
    inl = keep & ~(clean & ~sat & far_off) & ~pole
    noise = st.noise_fitter((y - lam)[inl], lam[inl])
    sd = noise.sd_at(lam)
    del z
    st.sat = cuts.saturated(y, lam, st.top, sd) & ~pole
    st.small = cuts.tiny(lam, sd) & ~st.sat & ~pole
    st.pole = pole
    # outliers among the entries the fit will use: the saturation cut at the noise model's sd
    # (narrower than the robust scale's) keeps entries the robust cut had called saturated
    st.outlier_entries = clean & ~st.sat & ~pole & far_off
    st.used = clean & ~st.sat & ~st.small & ~pole & ~st.outlier_entries
    st.sd = sd


def after_weighted(st: FitState) -> None:
    """After the weighted pass: the noise model refitted on its residuals (the Gaussian member)."""
    res, s = st.result, st.samples
    lam = st.joint.predict(res.values, s)
    st.noise = st.noise_fitter((s.y - lam)[st.used], lam[st.used])
    st.observation = observation_fit.gaussian_of(st.noise)
    st.log(f"fit: pass 3 (weighted, {int(st.used.sum())} entries): chi2/dof {res.reduced_chi2:.3f}, "
           f"noise {st.noise.model} sigma {st.noise.sigma:.3f} counts, {res.nfev} evaluations")


def _lam(st: FitState) -> np.ndarray:
    """lambda (counts) of every entry at the last pass's solution."""
    return st.joint.predict(st.result.values, st.samples)


def _firmware_levels(st: FitState, lam: np.ndarray, sigma: float):
    """(ambient, background entries) of the firmware statistic from the entries near zero and
    the saturated ones."""
    s = st.samples
    base = st.clean & ~st.pole & ~st.outlier_entries
    y0 = s.y[base & (lam < observation_fit.NEAR_ZERO_COUNTS)]
    if st.top is None:
        return observation_fit.DEFAULT_AMBIENT, y0
    sat = st.clean & ~st.pole & (lam > st.top + observation_fit.SATURATED_BEYOND_SD * np.asarray(st.sd))
    return observation_fit.ambient_from_saturation(s.y[sat], sigma=sigma), y0


def _observed_sd(st: FitState, lam: np.ndarray) -> np.ndarray:
    """The observation model's sd (counts) at the observed entries (1 elsewhere: unused)."""
    sd = np.ones_like(lam)
    sd[st.observed] = st.observation.sd(lam[st.observed])
    return sd


def start_firmware(st: FitState) -> None:
    """Before the firmware passes: its sigma from the background entries, its ambient from the
    saturated ones, its entries (tiny ones included, every k-th row's) and weights."""
    s = st.samples
    lam = _lam(st)
    ambient, y0 = _firmware_levels(st, lam, 1.0)
    sigma = observation_fit.sigma_from_background(y0, ambient=ambient, fallback_sd=st.mad_sd)
    ambient, _ = _firmware_levels(st, lam, sigma)
    st.observation = observation_fit.firmware(sigma, ambient)
    tiny = st.clean & ~st.sat & ~st.pole & ~st.outlier_entries & ~st.used
    k = max(1, int(np.ceil(int(tiny.sum()) / NEAR_ZERO_ENTRIES)))
    st.observed = st.used | (tiny & (s.row % k == 0))
    n_obs = int(st.observed.sum())
    st.observed_start = st.observed & (s.row % max(1, int(np.ceil(n_obs / SUBSAMPLE_ENTRIES))) == 0)
    st.obs_sd = _observed_sd(st, lam)
    st.log(f"fit: firmware statistic: sigma {sigma:.3f} counts from {y0.size} background entries, "
           f"ambient {ambient:.2f} counts; {int(st.observed.sum())} entries")


def _going_on(st: FitState) -> bool:
    """A member goes on after its first pass if it converged there, fits its entries to their
    noise already (slow there, not the wrong model), or is forced."""
    return bool(st.result.success) or st.result.reduced_chi2 <= FITS_TO_NOISE_CHI2 or st.forced


def refit_firmware(st: FitState) -> None:
    """Between the firmware passes: the conversion sigma by maximum likelihood at the fitted
    intensities, the ambient again at that sigma, the weights at the new model."""
    if not _going_on(st):           # the wrong model for these data: its AIC at the stop
        st.log(f"fit: pass 3 (firmware mean, {st.result.n} entries): not converged in "
               f"{st.result.nfev} evaluations, chi2/dof {st.result.reduced_chi2:.3f}")
        return
    lam = _lam(st)
    obs = observation_fit.fit_firmware_sigma(st.observation, st.samples.y[st.observed], lam[st.observed])
    ambient, _ = _firmware_levels(st, lam, obs.sigma)
    st.observation = observation_fit.firmware(obs.sigma, ambient)
    st.obs_sd = _observed_sd(st, lam)
    st.log(f"fit: pass 3 (firmware mean, {st.result.n} entries): chi2/dof "
           f"{st.result.reduced_chi2:.3f}, {st.result.nfev} evaluations; sigma {obs.sigma:.3f}, "
           f"ambient {ambient:.2f} counts")


def finish_firmware(st: FitState) -> None:
    """After the last firmware pass: its entries are the fit's, the residual summary (the
    statistic's moments at the used entries only: at every entry they would cost ~25 arrays of
    a million)."""
    lam = _lam(st)[st.observed]
    st.used = st.observed
    st.noise = st.noise_fitter(st.samples.y[st.used] - st.observation.mean(lam), lam)
    st.log(f"fit: pass 4 (firmware mean, {st.result.n} entries): chi2/dof "
           f"{st.result.reduced_chi2:.3f}, residual mean {st.noise.mean:+.3f} counts, "
           f"{st.result.nfev} evaluations")


def _log_start(st: FitState) -> None:
    st.log(f"fit: pass 0 (soft_l1, 1/{row_stride(st.samples)} of rows): rms "
           f"{st.result.rms_counts:.2f} counts, {st.result.nfev} evaluations")


#: The shapes robustly: from generic starts on a row subsample, then on all clean rows.
COMMON_PASSES = (
    Pass("start", entries="subsample", weights="unit", loss="soft_l1", f_scale=START_SCALE_COUNTS,
         then=_log_start),
    Pass("robust", entries="subsample", weights="unit", loss="soft_l1",
         f_scale=SOFT_L1_SCALE_COUNTS, then=after_robust),
    Pass("huber", entries="candidates", weights="mad_sd", loss="huber", f_scale=HUBER_SCALE_SD,
         then=after_huber),
)

#: Each member's passes after the common ones: weighted least squares of its mean.
MEMBER_PASSES = {
    "gaussian": (
        Pass("weighted", entries="used", weights="sd", loss="linear", f_scale=1.0,
             then=after_weighted),
    ),
    "firmware": (
        Pass("firmware", entries="observed_start", weights="obs_sd", loss="linear", f_scale=1.0,
             mean="observation", max_nfev=FIRMWARE_FIRST_NFEV, before=start_firmware,
             then=refit_firmware),
        Pass("firmware-final", entries="observed", weights="obs_sd", loss="linear", f_scale=1.0,
             mean="observation", max_nfev=FIRMWARE_MAX_NFEV, gain_tol=FIRMWARE_GAIN_TOL,
             then=finish_firmware, when=_going_on),
    ),
}


def row_stride(samples: Samples) -> int:
    """Every k-th row keeps the subsample near SUBSAMPLE_ENTRIES entries."""
    n_rows = len(samples.rows)
    per_row = max(samples.n_entries / max(n_rows, 1), 1.0)
    return max(1, int(np.ceil(n_rows * per_row / SUBSAMPLE_ENTRIES)))


def first_entries(samples: Samples, top: float | None) -> np.ndarray:
    """Before any fit: entries measured at least INITIAL_MIN_COUNTS and below the saturation cut."""
    y = samples.y
    return (y >= INITIAL_MIN_COUNTS) & ~cuts.saturated(y, None, top, START_SD_COUNTS)
