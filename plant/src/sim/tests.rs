use super::*;
use crate::device::QubeIo;
use crate::integrate;

fn ideal() -> SimConfig {
    SimConfig {
        quantize: false,
        saturate: false,
        tachometer: false,
        ..SimConfig::default()
    }
}

/// A +-10 V bang-bang input at 1 Hz: a violent swing-up-like excitation.
fn bang(k: u64) -> f64 {
    if (k / 250).is_multiple_of(2) {
        10.0
    } else {
        -10.0
    }
}

#[test]
fn ideal_simulator_is_the_model_integrated_at_the_substep() {
    let p = Params::default();
    let m = Model::new(&p);
    let mut sim = Simulator::new(&p, &ideal()).unwrap();
    let mut x = Vector4::zeros();
    for k in 0..1500 {
        let u = bang(k) * 0.3;
        sim.step(u);
        x = integrate::steps(&m, Method::Rk4, &x, u, p.Ts / 4.0, 4);
        assert_eq!(sim.state(), x, "step {k}");
    }
    assert!((sim.time() - 3.0).abs() < 1e-12);
    let y = sim.measurement();
    assert_eq!((y.theta, y.alpha), (x[0], x[1]));
}

#[test]
fn substep_accuracy() {
    // Error of `substeps` in {1, 2, 4, 8} against 64, over 3 s of +-10 V bang-bang from rest.
    let p = Params::default();
    let run = |n: usize| {
        let cfg = SimConfig {
            substeps: n,
            ..ideal()
        };
        let mut sim = Simulator::new(&p, &cfg).unwrap();
        let mut traj = Vec::with_capacity(1500);
        for k in 0..1500 {
            sim.step(bang(k));
            traj.push(sim.state());
        }
        traj
    };
    let reference = run(64);
    let mut errs = Vec::new();
    for n in [1usize, 2, 4, 8] {
        let traj = run(n);
        let angle = traj
            .iter()
            .zip(&reference)
            .map(|(a, b)| (a[0] - b[0]).abs().max((a[1] - b[1]).abs()))
            .fold(0.0, f64::max);
        let rate = traj
            .iter()
            .zip(&reference)
            .map(|(a, b)| (a[2] - b[2]).abs().max((a[3] - b[3]).abs()))
            .fold(0.0, f64::max);
        println!("substeps {n}: max angle error {angle:.3e} rad, max rate error {rate:.3e} rad/s");
        errs.push(angle);
    }
    // The swing is large (the pendulum goes over the top), so this exercises the nonlinearity.
    assert!(reference.iter().any(|x| x[1].abs() > 2.0));
    // Fourth order once asymptotic: halving the substep divides the error by about 16 (the
    // coarsest pair is pre-asymptotic: the swing over the top amplifies early errors).
    for w in errs[1..].windows(2) {
        let order = (w[0] / w[1]).log2();
        assert!(order > 3.3 && order < 4.5, "order {order} from {errs:?}");
    }
    // The default (4) stays below 1/20 of an encoder count (2 pi / 2048 = 3.1e-3 rad).
    assert!(errs[2] < 1.5e-4, "{errs:?}");
}

fn everything_on(seed: u64) -> SimConfig {
    SimConfig {
        friction: FrictionModel::Coulomb,
        noise_std: [1e-3, 2e-3],
        dropout_prob: 0.1,
        delay_samples: 2,
        seed,
        x0: [0.1, 0.3, 0.0, 0.0],
        ..SimConfig::default()
    }
}

fn record(cfg: &SimConfig, n: u64) -> Vec<(State, Measurement, RawSample)> {
    let mut sim = Simulator::new(&Params::default(), cfg).unwrap();
    (0..n)
        .map(|k| {
            let y = sim.step(2.0 * ((k as f64) * 0.01).sin() + 0.5);
            (sim.state(), y, sim.raw())
        })
        .collect()
}

#[test]
fn same_seed_same_trajectory_bit_for_bit() {
    let a = record(&everything_on(7), 2000);
    let b = record(&everything_on(7), 2000);
    assert!(a == b);
    let c = record(&everything_on(8), 2000);
    assert!(a.iter().zip(&c).any(|(x, y)| x.1 != y.1));
    // The state does not depend on the measurement noise (open loop).
    assert!(a.iter().zip(&c).all(|(x, y)| x.0 == y.0));
    // Reset replays exactly.
    let mut sim = Simulator::new(&Params::default(), &everything_on(7)).unwrap();
    for k in 0..100 {
        sim.step(k as f64 * 0.01);
    }
    sim.reset(&Vector4::new(0.1, 0.3, 0.0, 0.0));
    for (k, want) in a.iter().take(500).enumerate() {
        let y = sim.step(2.0 * ((k as f64) * 0.01).sin() + 0.5);
        assert_eq!((sim.state(), y), (want.0, want.1), "after reset, step {k}");
    }
}

#[test]
fn noise_has_the_configured_statistics_and_dropouts_keep_it_aligned() {
    let cfg = SimConfig {
        quantize: false,
        noise_std: [1e-3, 4e-3],
        seed: 3,
        ..SimConfig::default()
    };
    let mut sim = Simulator::new(&Params::default(), &cfg).unwrap();
    let n = 20000;
    let (mut s0, mut s1, mut m0) = (0.0, 0.0, 0.0);
    let mut clean = Vec::with_capacity(n);
    for _ in 0..n {
        let y = sim.step(0.0);
        s0 += y.theta * y.theta;
        s1 += y.alpha * y.alpha;
        m0 += y.theta;
        clean.push(y);
    }
    let (sd0, sd1) = ((s0 / n as f64).sqrt(), (s1 / n as f64).sqrt());
    assert!((sd0 / 1e-3 - 1.0).abs() < 0.03, "{sd0}");
    assert!((sd1 / 4e-3 - 1.0).abs() < 0.03, "{sd1}");
    assert!((m0 / n as f64).abs() < 4.0 * 1e-3 / (n as f64).sqrt());
    // With dropouts: every fresh sample equals the dropout-free one; stale ones repeat.
    let mut sim = Simulator::new(
        &Params::default(),
        &SimConfig {
            dropout_prob: 0.3,
            ..cfg
        },
    )
    .unwrap();
    let (mut stale, mut prev) = (0, sim.measurement());
    for want in &clean {
        let y = sim.step(0.0);
        if y == *want {
            prev = y;
        } else {
            assert_eq!(y, prev);
            stale += 1;
        }
    }
    let frac = stale as f64 / n as f64;
    assert!((frac - 0.3).abs() < 0.02, "{frac}");
}

#[test]
fn encoder_quantisation_floors_raw_counts() {
    let cfg = SimConfig {
        saturate: false,
        ..SimConfig::default()
    };
    let mut sim = Simulator::new(&Params::default(), &cfg).unwrap();
    let map = SignMap::default();
    let q = map.rad_per_count();
    for k in 0..2000 {
        let y = sim.step(bang(k) * 0.2);
        let x = sim.state();
        let raw = sim.raw();
        assert_eq!(raw.enc0 as f64, (x[0] / (map.theta_sign * q)).floor());
        assert_eq!(raw.enc1 as f64, (x[1] / (map.alpha_sign * q)).floor());
        assert!((y.theta - x[0]).abs() < q && (y.alpha - x[1]).abs() < q);
        // Quantised values sit on the count grid.
        assert!(((y.theta / q).round() * q - y.theta).abs() < 1e-12);
        // Tachometer: exact theta_dot in counts/s, same sign rule as enc0.
        assert!((y.theta_dot_tach.unwrap() - x[2]).abs() < 1e-12 * x[2].abs().max(1.0));
    }
}

#[test]
fn saturation_clips_at_vsat() {
    let p = Params::default();
    let mut a = Simulator::new(&p, &SimConfig::default()).unwrap();
    let mut b = Simulator::new(&p, &SimConfig::default()).unwrap();
    let mut c = Simulator::new(
        &p,
        &SimConfig {
            saturate: false,
            ..SimConfig::default()
        },
    )
    .unwrap();
    for _ in 0..200 {
        a.step(25.0);
        b.step(p.Vsat);
        c.step(25.0);
    }
    assert_eq!(a.state(), b.state());
    assert_eq!(a.motor_voltage(), p.Vsat);
    assert!(c.state()[2] > a.state()[2]);
}

#[test]
fn input_delay_shifts_the_response_by_whole_samples() {
    let p = Params::default();
    let d = 3;
    let mut delayed = Simulator::new(
        &p,
        &SimConfig {
            delay_samples: d,
            ..ideal()
        },
    )
    .unwrap();
    let mut direct = Simulator::new(&p, &ideal()).unwrap();
    let u = |k: usize| {
        if k >= 5 {
            3.0 + (k as f64 * 0.05).sin()
        } else {
            0.0
        }
    };
    let mut hist = Vec::new();
    for k in 0..600 {
        delayed.step(u(k));
        hist.push(delayed.state());
    }
    for k in 0..600 - d {
        direct.step(u(k));
        assert_eq!(direct.state(), hist[k + d], "sample {k}");
    }
    // Nothing moves before the delayed step arrives.
    assert_eq!(hist[5 + d - 1], Vector4::zeros());
}

#[test]
fn dead_zone_friction_matches_the_reports_static_model() {
    let p = Params::default();
    let cfg = SimConfig {
        friction: FrictionModel::DeadZone,
        quantize: false,
        ..SimConfig::default()
    };
    let v_dead = p.tau_s * p.Rm / p.Km;
    // Below the friction-winning voltage nothing moves (report 2.3.1).
    let mut sim = Simulator::new(&p, &cfg).unwrap();
    for _ in 0..1000 {
        sim.step(0.9 * v_dead);
    }
    assert_eq!(sim.state(), Vector4::zeros());
    // A 1 V step settles where Ks theta + tau_s = Km/Rm V (report 2.3.2).
    let mut sim = Simulator::new(&p, &cfg).unwrap();
    for _ in 0..15000 {
        sim.step(1.0);
    }
    let want = (p.Km / p.Rm * 1.0 - p.tau_s) / p.Ks;
    assert!(
        (sim.state()[0] - want).abs() < 1e-3 * want,
        "{} vs {want}",
        sim.state()[0]
    );
    // Without friction it settles higher.
    let mut free = Simulator::new(&p, &ideal()).unwrap();
    for _ in 0..15000 {
        free.step(1.0);
    }
    assert!((free.state()[0] - p.Km / p.Rm / p.Ks).abs() < 1e-3);
}

#[test]
fn coulomb_friction_sticks_and_breaks_away() {
    let p = Params::default();
    let cfg = SimConfig {
        friction: FrictionModel::Coulomb,
        quantize: false,
        ..SimConfig::default()
    };
    let kv = p.Km / p.Rm;
    // Motor torque below tau_s: stuck exactly.
    let mut sim = Simulator::new(&p, &cfg).unwrap();
    for _ in 0..1000 {
        sim.step(0.9 * p.tau_s / kv);
    }
    // The arm does not move at all; the pendulum only sees round-off (r = M a) of 1e-17.
    let x = sim.state();
    assert_eq!((x[0], x[2]), (0.0, 0.0));
    assert!(x.amax() < 1e-15, "{x}");
    assert!(sim.arm_stuck());
    // 1 V: breaks away, comes to rest inside the stiction band |Ks theta - kv V| <= tau_s.
    let mut sim = Simulator::new(&p, &cfg).unwrap();
    let mut moved = false;
    for _ in 0..15000 {
        sim.step(1.0);
        moved |= sim.state()[2].abs() > 0.1;
    }
    let x = sim.state();
    assert!(moved);
    assert!(sim.arm_stuck() && x[2] == 0.0);
    assert!((p.Ks * x[0] - kv).abs() <= p.tau_s * (1.0 + 1e-9), "{x}");
    // While the arm is stuck, the pendulum still swings (about a fixed pivot).
    let mut sim = Simulator::new(
        &p,
        &SimConfig {
            x0: [0.0, 0.02, 0.0, 0.0],
            ..cfg.clone()
        },
    )
    .unwrap();
    let mut alpha_max: f64 = 0.0;
    for _ in 0..200 {
        sim.step(0.0);
        alpha_max = alpha_max.max(sim.state()[1].abs());
    }
    assert!(sim.state()[0] == 0.0 && alpha_max > 0.019);
    // Friction dissipates: an arm spun up and released swings out less than without it.
    let spin = |cfg: &SimConfig| {
        let mut s = Simulator::new(
            &p,
            &SimConfig {
                x0: [0.0, 0.0, 5.0, 0.0],
                ..cfg.clone()
            },
        )
        .unwrap();
        let mut reach: f64 = 0.0;
        for _ in 0..500 {
            s.step(0.0);
            reach = reach.max(s.state()[0]);
        }
        reach
    };
    assert!(spin(&cfg) < spin(&ideal()));
}

struct Push {
    volts: f64,
    torque: [f64; 2],
}

impl Disturbance for Push {
    fn voltage(&mut self, _t: f64, _x: &State) -> f64 {
        self.volts
    }
    fn torque(&mut self, _t: f64, _x: &State) -> [f64; 2] {
        self.torque
    }
}

#[test]
fn disturbance_hooks_act_like_their_physical_equivalents() {
    let p = Params::default();
    let kv = p.Km / p.Rm;
    let run = |u: f64, d: Option<Push>| {
        let mut sim = Simulator::new(&p, &ideal()).unwrap();
        if let Some(d) = d {
            sim.set_disturbance(Box::new(d));
        }
        for _ in 0..500 {
            sim.step(u);
        }
        sim.state()
    };
    let base = run(1.0, None);
    let dv = run(
        0.0,
        Some(Push {
            volts: 1.0,
            torque: [0.0, 0.0],
        }),
    );
    assert_eq!(base, dv);
    let dt = run(
        0.0,
        Some(Push {
            volts: 0.0,
            torque: [kv, 0.0],
        }),
    );
    assert!((base - dt).norm() < 1e-12);
    // A torque on the pendulum from rest: velocities after one period are M^-1 [0, tau] Ts
    // (other forces are second order over 2 ms).
    let mut sim = Simulator::new(&p, &ideal()).unwrap();
    sim.set_disturbance(Box::new(Push {
        volts: 0.0,
        torque: [0.0, 1e-4],
    }));
    sim.step(0.0);
    let m = Model::new(&p);
    let want = m.mass(0.0).try_inverse().unwrap() * Vector2::new(0.0, 1e-4) * p.Ts;
    let x = sim.state();
    assert!((x[2] - want[0]).abs() < 1e-2 * want[0].abs(), "{x} {want}");
    assert!((x[3] - want[1]).abs() < 1e-2 * want[1].abs(), "{x} {want}");
    assert!(want[0] < 0.0 && want[1] > 0.0);
}

#[test]
fn mismatch_scales_the_true_parameters() {
    let design = Params::default();
    let cfg = SimConfig {
        mismatch: Mismatch {
            Jtot: 1.2,
            Km: 0.9,
            ..Mismatch::default()
        },
        ..ideal()
    };
    let sim = Simulator::new(&design, &cfg).unwrap();
    assert!((sim.params().jtot() - 1.2 * design.jtot()).abs() < 1e-18);
    assert_eq!(sim.params().Km, 0.9 * design.Km);
    assert_eq!(sim.params().Kt, 0.9 * design.Kt);
    assert_eq!(sim.params().Jp, design.Jp);
    // Identity mismatch leaves the parameters untouched (Jtot stays as given).
    let mut p = design;
    p.Jtot = None;
    assert_eq!(Mismatch::default().apply(&p), p);
    assert!(Mismatch::default().is_identity());
}

#[test]
fn settings_are_validated_with_the_key_named() {
    let p = Params::default();
    let cases: [(SimConfig, &str); 6] = [
        (
            SimConfig {
                substeps: 0,
                ..SimConfig::default()
            },
            "substeps",
        ),
        (
            SimConfig {
                stick_velocity: -1.0,
                ..SimConfig::default()
            },
            "stick_velocity",
        ),
        (
            SimConfig {
                noise_std: [0.0, f64::NAN],
                ..SimConfig::default()
            },
            "noise_std",
        ),
        (
            SimConfig {
                dropout_prob: 1.0,
                ..SimConfig::default()
            },
            "dropout_prob",
        ),
        (
            SimConfig {
                x0: [0.0, f64::INFINITY, 0.0, 0.0],
                ..SimConfig::default()
            },
            "x0",
        ),
        (
            SimConfig {
                mismatch: Mismatch {
                    Bp: 0.0,
                    ..Mismatch::default()
                },
                ..SimConfig::default()
            },
            "mismatch.Bp",
        ),
    ];
    for (cfg, key) in cases {
        let e = Simulator::new(&p, &cfg).unwrap_err().to_string();
        assert!(e.contains(key), "{e}");
    }
    let mut bad = p;
    bad.mp = -1.0;
    assert!(Simulator::new(&bad, &SimConfig::default())
        .unwrap_err()
        .to_string()
        .contains("mp = -1: must be > 0"));
    // TOML: defaults fill in, unknown keys are rejected.
    let cfg = SimConfig::from_toml_str(
        "friction = \"coulomb\"\ndelay_samples = 2\n[mismatch]\nJtot = 1.1\n",
        Path::new("s.toml"),
    )
    .unwrap();
    assert_eq!(cfg.friction, FrictionModel::Coulomb);
    assert_eq!(cfg.delay_samples, 2);
    assert_eq!(cfg.substeps, 4);
    assert_eq!(cfg.mismatch.Jtot, 1.1);
    let e = SimConfig::from_toml_str("substep = 3\n", Path::new("s.toml"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("s.toml") && e.contains("substep"), "{e}");
    let round = toml::to_string(&SimConfig::default()).unwrap();
    assert_eq!(
        SimConfig::from_toml_str(&round, Path::new("r")).unwrap(),
        SimConfig::default()
    );
}

#[test]
fn nan_command_is_applied_as_zero() {
    let p = Params::default();
    let mut a = Simulator::new(&p, &ideal()).unwrap();
    let mut b = Simulator::new(&p, &ideal()).unwrap();
    a.step(f64::NAN);
    b.step(0.0);
    assert_eq!(a.state(), b.state());
}

#[test]
fn sim_device_speaks_raw_conventions() {
    let p = Params::default();
    let cfg = SimConfig {
        saturate: false,
        ..SimConfig::default()
    };
    let mut dev = SimDevice::new(Simulator::new(&p, &cfg).unwrap());
    let map = SignMap::default();
    assert_eq!(dev.name(), "sim");
    // Disabled: writes are accepted but the motor gets 0 V.
    dev.write(-5.0, None).unwrap();
    for _ in 0..50 {
        dev.read().unwrap();
    }
    assert_eq!(dev.true_state().unwrap(), [0.0; 4]);
    // Enabled: raw -2 V is model +2 V, theta increases, raw enc0 decreases.
    dev.set_enable(true).unwrap();
    dev.write(-2.0, Some([0.0, 1.0, 0.0])).unwrap();
    let mut s = dev.read().unwrap();
    for _ in 0..100 {
        s = dev.read().unwrap();
    }
    let x = dev.true_state().unwrap();
    assert!(x[0] > 0.0 && s.enc0 < 0, "{x:?} {s:?}");
    let y = map.to_model(&s);
    assert!((y.theta - x[0]).abs() < map.rad_per_count());
    assert!(y.theta_dot_tach.unwrap() > 0.0);
    assert_eq!(dev.led(), [0.0, 1.0, 0.0]);
    assert!((s.t_hw.unwrap() - 151.0 * p.Ts).abs() < 1e-12);
    // The model-sign current is positive while accelerating with +V.
    assert!(y.current > 0.0);
    // Device clip: -40 V raw acts as -15 V raw.
    let mut a = SimDevice::new(Simulator::new(&p, &cfg).unwrap());
    let mut b = SimDevice::new(Simulator::new(&p, &cfg).unwrap());
    for d in [&mut a, &mut b] {
        d.set_enable(true).unwrap();
    }
    a.write(-40.0, None).unwrap();
    b.write(-DEVICE_CLIP_V, None).unwrap();
    for _ in 0..20 {
        a.read().unwrap();
        b.read().unwrap();
    }
    assert_eq!(a.true_state(), b.true_state());
    assert!(a.write(f64::NAN, None).is_err());
    // Zeroing: the next still reading is 0 counts.
    a.safe_stop();
    a.safe_stop();
    assert!(!a.enabled() && a.output_raw() == 0.0 && a.led() == [1.0, 0.0, 0.0]);
    a.zero_encoders(true, true).unwrap();
    let before = a.simulator().raw();
    assert_eq!(a.offset(before).enc0, 0);
    assert_eq!(a.offset(before).enc1, 0);
    // Disabling drops the command.
    b.set_enable(false).unwrap();
    b.set_enable(true).unwrap();
    assert_eq!(b.output_raw(), 0.0);
}

#[test]
fn held_links_follow_their_reduced_dynamics() {
    let p = Params::default();
    let m = Model::new(&p);
    let ts = p.Ts;
    // Pendulum held: Jtot th'' + b1 th' + Ks th = kv V, closed-form underdamped step.
    let cfg = SimConfig {
        hold: Hold::Pendulum,
        substeps: 20,
        ..ideal()
    };
    let mut sim = Simulator::new(&p, &cfg).unwrap();
    let wn = (m.ks / m.jtot).sqrt();
    let xi = m.b1 / (2.0 * (m.ks * m.jtot).sqrt());
    let wd = wn * (1.0 - xi * xi).sqrt();
    let ss = m.kv * 0.5 / m.ks;
    for k in 1..=1500u64 {
        sim.step(0.5);
        let t = k as f64 * ts;
        let y =
            ss * (1.0 - (-xi * wn * t).exp() * ((wd * t).cos() + xi * wn / wd * (wd * t).sin()));
        let x = sim.state();
        assert!((x[0] - y).abs() < 1e-7 * (1.0 + ss), "{t}: {} vs {y}", x[0]);
        assert_eq!((x[1], x[3]), (0.0, 0.0));
    }
    // Arm held: jpp al'' + Bp al' + gp sin(al) = 0 whatever the voltage; compare with a
    // fine independent RK4 of that scalar ODE.
    let cfg = SimConfig {
        hold: Hold::Arm,
        x0: [0.0, 0.3, 0.0, 0.0],
        substeps: 20,
        ..ideal()
    };
    let mut sim = Simulator::new(&p, &cfg).unwrap();
    let f = |a: f64, w: f64| (w, (-m.bp * w - m.gp * a.sin()) / m.jpp);
    let (mut a, mut w) = (0.3, 0.0);
    let h = ts / 100.0;
    for _ in 0..1000 {
        sim.step(3.0);
        for _ in 0..100 {
            let k1 = f(a, w);
            let k2 = f(a + 0.5 * h * k1.0, w + 0.5 * h * k1.1);
            let k3 = f(a + 0.5 * h * k2.0, w + 0.5 * h * k2.1);
            let k4 = f(a + h * k3.0, w + h * k3.1);
            a += h / 6.0 * (k1.0 + 2.0 * k2.0 + 2.0 * k3.0 + k4.0);
            w += h / 6.0 * (k1.1 + 2.0 * k2.1 + 2.0 * k3.1 + k4.1);
        }
        let x = sim.state();
        assert_eq!((x[0], x[2]), (0.0, 0.0));
        assert!((x[1] - a).abs() < 1e-8, "{} vs {a}", x[1]);
    }
}

/// Issue 15: a start of `x0 = [1e300, ...]` was accepted and overflowed the integrator.
#[test]
fn a_start_the_rig_cannot_be_in_is_refused() {
    let c = SimConfig {
        x0: [1e300, 0.0, 0.0, 0.0],
        ..SimConfig::default()
    };
    let e = c.validate().unwrap_err().to_string();
    assert_eq!(
        e,
        "simulator setting `x0`: x0[0] = 1e300: too large (allowed [-1000, 1000])"
    );
    let ok = SimConfig {
        x0: [0.1, 3.0, -2.0, 50.0],
        ..SimConfig::default()
    };
    ok.validate().unwrap();
}
