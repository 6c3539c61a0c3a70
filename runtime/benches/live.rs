//! What `--live` costs, on each side of the lock-free queue.
//!
//! * The loop's side (`loop_finish_tick`): `Engine::finish_tick` of the balancing MPC of
//!   `scenarios/live_mpc.toml` without a consumer and with the live server's tap (a second
//!   rtrb queue, drained by another thread), which adds one `Record` copy per tick and the plan
//!   record (the scene's rate, every 17th tick). Everything else of the live server runs off
//!   the loop's thread.
//! * The server's side (`server_encode`): the messages of one tick (every channel subscribed)
//!   and one 3D scene with its transforms, as the drain thread encodes them.

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use qube_runtime::scenario::ScenarioFile;
use qube_runtime::telemetry::channels::Encoder;
use qube_runtime::telemetry::scene::SceneGeometry;
use qube_runtime::telemetry::Record;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

mod common;

fn bench(c: &mut Criterion) {
    let sf = ScenarioFile::load(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/live_mpc.toml"),
    )
    .unwrap();
    let (mut dev, mut eng) = common::sim_and_engine(&sf);
    let mut k = 0u64;
    // one tick; the time of its finish_tick
    let mut tick = |dev: &mut qube_plant::sim::SimDevice, eng: &mut qube_runtime::rt::Engine| {
        let t = common::tick(dev, eng, k, true);
        k += 1;
        t.finish_tick
    };
    // swing-up, catch, and into the MPC's balance
    for _ in 0..1500 {
        tick(&mut dev, &mut eng);
    }
    assert_eq!(eng.supervisor.mode(), qube_runtime::Mode::Balance);
    let mut g = c.benchmark_group("loop_finish_tick");
    g.bench_function("no_consumer", |b| {
        b.iter_custom(|iters| (0..iters).map(|_| tick(&mut dev, &mut eng)).sum())
    });
    let (tx, mut rx) = rtrb::RingBuffer::new(16384);
    eng.telemetry.set_tap(tx);
    let done = Arc::new(AtomicBool::new(false));
    let d2 = done.clone();
    let drain = std::thread::spawn(move || {
        let mut records = Vec::new();
        while !d2.load(Ordering::Relaxed) {
            while let Ok(r) = rx.pop() {
                if records.len() < 64 {
                    records.push(r);
                }
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        records
    });
    g.bench_function("live_tap", |b| {
        b.iter_custom(|iters| (0..iters).map(|_| tick(&mut dev, &mut eng)).sum())
    });
    g.finish();
    assert_eq!(eng.telemetry.tap_dropped(), 0);
    done.store(true, Ordering::Relaxed);
    let records = drain.join().unwrap();
    let tick_rec = *records
        .iter()
        .find(|r| matches!(r, Record::Tick(t) if t.solver.is_some()))
        .unwrap();
    let plan_rec = *records
        .iter()
        .find(|r| matches!(r, Record::Plan { plan, .. } if plan.n > 0))
        .unwrap();

    let mut enc = Encoder::new(SceneGeometry::from_params(&sf.design));
    let mut g = c.benchmark_group("server_encode");
    g.bench_function("tick_all_channels", |b| {
        b.iter(|| encoded_bytes(&mut enc, black_box(&tick_rec)))
    });
    g.bench_function("scene_and_tf", |b| {
        b.iter(|| encoded_bytes(&mut enc, black_box(&plan_rec)))
    });
    g.finish();
}

/// Encode `r` into every channel it feeds; the bytes it made.
fn encoded_bytes(enc: &mut Encoder, r: &Record) -> usize {
    let mut bytes = 0usize;
    enc.encode(
        r,
        |_| true,
        |_, _, m| {
            bytes += m.len();
            Ok::<(), ()>(())
        },
    )
    .unwrap();
    bytes
}

criterion_group!(benches, bench);
criterion_main!(benches);
