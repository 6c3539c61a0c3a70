//! SEM (report 2.3.6) on a 20 s log: 10 000 samples at 2 ms, four parameters (Jp, Jtot, Br,
//! Bp) plus the initial state, RK2, from a warm start 10-20 % off, with quantisation and noise.
//! Also one sensitivity pass (simulation with the normal equations), the per-iteration cost.

use criterion::{criterion_group, criterion_main, Criterion};
use qube_ident::excite::Excitation;
use qube_ident::sem::{sem, SemSettings};
use qube_ident::synth::{synthesize, SynthSettings, ENCODER_RES};
use qube_plant::Params;

fn bench(c: &mut Criterion) {
    let mut truth = Params::default();
    truth.Jp *= 1.15;
    truth.Jtot = Some(truth.jtot() * 0.85);
    truth.Br *= 1.2;
    truth.Bp *= 0.82;
    let e = Excitation::resonance_plus_sawtooth(15.6308);
    let s = SynthSettings {
        n: 10_000,
        noise_std: 0.5 * ENCODER_RES,
        ..Default::default()
    };
    let rec = synthesize(&truth, |t| e.value(t), &s).record;
    let warm = Params::default();
    let settings = SemSettings::default();
    let mut g = c.benchmark_group("sem_20s");
    g.sample_size(10);
    g.bench_function("fit_jp_jtot_br_bp", |b| {
        b.iter(|| sem(&rec, &warm, &settings).unwrap());
    });
    let one = SemSettings {
        max_iter: 1,
        ..SemSettings::default()
    };
    g.bench_function("one_iteration", |b| {
        b.iter(|| sem(&rec, &warm, &one).unwrap())
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
