//! Velocity-map benchmarks: evaluation of map + derivatives through `VelocityModel` (target
//! ≤ 100 ns, allocation free), inverse solves, and a cross-validated fit of a paper-grid sweep.

use criterion::{criterion_group, criterion_main, Criterion};
use nanompc::axis::{Axis, Direction, VelocityModel};
use nanompc::velocity_map::{fit_sweep, Domain, FitSettings, MapSet, OperatingRule, SweepRow};
use std::hint::black_box;

fn rows() -> Vec<SweepRow> {
    let mut rows = Vec::new();
    for axis in Axis::PLANE {
        for d in Direction::BOTH {
            for (i, &a) in [35.0, 40.0, 60.0, 80.0, 90.0].iter().enumerate() {
                for (j, &f) in [1.0, 3.0, 5.0, 7.0, 9.0, 11.0, 13.0, 15.0, 17.0, 19.0, 20.0]
                    .iter()
                    .enumerate()
                {
                    // Deterministic small perturbation so that a full 3 × 3 fit is non-trivial.
                    let wiggle = 0.05 * (((i * 11 + j) * 7919) % 17) as f64 / 17.0;
                    let v = 0.0135 * f * (a - 10.0) * (1.0 - 0.01 * f) + wiggle;
                    rows.push(SweepRow::new(
                        axis,
                        d,
                        a,
                        f,
                        0,
                        d.sign() * v,
                        0.01,
                        0.99,
                        100,
                        10.0,
                        "truth",
                    ));
                }
            }
        }
    }
    rows
}

fn maps(deg: usize) -> MapSet {
    fit_sweep(&rows(), &FitSettings::fixed(deg, deg))
        .unwrap()
        .maps
}

fn bench(c: &mut Criterion) {
    let set = maps(3);
    let mut g = c.benchmark_group("velocity_map");
    g.bench_function("sample_3x3_via_velocity_model", |b| {
        let mut k = 0u32;
        b.iter(|| {
            k = k.wrapping_add(1);
            let a = 36.0 + (k % 50) as f64;
            let f = 1.5 + (k % 17) as f64;
            black_box(set.sample(black_box(Axis::Y), black_box(Direction::Backward), a, f))
        })
    });
    let m = set.get(Axis::Y, Direction::Forward).unwrap().clone();
    g.bench_function("amplitude_for_speed_3x3", |b| {
        b.iter(|| m.amplitude_for_speed(black_box(3.0), black_box(10.0), (35.0, 90.0)))
    });
    let bounds = Domain::new(34.0, 80.0, 5.0, 20.0).unwrap();
    g.bench_function("operating_point_lowest_frequency_3x3", |b| {
        b.iter(|| m.operating_point(black_box(3.0), &bounds, OperatingRule::LowestFrequency))
    });
    // Near the top of the range: the lowest feasible frequency lies inside the scan and is
    // bisected.
    g.bench_function("operating_point_lowest_frequency_bisected_3x3", |b| {
        b.iter(|| m.operating_point(black_box(12.0), &bounds, OperatingRule::LowestFrequency))
    });
    let r = rows();
    g.bench_function("fit_cv_4_maps_paper_grid", |b| {
        b.iter(|| fit_sweep(black_box(&r), &FitSettings::default()).unwrap())
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
