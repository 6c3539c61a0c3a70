//! `LtvMpc::set_reference` is allocation-free (the runtime calls it between the sample and the
//! write on the tick where a set-point's theta_ref changes), and the terminal cost it keeps
//! or recomputes is the DARE at the new end point.
//!
//! Counted per thread by `qube_testkit::CountingAlloc`, like `ltv_alloc.rs`.

use nalgebra::{Matrix4, Vector4};
use qube_mpc::ltv::{dare, dare_fixed, LtvMpc, LtvSettings, NativeWithRescue, Reference};
use qube_plant::integrate::steps_sens;
use qube_plant::{Model, Params, State};
use std::f64::consts::PI;
#[global_allocator]
static GLOBAL: qube_testkit::CountingAlloc = qube_testkit::CountingAlloc;

fn allocs() -> usize {
    qube_testkit::thread_allocations()
}

/// The crate's (allocating, PBH-checked) DARE at a set-point's end point, scaled like the MPC's
/// terminal weight: what the old `set_reference` computed on every change.
fn fresh_terminal(m: &Model, s: &LtvSettings, theta: f64) -> Matrix4<f64> {
    let (xe, ue) = Reference::set_point(m, theta).unwrap().end_point();
    let lin = steps_sens(m, s.integrator, &xe, ue, s.ts, s.stage_ticks);
    let tl = s.stage_len();
    let q = Matrix4::from_diagonal(&Vector4::from(s.q)) * tl;
    dare(&lin.a, &lin.b, &q, s.r * tl).unwrap().p * s.terminal_scale
}

fn upright(theta: f64) -> State {
    Vector4::new(theta, PI, 0.0, 0.0)
}

#[test]
fn theta_steps_do_not_allocate_and_keep_the_exact_terminal_cost() {
    let m = Model::new(&Params::default());
    for (ticks, n) in [(1, 50), (5, 40)] {
        let s = LtvSettings {
            stage_ticks: ticks,
            horizon: n,
            ..Default::default()
        };
        let r0 = Reference::set_point(&m, 0.0).unwrap();
        let mut mpc = LtvMpc::new(m, s, r0, NativeWithRescue::new(n)).unwrap();
        mpc.reset(0.0, &upright(0.0)).unwrap();
        // warm up: the first solves may size lazily
        for _ in 0..20 {
            mpc.feedback(&upright(0.0));
            mpc.prepare();
        }

        // Before the fix: the allocations of one terminal redesign through the dynamic DARE.
        let a0 = allocs();
        let _ = std::hint::black_box(fresh_terminal(&m, &s, PI / 6.0));
        let old = allocs() - a0;
        assert!(old > 0, "the dynamic DARE allocates");

        // pi/6 steps as in scenarios/mpc_steps.toml, each followed by ticks, all counted
        let schedule = [PI / 6.0, -PI / 6.0, 0.0, PI / 3.0, -2.0 * PI / 3.0];
        let before = allocs();
        let mut x = upright(0.0);
        for &th in &schedule {
            let r = Reference::set_point(&m, th).unwrap();
            mpc.set_reference(r).unwrap();
            for _ in 0..5 {
                let _ = std::hint::black_box(mpc.feedback(&x));
                mpc.prepare();
                x[0] += 0.1 * (th - x[0]);
            }
        }
        let after = allocs();
        assert_eq!(
            after - before,
            0,
            "{} allocations over {} set_reference calls and their ticks (stage_ticks {ticks}, N \
             {n}); the dynamic DARE alone took {old}",
            after - before,
            schedule.len()
        );
        eprintln!(
            "stage_ticks {ticks}, N {n}: set_reference allocations {} (dynamic DARE redesign: {old})",
            after - before
        );

        // the kept terminal cost is the DARE at the new end point
        let last = *schedule.last().unwrap();
        let fresh = fresh_terminal(&m, &s, last);
        let kept = mpc.terminal_weight();
        assert!(
            (kept - fresh).amax() <= 1e-9 * fresh.amax(),
            "kept {kept} vs fresh {fresh}"
        );
        // and the same as a controller built at that set-point from scratch
        let built = LtvMpc::new(
            m,
            s,
            Reference::set_point(&m, last).unwrap(),
            NativeWithRescue::new(n),
        )
        .unwrap();
        assert!((kept - built.terminal_weight()).amax() <= 1e-9 * fresh.amax());
        assert!((mpc.terminal_gain() - built.terminal_gain()).amax() <= 1e-9);
        // the reference did change
        assert_eq!(mpc.reference().sample(0.0).0[0], last);
    }
}

/// The recompute path for an end point that truly linearises differently: the fixed-size DARE
/// allocates nothing and agrees with the dynamic one (here on linearisations away from the
/// upright rest, which a future reference could end at).
#[test]
fn fixed_size_dare_is_allocation_free_and_exact() {
    let m = Model::new(&Params::default());
    let s = LtvSettings::default();
    let tl = s.stage_len();
    let q = Matrix4::from_diagonal(&Vector4::from(s.q)) * tl;
    let points = [
        (upright(0.0), 0.0),
        (Vector4::new(0.3, PI + 0.05, 0.0, 0.0), 0.4),
        (Vector4::new(-0.2, PI - 0.1, 0.5, -0.3), -0.2),
    ];
    let lins: Vec<_> = points
        .iter()
        .map(|(x, u)| steps_sens(&m, s.integrator, x, *u, s.ts, s.stage_ticks))
        .collect();
    let wants: Vec<_> = lins
        .iter()
        .map(|l| dare(&l.a, &l.b, &q, s.r * tl).unwrap())
        .collect();
    let mut got = [None; 3];
    let before = allocs();
    for (g, l) in got.iter_mut().zip(&lins) {
        *g = Some(dare_fixed(&l.a, &l.b, &q, s.r * tl).unwrap());
    }
    let after = allocs();
    assert_eq!(after - before, 0, "dare_fixed allocated");
    for (g, w) in got.iter().zip(&wants) {
        let g = g.unwrap();
        assert!(
            (g.p - w.p).amax() <= 1e-9 * w.p.amax(),
            "{} vs {}",
            g.p,
            w.p
        );
        assert!((g.k - w.k).amax() <= 1e-9 * w.k.amax());
    }
}
