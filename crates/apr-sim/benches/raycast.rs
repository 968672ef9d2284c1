//! Criterion bench of the simulator's ray casting: one HDL-64E scan (64 × 2083 = 133 312 rays)
//! of a typical street (frame 20 of sequence 00 of world seed 0, i.e. what
//! `apr synth --seed 0` writes as `sequences/00/velodyne/000020.bin`), on rayon's default pool
//! and on one thread, reported as throughput in rays.
//!
//! `cargo bench -p apr-sim --bench raycast` (set `RAYON_NUM_THREADS` to change the pool).

use std::hint::black_box;

use apr_sim::{SimConfig, Simulation, sequence_seed};
use criterion::{Criterion, Throughput, criterion_group, criterion_main};

const FRAME: usize = 20;

fn benches(c: &mut Criterion) {
    let sim = Simulation::new(&SimConfig::hdl64e(), sequence_seed(0, 0), FRAME + 1)
        .expect("the preset is valid");
    let rays = sim.sensor().num_rays();
    let points = sim.scan(FRAME).expect("frame in range").cloud.len();
    println!(
        "HDL-64E frame {FRAME}: {rays} rays, {points} points, {} primitives, pool of {} threads",
        sim.world().num_primitives(),
        rayon::current_num_threads()
    );
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("a one-thread pool");

    let mut g = c.benchmark_group("raycast");
    g.sample_size(20);
    g.throughput(Throughput::Elements(rays as u64));
    g.bench_function("hdl64e scan, default pool", |b| {
        b.iter(|| black_box(sim.scan(FRAME).expect("frame in range")))
    });
    g.bench_function("hdl64e scan, 1 thread", |b| {
        b.iter(|| one.install(|| black_box(sim.scan(FRAME).expect("frame in range"))))
    });
    g.finish();
}

criterion_group!(raycast, benches);
criterion_main!(raycast);
