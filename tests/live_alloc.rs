//! Live steering on the loop's thread allocates nothing: the commands a client can send
//! (MPC weights, theta_ref, a stabiliser switch, lowered limits, re-swing, stop), applied by
//! the steering hook at tick boundaries, the events they answer with and the scene's plan
//! records pushed into the telemetry's tap, counted by a global allocator over whole runs of
//! `swingup_mpc.toml` (MPC swing-up, LQR catch) and `swingup.toml` (energy swing-up). Each
//! command also does what it says (the arm follows, the clamp holds, the re-swing swings up).

use qube_plant::device::QubeIo;
use qube_runtime::live::hook::SteeringHook;
use qube_runtime::live::{Command, Request};
use qube_runtime::scenario::{ScenarioFile, StabiliserSpec};
use qube_runtime::telemetry::{Record, Telemetry};
use qube_runtime::Mode;
use std::path::Path;

mod common;

#[global_allocator]
static GLOBAL: qube_testkit::CountingAlloc = qube_testkit::CountingAlloc;

struct Outcome {
    allocating: Vec<(u64, usize)>,
    events: Vec<(u64, &'static str, Result<(), &'static str>)>,
    plans: usize,
    replans: Vec<qube_runtime::replan::ReplanEvent>,
    trace: Vec<qube_runtime::rt::TraceRow>,
    stopped_at: Option<u64>,
    transitions: Vec<qube_runtime::Transition>,
}

/// Run `name` tick by tick with `cmds` (tick, command) queued into the steering hook; `hold`:
/// the supervisor waits for a start (`[live] wait_for_start`).
fn run(name: &str, cmds: &[(u64, Command)], hold: bool) -> Outcome {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("scenarios/{name}.toml"));
    run_file(&ScenarioFile::load(&p).unwrap(), cmds, hold, 0..0)
}

/// [`run`] of a loaded scenario; the ticks in `paced` sleep 1 ms each (a worker thread beside
/// the loop gets the time to answer).
fn run_file(
    sf: &ScenarioFile,
    cmds: &[(u64, Command)],
    hold: bool,
    paced: std::ops::Range<u64>,
) -> Outcome {
    let mut dev = sf.build_sim().unwrap();
    let mut eng = sf.build_engine(Telemetry::disabled(), false).unwrap();
    if hold {
        eng.supervisor.hold();
    }
    let (tap_tx, mut tap) = rtrb::RingBuffer::new(1 << 16);
    eng.telemetry.set_tap(tap_tx);
    let choices = vec![
        None,
        Some(
            qube_runtime::scenario::build_stabiliser(
                &StabiliserSpec::Pp {
                    poles: None,
                    k: None,
                },
                &sf.design,
            )
            .unwrap(),
        ),
    ];
    let (mut tx, rx) = rtrb::RingBuffer::new(64);
    eng.command_hook = Some(Box::new(SteeringHook::new(rx, eng.reference, choices)));
    dev.set_enable(true).unwrap();
    let mut out = Outcome {
        allocating: vec![],
        events: vec![],
        plans: 0,
        replans: vec![],
        trace: vec![],
        stopped_at: None,
        transitions: vec![],
    };
    for k in 0..sf.n_ticks() {
        if eng.stop_requested() {
            out.stopped_at = Some(k);
            break;
        }
        for (i, (kc, c)) in cmds.iter().enumerate() {
            if *kc == k {
                tx.push(Request {
                    seq: i as u32,
                    cmd: *c,
                })
                .unwrap();
            }
        }
        if paced.contains(&k) {
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        let d = common::counted_tick(&mut dev, &mut eng, k);
        if d > 0 {
            out.allocating.push((k, d));
        }
        while let Ok(r) = tap.pop() {
            match r {
                Record::Live(e) => out.events.push((e.k, e.command.name(), e.outcome)),
                Record::Plan { plan, .. } if plan.n > 0 => out.plans += 1,
                Record::Replan(e) => out.replans.push(e),
                _ => {}
            }
        }
    }
    out.trace = eng.trace().to_vec();
    out.transitions = eng.supervisor.transitions().to_vec();
    out
}

#[test]
fn steering_the_mpc_run_allocates_nothing_and_acts() {
    let cmds = [
        (
            100,
            Command::MpcWeights {
                controller: None,
                q: Some([12.0, 45.0, 0.05, 0.5]),
                r: Some(0.12),
            },
        ),
        (2000, Command::ThetaRef(Some(0.3))),
        (2600, Command::Vsat(3.0)),
        (
            3000,
            Command::Stabiliser {
                index: 1,
                name: "pp",
            },
        ),
        (3500, Command::ThetaRef(None)),
        (
            4000,
            Command::Stabiliser {
                index: 0,
                name: "file",
            },
        ),
        (4500, Command::Stop),
    ];
    let o = run("live_mpc", &cmds, false);
    assert!(
        o.allocating.is_empty(),
        "allocating ticks {:?}",
        o.allocating
    );
    assert_eq!(o.events.len(), cmds.len(), "{:?}", o.events);
    for (e, c) in o.events.iter().zip(&cmds) {
        assert_eq!(
            e.0, c.0,
            "applied at the tick boundary it was queued before"
        );
        assert_eq!(e.2, Ok(()), "{e:?}");
    }
    assert!(o.plans > 50, "the MPC's plans reach the scene: {}", o.plans);
    let tr = &o.trace;
    // caught and balancing by the MPC; the arm followed theta_ref = 0.3 rad: reached within
    // 1 s, and held around it (the simulator's Coulomb friction makes it limit-cycle a little)
    let mean = |a: usize, b: usize| tr[a..b].iter().map(|r| r.x[0]).sum::<f64>() / (b - a) as f64;
    assert_eq!(tr[2000].mode, Mode::Balance);
    let reach = (2000..2500).find(|&k| (tr[k].x[0] - 0.3).abs() < 0.02);
    assert!(reach.is_some(), "theta at 2500: {}", tr[2500].x[0]);
    assert!(
        (mean(2300, 3000) - 0.3).abs() < 0.06,
        "{}",
        mean(2300, 3000)
    );
    assert!((tr[2500].theta_ref - 0.3).abs() < 1e-12);
    // the lowered clamp holds from its tick on
    let vmax = tr[2600..4500]
        .iter()
        .map(|r| r.v_applied.abs())
        .fold(0.0, f64::max);
    assert!(vmax <= 3.0 + 1e-12 && vmax > 0.0, "{vmax}");
    assert_eq!(
        tr[4400].mode,
        Mode::Balance,
        "balanced through the switches"
    );
    // the file's reference (0) again
    assert!(mean(3900, 4500).abs() < 0.06, "{}", mean(3900, 4500));
    assert_eq!(tr[4400].theta_ref, 0.0);
    // stop: 0 V on its tick, then the loop ends at the next boundary
    assert_eq!(o.stopped_at, Some(4501));
    assert_eq!(tr[4500].v_applied, 0.0);
}

#[test]
fn reswing_and_limits_in_the_energy_run_allocate_nothing() {
    let cmds = [
        (100, Command::Start),
        (150, Command::Start),
        (3000, Command::Reswing),
        (3001, Command::Reswing),
        (5000, Command::ThetaRef(Some(0.2))),
        (6000, Command::ThetaTrip(5.0)),
        (6100, Command::Reswing),
    ];
    let o = run("swingup", &cmds, true);
    assert!(
        o.allocating.is_empty(),
        "allocating ticks {:?}",
        o.allocating
    );
    let first_catch = o
        .transitions
        .iter()
        .find(|t| t.to == Mode::Catch)
        .expect("caught")
        .k;
    assert!(first_catch < 3000, "{first_catch}");
    let r: Vec<_> = o.events.iter().map(|e| (e.0, e.2)).collect();
    // held in idle with the motor off until the start; a second start is refused
    assert_eq!(r[0], (100, Ok(())));
    assert_eq!(r[1], (150, Err("already started")));
    assert_eq!(
        (o.transitions[0].k, o.transitions[0].to),
        (100, Mode::SwingUp)
    );
    assert!(o.trace[..100]
        .iter()
        .all(|t| t.v_applied == 0.0 && t.mode == Mode::Idle));
    assert_eq!(r[2], (3000, Ok(())));
    // the operator's re-swing: motor off, then a new swing-up and a new catch
    let i = o
        .transitions
        .iter()
        .position(|t| t.k == 3000 && t.to == Mode::Fall)
        .expect("re-swing transition");
    assert_eq!(o.transitions[i].reason.to_string(), "operator: re-swing");
    assert!(o.transitions[i..]
        .iter()
        .any(|t| t.to == Mode::SwingUp && t.k > 3000));
    assert!(o.transitions[i..]
        .iter()
        .any(|t| t.to == Mode::Catch && t.k < 6000));
    // the lowered trip angle trips at once; a re-swing is then refused
    assert!(o
        .transitions
        .iter()
        .any(|t| t.to == Mode::Fault && (6000..6010).contains(&t.k)));
    assert_eq!(r[6], (6100, Err("a fault is latched")));
}

/// Issue 17: the live `replan` command. On `swingup_replan_mpc.toml` with the planner on its
/// worker thread (`driver = "thread"`), a request mid-swing is applied at its tick boundary;
/// the re-planning recovery takes over and asks the planner, whose answer is handled, counted
/// and logged (`/replan`, reason `request`): applied, or late when the unpaced loop outruns
/// the solve (the motor is held off only until the last tick the plan could be applied on,
/// then the energy law swings up). The loop's thread allocates nothing (the plan
/// is solved on the worker); a second request, outside a swing-up, is refused with a reason.
#[test]
fn a_live_replan_request_is_handled_off_the_loop_and_allocates_nothing() {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/swingup_replan_mpc.toml");
    let text = std::fs::read_to_string(&p)
        .unwrap()
        .replace("torque_nm = 0.03", "torque_nm = 0.0")
        .replace("[replan]\n", "[replan]\ndriver = \"thread\"\n");
    let sf = ScenarioFile::from_str(&text, &p).unwrap();
    let cmds = [(300, Command::Replan), (4000, Command::Replan)];
    let o = run_file(&sf, &cmds, false, 300..1000);
    assert!(
        o.allocating.is_empty(),
        "allocating ticks {:?}",
        o.allocating
    );
    assert_eq!(
        o.events,
        vec![
            (300, "replan", Ok(())),
            (4000, "replan", Err("re-plans only during a swing-up"))
        ]
    );
    let e = o.replans.first().expect("the plan was handled");
    assert_eq!(o.replans.len(), 1, "{:?}", o.replans);
    assert_eq!(e.reason, qube_runtime::replan::ReplanReason::Request);
    assert_eq!((e.k_request, e.k_start), (300, 315));
    use qube_runtime::replan::ReplanVerdict;
    assert!(
        [ReplanVerdict::Applied, ReplanVerdict::Late].contains(&e.verdict),
        "{:?}",
        e.verdict
    );
    // caught and balancing after the re-plan (the plan, or the energy law after a late one)
    assert!(o.trace[4500].mode.is_upright(), "{:?}", o.trace[4500].mode);
    assert!(o.transitions.iter().all(|t| t.to != Mode::Fault));
}
