//! Speed of the simulated SEM and of the localizer: render a 610 × 460 frame (target ≤ 10 ms),
//! scan one frame from a stage, localize in the search region (target ≤ 2 ms), localize over the
//! full frame (pure Rust; OpenCV target ≤ 30 ms), detect obstacles.
//!
//! `cargo bench --bench vision -- --warm-up-time 1 --measurement-time 3`

use criterion::{criterion_group, criterion_main, Criterion};
use nanompc::axis::Axis;
use nanompc::plant::{Drive, PlantError, Stage};
use nanompc::vision::{
    detect_obstacles, DetectionConfig, FrameSource, Localizer, LocalizerConfig, Particle,
    PureRustMatcher, SceneConfig, ScoreMap, SearchRegion, Sem, SemConfig, TemplateMatcher,
};
use std::hint::black_box;

/// Bench-only stage moving at constant velocity.
struct ConstVelocityStage {
    t_s: f64,
    v_um_s: [f64; 2],
}

impl Stage for ConstVelocityStage {
    fn axes(&self) -> &[Axis] {
        &Axis::PLANE
    }
    fn set_drive(&mut self, _: Axis, _: Drive) -> Result<(), PlantError> {
        Ok(())
    }
    fn stop(&mut self, _: Axis) -> Result<(), PlantError> {
        Ok(())
    }
    fn drive(&self, _: Axis) -> Option<Drive> {
        None
    }
    fn advance(&mut self, dt_s: f64) -> Result<(), PlantError> {
        self.t_s += dt_s;
        Ok(())
    }
    fn time_s(&self) -> f64 {
        self.t_s
    }
    fn true_position_um(&self) -> Option<[f64; 3]> {
        // Back and forth within ±30 µm so the probe stays in view however long the bench runs.
        let ph = (self.t_s / 20.0).sin() * 10.0;
        Some([self.v_um_s[0] * ph, self.v_um_s[1] * ph, 0.0])
    }
    fn max_frequency_hz(&self) -> f64 {
        1000.0
    }
}

fn scene() -> SceneConfig {
    SceneConfig {
        particles: Particle::random_set(1, 4, [10.0, 20.0], [-280.0, -200.0, -40.0, 200.0], 10.0)
            .unwrap(),
        ..SceneConfig::default()
    }
}

fn benches(c: &mut Criterion) {
    let mut sem = Sem::new(SemConfig::default(), scene()).unwrap();
    let template = sem.probe_template(40, 40).unwrap();
    let mut t = 0.0;
    c.bench_function("render_610x460_static", |b| {
        b.iter(|| {
            t += 1.3;
            black_box(sem.render_static([1.0, 2.0], t).unwrap())
        })
    });
    let mut stage = ConstVelocityStage {
        t_s: 0.0,
        v_um_s: [3.0, 1.0],
    };
    c.bench_function("acquire_610x460_from_stage", |b| {
        b.iter(|| black_box(sem.acquire(&mut stage).unwrap()))
    });
    let frame = sem.render_static([1.0, 2.0], 0.0).unwrap();
    let tip = sem.tip_px([1.0, 2.0]);
    let mut loc = Localizer::new(template.clone(), LocalizerConfig::default()).unwrap();
    c.bench_function("localize_region_r20_t40", |b| {
        b.iter(|| {
            black_box(
                loc.localize(&frame, Some([tip[0] + 3.0, tip[1] - 2.0]))
                    .unwrap(),
            )
        })
    });
    let mut loc_unmasked = Localizer::new(
        sem.probe_template_with_band(40, 40, None).unwrap(),
        LocalizerConfig::default(),
    )
    .unwrap();
    c.bench_function("localize_region_r20_t40_unmasked", |b| {
        b.iter(|| {
            black_box(
                loc_unmasked
                    .localize(&frame, Some([tip[0] + 3.0, tip[1] - 2.0]))
                    .unwrap(),
            )
        })
    });
    c.bench_function("localize_full_frame_t40", |b| {
        b.iter(|| {
            loc.reset();
            black_box(loc.localize(&frame, None).unwrap())
        })
    });
    let full = SearchRegion::full(&frame, &template).unwrap();
    let mut map = ScoreMap::default();
    let serial = PureRustMatcher {
        parallel_min_positions: usize::MAX,
    };
    c.bench_function("match_full_frame_t40_one_thread", |b| {
        b.iter(|| {
            serial
                .match_region(&frame, &template, full, &mut map)
                .unwrap();
            black_box(map.scores[0])
        })
    });
    let unmasked = sem.probe_template_with_band(40, 40, None).unwrap();
    c.bench_function("match_full_frame_t40_one_thread_unmasked", |b| {
        b.iter(|| {
            serial
                .match_region(&frame, &unmasked, full, &mut map)
                .unwrap();
            black_box(map.scores[0])
        })
    });
    #[cfg(feature = "opencv")]
    {
        // `cargo bench --features opencv --bench vision`: the same full-frame search in OpenCV.
        use nanompc::vision::OpenCvMatcher;
        for (name, t) in [
            ("match_full_frame_t40_opencv", &template),
            ("match_full_frame_t40_opencv_unmasked", &unmasked),
        ] {
            c.bench_function(name, |b| {
                b.iter(|| {
                    OpenCvMatcher
                        .match_region(&frame, t, full, &mut map)
                        .unwrap();
                    black_box(map.scores[0])
                })
            });
        }
    }
    c.bench_function("detect_obstacles_610x460", |b| {
        b.iter(|| black_box(detect_obstacles(&frame, &DetectionConfig::default()).unwrap()))
    });
}

criterion_group!(vision, benches);
criterion_main!(vision);
