use super::poly::*;
use super::*;
use crate::angle::wrap_pi;
use crate::model::Model;
use crate::params::Params;
use nalgebra::{DMatrix, Vector4};

fn model() -> Model {
    Model::new(&Params::default())
}

/// Round to `d` decimals, as the report prints.
fn r(x: f64, d: i32) -> f64 {
    let k = 10f64.powi(d);
    (x * k).round() / k
}

fn assert_roots(got: &[C64], want: &[(f64, f64)], decimals: i32) {
    assert_eq!(got.len(), want.len(), "{got:?}");
    for (g, w) in got.iter().zip(want) {
        assert_eq!((r(g.re, decimals), r(g.im, decimals)), *w, "got {got:?}");
    }
}

#[test]
fn down_poles_match_report() {
    let p = LinearModel::down(&model()).poles().unwrap();
    assert_roots(
        &p,
        &[
            (-0.5981, 15.6308),
            (-0.5981, -15.6308),
            (-0.5845, 2.7734),
            (-0.5845, -2.7734),
        ],
        4,
    );
}

#[test]
fn up_poles_match_report() {
    let p = LinearModel::up(&model()).poles().unwrap();
    assert_roots(
        &p,
        &[
            (-15.8255, 0.0),
            (14.7571, 0.0),
            (-0.6484, 2.8278),
            (-0.6484, -2.8278),
        ],
        4,
    );
}

#[test]
fn theta_zeros_match_report_and_closed_form() {
    let m = model();
    let z = LinearModel::down(&m).zeros(Output::Theta).unwrap();
    assert_roots(&z, &[(-0.0294, 11.4262), (-0.0294, -11.4262)], 4);
    // Closed form: the theta/V numerator is kv (Jpp s^2 + Bp s + mp lp g) at alpha = 0.
    let re = -m.bp / (2.0 * m.jpp);
    let im = (m.gp / m.jpp - re * re).sqrt();
    assert!((z[0] - C64::new(re, im)).norm() < 1e-9 * im, "{z:?}");
    // Upright: gravity flips sign, the zeros become real +-sqrt(gp/Jpp) (nearly).
    let zu = LinearModel::up(&m).zeros(Output::Theta).unwrap();
    let disc = (m.bp * m.bp + 4.0 * m.jpp * m.gp).sqrt();
    let want = [
        (-m.bp + disc) / (2.0 * m.jpp),
        (-m.bp - disc) / (2.0 * m.jpp),
    ];
    let mut got: Vec<f64> = zu.iter().map(|z| z.re).collect();
    got.sort_by(|a, b| b.total_cmp(a));
    for (g, w) in got.iter().zip(want) {
        assert!((g - w).abs() < 1e-9 * w.abs(), "{zu:?}");
    }
    assert!(zu.iter().all(|z| z.im == 0.0));
}

#[test]
fn alpha_has_a_double_zero_at_the_origin() {
    for lm in [LinearModel::down(&model()), LinearModel::up(&model())] {
        let z = lm.zeros(Output::Alpha).unwrap();
        assert_eq!(z, vec![C64::new(0.0, 0.0); 2]);
        // +40 dB/decade at low frequency (report Fig. 19).
        let g1 = lm.freq_response(Output::Alpha, 1e-3).norm();
        let g2 = lm.freq_response(Output::Alpha, 1e-2).norm();
        assert!((20.0 * (g2 / g1).log10() - 40.0).abs() < 0.01);
    }
}

#[test]
fn dominant_figures_match_report() {
    let f = LinearModel::down(&model()).dominant().unwrap().unwrap();
    assert_eq!(r(f.omega_n, 2), 2.83);
    assert_eq!(r(f.xi, 3), 0.206);
    assert_eq!(r(f.peak_time_s, 2), 1.13);
    assert_eq!(r(f.overshoot_pct, 1), 51.6);
    // The report's 7.89 s is 4.6/(0.206*2.83) from the *rounded* omega_n and xi; from the
    // unrounded pole it is 4.6/0.5845 = 7.87 s.
    assert_eq!(r(f.settling_time_s, 2), 7.87);
    assert_eq!(r(4.6 / (r(f.xi, 3) * r(f.omega_n, 2)), 2), 7.89);
    // Unstable upright model: the dominant stable pole is the slow complex pair.
    assert!(LinearModel::up(&model()).dominant().unwrap().is_some());
}

#[test]
fn poles_follow_physics_when_params_change() {
    let base = LinearModel::down(&model()).poles().unwrap();
    let slow = |p: &[C64]| p[2].im;
    let fast = |p: &[C64]| p[0].im;
    let mut p = Params::default();
    p.Jtot = Some(1.2 * p.jtot());
    let heavier = LinearModel::down(&Model::new(&p)).poles().unwrap();
    assert!(slow(&heavier) < slow(&base) - 0.1, "{heavier:?}");
    let mut p = Params::default();
    p.Ks *= 1.5;
    let stiffer = LinearModel::down(&Model::new(&p)).poles().unwrap();
    assert!(slow(&stiffer) > slow(&base) + 0.1);
    // Longer pendulum (larger pivot inertia, same mass): lower pendulum frequency.
    let mut p = Params::default();
    p.Jp *= 2.0;
    let longer = LinearModel::down(&Model::new(&p)).poles().unwrap();
    assert!(fast(&longer) < fast(&base) - 0.5);
    // More pendulum damping moves the fast pair left.
    let mut p = Params::default();
    p.Bp *= 3.0;
    let damped = LinearModel::down(&Model::new(&p)).poles().unwrap();
    assert!(damped[0].re < base[0].re - 0.1);
}

#[test]
fn linearisation_is_first_order_accurate_anywhere() {
    let m = model();
    let x0 = Vector4::new(0.4, 2.0, -3.0, 5.0);
    let lm = LinearModel::linearize(&m, &x0, 2.0);
    let dx = Vector4::new(1e-4, -2e-4, 3e-4, -1e-4);
    let du = 1e-3;
    let lin = lm.f0 + lm.a * dx + lm.b * du;
    let err = (m.f(&(x0 + dx), 2.0 + du) - lin).norm();
    let err2 = (m.f(&(x0 + dx * 2.0), 2.0 + 2.0 * du)
        - (lm.f0 + lm.a * dx * 2.0 + lm.b * 2.0 * du))
        .norm();
    // Second-order remainder: doubling the step quadruples the error.
    assert!((err2 / err - 4.0).abs() < 0.1, "{err} {err2}");
}

#[test]
fn freq_response_matches_transfer_function_and_dc_gain() {
    let m = model();
    let lm = LinearModel::down(&m);
    let ss = lm.siso(Output::Theta);
    let tf = ss.tf().unwrap();
    for w in [0.1, 1.0, 2.77, 11.4, 15.6, 100.0] {
        let a = ss.freq(w);
        let b = tf.freq(w);
        assert!((a - b).norm() < 1e-8 * a.norm(), "{w}: {a} vs {b}");
    }
    // DC gain of theta/V with the cable spring: kv / Ks.
    let g0 = ss.eval(C64::new(0.0, 0.0));
    assert!((g0.re - m.kv / m.ks).abs() < 1e-10 * g0.re && g0.im.abs() < 1e-12);
    // Bode phase: 0 at DC, continuous, -180 deg above both resonances (2 poles - 0 zeros net
    // after the zero pair: 4 poles, 2 zeros).
    let omegas: Vec<f64> = (0..400)
        .map(|i| 10f64.powf(-2.0 + 5.0 * i as f64 / 399.0))
        .collect();
    let b = lm.bode(Output::Theta, &omegas).unwrap();
    assert!(b[0].phase_deg.abs() < 1.0);
    assert!((b.last().unwrap().phase_deg + 180.0).abs() < 1.0);
    // Coarse grid gives the same unwrapped phase at shared frequencies.
    let coarse = lm
        .bode(Output::Theta, &[omegas[0], omegas[200], omegas[399]])
        .unwrap();
    assert_eq!(coarse[1].phase_deg, b[200].phase_deg);
    for p in &b {
        let g = C64::new(p.re, p.im);
        assert!((p.mag_db - 20.0 * g.norm().log10()).abs() < 1e-12);
        assert!(wrap_pi(p.phase_deg.to_radians() - g.arg()).abs() < 1e-9);
    }
}

#[test]
fn margins_of_a_textbook_loop() {
    // L = 2 / (s (s+1) (s+2)): phase crossover at sqrt(2), |L| = 1/3 there (GM 9.54 dB).
    let tf = Tf::from_zpk(
        &[],
        &[C64::new(0.0, 0.0), C64::new(-1.0, 0.0), C64::new(-2.0, 0.0)],
        2.0,
    );
    let mg = margins(|w| tf.freq(w), &MarginOptions::default()).unwrap();
    assert!((mg.phase_crossover.unwrap() - 2f64.sqrt()).abs() < 1e-9);
    assert!((mg.gain_margin_db.unwrap() - 20.0 * 3f64.log10()).abs() < 1e-9);
    // Gain crossover: w^2 (w^2+1)(w^2+4) = 4, i.e. x^3 + 5x^2 + 4x - 4 = 0 with x = w^2.
    let (mut lo, mut hi) = (0.0f64, 1.0f64);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if mid * mid * mid + 5.0 * mid * mid + 4.0 * mid - 4.0 > 0.0 {
            hi = mid
        } else {
            lo = mid
        }
    }
    let wc = lo.sqrt();
    let pm = 180.0 - 90.0 - wc.atan().to_degrees() - (wc / 2.0).atan().to_degrees();
    assert!((mg.gain_crossover.unwrap() - wc).abs() < 1e-9);
    assert!((mg.phase_margin_deg.unwrap() - pm).abs() < 1e-7);
    assert_eq!(mg.gain_crossings.len(), 1);
    assert_eq!(mg.phase_crossings.len(), 1);
}

#[test]
fn margins_of_the_reports_pid_loop() {
    // Section 6: IFB PID Kp = 6.2, Ki = 6.3, Kd = 1.5, N = 20, designed for
    // omega_c = 4 rad/s and 75 deg phase margin on theta/V (the gains are rounded).
    let g = LinearModel::down(&model()).siso(Output::Theta);
    let (kp, ki, kd, nf) = (6.2, 6.3, 1.5, 20.0);
    let (ti, td) = (kp / ki, kd / kp);
    let l = |w: f64| {
        let s = C64::new(0.0, w);
        let gs = g.freq(w);
        let pi_part = (s * ti + 1.0) / (s * ti) * kp;
        let d_part = s * (kp * td) / (s * (td / nf) + 1.0);
        pi_part * gs / (d_part * gs + 1.0)
    };
    let mg = margins(l, &MarginOptions::default()).unwrap();
    let wc = mg.gain_crossover.unwrap();
    let pm = mg.phase_margin_deg.unwrap();
    // With the printed (rounded) gains: omega_c = 4.05 rad/s, PM = 73.1 deg.
    assert!((wc - 4.0).abs() < 0.1, "wc {wc}");
    assert!((pm - 75.0).abs() < 2.5, "pm {pm}");
}

#[test]
fn series_feedback_and_realisation_agree_with_rational_algebra() {
    let g = LinearModel::down(&model()).siso(Output::Theta);
    let k = Tf::new(vec![2.0, 3.0], vec![1.0, 10.0]).unwrap(); // (2s+3)/(s+10)
    let kss = k.to_ss().unwrap();
    let open = kss.series(&g);
    let closed = open.feedback(&Ss::gain(1.0)).unwrap();
    for w in [0.3, 3.0, 30.0] {
        let s = C64::new(0.0, w);
        let lw = k.eval(s) * g.eval(s);
        assert!((open.eval(s) - lw).norm() < 1e-9 * lw.norm());
        let t = lw / (lw + 1.0);
        assert!((closed.eval(s) - t).norm() < 1e-9 * t.norm());
        let par = kss.parallel(&g).eval(s);
        assert!((par - (k.eval(s) + g.eval(s))).norm() < 1e-9 * par.norm());
    }
    // Closed-loop poles = roots of den_k den_g + num_k num_g.
    let gt = g.tf().unwrap();
    let num = poly_mul(&k.num, &gt.num);
    let den = poly_mul(&k.den, &gt.den);
    let n = den.len();
    let mut char_poly = den.clone();
    for (i, c) in num.iter().enumerate() {
        char_poly[n - num.len() + i] += c;
    }
    let want = poly_roots(&char_poly).unwrap();
    let got = closed.poles().unwrap();
    for (a, b) in got.iter().zip(&want) {
        assert!(
            (a - b).norm() < 1e-6 * b.norm().max(1.0),
            "{got:?} vs {want:?}"
        );
    }
    // Zeros of a biproper Tf through its realisation (D != 0 branch).
    let z = kss.zeros().unwrap();
    assert_eq!(z.len(), 1);
    assert!((z[0] - C64::new(-1.5, 0.0)).norm() < 1e-12);
}

#[test]
fn step_response_is_exact_and_the_dominant_pair_predicts_it() {
    // First order 2/(s+3): y = 2/3 (1 - exp(-3t)).
    let g = Tf::new(vec![2.0], vec![1.0, 3.0]).unwrap().to_ss().unwrap();
    let y = g.step_response(0.01, 200).unwrap();
    for (i, v) in y.iter().enumerate() {
        let t = i as f64 * 0.01;
        assert!((v - 2.0 / 3.0 * (1.0 - (-3.0 * t).exp())).abs() < 1e-12);
    }
    // theta/V: settles at the DC gain; the first peak lies near the dominant pair's peak
    // time (the fast pendulum mode and the zeros shift it; the report's Fig. 21).
    let m = model();
    let lm = LinearModel::down(&m);
    let y = lm.siso(Output::Theta).step_response(1e-3, 30_000).unwrap();
    let dc = m.kv / m.ks;
    assert!((y.last().unwrap() - dc).abs() < 1e-3 * dc);
    let (ipk, ypk) =
        y.iter().enumerate().take(3000).fold(
            (0, f64::MIN),
            |acc, (i, &v)| if v > acc.1 { (i, v) } else { acc },
        );
    let f = lm.dominant().unwrap().unwrap();
    let tp = ipk as f64 * 1e-3;
    assert!(
        (tp - f.peak_time_s).abs() < 0.15,
        "{tp} vs {}",
        f.peak_time_s
    );
    let os = 100.0 * (ypk - dc) / dc;
    assert!(os > 30.0 && os < 70.0, "{os}");
    assert!(g.margins(&MarginOptions::default()).is_ok());
    assert!(g.step_response(0.0, 3).is_err());
}

#[test]
fn poly_roots_and_from_roots_invert() {
    let roots = [
        C64::new(-1.0, 2.0),
        C64::new(-1.0, -2.0),
        C64::new(3.0, 0.0),
        C64::new(0.0, 0.0),
    ];
    let c = poly_from_roots(&roots);
    let mut back = poly_roots(&c).unwrap();
    let mut want = roots.to_vec();
    sort_roots(&mut back);
    sort_roots(&mut want);
    for (a, b) in back.iter().zip(&want) {
        assert!((a - b).norm() < 1e-12);
    }
    assert!(Tf::new(vec![1.0], vec![0.0]).is_err());
    assert!(Tf::new(vec![1.0, 0.0, 0.0], vec![1.0, 1.0])
        .unwrap()
        .to_ss()
        .is_err());
    assert!(margins(
        |_| C64::new(1.0, 0.0),
        &MarginOptions {
            omega_min: -1.0,
            ..Default::default()
        }
    )
    .is_err());
}

#[test]
fn zoh_of_the_linear_model_matches_small_step_integration() {
    let lm = LinearModel::down(&model());
    let (ad, bd) = lm.discretize(2e-3).unwrap();
    // Integrate the linear ODE with tiny Euler-free RK4 steps as an independent check.
    let mut x = Vector4::new(0.1, -0.05, 0.2, 0.3);
    let x0 = x;
    let h = 2e-5;
    for _ in 0..100 {
        let f = |x: &Vector4<f64>| lm.a * x + lm.b * 1.5;
        let k1 = f(&x);
        let k2 = f(&(x + k1 * (h / 2.0)));
        let k3 = f(&(x + k2 * (h / 2.0)));
        let k4 = f(&(x + k3 * h));
        x += (k1 + (k2 + k3) * 2.0 + k4) * (h / 6.0);
    }
    assert!((ad * x0 + bd * 1.5 - x).norm() < 1e-12);
}

#[test]
fn charpoly_matches_the_eigenvalues_and_the_polynomial_helpers_agree() {
    let a = DMatrix::from_row_slice(3, 3, &[1.0, 2.0, 0.0, 0.0, 3.0, 1.0, 4.0, 0.0, -2.0]);
    let p = charpoly(&a);
    let ev = eig_by_real_part(&a).unwrap();
    for l in &ev {
        assert!(poly_eval(&p, *l).norm() < 1e-9, "{l}");
    }
    let r = poly_roots(&p).unwrap();
    assert!(pole_mismatch(&r, &ev) < 1e-9);
    assert_eq!(poly_mul(&[1.0, 2.0], &[1.0, -3.0]), vec![1.0, -1.0, -6.0]);
    assert_eq!(poly_add(&[1.0, 2.0, 3.0], &[1.0, 1.0]), vec![1.0, 3.0, 4.0]);
    assert!(pole_mismatch(&[C64::new(1.0, 0.0)], &[C64::new(1.0, 1e-9)]) < 1e-8);
    // Real part ascending, then imaginary part.
    assert!(ev.windows(2).all(|w| w[0].re <= w[1].re));
}
