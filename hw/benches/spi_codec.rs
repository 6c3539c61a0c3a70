//! Per-tick cost of the SPI path's pure parts: encoding a command frame, decoding a reply, and
//! one whole backend tick against the emulated peer (which includes 4 RK4 substeps of the plant).

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use qube_hw::spi::codec::{self, Command, Status};
use qube_hw::spi::emu::{EmuSpiPeer, PeerClock};
use qube_hw::spi::{SpiBackend, SpiLatency};
use qube_plant::device::QubeIo;

fn bench(c: &mut Criterion) {
    let cmd = Command::normal(true, -321, [999, 500, 0]);
    c.bench_function("spi_encode", |b| b.iter(|| codec::encode(black_box(&cmd))));
    let rx = codec::encode_reply(
        -12345,
        678,
        codec::cps_to_tach(-2500.0),
        Status::default(),
        8200,
    );
    c.bench_function("spi_decode", |b| {
        b.iter(|| codec::decode(black_box(&rx)).unwrap())
    });
    let (peer, _h) = EmuSpiPeer::new(
        EmuSpiPeer::default_config(),
        PeerClock::Stepped { dt: 0.002 },
    );
    let mut dev = SpiBackend::open(peer, SpiLatency::OneFrame).unwrap();
    dev.set_enable(true).unwrap();
    c.bench_function("spi_emulated_tick", |b| {
        b.iter(|| {
            let s = dev.read().unwrap();
            dev.write(black_box(0.001 * s.enc0 as f64), None).unwrap();
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
