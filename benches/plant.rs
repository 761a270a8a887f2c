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

/// The sliding-contact RK4 kernel side by side with the plain RK4 of the documented
/// right-hand side (the scheme the default integrator used before issue 13's kernel): one 1 µs
/// grid step (4 sub-steps of 0.25 µs) from a state sliding in the Coulomb range just after a
/// 90 V flyback, Y forward.
fn bench_slide_kernel(c: &mut Criterion) {
    use nanompc::plant::dynamics::Dynamics;
    let p = PlatformParams::default_platform();
    let ap = p.axis(Axis::Y);
    let d = Dynamics::new(ap, ap.direction(Direction::Forward), 1.0);
    let zss = d.fc_n / d.sigma0_n_per_m * 1e6;
    let x0 = [0.6, -0.15, 0.95, -0.002, -0.9999 * zss];
    let (u0, r) = (0.4, -0.19);
    let mut g = c.benchmark_group("plant_slide_step_1us");
    g.bench_function("plain_rk4", |b| {
        b.iter(|| {
            let mut x = black_box(x0);
            for i in 0..4 {
                x = d.rk4_step(&x, u0 + r * 0.25 * i as f64, r, 0.25);
            }
            black_box(x)
        })
    });
    g.bench_function("slide_kernel", |b| {
        b.iter(|| black_box(d.rk4_steps(&black_box(x0), u0, r, 0.25, 4)))
    });
    g.finish();
}

criterion_group!(benches, bench_axis, bench_stage_sem, bench_slide_kernel);
criterion_main!(benches);
