//! The re-plan sweeps of `docs/benchmarks.md`: warm re-plans from states near the current
//! plan and cold ones from arbitrary states, each solve's wall and thread-CPU time, with the
//! distribution (median, p90, p99, max) and every solve's status and bounds on the 2 ms
//! re-simulation.
//!
//! ```text
//! cargo run --release -p qube-ocp --example replan_sweep -- [--warm N] [--cold N] [--seed S]
//! ```
//! - warm: the plan from rest (`Problem::replanning`), a time `te` uniform in [0, 1.8] s
//!   along it (the swing-up; the hold after it is easier), its state perturbed by up to
//!   10 deg in each angle and 1 rad/s in each rate, re-planned from the plan shifted by `te`;
//! - cold: `|theta| <= 90 deg`, alpha uniform in `[-pi, pi)`, `|rates| <= 10 rad/s`,
//!   re-planned from the plan library (the seed plan, shifted and mirrored).

use nalgebra::Vector4;
use qube_ocp::fhocp::library::anchor_states;
use qube_ocp::fhocp::{
    Problem, ReplanOutcome, ReplanSettings, ReplanStatus, Replanner, Request, Start, Trajectory,
};
use qube_plant::{Params, State};
use qube_testkit::replan_states;
use rand::{Rng, SeedableRng};
use std::time::Instant;

fn thread_cpu_s() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid timespec for the call to write.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

fn arg(name: &str, default: u64) -> u64 {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .map_or(default, |v| v.parse().expect("a number"))
}

#[derive(Default)]
struct Stats {
    wall_ms: Vec<f64>,
    cpu_ms: Vec<f64>,
    iterations: Vec<usize>,
    failed: Vec<String>,
    homotopy: usize,
    first_attempt: usize,
}

impl Stats {
    fn add(&mut self, x0: &State, o: &ReplanOutcome, tr: &Trajectory, wall: f64, cpu: f64) {
        let th = tr.problem.theta_max_deg.to_radians();
        let within = tr.resim.max_abs_theta <= th + 1e-9
            && tr.resim.max_abs_voltage <= tr.problem.voltage_max + 1e-9
            && (tr.resim.dt - 2e-3).abs() < 1e-12;
        if o.status != ReplanStatus::Solved || !within {
            self.failed.push(format!("{x0:?}: {o:?}"));
        }
        self.homotopy += usize::from(o.homotopy_steps > 0);
        self.first_attempt += usize::from(o.attempts == 1 && o.homotopy_steps == 0);
        self.wall_ms.push(wall * 1e3);
        self.cpu_ms.push(cpu * 1e3);
        self.iterations.push(o.iterations);
    }

    fn print(&mut self, name: &str) {
        let n = self.wall_ms.len();
        let q = |v: &mut Vec<f64>, p: f64| {
            v.sort_by(f64::total_cmp);
            v[((n as f64 * p).ceil() as usize).clamp(1, n) - 1]
        };
        let line = |v: &mut Vec<f64>| {
            format!(
                "p50 {:.2}  p90 {:.2}  p99 {:.2}  max {:.2}",
                q(v, 0.5),
                q(v, 0.9),
                q(v, 0.99),
                q(v, 1.0)
            )
        };
        self.iterations.sort();
        println!(
            "{name}: {n} re-plans, {} not solved within the bounds",
            self.failed.len()
        );
        println!("  wall ms  {}", line(&mut self.wall_ms));
        println!("  cpu ms   {}", line(&mut self.cpu_ms));
        println!(
            "  SQP iterations p50 {}  p99 {}  max {}; first start solved {}; homotopy {}",
            self.iterations[n / 2],
            self.iterations[(n * 99 / 100).min(n - 1)],
            self.iterations[n - 1],
            self.first_attempt,
            self.homotopy
        );
        for f in &self.failed {
            println!("  not solved: {f}");
        }
    }
}

fn main() {
    let warm_n = arg("--warm", 1000) as usize;
    let cold_n = arg("--cold", 1000) as usize;
    let seed = arg("--seed", 1);
    let params = Params::default();
    let t = Instant::now();
    let settings = ReplanSettings {
        brake_rate: arg("--brake-rate", 3) as f64,
        ..ReplanSettings::default()
    };
    let mut rp =
        Replanner::new(&Problem::replanning(), &params, settings).expect("the seed plan solves");
    println!(
        "setup (seed plan from rest) {:.1} ms",
        t.elapsed().as_secs_f64() * 1e3
    );
    let grow = arg("--grow", 0) as usize;
    if grow > 0 {
        let anchors = anchor_states(grow, 90f64.to_radians(), 10.0);
        let t = Instant::now();
        let k = rp.extend_library(&anchors);
        println!(
            "library grown by {k}/{grow} plans in {:.1} ms",
            t.elapsed().as_secs_f64() * 1e3
        );
    }
    let mut plan = rp.new_plan();
    let o = rp.replan(&Request::new(Vector4::zeros(), Start::Library), &mut plan);
    assert_eq!(o.status, ReplanStatus::Solved);
    let mut out = rp.new_plan();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut warm = Stats::default();
    for _ in 0..warm_n {
        let te = rng.random_range(0.0..1.8);
        let d = Vector4::from(replan_states::perturbation(&mut rng));
        let x0 = Vector4::from(plan.state_at(te)) + d;
        let start = Start::Shifted {
            plan: &plan,
            elapsed: te,
        };
        let (w, c) = (Instant::now(), thread_cpu_s());
        let o = rp.replan(&Request::new(x0, start), &mut out);
        warm.add(&x0, &o, &out, w.elapsed().as_secs_f64(), thread_cpu_s() - c);
    }
    if warm_n > 0 {
        warm.print("warm (shifted plan, perturbed by <= 10 deg / 1 rad/s)");
    }
    let mut cold = Stats::default();
    for _ in 0..cold_n {
        let x0 = State::from(replan_states::arbitrary_state(&mut rng));
        let (w, c) = (Instant::now(), thread_cpu_s());
        let o = rp.replan(&Request::new(x0, Start::Library), &mut out);
        cold.add(&x0, &o, &out, w.elapsed().as_secs_f64(), thread_cpu_s() - c);
    }
    if cold_n > 0 {
        cold.print("cold (arbitrary states, library)");
    }
}
