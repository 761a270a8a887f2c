//! Integration tests of the simulated SEM, the frame sources, the localizer and obstacle
//! detection, plus the reproducible accuracy report of docs/vision.md (ignored test
//! `accuracy_report`).
mod common;

use nanompc::device::testing::DriftStage;
use nanompc::plant::Stage;
use nanompc::vision::localizer::Subpixel;
use nanompc::vision::{
    detect_obstacles, BitDepth, DetectionConfig, FrameRecorder, FrameSource, LocalizationStatus,
    Localizer, LocalizerConfig, MaskBand, Particle, ReplayConfig, ReplayFolder, SceneConfig, Sem,
    SemConfig, Template, VisionError,
};
use proptest::prelude::*;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Acceptance bound of the issue: static probe, σ = 0.05, RMS error ≤ 0.1 px.
const STATIC_RMS_LIMIT_PX: f64 = 0.1;
/// Template size used throughout [px].
const TEMPLATE_PX: usize = 40;

fn sem_with_sigma(sigma: f64, seed: u64) -> Sem {
    let cfg = SemConfig {
        noise_sigma: Some(sigma),
        seed,
        ..SemConfig::default()
    };
    Sem::new(cfg, SceneConfig::default()).unwrap()
}

/// Which template a static series uses.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Tpl {
    /// `probe_template` (clean render, masked to the default band).
    Clean,
    /// The same window cut from a noisy frame (unmasked, as a clicked template would be).
    Noisy,
    /// Clean render, unmasked.
    Unmasked,
}

impl Tpl {
    fn label(self) -> &'static str {
        match self {
            Tpl::Clean => "clean render, masked",
            Tpl::Noisy => "noisy frame",
            Tpl::Unmasked => "clean render, unmasked",
        }
    }
}

/// Localization errors [px] over `frames` static frames with the probe at random sub-pixel
/// positions within ±3 µm of the origin: (dx, dy) per valid frame and the lost count.
fn static_errors(
    sigma: f64,
    frames: usize,
    seed: u64,
    kind: Tpl,
    subpixel: Subpixel,
) -> (Vec<[f64; 2]>, usize, f64) {
    let mut sem = sem_with_sigma(sigma, seed);
    let clean = sem.probe_template(TEMPLATE_PX, TEMPLATE_PX).unwrap();
    let template = if kind == Tpl::Unmasked {
        sem.probe_template_with_band(TEMPLATE_PX, TEMPLATE_PX, None)
            .unwrap()
    } else if kind == Tpl::Noisy {
        // Same window as the clean template, cut from a noisy frame.
        let f = sem.render_static([0.0, 0.0], 0.0).unwrap();
        let a = clean.anchor_px();
        let tip = sem.tip_px([0.0, 0.0]);
        let (left, top) = ((tip[0] - a[0]).round(), (tip[1] - a[1]).round());
        Template::from_frame(
            &f,
            left as usize,
            top as usize,
            TEMPLATE_PX,
            TEMPLATE_PX,
            tip,
        )
        .unwrap()
    } else {
        clean
    };
    let cfg = LocalizerConfig {
        subpixel,
        ..LocalizerConfig::default()
    };
    let mut loc = Localizer::new(template, cfg).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xA5A5);
    let mut errs = Vec::with_capacity(frames);
    let mut lost = 0;
    let mut min_score = f64::INFINITY;
    for k in 0..frames {
        let p = [rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0)];
        let f = sem.render_static(p, 1.3 * k as f64).unwrap();
        let m = loc.localize(&f, None).unwrap();
        min_score = min_score.min(m.score);
        if m.status == LocalizationStatus::Lost {
            lost += 1;
            continue;
        }
        let truth = sem.tip_px(p);
        errs.push([m.x_px - truth[0], m.y_px - truth[1]]);
    }
    (errs, lost, min_score)
}

fn rms(errs: &[[f64; 2]]) -> f64 {
    (errs.iter().map(|e| e[0] * e[0] + e[1] * e[1]).sum::<f64>() / errs.len() as f64).sqrt()
}

/// (RMS x, RMS y, bias x, bias y, max) of error vectors.
fn stats(e: &[[f64; 2]]) -> [f64; 5] {
    let n = e.len() as f64;
    [
        (e.iter().map(|v| v[0] * v[0]).sum::<f64>() / n).sqrt(),
        (e.iter().map(|v| v[1] * v[1]).sum::<f64>() / n).sqrt(),
        e.iter().map(|v| v[0]).sum::<f64>() / n,
        e.iter().map(|v| v[1]).sum::<f64>() / n,
        e.iter().map(|v| v[0].hypot(v[1])).fold(0.0, f64::max),
    ]
}

#[test]
fn static_probe_rms_error_within_limit_at_sigma_005() {
    let (errs, lost, _) = static_errors(0.05, 200, 11, Tpl::Clean, Subpixel::Paraboloid3x3);
    assert_eq!(lost, 0);
    let r = rms(&errs);
    assert!(r <= STATIC_RMS_LIMIT_PX, "RMS error {r:.4} px");
}

#[test]
fn acquire_scans_line_by_line_and_ends_at_frame_end() {
    let mut sem = sem_with_sigma(0.05, 1);
    let mut stage = DriftStage::new([10.0, -5.0], [3.0, 1.0]);
    stage.advance(2.0).unwrap();
    stage.advances = 0;
    let f = sem.acquire(&mut stage).unwrap();
    assert_eq!((f.width(), f.height()), (610, 460));
    assert_eq!(f.t_start_s(), 2.0);
    // Tolerance: float rounding of the summed line periods.
    assert!((stage.time_s() - 3.3).abs() < 1e-9);
    assert!((f.line_period_s() - 1.3 / 460.0).abs() < 1e-15);
    assert!(stage.advances >= 459, "one advance per line");
    let truth = f.line_truth_um().unwrap();
    for y in [0usize, 100, 459] {
        let want = stage.at(f.line_time_s(y as f64));
        assert!((truth[y][0] - want[0]).abs() < 1e-9 && (truth[y][1] - want[1]).abs() < 1e-9);
    }
    // The next frame starts where this one ended.
    let g = sem.acquire(&mut stage).unwrap();
    assert!((g.t_start_s() - 3.3).abs() < 1e-9);
}

#[test]
fn sparse_stage_sampling_interpolates_the_trajectory() {
    // Constant velocity: linear interpolation between sampled lines is exact.
    let cfg = SemConfig {
        stage_sample_lines: 50,
        ..SemConfig::default()
    };
    let mut sem = Sem::new(cfg, SceneConfig::default()).unwrap();
    let mut stage = DriftStage::new([1.0, 2.0], [3.0, -4.0]);
    let f = sem.acquire(&mut stage).unwrap();
    // Lines 0, 50, …, 450 and 459: 11 samples (10 advances) plus the advance to the frame end.
    assert_eq!(stage.advances, 11);
    assert!((stage.time_s() - 1.3).abs() < 1e-9);
    let truth = f.line_truth_um().unwrap();
    for y in [0usize, 17, 50, 333, 455, 459] {
        let want = stage.at(f.line_time_s(y as f64));
        // Interpolation rounding only.
        assert!((truth[y][0] - want[0]).abs() < 1e-9 && (truth[y][1] - want[1]).abs() < 1e-9);
    }
}

#[test]
fn moving_probe_is_measured_at_its_line_time() {
    // 20 µm/s along x: 26 µm per frame, so the tip line's time matters.
    let mut sem = sem_with_sigma(0.05, 2);
    let mut stage = DriftStage::new([-20.0, 0.0], [20.0, 0.0]);
    let template = sem.probe_template(TEMPLATE_PX, TEMPLATE_PX).unwrap();
    let mut loc = Localizer::new(template, LocalizerConfig::default()).unwrap();
    let f = sem.acquire(&mut stage).unwrap();
    let m = loc.localize(&f, None).unwrap();
    assert!(m.status.is_valid());
    let x_true = m.x_true_um.unwrap();
    // The truth at the tip's line is ≈ 13 µm past the position at frame start.
    assert!((x_true - stage.at(f.t_start_s())[0]).abs() > 10.0);
    assert!((x_true - stage.at(m.t_s)[0]).abs() < 1e-9);
    // Skew across the template (≈ 2.3 µm over 40 lines) limits the agreement to about 1 µm.
    assert!((m.x_um - x_true).abs() < 1.0, "{} vs {x_true}", m.x_um);
    assert!((m.y_um - m.y_true_um.unwrap()).abs() < 1.0);
}

#[test]
fn lost_when_the_probe_leaves_the_image_and_reacquired_after_a_jump() {
    let mut sem = sem_with_sigma(0.05, 3);
    let template = sem.probe_template(TEMPLATE_PX, TEMPLATE_PX).unwrap();
    let mut loc = Localizer::new(template, LocalizerConfig::default()).unwrap();
    let m = loc
        .localize(&sem.render_static([0.0, 0.0], 0.0).unwrap(), None)
        .unwrap();
    assert_eq!(
        m.status,
        LocalizationStatus::Reacquired,
        "first frame: full search"
    );
    let m = loc
        .localize(&sem.render_static([2.0, 1.0], 1.3).unwrap(), None)
        .unwrap();
    assert_eq!(m.status, LocalizationStatus::Tracked);
    let before = loc.last_tip_px().unwrap();
    // Probe far outside the field of view.
    let m = loc
        .localize(&sem.render_static([5000.0, 5000.0], 2.6).unwrap(), None)
        .unwrap();
    assert_eq!(m.status, LocalizationStatus::Lost, "score {}", m.score);
    assert_eq!(
        loc.last_tip_px(),
        Some(before),
        "a lost frame does not move the track"
    );
    // A jump of 150 µm, far outside the search region: found again by a full-frame search.
    let m = loc
        .localize(&sem.render_static([-150.0, 60.0], 3.9).unwrap(), None)
        .unwrap();
    assert_eq!(m.status, LocalizationStatus::Reacquired);
    assert!(
        (m.x_um + 150.0).abs() < 0.5 && (m.y_um - 60.0).abs() < 0.5,
        "{m:?}"
    );
}

#[test]
fn thresholds_decide_between_tracked_reacquired_and_lost() {
    // σ = 0.1: the true match scores ≈ 0.8 (docs/vision.md), between the thresholds below.
    let mut sem = sem_with_sigma(0.1, 12);
    let frame = sem.render_static([0.0, 0.0], 0.0).unwrap();
    let tip = sem.tip_px([0.0, 0.0]);
    let strict = |lost_below: f64| LocalizerConfig {
        reacquire_below: 0.95,
        lost_below,
        ..LocalizerConfig::default()
    };
    let t = sem.probe_template(TEMPLATE_PX, TEMPLATE_PX).unwrap();
    // Near the prediction a weaker match is accepted when lost_below allows it…
    let mut weak = Localizer::new(t.clone(), strict(0.3)).unwrap();
    let m = weak.localize(&frame, Some(tip)).unwrap();
    assert_eq!(m.status, LocalizationStatus::Tracked, "{m:?}");
    assert!(m.score < 0.95 && (m.x_px - tip[0]).abs() < 0.5);
    // …and without a prediction the same score is not enough to (re)acquire.
    let m = Localizer::new(t.clone(), strict(0.3))
        .unwrap()
        .localize(&frame, None)
        .unwrap();
    assert_eq!(m.status, LocalizationStatus::Lost, "{m:?}");
    // With lost_below = reacquire_below the weak match is lost too.
    let m = Localizer::new(t, strict(0.95))
        .unwrap()
        .localize(&frame, Some(tip))
        .unwrap();
    assert_eq!(m.status, LocalizationStatus::Lost, "{m:?}");
}

#[test]
fn obstacles_on_rendered_scenes_within_one_pixel() {
    // Particles in the left part of the image; the probe (pointing up-right from the centre)
    // stays clear of them. Noise of scan mode 5 (σ = 0.024), mode 1 (0.08) and worse (0.15).
    for sigma in [0.024, 0.08, 0.15] {
        for seed in 0..4u64 {
            let particles =
                Particle::random_set(seed, 5, [6.0, 25.0], [-270.0, -195.0, -45.0, 195.0], 10.0)
                    .unwrap();
            let scene = SceneConfig {
                seed,
                particles: particles.clone(),
                ..SceneConfig::default()
            };
            let cfg = SemConfig {
                noise_sigma: Some(sigma),
                seed,
                ..SemConfig::default()
            };
            let frame = Sem::new(cfg, scene)
                .unwrap()
                .render_static([0.0, 0.0], 0.0)
                .unwrap();
            let found = detect_obstacles(&frame, &DetectionConfig::default()).unwrap();
            assert_eq!(
                found.len(),
                particles.len(),
                "σ {sigma} seed {seed}: {found:?}"
            );
            let dist =
                |c: [f64; 2], p: &Particle| (c[0] - p.center_um[0]).hypot(c[1] - p.center_um[1]);
            for p in &particles {
                let o = found
                    .iter()
                    .min_by(|a, b| dist(a.disc.center_um, p).total_cmp(&dist(b.disc.center_um, p)))
                    .unwrap();
                // 1 px = 1 µm here; the acceptance tolerance of the issue.
                let ok = (o.disc.center_um[0] - p.center_um[0]).abs() < 1.0
                    && (o.disc.center_um[1] - p.center_um[1]).abs() < 1.0
                    && (o.disc.radius_um - p.radius_um).abs() < 1.0;
                assert!(ok, "σ {sigma} seed {seed}: {o:?} vs {p:?}");
            }
        }
    }
}

#[test]
fn obstacle_margin_and_exclusion() {
    let particles = vec![
        Particle::new([-150.0, 0.0], 15.0),
        Particle::new([-150.0, 120.0], 10.0),
    ];
    let scene = SceneConfig {
        particles,
        ..SceneConfig::default()
    };
    let frame = Sem::new(SemConfig::default(), scene)
        .unwrap()
        .render_static([0.0, 0.0], 0.0)
        .unwrap();
    let cfg = DetectionConfig {
        margin_um: 5.0,
        // Pixel rectangle around the second particle (centre at pixel (155, 350)).
        exclude_px: vec![[130.0, 325.0, 180.0, 375.0]],
        ..DetectionConfig::default()
    };
    let found = detect_obstacles(&frame, &cfg).unwrap();
    assert_eq!(found.len(), 1, "{found:?}");
    // Radius 15 µm + 5 µm margin, within the 1 px detection tolerance.
    assert!((found[0].disc.radius_um - 20.0).abs() < 1.0, "{found:?}");
}

#[test]
fn replayed_recording_localizes_like_the_original() {
    let dir = tempfile::tempdir().unwrap();
    let mut sem = sem_with_sigma(0.05, 4);
    let mut stage = DriftStage::new([0.0, 0.0], [3.0, -2.0]);
    let template = sem.probe_template(TEMPLATE_PX, TEMPLATE_PX).unwrap();
    let mut rec = FrameRecorder::create(&dir.path().join("rec"), BitDepth::Sixteen).unwrap();
    let mut live = Localizer::new(template.clone(), LocalizerConfig::default()).unwrap();
    let mut want = Vec::new();
    for _ in 0..3 {
        let f = sem.acquire(&mut stage).unwrap();
        rec.record(&f).unwrap();
        want.push(live.localize(&f, None).unwrap());
    }
    let cfg = ReplayConfig {
        origin_um: sem.config().origin_um(),
        expected_size_px: Some([610, 460]),
        ..ReplayConfig::default()
    };
    let mut replay = ReplayFolder::open(&dir.path().join("rec"), cfg).unwrap();
    let mut loc = Localizer::new(template, LocalizerConfig::default()).unwrap();
    let mut other = DriftStage::new([0.0, 0.0], [0.0, 0.0]);
    for w in &want {
        let f = replay.acquire(&mut other).unwrap();
        let m = loc.localize(&f, None).unwrap();
        // 16-bit quantization (1.5e-5 of full scale) moves the peak by far less than 0.01 px.
        assert!((m.x_px - w.x_px).abs() < 0.01 && (m.y_px - w.y_px).abs() < 0.01);
        assert!((m.t_s - w.t_s).abs() < 1e-4);
        assert!((m.x_um - w.x_um).abs() < 0.01);
        assert_eq!(m.x_true_um, None, "recorded frames carry no truth");
    }
    assert!(matches!(
        replay.acquire(&mut other),
        Err(VisionError::EndOfReplay(3))
    ));
}

#[test]
fn bad_input_gives_clear_errors() {
    let mut sem = sem_with_sigma(0.05, 5);
    let frame = sem.render_static([0.0, 0.0], 0.0).unwrap();
    assert!(matches!(
        Template::new(0, 0, vec![], [0.0; 2]),
        Err(VisionError::EmptyTemplate)
    ));
    assert!(matches!(
        Template::from_frame(&frame, 10, 10, 0, 5, [0.0; 2]),
        Err(VisionError::EmptyTemplate)
    ));
    // A template larger than the image.
    let big = Template::new(
        700,
        2,
        (0..1400).map(|i| (i % 13) as f32).collect(),
        [0.0; 2],
    )
    .unwrap();
    let mut loc = Localizer::new(big, LocalizerConfig::default()).unwrap();
    let e = loc.localize(&frame, None).unwrap_err();
    assert!(e.to_string().contains("larger than the image"), "{e}");
    // A template window outside the frame.
    assert!(Template::from_frame(&frame, 600, 0, 20, 20, [0.0; 2]).is_err());
    // Unreadable template file.
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("t.png");
    std::fs::write(&junk, b"nope").unwrap();
    assert!(matches!(
        Template::load(&junk, None),
        Err(VisionError::UnreadableFrame { .. })
    ));
    // Wrong-sized frames in a replay.
    let small = Sem::new(
        SemConfig {
            width_px: 300,
            height_px: 200,
            tip_offset_px: [150.0, 100.0],
            ..SemConfig::default()
        },
        SceneConfig::default(),
    )
    .unwrap()
    .render_static([0.0, 0.0], 0.0)
    .unwrap();
    let rec_dir = dir.path().join("rec");
    let mut rec = FrameRecorder::create(&rec_dir, BitDepth::Eight).unwrap();
    rec.record(&frame).unwrap();
    rec.record(&small).unwrap();
    let mut rp = ReplayFolder::open(&rec_dir, ReplayConfig::default()).unwrap();
    rp.next_frame().unwrap();
    let e = rp.next_frame().unwrap_err();
    assert!(
        e.to_string()
            .contains("is 300 x 200 px, expected 610 x 460 px"),
        "{e}"
    );
}

#[test]
fn templates_round_trip_through_png() {
    let dir = tempfile::tempdir().unwrap();
    let mut sem = sem_with_sigma(0.05, 6);
    let t = sem.probe_template(TEMPLATE_PX, TEMPLATE_PX).unwrap();
    let p = dir.path().join("tip.png");
    t.to_frame().save_png(&p, BitDepth::Sixteen).unwrap();
    let u = Template::load(&p, Some(t.anchor_px())).unwrap();
    assert_eq!(
        (u.width(), u.height(), u.anchor_px()),
        (t.width(), t.height(), t.anchor_px())
    );
    let f = sem.render_static([1.5, -0.5], 0.0).unwrap();
    let a = Localizer::new(t, LocalizerConfig::default())
        .unwrap()
        .localize(&f, None)
        .unwrap();
    let b = Localizer::new(u, LocalizerConfig::default())
        .unwrap()
        .localize(&f, None)
        .unwrap();
    assert!((a.x_px - b.x_px).abs() < 0.01 && (a.y_px - b.y_px).abs() < 0.01);
}

#[test]
fn same_seeds_give_identical_measurements() {
    let run = || {
        let mut sem = sem_with_sigma(0.08, 9);
        let mut stage = DriftStage::new([0.0, 0.0], [3.0, 0.0]);
        let t = sem.probe_template(TEMPLATE_PX, TEMPLATE_PX).unwrap();
        let mut loc = Localizer::new(t, LocalizerConfig::default()).unwrap();
        (0..3)
            .map(|_| {
                loc.localize(&sem.acquire(&mut stage).unwrap(), None)
                    .unwrap()
            })
            .collect::<Vec<_>>()
    };
    assert_eq!(run(), run());
}

#[test]
fn poisson_noise_scales_with_signal() {
    let cfg = SemConfig {
        noise_sigma: Some(0.1),
        poisson_noise: true,
        line_jitter_px: 0.0,
        ..SemConfig::default()
    };
    let mut sem = Sem::new(cfg, SceneConfig::default()).unwrap();
    let clean = sem.render_clean([0.0, 0.0]).unwrap();
    let noisy = sem.render_static([0.0, 0.0], 0.0).unwrap();
    // Shot noise: variance = I·σ² (σ relative at full scale) at grey level I ≈ 0.35.
    let d: Vec<f64> = clean
        .pixels()
        .iter()
        .zip(noisy.pixels())
        .filter(|(c, _)| **c >= 0.34 && **c < 0.36)
        .map(|(c, n)| (*n - *c) as f64)
        .collect();
    let var = d.iter().map(|v| v * v).sum::<f64>() / d.len() as f64;
    // Expected 0.35 · 0.01 = 0.0035; 5 % covers the sampling error of > 10 000 pixels
    // (relative standard error √(2/n) < 1.5 %).
    assert!(d.len() > 10_000, "{}", d.len());
    assert!((var - 0.0035).abs() < 0.000175, "{var}");
}

#[test]
fn other_scale_and_size_give_stage_coordinates() {
    // 2 µm/px on a 320 × 240 image: the probe is half as many pixels wide.
    let cfg = SemConfig {
        width_px: 320,
        height_px: 240,
        scale_um_per_px: 2.0,
        tip_offset_px: [160.0, 120.0],
        noise_sigma: Some(0.05),
        ..SemConfig::default()
    };
    let mut sem = Sem::new(cfg, SceneConfig::default()).unwrap();
    let t = sem.probe_template(32, 32).unwrap();
    let mut loc = Localizer::new(t, LocalizerConfig::default()).unwrap();
    let m = loc
        .localize(&sem.render_static([21.3, -14.6], 0.0).unwrap(), None)
        .unwrap();
    assert!(m.status.is_valid());
    // The test is about the px ↔ µm mapping; 0.25 px (0.5 µm here) is ≈ 3 × the single-frame
    // RMS error, while a wrong scale or offset would be off by ≥ 10 µm.
    assert!(
        (m.x_um - 21.3).abs() < 0.5 && (m.y_um + 14.6).abs() < 0.5,
        "{m:?}"
    );
    assert!((m.x_px - (160.0 + 21.3 / 2.0)).abs() < 0.25);
    assert!((m.y_px - (120.0 - 14.6 / 2.0)).abs() < 0.25);
}

#[test]
fn simulated_sem_needs_a_stage_with_truth() {
    let mut sem = sem_with_sigma(0.05, 7);
    let e = sem.acquire(&mut DriftStage::without_truth()).unwrap_err();
    assert!(matches!(e, VisionError::NoTruePosition), "{e}");
}

#[test]
fn dropped_frames_are_reported_lost_not_jumped() {
    let cfg = SemConfig {
        dropout_probability: 0.5,
        seed: 8,
        ..SemConfig::default()
    };
    let mut sem = Sem::new(cfg, SceneConfig::default()).unwrap();
    let t = sem.probe_template(TEMPLATE_PX, TEMPLATE_PX).unwrap();
    let mut loc = Localizer::new(t, LocalizerConfig::default()).unwrap();
    let mut stage = DriftStage::new([0.0, 0.0], [3.0, 0.0]);
    let (mut lost, mut valid) = (0, 0);
    for _ in 0..20 {
        let m = loc
            .localize(&sem.acquire(&mut stage).unwrap(), None)
            .unwrap();
        if m.status.is_valid() {
            valid += 1;
            // Valid measurements stay on the truth (0.5 µm covers motion skew and noise).
            assert!((m.x_um - m.x_true_um.unwrap()).abs() < 0.5, "{m:?}");
        } else {
            lost += 1;
        }
    }
    // With p = 0.5 over 20 frames, both kinds occur (probability of neither failing ≈ 2e-6).
    assert!(lost > 0 && valid > 0, "lost {lost}, valid {valid}");
}

/// One localization series next to a particle of radius `r_um` whose centre is 20 µm from the
/// tip (the paper's r_s = 20 px), at `angle_deg` around the tip: (worst error of valid frames
/// [µm], lost count, statuses as letters).
fn near_particle(
    r_um: f64,
    angle_deg: f64,
    band: Option<MaskBand>,
    frames: usize,
) -> (f64, usize, String) {
    let a = angle_deg.to_radians();
    let scene = SceneConfig {
        particles: vec![Particle::new([20.0 * a.cos(), 20.0 * a.sin()], r_um)],
        ..SceneConfig::default()
    };
    let cfg = SemConfig {
        noise_sigma: Some(0.08),
        ..SemConfig::default()
    };
    let mut sem = Sem::new(cfg, scene).unwrap();
    let t = sem
        .probe_template_with_band(TEMPLATE_PX, TEMPLATE_PX, band)
        .unwrap();
    let mut loc = Localizer::new(t, LocalizerConfig::default()).unwrap();
    let p = [0.3, -0.2];
    let (mut worst, mut lost, mut st) = (0.0f64, 0, String::new());
    for k in 0..frames {
        let f = sem.render_static(p, 1.3 * k as f64).unwrap();
        // Prediction: where the tip is drawn with the stage at the origin (0.36 px off).
        let m = loc.localize(&f, Some(sem.tip_px([0.0, 0.0]))).unwrap();
        st.push_str(&m.status.as_str()[..1]);
        if m.status.is_valid() {
            worst = worst.max((m.x_um - p[0]).hypot(m.y_um - p[1]));
        } else {
            lost += 1;
        }
    }
    (worst, lost, st)
}

#[test]
fn masked_template_tracks_next_to_an_obstacle() {
    for angle in (0..360).step_by(30) {
        // Radius 12 µm, centre 20 µm from the tip (edge 8 µm away), all around: tracking goes
        // on (1.5 µm bounds the measured worst case of 0.93 µm, bias included).
        let (worst, lost, st) = near_particle(12.0, angle as f64, Some(MaskBand::default()), 3);
        assert_eq!(lost, 0, "r 12, angle {angle}: {st}");
        assert!(worst < 1.5, "r 12, angle {angle}: worst {worst:.2} µm");
        // Radius 18 µm touches the probe outline: frames may be lost, but a valid one is never
        // off by more than 2 µm (measured worst 1.36 µm).
        let (worst, _, st) = near_particle(18.0, angle as f64, Some(MaskBand::default()), 3);
        assert!(
            worst < 2.0,
            "r 18, angle {angle}: worst {worst:.2} µm ({st})"
        );
    }
}

/// Near-obstacle table of docs/vision.md:
/// `cargo test --release --test vision -- --ignored --nocapture near_obstacle_report`
#[test]
#[ignore]
fn near_obstacle_report() {
    println!("| template | particle radius [µm] | angle [deg] | worst valid error [µm] | lost / 10 | statuses |");
    println!("|---|---|---|---|---|---|");
    for (name, band) in [
        ("unmasked", None),
        ("masked (default)", Some(MaskBand::default())),
    ] {
        for r in [8.0, 12.0, 18.0] {
            for angle in (0..360).step_by(30) {
                let (worst, lost, st) = near_particle(r, angle as f64, band, 10);
                println!("| {name} | {r} | {angle} | {worst:.2} | {lost} | {st} |");
            }
        }
    }
}

proptest! {
    #![proptest_config(common::proptest_config(24))]
    /// Noise-free frames: sub-pixel localization of the clean template is within 0.15 px anywhere
    /// in ±50 µm. Pixel locking of the 3 × 3 paraboloid plus the pull of the substrate texture
    /// around the probe: median 0.035 px, max 0.106 px (near (2, 29) µm) over the 6 561 positions
    /// of `clean_frame_error_grid`, docs/vision.md.
    #[test]
    fn clean_frames_localize_within_015_px(x in -50.0f64..50.0, y in -50.0f64..50.0) {
        let cfg = SemConfig { noise_sigma: Some(0.0), line_jitter_px: 0.0, ..SemConfig::default() };
        let mut sem = Sem::new(cfg, SceneConfig::default()).unwrap();
        let t = sem.probe_template(TEMPLATE_PX, TEMPLATE_PX).unwrap();
        let f = sem.render_clean([x, y]).unwrap();
        let m = Localizer::new(t, LocalizerConfig::default()).unwrap().localize(&f, None).unwrap();
        let truth = sem.tip_px([x, y]);
        prop_assert!(m.score > 0.9);
        prop_assert!((m.x_px - truth[0]).abs() < 0.15 && (m.y_px - truth[1]).abs() < 0.15,
            "({}, {}) vs {:?}", m.x_px, m.y_px, truth);
    }
}

/// Reproduces the accuracy tables of docs/vision.md:
/// `cargo test --release --test vision -- --ignored --nocapture accuracy_report`
#[test]
#[ignore]
fn accuracy_report() {
    println!("Static probe, 200 frames per row, default SEM (blur 0.6 px, jitter 0.1 px), template 40 x 40 px");
    println!();
    println!("| σ | sub-pixel | template | lost | min score | RMS x [px] | RMS y [px] | RMS [px] | bias x | bias y | max [px] |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    let rows: Vec<(f64, Subpixel, Tpl)> = [0.02, 0.05, 0.1, 0.2]
        .iter()
        .flat_map(|&s| {
            [
                (s, Subpixel::Paraboloid3x3, Tpl::Clean),
                (s, Subpixel::Paraboloid3x3, Tpl::Noisy),
                (s, Subpixel::Paraboloid3x3, Tpl::Unmasked),
            ]
        })
        .chain([
            (0.05, Subpixel::Parabola1d, Tpl::Clean),
            (0.05, Subpixel::None, Tpl::Clean),
        ])
        .collect();
    for (sigma, sub, kind) in rows {
        let (e, lost, min_score) = static_errors(sigma, 200, 11, kind, sub);
        let s = stats(&e);
        println!(
            "| {sigma} | {sub:?} | {} | {lost} | {min_score:.2} | {:.3} | {:.3} | {:.3} | {:+.3} | {:+.3} | {:.3} |",
            kind.label(),
            s[0],
            s[1],
            rms(&e),
            s[2],
            s[3],
            s[4]
        );
    }
    println!();
    println!("Moving probe, 3 µm/s, scan mode 1 (1.3 s, σ = 0.08), 46 frames (60 s) per row; error vs truth at the tip's line");
    println!();
    println!(
        "| direction | lost | RMS x [µm] | RMS y [µm] | RMS [µm] | bias x | bias y | max [µm] |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    let dirs: [(&str, [f64; 2]); 5] = [
        ("static", [0.0, 0.0]),
        ("+x", [3.0, 0.0]),
        ("−x", [-3.0, 0.0]),
        ("+y", [0.0, 3.0]),
        ("diagonal", [2.1213, 2.1213]),
    ];
    for (name, v) in dirs {
        let cfg = SemConfig {
            seed: 21,
            ..SemConfig::default()
        };
        let mut sem = Sem::new(cfg, SceneConfig::default()).unwrap();
        let t = sem.probe_template(TEMPLATE_PX, TEMPLATE_PX).unwrap();
        let mut loc = Localizer::new(t, LocalizerConfig::default()).unwrap();
        let mut stage = DriftStage::new([-30.0 * v[0], -30.0 * v[1]], v);
        let (mut e, mut lost) = (Vec::new(), 0);
        for _ in 0..46 {
            let f = sem.acquire(&mut stage).unwrap();
            let m = loc.localize(&f, None).unwrap();
            if !m.status.is_valid() {
                lost += 1;
                continue;
            }
            e.push([m.x_um - m.x_true_um.unwrap(), m.y_um - m.y_true_um.unwrap()]);
        }
        let s = stats(&e);
        println!(
            "| {name} | {lost} | {:.3} | {:.3} | {:.3} | {:+.3} | {:+.3} | {:.3} |",
            s[0],
            s[1],
            rms(&e),
            s[2],
            s[3],
            s[4]
        );
    }
}

/// Substrate dependence of the static error (docs/vision.md):
/// `cargo test --release --test vision -- --ignored --nocapture accuracy_substrate_report`
#[test]
#[ignore]
fn accuracy_substrate_report() {
    println!("| scene seed | texture amplitude | RMS [px] | bias x [px] | bias y [px] |");
    println!("|---|---|---|---|---|");
    for scene_seed in 0..6u64 {
        for amp in [0.06, 0.12] {
            let cfg = SemConfig {
                noise_sigma: Some(0.05),
                seed: 11,
                ..SemConfig::default()
            };
            let mut scene = SceneConfig {
                seed: scene_seed,
                ..SceneConfig::default()
            };
            scene.substrate.amplitude = amp;
            let mut sem = Sem::new(cfg, scene).unwrap();
            let t = sem.probe_template(TEMPLATE_PX, TEMPLATE_PX).unwrap();
            let mut loc = Localizer::new(t, LocalizerConfig::default()).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(3);
            let mut e = Vec::new();
            for k in 0..100 {
                let p = [rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0)];
                let f = sem.render_static(p, 1.3 * k as f64).unwrap();
                let m = loc.localize(&f, None).unwrap();
                let truth = sem.tip_px(p);
                e.push([m.x_px - truth[0], m.y_px - truth[1]]);
            }
            let s = stats(&e);
            println!(
                "| {scene_seed} | {amp} | {:.3} | {:+.3} | {:+.3} |",
                rms(&e),
                s[2],
                s[3]
            );
        }
    }
}

/// docs/vision.md, "Templates": the default mask band covers about a fifth of the window, and a
/// saved template (image, mask, JSON) reads back to the same template.
#[test]
fn default_template_mask_fraction_and_save_round_trip() {
    let mut sem = sem_with_sigma(0.05, 3);
    let t = sem.probe_template(TEMPLATE_PX, TEMPLATE_PX).unwrap();
    let fraction = t.used_pixels() as f64 / (TEMPLATE_PX * TEMPLATE_PX) as f64;
    println!("mask covers {:.1} % of the window", 100.0 * fraction);
    assert!(
        (0.17..=0.23).contains(&fraction),
        "mask fraction {fraction}"
    );
    let d = tempfile::tempdir().unwrap();
    let files = t.save(&d.path().join("probe.png")).unwrap();
    assert!(files.mask.as_deref().is_some_and(|m| m.exists()) && files.meta.exists());
    let back = Template::load_saved(&files.image).unwrap();
    assert_eq!(back.mask(), t.mask());
    assert_eq!(back.anchor_px(), t.anchor_px());
    let max_diff = back
        .pixels()
        .iter()
        .zip(t.pixels())
        .map(|(a, b)| (a - b).abs())
        .fold(0.0_f32, f32::max);
    assert!(
        max_diff <= 0.5 / 65535.0 + 1e-7,
        "16-bit round trip: {max_diff}"
    );
}

/// Clean-frame localization error over an 81 × 81 grid of ±50 µm (the measured basis of the bound
/// of `clean_frames_localize_within_015_px`, quoted in docs/vision.md):
/// `cargo test --release --test vision -- --ignored --nocapture clean_frame_error_grid`
#[test]
#[ignore]
fn clean_frame_error_grid() {
    let cfg = SemConfig {
        noise_sigma: Some(0.0),
        line_jitter_px: 0.0,
        ..SemConfig::default()
    };
    let mut sem = Sem::new(cfg, SceneConfig::default()).unwrap();
    let t = sem.probe_template(TEMPLATE_PX, TEMPLATE_PX).unwrap();
    let n = 81;
    let mut errs = Vec::with_capacity(n * n);
    for i in 0..n {
        for j in 0..n {
            // Off-lattice offsets so the sub-pixel phase varies along both axes.
            let x = -50.0 + 100.0 * i as f64 / (n - 1) as f64 + 0.0137 * j as f64;
            let y = -50.0 + 100.0 * j as f64 / (n - 1) as f64 + 0.0173 * i as f64;
            let f = sem.render_clean([x, y]).unwrap();
            // A fresh localizer per frame: no tracking window from the previous position.
            let m = Localizer::new(t.clone(), LocalizerConfig::default())
                .unwrap()
                .localize(&f, None)
                .unwrap();
            let truth = sem.tip_px([x, y]);
            let e = (m.x_px - truth[0]).abs().max((m.y_px - truth[1]).abs());
            errs.push((e, x, y, m.score));
        }
    }
    errs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let q = |p: f64| errs[((errs.len() - 1) as f64 * p) as usize].0;
    println!(
        "clean frames, {} positions: median {:.3} px, p99 {:.3} px, max {:.3} px, min score {:.3}",
        errs.len(),
        q(0.5),
        q(0.99),
        q(1.0),
        errs.iter().map(|e| e.3).fold(f64::INFINITY, f64::min)
    );
    for (e, x, y, score) in errs.iter().rev().take(5) {
        println!("  ({x:.2}, {y:.2}) µm: {e:.3} px, score {score:.3}");
    }
}
