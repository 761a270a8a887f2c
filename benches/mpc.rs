//! Controller step (upper layer + prediction + QP assembly + Clarabel solve) at N = 10, 20, 30,
//! timed inside a running closed loop on the kinematic stage (stage and sensor time excluded).

use std::hint::black_box;
use std::sync::Arc;
use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion};
use nanompc::axis::Axis;
use nanompc::device::testing::{sim_device, AnalyticVelocityModel, KinematicStage};
use nanompc::device::{Actuator, Clock, SimStage};
use nanompc::geometry::{Obstacle, Path};
use nanompc::mpc::{Controller, IdealSensor, MpcConfig, PositionSensor};
use nanompc::plant::Drive;

/// A controller embedded in a loop: `step` advances the loop by one control period and returns
/// the wall time of the controller step alone.
struct Loop {
    stage: SimStage,
    sensor: IdealSensor,
    ctl: Controller,
}

impl Loop {
    fn new(n: usize) -> Loop {
        let model = AnalyticVelocityModel::paper_like();
        // The eight with one obstacle next to it: every QP carries clearance rows.
        let path = Arc::new(Path::eight([0.0, 0.0], 300.0, 150.0).unwrap());
        let obs = [Obstacle::new([150.0, 40.0], 18.0, 20.0).unwrap()];
        let cfg = MpcConfig {
            horizon_steps: n,
            ..MpcConfig::default()
        };
        let (stage, truth) = sim_device(KinematicStage::new(model.clone(), [0.0, 0.0]));
        let mut l = Loop {
            stage,
            sensor: IdealSensor::new(truth, 1.3, 0.1, 1).unwrap(),
            ctl: Controller::new(cfg, path, &obs, Arc::new(model)).unwrap(),
        };
        l.advance(1.4);
        l
    }

    fn advance(&mut self, dt: f64) {
        let t_end = self.stage.now_s() + dt;
        while self.stage.now_s() < t_end - 1e-9 {
            let t = self.stage.now_s();
            let next = t_end.min(self.sensor.next_event_s()).max(t + 1e-9);
            self.stage.advance(next - t).unwrap();
            if let Some(r) = self.sensor.poll(self.stage.now_s()).unwrap() {
                self.ctl.observe(r);
            }
        }
    }

    fn step(&mut self) -> Duration {
        let now = self.stage.now_s();
        let t0 = Instant::now();
        let out = black_box(self.ctl.step(now));
        let el = t0.elapsed();
        for (h, axis) in [Axis::X, Axis::Y].into_iter().enumerate() {
            let c = out.command[h];
            if c.stopped {
                self.stage.stop(axis).unwrap();
            } else {
                let d = Drive::new(c.amplitude_v, c.frequency_hz, c.direction, 1000.0).unwrap();
                self.stage.set_drive(axis, d).unwrap();
            }
        }
        self.advance(out.decision.th_s);
        // Restart the lap when the path is done.
        if out.projection.s_um > self.ctl.path().length_um() - 5.0 {
            *self = Loop::new(self.ctl.config().horizon_steps);
        }
        el
    }
}

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("mpc_step");
    for n in [10usize, 20, 30] {
        // Percentiles from one lap of individual step timings.
        let mut l = Loop::new(n);
        let mut t: Vec<f64> = (0..300).map(|_| l.step().as_secs_f64() * 1e6).collect();
        t.sort_by(f64::total_cmp);
        let (n_vars, n_rows) = l.ctl.qp_size();
        eprintln!(
            "N={n}: QP {n_vars} vars x {n_rows} rows; step p50 {:.0} us, p99 {:.0} us, max {:.0} us",
            t[t.len() / 2],
            t[t.len() * 99 / 100],
            t[t.len() - 1]
        );
        let mut l = Loop::new(n);
        g.bench_function(format!("N={n}"), |b| {
            b.iter_custom(|iters| (0..iters).map(|_| l.step()).sum())
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
