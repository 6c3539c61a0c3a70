//! The simulation-error method (report 2.3.6): fit parameters so that the nonlinear model,
//! driven by the measured voltage, reproduces the measured angles.
//!
//! ```text
//! min_p  1/2 sum_k [ w_alpha^2 (alpha_meas(k) - alpha_sim(k, p))^2
//!                  + w_theta^2 (theta_meas(k) - theta_sim(k, p))^2 ]
//! s.t.   p_lo <= p <= p_hi,   x_{k+1} = Phi(x_k, V_meas(k), p)  (RK2 or RK4 at Ts)
//! ```
//!
//! The simulation error is a smooth function of `p` through the whole trajectory, so its
//! Jacobian is the simulation sensitivity `S_k = dx_k/dp`, propagated exactly with the
//! integrator's own derivatives: `S_{k+1} = A_d(x_k) S_k + dPhi/dp(x_k)` (`step_sens`,
//! `step_param_sens`). Parameters are worked in log units, `p = p_warm exp(z)`, so the steps
//! are relative and the very different magnitudes (1e-5 to 1e-3) do not matter; the bounds
//! become a box on `z`. The solver is a projected Levenberg-Marquardt (a bounded Gauss-Newton
//! with a trust region expressed by the damping, Marquardt-scaled). The simulation fills the
//! weighted residual Jacobian `J` (`2N x n`, a few MB), and each step is the least-squares
//! solution of `[J; sqrt(lambda) D] dz = [-r; 0]` by Householder QR (faer), not of the normal
//! equations `(J'J + lambda D^2) dz = -J'r`: forming `J'J` squares the condition number, and
//! the log-unit columns of `Jp`, `Jtot` and `Ks` are close to collinear on a weakly exciting
//! log. One QR of `[J r]` per Jacobian, then per damping a small QR of `[R; sqrt(lambda) D]`
//! (MINPACK's arrangement).
//!
//! Defaults (chosen on units drawn +-25 % from the report, `tests/scenario/unseen_plants.rs`):
//! the fit starts from the report's values and fits `Jp, Jtot, Br, Bp` *and* `Ks` (a unit's
//! cable stiffness is as unknown as the rest, and a wrong fixed `Ks` biases the others), with
//! both angles weighted equally. The report fits alpha only (theta weight 0): on the rig theta
//! shifts away from the cable's zero through static friction, which the model lacks, and
//! fitting it degraded alpha there. On a unit's own simulation, alpha alone left `Bp` 2.6-4.4 %
//! off on the shipped sine + sawtooth (its interval missing the truth), both angles 0.2 %. On
//! a rig whose arm sticks, cut the record to where the arm moves, or pass `w_theta = 0`.
//!
//! Accuracy on 12 unseen units x 2 noise seeds (1.5 mrad noise, quantised, through the shipped
//! scenarios; figures in `docs/identification.md`): every parameter within 0.5 % on the sine +
//! sawtooth; on the chirp within 0.4 % except Bp (within 1.8 %). The model has no static friction: on the simulator with the
//! dead-zone friction model the errors grow to about 2 %, and with Coulomb friction plus
//! stiction (the arm sticks whenever the sawtooth is below the breakaway voltage) the fit is
//! wrong. On such data use larger voltages, or cut the record to where the arm moves.
//!
//! Uncertainty: the Newey-West sandwich `H^-1 S H^-1` (`H = J'J = R'R`, `H^-1 = R^-1 R^-T` from
//! the QR of `J`; `S` the residual gradients' covariance with `hac_lag` samples of
//! autocorrelation), in physical units. Quantisation and
//! model error make the residuals coloured, and the white-residual `sigma^2 (J'J)^-1` (still
//! available as `hac_lag = 0`) held the truth in 95 of 240 cases on those units, the sandwich in
//! 240 of 240. Each
//! parameter whose 95 % interval is wider than `warn_rel_ci` (5 %) is named in
//! `SemResult::warnings`: the log does not excite it enough to identify it.

use super::{nrmse, IdentError, Record};
use faer::linalg::solvers::SolveLstsq;
use faer::{Col, Mat, Par};
use nalgebra::{DMatrix, DVector, Matrix4, Vector4};
use qube_plant::integrate::{step_param_sens, step_sens};
use qube_plant::{IdParam, Method, Model, Params, State};
use serde::Serialize;

/// How the simulation starts.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InitialState {
    /// Measured angles of the first sample, zero velocities (experiments start at rest).
    AtRestFromData,
    /// Measured angles and velocities from a line through the first `n` samples.
    FromData {
        /// Samples of the line fit.
        n: usize,
    },
    /// A given state.
    Given([f64; 4]),
}

/// Settings of a SEM fit. Build with `Default` and adjust; [`SemSettings::validate`] runs at
/// the start of [`sem`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SemSettings {
    /// Parameters to fit (others stay at the warm start). Default: Jp, Jtot, Br, Bp.
    pub params: Vec<IdParam>,
    /// Bounds as factors of the warm start, per parameter: `[lo * p0, hi * p0]`.
    pub bound_factors: (f64, f64),
    /// Residual weights (alpha, theta); the report uses (1, 0).
    pub w_alpha: f64,
    /// Residual weight of theta (default 1).
    pub w_theta: f64,
    /// Integrator at the record's `Ts` (the report: RK2).
    pub method: Method,
    /// The simulation's initial state (default: measured angles, zero rates).
    pub initial: InitialState,
    /// Also fit the initial state (all four components, unbounded), starting from `initial`.
    /// On by default: an initial angle taken from one quantised, noisy sample is off by up to
    /// a count or two, and the free oscillation that this offset starts in the simulation is
    /// fitted by distorting `Bp` (2-3 % on a 20 s record otherwise).
    pub fit_x0: bool,
    /// Levenberg-Marquardt iteration cap (default 50).
    pub max_iter: usize,
    /// Stop when the relative cost decrease of an accepted step is below this.
    pub tol_cost: f64,
    /// Stop when the largest log-step is below this.
    pub tol_step: f64,
    /// Initial Levenberg-Marquardt damping (relative to the diagonal of `J'J`).
    pub lambda0: f64,
    /// Lag window of the residual autocorrelation in the covariance (Newey-West, samples):
    /// the residuals of a quantised, noisy record are not white, and `sigma^2 (J'J)^-1`
    /// then understates the uncertainty. 0 = the white-residual formula.
    pub hac_lag: usize,
    /// Warn when a parameter's 95 % interval is wider than this fraction of its value (the
    /// log does not excite it enough to identify it).
    pub warn_rel_ci: f64,
}

impl Default for SemSettings {
    fn default() -> Self {
        Self {
            params: vec![
                IdParam::Jp,
                IdParam::Jtot,
                IdParam::Br,
                IdParam::Bp,
                IdParam::Ks,
            ],
            bound_factors: (0.5, 2.0),
            w_alpha: 1.0,
            w_theta: 1.0,
            method: Method::Rk2,
            initial: InitialState::AtRestFromData,
            fit_x0: true,
            max_iter: 50,
            tol_cost: 1e-9,
            tol_step: 1e-7,
            lambda0: 1e-3,
            hac_lag: 100,
            warn_rel_ci: 0.05,
        }
    }
}

impl SemSettings {
    /// Check the settings (known parameters, positive bounds and tolerances).
    pub fn validate(&self) -> Result<(), IdentError> {
        let bad = |m: String| Err(IdentError::Settings(m));
        if self.params.is_empty() {
            return bad("no parameter to fit".into());
        }
        for (i, p) in self.params.iter().enumerate() {
            if self.params[..i].contains(p) {
                return bad(format!("parameter {} listed twice", p.key()));
            }
        }
        let (lo, hi) = self.bound_factors;
        if !(lo > 0.0 && lo <= 1.0 && hi >= 1.0 && hi.is_finite()) {
            return bad(format!(
                "bound factors must satisfy 0 < lo <= 1 <= hi, got ({lo}, {hi})"
            ));
        }
        if !(self.w_alpha >= 0.0 && self.w_theta >= 0.0 && self.w_alpha + self.w_theta > 0.0) {
            return bad("weights must be >= 0 and not both zero".into());
        }
        if self.max_iter == 0
            || !(self.tol_cost > 0.0)
            || !(self.tol_step > 0.0)
            || !(self.lambda0 > 0.0)
        {
            return bad("max_iter, tol_cost, tol_step and lambda0 must be > 0".into());
        }
        if !(self.warn_rel_ci > 0.0) {
            return bad(format!("warn_rel_ci must be > 0, got {}", self.warn_rel_ci));
        }
        if let InitialState::FromData { n } = self.initial {
            if n < 2 {
                return bad("initial state from data needs n >= 2".into());
            }
        }
        Ok(())
    }
}

/// How the fit ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SemStatus {
    /// Relative cost decrease or step below tolerance.
    Converged,
    /// `max_iter` reached.
    MaxIterations,
    /// No decrease possible even with a very large damping (at a bound or a minimum within
    /// numerical precision).
    Stalled,
}

/// One fitted parameter.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FittedParam {
    /// The parameter.
    pub param: IdParam,
    /// Its warm-start value.
    pub warm: f64,
    /// The fitted value.
    pub value: f64,
    /// Standard deviation (linearised, white-residual assumption).
    pub std: f64,
    /// 95 % confidence interval (`value +- 1.96 std`).
    pub ci95: (f64, f64),
    /// Lower bound of the fit.
    pub lower: f64,
    /// Upper bound of the fit.
    pub upper: f64,
    /// The fit ended at a bound (the interval is then not meaningful).
    pub at_bound: bool,
}

/// Result of a SEM fit.
#[derive(Debug, Clone, Serialize)]
pub struct SemResult {
    /// How the fit ended.
    pub status: SemStatus,
    /// Levenberg-Marquardt iterations.
    pub iterations: usize,
    /// `1/2 sum r^2` at the start and at the end.
    pub cost_initial: f64,
    /// `1/2 sum r^2` at the end.
    pub cost: f64,
    /// The fitted parameters.
    pub fitted: Vec<FittedParam>,
    /// Parameter covariance in physical units (order of `fitted`).
    #[serde(skip)]
    pub covariance: DMatrix<f64>,
    /// NRMSE of alpha and theta with the warm start and with the fit.
    pub nrmse_alpha_initial: f64,
    /// NRMSE of theta with the warm start.
    pub nrmse_theta_initial: f64,
    /// NRMSE of alpha with the fit.
    pub nrmse_alpha: f64,
    /// NRMSE of theta with the fit.
    pub nrmse_theta: f64,
    /// The initial state used by the final simulation (fitted when `fit_x0`).
    pub x0: [f64; 4],
    /// The warm start with the fitted values written in (save with `Params::save`).
    #[serde(skip)]
    pub params: Params,
    /// What the fit cannot vouch for: a parameter the log does not excite enough (95 %
    /// interval wider than `warn_rel_ci`), at a bound, or not separable from another one.
    pub warnings: Vec<String>,
}

/// Simulate the record's input with `p` from the settings' initial state; returns the states.
pub fn simulate(rec: &Record, p: &Params, method: Method, initial: InitialState) -> Vec<State> {
    let m = Model::new(p);
    let ts = rec.ts();
    let mut x = initial_state(rec, initial);
    let mut out = Vec::with_capacity(rec.len());
    for k in 0..rec.len() {
        out.push(x);
        x = qube_plant::integrate::step(&m, method, &x, rec.v[k], ts);
    }
    out
}

fn initial_state(rec: &Record, init: InitialState) -> State {
    match init {
        InitialState::AtRestFromData => State::new(rec.theta[0], rec.alpha[0], 0.0, 0.0),
        InitialState::FromData { n } => {
            let n = n.min(rec.len());
            let (a0, b0) = super::line_fit(&rec.t[..n], &rec.theta[..n]);
            let (a1, b1) = super::line_fit(&rec.t[..n], &rec.alpha[..n]);
            let t0 = rec.t[0];
            State::new(a0 + b0 * t0, a1 + b1 * t0, b0, b1)
        }
        InitialState::Given(x) => State::from(x),
    }
}

/// Evaluation of the cost and, with derivatives, the weighted residuals, their Jacobian and
/// the gradient `J'r` in log units.
struct Eval {
    cost: f64,
    /// `2N x n`: row `2k` the alpha residual of sample `k`, row `2k + 1` its theta residual
    /// (no rows without derivatives).
    jac: Mat<f64>,
    /// The weighted residuals in the rows' order.
    res: Col<f64>,
    /// `J'r`.
    grad: DVector<f64>,
}

/// Simulates, with sensitivities when `want_derivs`, filling the residual Jacobian. `sens` is
/// scratch (one `Vector4` per parameter), preallocated by the caller.
fn evaluate(
    rec: &Record,
    p: &Params,
    x0: &State,
    s: &SemSettings,
    want_derivs: bool,
    sens: &mut [Vector4<f64>],
) -> Eval {
    let m = Model::new(p);
    let ts = rec.ts();
    let npar = s.params.len();
    let np = npar + if s.fit_x0 { 4 } else { 0 };
    let mut x = *x0;
    for v in sens.iter_mut() {
        *v = Vector4::zeros();
    }
    // dx_k/dx0 = A_{k-1} ... A_0, starting at the identity.
    let mut sx0 = Matrix4::<f64>::identity();
    let scale: Vec<f64> = s.params.iter().map(|q| q.get(p)).collect();
    let nrows = if want_derivs { 2 * rec.len() } else { 0 };
    let mut jac = Mat::<f64>::zeros(nrows, np);
    let mut res = Col::<f64>::zeros(nrows);
    let mut cost = 0.0;
    let (wa, wt) = (s.w_alpha, s.w_theta);
    let mut ja = [0.0f64; 10];
    let mut jt = [0.0f64; 10];
    for k in 0..rec.len() {
        let ra = wa * (x[1] - rec.alpha[k]);
        let rt = wt * (x[0] - rec.theta[k]);
        cost += 0.5 * (ra * ra + rt * rt);
        if want_derivs {
            for j in 0..npar {
                // d r / d z_j = w * dx/dp_j * p_j  (p = p0 exp z).
                ja[j] = wa * sens[j][1] * scale[j];
                jt[j] = wt * sens[j][0] * scale[j];
            }
            if s.fit_x0 {
                for c in 0..4 {
                    ja[npar + c] = wa * sx0[(1, c)];
                    jt[npar + c] = wt * sx0[(0, c)];
                }
            }
            for a in 0..np {
                jac[(2 * k, a)] = ja[a];
                jac[(2 * k + 1, a)] = jt[a];
            }
            res[2 * k] = ra;
            res[2 * k + 1] = rt;
        }
        if k + 1 == rec.len() {
            break;
        }
        let u = rec.v[k];
        if want_derivs {
            let st = step_sens(&m, s.method, &x, u, ts);
            for (j, q) in s.params.iter().enumerate() {
                let d = step_param_sens(&m, s.method, &x, u, ts, *q);
                sens[j] = st.a * sens[j] + d;
            }
            if s.fit_x0 {
                sx0 = st.a * sx0;
            }
            x = st.x;
        } else {
            x = qube_plant::integrate::step(&m, s.method, &x, u, ts);
        }
        if !x.iter().all(|v| v.is_finite()) {
            cost = f64::INFINITY;
            break;
        }
    }
    let g = jac.transpose() * &res;
    Eval {
        cost,
        grad: DVector::from_fn(np, |a, _| g[a]),
        jac,
        res,
    }
}

/// The Levenberg-Marquardt step of one Jacobian for any damping, by QR (MINPACK's
/// arrangement): `[J_F r] = Q [R c; 0 rho]` once, then per damping `lambda` the least-squares
/// solution of `[R; sqrt(lambda) D_F] dz_F = [-c; 0]`, which is that of
/// `[J_F; sqrt(lambda) D_F] dz_F = [-r; 0]` with a `2 n_F`-row QR instead of a `2N`-row one.
/// `F` are the free parameters; the held ones get a zero step. `D` is Marquardt's scaling, the
/// column norms of `J` (floored at `1e-6` of the largest, so that an unexcited parameter still
/// gets a bounded step).
struct LmStep {
    free: Vec<usize>,
    np: usize,
    r: Mat<f64>,
    c: Col<f64>,
    d: Vec<f64>,
}

impl LmStep {
    fn new(jac: &Mat<f64>, res: &Col<f64>, free: Vec<usize>) -> Self {
        let (np, nf) = (jac.ncols(), free.len());
        let mut a = Mat::<f64>::zeros(jac.nrows(), nf + 1);
        for (c, &j) in free.iter().enumerate() {
            a.col_mut(c).copy_from(jac.col(j));
        }
        a.col_mut(nf).copy_from(res);
        let rr = a.qr().thin_R().to_owned();
        let norms2: Vec<f64> = (0..np).map(|j| jac.col(j).squared_norm_l2()).collect();
        let floor = 1e-12 * norms2.iter().copied().fold(0.0, f64::max).max(1e-300);
        let d = free.iter().map(|&j| norms2[j].max(floor).sqrt()).collect();
        Self {
            np,
            r: rr.get(..nf, ..nf).to_owned(),
            c: rr.get(..nf, nf).to_owned(),
            d,
            free,
        }
    }

    /// The step at damping `lambda`; `None` if it is not finite.
    fn step(&self, lambda: f64) -> Option<DVector<f64>> {
        let nf = self.free.len();
        let mut dz = DVector::zeros(self.np);
        if nf == 0 {
            return Some(dz);
        }
        let mut b = Mat::<f64>::zeros(2 * nf, nf);
        b.get_mut(..nf, ..).copy_from(&self.r);
        let mut rhs = Mat::<f64>::zeros(2 * nf, 1);
        for i in 0..nf {
            b[(nf + i, i)] = lambda.sqrt() * self.d[i];
            rhs[(i, 0)] = -self.c[i];
        }
        let x = b.qr().solve_lstsq(&rhs);
        for (i, &j) in self.free.iter().enumerate() {
            dz[j] = x[(i, 0)];
        }
        dz.iter().all(|v| v.is_finite()).then_some(dz)
    }
}

/// `|J v|^2`.
fn jac_norm2(jac: &Mat<f64>, v: &DVector<f64>) -> f64 {
    let v = Col::<f64>::from_fn(v.len(), |i| v[i]);
    (jac * &v).squared_norm_l2()
}

fn with_values(warm: &Params, s: &SemSettings, p0: &[f64], z: &DVector<f64>) -> Params {
    let mut p = *warm;
    for (j, q) in s.params.iter().enumerate() {
        q.set(&mut p, p0[j] * z[j].exp());
    }
    p
}

fn x0_of(s: &SemSettings, base: &State, z: &DVector<f64>) -> State {
    let n = s.params.len();
    if s.fit_x0 {
        State::new(z[n], z[n + 1], z[n + 2], z[n + 3])
    } else {
        *base
    }
}

/// Fit the chosen parameters to a record, starting from (and bounded around) `warm`.
///
/// The report's simulation error method (section 2.3.6) on a synthetic chirp experiment whose
/// "true" pendulum has 15 % more `Jp` and 18 % less `Bp` than the warm start, with encoder
/// quantisation: both come back within 2 %.
///
/// ```
/// use qube_ident::excite::Excitation;
/// use qube_ident::sem::{sem, SemSettings, SemStatus};
/// use qube_ident::synth::{synthesize, SynthSettings};
/// use qube_plant::{IdParam, Params};
/// let mut truth = Params::default();
/// truth.Jp *= 1.15;
/// truth.Bp *= 0.82;
/// let chirp = Excitation::default_chirp();
/// let rec = synthesize(&truth, |t| chirp.value(t), &SynthSettings { n: 5000, ..Default::default() })
///     .record;
/// let settings = SemSettings { params: vec![IdParam::Jp, IdParam::Bp], ..Default::default() };
/// let fit = sem(&rec, &Params::default(), &settings).unwrap();
/// assert_eq!(fit.status, SemStatus::Converged);
/// for f in &fit.fitted {
///     let rel = (f.value - f.param.get(&truth)) / f.param.get(&truth);
///     assert!(rel.abs() < 0.02, "{:?}: {:+.2} %", f.param, 100.0 * rel);
/// }
/// ```
pub fn sem(rec: &Record, warm: &Params, s: &SemSettings) -> Result<SemResult, IdentError> {
    s.validate()?;
    rec.validate(20)?;
    let npar = s.params.len();
    let np = npar + if s.fit_x0 { 4 } else { 0 };
    let p0: Vec<f64> = s.params.iter().map(|q| q.get(warm)).collect();
    if let Some(j) = p0.iter().position(|v| !(*v > 0.0)) {
        return Err(IdentError::Settings(format!(
            "warm start of {} must be > 0 to bound it relatively, got {}",
            s.params[j].key(),
            p0[j]
        )));
    }
    let (flo, fhi) = s.bound_factors;
    let base_x0 = initial_state(rec, s.initial);
    let (zlo, zhi): (Vec<f64>, Vec<f64>) = (0..np)
        .map(|j| {
            if j < npar {
                (flo.ln(), fhi.ln())
            } else {
                (f64::NEG_INFINITY, f64::INFINITY)
            }
        })
        .unzip();
    let mut sens = vec![Vector4::zeros(); npar];
    let mut z = DVector::zeros(np);
    for c in npar..np {
        z[c] = base_x0[c - npar];
    }
    let mut p = *warm;
    let mut ev = evaluate(rec, &p, &x0_of(s, &base_x0, &z), s, true, &mut sens);
    if !ev.cost.is_finite() {
        return Err(IdentError::NotFound(
            "the warm-start simulation diverges".into(),
        ));
    }
    let cost_initial = ev.cost;
    let sim0 = simulate(rec, warm, s.method, s.initial);
    let mut lambda = s.lambda0;
    let mut status = SemStatus::MaxIterations;
    let mut iterations = 0;
    'outer: for it in 0..s.max_iter {
        iterations = it + 1;
        // Active set: at a bound with the gradient pushing outwards, hold the parameter.
        let free: Vec<usize> = (0..np)
            .filter(|&j| {
                !((z[j] <= zlo[j] + 1e-12 && ev.grad[j] > 0.0)
                    || (z[j] >= zhi[j] - 1e-12 && ev.grad[j] < 0.0))
            })
            .collect();
        let lm = LmStep::new(&ev.jac, &ev.res, free);
        loop {
            let Some(dz) = lm.step(lambda) else {
                lambda *= 10.0;
                if lambda > 1e12 {
                    status = SemStatus::Stalled;
                    break 'outer;
                }
                continue;
            };
            let mut zn = &z + &dz;
            for j in 0..np {
                zn[j] = zn[j].clamp(zlo[j], zhi[j]);
            }
            let step = &zn - &z;
            let pn = with_values(warm, s, &p0, &zn);
            let cost_n = evaluate(rec, &pn, &x0_of(s, &base_x0, &zn), s, false, &mut sens).cost;
            // Predicted decrease of the Gauss-Newton model along the projected step.
            let pred = -(step.dot(&ev.grad) + 0.5 * jac_norm2(&ev.jac, &step));
            if cost_n.is_finite() && cost_n < ev.cost {
                let rho = if pred > 0.0 {
                    (ev.cost - cost_n) / pred
                } else {
                    1.0
                };
                lambda *= if rho > 0.75 {
                    1.0 / 3.0
                } else if rho < 0.25 {
                    2.0
                } else {
                    1.0
                };
                lambda = lambda.max(1e-12);
                let rel = (ev.cost - cost_n) / ev.cost;
                z = zn;
                p = pn;
                ev = evaluate(rec, &p, &x0_of(s, &base_x0, &z), s, true, &mut sens);
                if rel < s.tol_cost || step.rows(0, npar).amax() < s.tol_step {
                    status = SemStatus::Converged;
                    break 'outer;
                }
                break;
            }
            if step.rows(0, npar).amax() < s.tol_step {
                status = SemStatus::Converged;
                break 'outer;
            }
            lambda *= 4.0;
            if lambda > 1e12 {
                status = SemStatus::Stalled;
                break 'outer;
            }
        }
    }
    // Covariance in log units (sandwich with the residuals' autocorrelation), then physical:
    // cov_p = diag(p) cov_z diag(p).
    let evf = evaluate(rec, &p, &x0_of(s, &base_x0, &z), s, true, &mut sens);
    let vals: Vec<f64> = (0..npar).map(|j| p0[j] * z[j].exp()).collect();
    let cov_z = covariance(&evf.jac, &evf.res, evf.cost, s);
    let mut cov = DMatrix::zeros(npar, npar);
    for a in 0..npar {
        for b in 0..npar {
            cov[(a, b)] = cov_z[(a, b)] * vals[a] * vals[b];
        }
    }
    let fitted: Vec<FittedParam> = (0..npar)
        .map(|j| {
            let std = cov[(j, j)].max(0.0).sqrt();
            FittedParam {
                param: s.params[j],
                warm: p0[j],
                value: vals[j],
                std,
                ci95: (vals[j] - 1.96 * std, vals[j] + 1.96 * std),
                lower: p0[j] * flo,
                upper: p0[j] * fhi,
                at_bound: z[j] <= zlo[j] + 1e-9 || z[j] >= zhi[j] - 1e-9,
            }
        })
        .collect();
    let warnings = warnings(&fitted, &cov, s.warn_rel_ci);
    let x0 = x0_of(s, &base_x0, &z);
    let sim = simulate(rec, &p, s.method, InitialState::Given(x0.into()));
    let col = |xs: &[State], i: usize| xs.iter().map(|x| x[i]).collect::<Vec<f64>>();
    Ok(SemResult {
        status,
        iterations,
        cost_initial,
        cost: ev.cost,
        fitted,
        covariance: cov,
        nrmse_alpha_initial: nrmse(&rec.alpha, &col(&sim0, 1)),
        nrmse_theta_initial: nrmse(&rec.theta, &col(&sim0, 0)),
        nrmse_alpha: nrmse(&rec.alpha, &col(&sim, 1)),
        nrmse_theta: nrmse(&rec.theta, &col(&sim, 0)),
        x0: x0.into(),
        params: p,
        warnings,
    })
}

/// Parameter covariance in log units. With `hac_lag = L > 0` the Newey-West sandwich
/// `H^-1 S H^-1`, `H = J'J`, `S = sum_{|l| <= L} (1 - |l|/(L+1)) sum_k g_k g_{k+l}'` with
/// `g_k` the gradient of sample `k`'s squared residuals: consistent when the residuals are
/// correlated over up to `L` samples (quantisation of a slowly moving angle, unmodelled
/// dynamics), where `sigma^2 H^-1` is too small. `L = 0`: `sigma^2 H^-1`, `sigma^2 = 2 cost /
/// (N - n)`. `H^-1 = R^-1 R^-T` from the QR of `J` (`J'J` is never formed).
fn covariance(jac: &Mat<f64>, res: &Col<f64>, cost: f64, s: &SemSettings) -> DMatrix<f64> {
    let np = jac.ncols();
    let Some(hinv) = gauss_newton_inverse(jac) else {
        return DMatrix::from_element(np, np, f64::INFINITY);
    };
    let n = jac.nrows() / 2;
    let to_na = |m: &Mat<f64>| DMatrix::from_fn(np, np, |i, j| m[(i, j)]);
    if s.hac_lag == 0 {
        let nres = n * (usize::from(s.w_alpha > 0.0) + usize::from(s.w_theta > 0.0));
        let sigma2 = 2.0 * cost / (nres.saturating_sub(np).max(1)) as f64;
        return to_na(&hinv) * sigma2;
    }
    // g_k' as the rows of G (N x n).
    let g = Mat::<f64>::from_fn(n, np, |k, a| {
        jac[(2 * k, a)] * res[2 * k] + jac[(2 * k + 1, a)] * res[2 * k + 1]
    });
    let mut meat = Mat::<f64>::zeros(np, np);
    for l in 0..=s.hac_lag.min(n.saturating_sub(1)) {
        let c = g.get(..n - l, ..).transpose() * g.get(l.., ..);
        if l == 0 {
            meat += c;
        } else {
            let w = 1.0 - l as f64 / (s.hac_lag + 1) as f64;
            meat += (&c + c.transpose()) * faer::Scale(w);
        }
    }
    // Small-sample correction as in `sigma^2 = 2 cost / (N - n)`.
    let dof = n as f64 / (n.saturating_sub(np).max(1)) as f64;
    to_na(&(&hinv * &meat * &hinv)) * dof
}

/// `(J'J)^-1 = R^-1 R^-T` from the QR of `J`; `None` when `J` is rank-deficient (or the
/// inverse not finite).
fn gauss_newton_inverse(jac: &Mat<f64>) -> Option<Mat<f64>> {
    let np = jac.ncols();
    if jac.nrows() < np {
        return None;
    }
    let qr = jac.qr();
    let r = qr.thin_R();
    if (0..np).any(|i| r[(i, i)] == 0.0) {
        return None;
    }
    let mut rinv = Mat::<f64>::identity(np, np);
    faer::linalg::triangular_solve::solve_upper_triangular_in_place(r, rinv.as_mut(), Par::Seq);
    let hinv = &rinv * rinv.transpose();
    let finite = hinv.col_iter().all(|c| c.iter().all(|v| v.is_finite()));
    finite.then_some(hinv)
}

/// The fit's caveats: weakly excited, at a bound, or nearly collinear parameters.
fn warnings(fitted: &[FittedParam], cov: &DMatrix<f64>, warn_rel_ci: f64) -> Vec<String> {
    let mut out = vec![];
    for (j, f) in fitted.iter().enumerate() {
        let half = 1.96 * f.std / f.value.abs();
        if !half.is_finite() || half > warn_rel_ci {
            out.push(format!(
                "{} is not excited enough by this log to be identified: 95 % interval +-{:.1} % (limit {:.1} %)",
                f.param.key(),
                100.0 * half,
                100.0 * warn_rel_ci
            ));
        }
        if f.at_bound {
            out.push(format!(
                "{} ended at its bound [{:.4e}, {:.4e}]: the log, the model or the warm start is off",
                f.param.key(),
                f.lower,
                f.upper
            ));
        }
        for (i, g) in fitted.iter().enumerate().take(j) {
            let r = cov[(i, j)] / (cov[(i, i)] * cov[(j, j)]).sqrt();
            if r.abs() > 0.995 {
                out.push(format!(
                    "{} and {} are not separable in this log (correlation {r:+.4})",
                    g.param.key(),
                    f.param.key()
                ));
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A `2N x n` Jacobian with columns nearly collinear: column `j` is a smooth signal
    /// plus `eps^j` times another, so `cond(J)` is about `eps^-(n-1)`.
    fn ill_conditioned(rows: usize, n: usize, eps: f64) -> Mat<f64> {
        Mat::from_fn(rows, n, |i, j| {
            let t = i as f64 / rows as f64;
            (3.0 * t).sin() + eps.powi(j as i32) * ((j + 2) as f64 * 7.0 * t).cos()
        })
    }

    #[test]
    fn qr_step_matches_the_normal_equations_on_a_well_conditioned_jacobian() {
        let jac = ill_conditioned(400, 5, 0.5);
        let res = Col::<f64>::from_fn(400, |i| ((i * 7919) % 13) as f64 / 13.0 - 0.5);
        let lm = LmStep::new(&jac, &res, vec![0, 2, 3, 4]);
        // The former path: (J_F'J_F + lambda D^2) dz_F = -J_F'r by Cholesky.
        let lambda = 0.3;
        let free = [0usize, 2, 3, 4];
        let jn = DMatrix::from_fn(400, 4, |i, c| jac[(i, free[c])]);
        let rn = DVector::from_fn(400, |i, _| res[i]);
        let mut h = jn.transpose() * &jn;
        let g = jn.transpose() * &rn;
        let dmax = (0..5)
            .map(|j| jac.col(j).squared_norm_l2())
            .fold(0.0, f64::max);
        for c in 0..4 {
            h[(c, c)] += lambda * h[(c, c)].max(1e-12 * dmax);
        }
        let want = -h.cholesky().unwrap().solve(&g);
        let dz = lm.step(lambda).unwrap();
        assert_eq!(dz[1], 0.0, "a held parameter does not move");
        for (c, &j) in free.iter().enumerate() {
            assert!(
                (dz[j] - want[c]).abs() < 1e-12 * want.amax(),
                "{j}: {} vs {}",
                dz[j],
                want[c]
            );
        }
        // The covariance's inverse as nalgebra inverts J'J.
        let jall = DMatrix::from_fn(400, 5, |i, j| jac[(i, j)]);
        let hinv_na = (jall.transpose() * &jall).try_inverse().unwrap();
        let hinv = gauss_newton_inverse(&jac).unwrap();
        for i in 0..5 {
            for j in 0..5 {
                let (a, b) = (hinv[(i, j)], hinv_na[(i, j)]);
                assert!(
                    (a - b).abs() < 1e-9 * hinv_na.amax(),
                    "({i}, {j}): {a} vs {b}"
                );
            }
        }
    }

    /// On a consistent system `J x = -r` with `cond(J)` near 1e7 the Gauss-Newton step is
    /// `x` (closed form): QR finds it to about `cond * eps`, the normal equations (`cond^2`
    /// near 1e14) lose most digits.
    #[test]
    fn qr_step_is_accurate_where_the_normal_equations_are_not() {
        let (rows, n) = (2000, 4);
        let jac = ill_conditioned(rows, n, 5e-3);
        let x = [1.0, -2.0, 0.5, 3.0];
        let res = Col::<f64>::from_fn(rows, |i| -(0..n).map(|j| jac[(i, j)] * x[j]).sum::<f64>());
        let dz = LmStep::new(&jac, &res, (0..n).collect())
            .step(1e-300)
            .unwrap();
        let qr_err = (0..n).map(|j| (dz[j] - x[j]).abs()).fold(0.0, f64::max);
        assert!(qr_err < 1e-6, "QR step off by {qr_err:e}");
        let jn = DMatrix::from_fn(rows, n, |i, j| jac[(i, j)]);
        let rn = DVector::from_fn(rows, |i, _| res[i]);
        let ne = (jn.transpose() * &jn)
            .lu()
            .solve(&(-(jn.transpose() * rn)))
            .unwrap();
        let ne_err = (0..n).map(|j| (ne[j] - x[j]).abs()).fold(0.0, f64::max);
        assert!(
            ne_err > 100.0 * qr_err,
            "normal equations {ne_err:e} vs QR {qr_err:e}"
        );
    }
}
