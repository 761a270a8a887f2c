//! Speed of the simulated SEM and of the localizer: render a 610 × 460 frame (target ≤ 10 ms),
//! scan one frame from a stage, localize in the search region (target ≤ 2 ms), localize over the
//! full frame (pure Rust; OpenCV target ≤ 30 ms), detect obstacles.
//!
//! `cargo bench --bench vision -- --warm-up-time 1 --measurement-time 3`

use criterion::{criterion_group, criterion_main, Criterion};
use nanompc::device::testing::DriftStage;
use nanompc::vision::{
    detect_obstacles, DetectionConfig, FrameSource, Localizer, LocalizerConfig, Particle,
    PureRustMatcher, SceneConfig, ScoreMap, SearchRegion, Sem, SemConfig, TemplateMatcher,
};
use std::hint::black_box;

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
    // Back and forth within ±30 µm so the probe stays in view however long the bench runs.
    let mut stage =
        DriftStage::new([0.0, 0.0], [1.5, 0.5]).with_swing(std::f64::consts::TAU * 20.0);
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
