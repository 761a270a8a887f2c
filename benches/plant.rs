//! Speed of the stick-slip axis simulator: simulated seconds per wall second for the default
//! (event-driven) integrator at 1, 5 and 20 Hz, beside the fixed-step RK4 reference, and the cost
//! of SEM-style line sampling (advance by 3 ms + read the true position).

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use nanompc::axis::{Axis, Direction};
use nanompc::plant::*;
use std::hint::black_box;

/// Simulates `sim_s` seconds of one axis (Y, default platform with its realism) at 90 V,
/// reading the position every 1 ms (the logging rate of a trajectory table).
fn run(p: &PlatformParams, integrator: Integrator, f_hz: f64, sim_s: f64) -> f64 {
    let mut sim = AxisSimulator::new(p, Axis::Y, 1, integrator);
    let drive = Drive::new(90.0, f_hz, Direction::Forward, p.max_frequency_hz).unwrap();
    sim.set_drive(drive, 0.0).unwrap();
    let n = (sim_s * 1000.0).round() as usize;
    let mut acc = 0.0;
    for k in 1..=n {
        let t = k as f64 * 1e-3;
        sim.advance_to(t);
        acc += sim.position_um(t);
    }
    acc
}

fn bench_axis(c: &mut Criterion) {
    let p = PlatformParams::default_platform();
    c.bench_function("axis_simulator_new", |b| {
        b.iter(|| black_box(AxisSimulator::new(&p, Axis::Y, 1, Integrator::EventDriven)))
    });
    let mut g = c.benchmark_group("plant_axis_1s_simulated");
    g.sample_size(10);
    for f_hz in [1.0, 5.0, 20.0] {
        g.bench_with_input(BenchmarkId::new("event_driven", f_hz), &f_hz, |b, &f| {
            b.iter(|| black_box(run(&p, Integrator::EventDriven, f, 1.0)))
        });
    }
    // The reference is ~1000x slower: time 0.05 s of simulated motion and scale.
    for f_hz in [1.0, 5.0, 20.0] {
        g.bench_with_input(
            BenchmarkId::new("reference_rk4_0.05s", f_hz),
            &f_hz,
            |b, &f| b.iter(|| black_box(run(&p, Integrator::ReferenceRk4, f, 0.05))),
        );
    }
    g.finish();
}

fn bench_stage_sem(c: &mut Criterion) {
    c.bench_function("physics_stage_3axes_20hz_1s_sampled_every_3ms", |b| {
        b.iter(|| {
            let mut st = PhysicsStage::default_platform(3);
            for (axis, dir) in [
                (Axis::X, Direction::Forward),
                (Axis::Y, Direction::Backward),
            ] {
                st.set_drive(axis, Drive::new(80.0, 20.0, dir, 1000.0).unwrap())
                    .unwrap();
            }
            let mut acc = 0.0;
            for _ in 0..333 {
                st.advance(3e-3).unwrap();
                acc += st.true_position_um().unwrap()[1];
            }
            black_box(acc)
        })
    });
}

criterion_group!(benches, bench_axis, bench_stage_sem);
criterion_main!(benches);
