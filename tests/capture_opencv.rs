//! The `capture` frame source (`--features opencv`): a video written by OpenCV's `VideoWriter`
//! from simulated frames is read back through `VideoCapture`, converted to calibrated grey frames,
//! and localized like the original frames. When no usable codec is available the tests print
//! `skipped: …`, unless `NANOMPC_REQUIRE_EXTERNAL=1` (CI), where that is a failure.
#![cfg(feature = "opencv")]

mod common;

use nanompc::feedback::TEMPLATE_SIZE_PX;
use nanompc::vision::capture::write_video;
use nanompc::vision::source::LiveConfig;
use nanompc::vision::{
    frame_source_from_toml, CaptureConfig, CaptureSource, CaptureTarget, Frame, FrameSource,
    Localizer, LocalizerConfig, SceneConfig, Sem, SemConfig, VisionError,
};
use std::path::Path;
use std::time::Duration;

const FRAME_TIME_S: f64 = 1.3;

fn sem() -> Sem {
    let cfg = SemConfig {
        seed: 21,
        noise_sigma: Some(0.05),
        ..Default::default()
    };
    Sem::new(
        cfg,
        SceneConfig {
            seed: 21,
            ..Default::default()
        },
    )
    .unwrap()
}

fn path_um(k: usize) -> [f64; 2] {
    [-40.0 + 9.7 * k as f64, 20.0 - 5.3 * k as f64]
}

/// Codecs tried in turn: (fourcc, file extension, localization agreement with the original [px]).
/// FFV1 is lossless (only the 8-bit quantization differs); MJPG at OpenCV's default quality is
/// near-lossless.
const CODECS: [([u8; 4], &str, f64); 2] = [(*b"FFV1", "avi", 0.05), (*b"MJPG", "avi", 0.3)];

/// Writes the frames with the first codec this OpenCV can encode; `None` (after printing
/// `skipped: …`) when there is none.
fn write_with_any_codec(
    dir: &Path,
    frames: &[Frame],
) -> Option<(std::path::PathBuf, [u8; 4], f64)> {
    for (fourcc, ext, tol) in CODECS {
        let path = dir.join(format!("{}.{ext}", String::from_utf8_lossy(&fourcc)));
        if write_video(&path, fourcc, 1.0 / FRAME_TIME_S, frames).unwrap() {
            return Some((path, fourcc, tol));
        }
    }
    let why = "OpenCV's VideoWriter encodes neither FFV1 nor MJPG here";
    common::skip_missing(why);
    None
}

fn localizer(sem: &mut Sem) -> Localizer {
    let t = sem
        .probe_template(TEMPLATE_SIZE_PX, TEMPLATE_SIZE_PX)
        .unwrap();
    Localizer::new(t, LocalizerConfig::default()).unwrap()
}

#[test]
fn video_file_frames_localize_like_the_simulated_truth() {
    const N: usize = 8;
    let dir = tempfile::tempdir().unwrap();
    let mut m = sem();
    let frames: Vec<Frame> = (0..N)
        .map(|k| {
            m.render_static(path_um(k), FRAME_TIME_S * k as f64)
                .unwrap()
        })
        .collect();
    let Some((path, fourcc, tol_px)) = write_with_any_codec(dir.path(), &frames) else {
        return;
    };
    let cfg = CaptureConfig {
        frames: LiveConfig {
            scale_um_per_px: m.config().scale_um_per_px,
            origin_um: m.config().origin_um(),
            frame_time_s: Some(FRAME_TIME_S),
            timeout_s: 30.0,
            ..Default::default()
        },
        ..Default::default()
    };
    let mut src = CaptureSource::open(CaptureTarget::File(path.clone()), cfg).unwrap();
    assert!(src.is_live());
    assert!(
        (src.reported_fps() - 1.0 / FRAME_TIME_S).abs() < 0.01,
        "fps {}",
        src.reported_fps()
    );
    let mut from_video = localizer(&mut m);
    let mut from_memory = localizer(&mut m);
    for (k, want) in frames.iter().enumerate() {
        let got = src
            .wait_frame(Duration::from_secs(30))
            .unwrap()
            .expect("a frame");
        assert_eq!((got.width(), got.height()), (want.width(), want.height()));
        assert!((got.t_start_s() - FRAME_TIME_S * k as f64).abs() < 1e-9);
        assert!((got.line_period_s() - FRAME_TIME_S / 460.0).abs() < 1e-12);
        if fourcc == *b"FFV1" {
            // Lossless: exactly the 8-bit grey levels that were written.
            for (a, b) in got.pixels().iter().zip(want.pixels()) {
                let q = (b.clamp(0.0, 1.0) * 255.0).round() / 255.0;
                assert!((a - q).abs() < 1e-6, "frame {k}: {a} vs {q}");
            }
        }
        let a = from_video.localize(&got, None).unwrap();
        let b = from_memory.localize(want, None).unwrap();
        assert!(a.status.is_valid(), "frame {k}: {a:?}");
        let d = (a.x_px - b.x_px).hypot(a.y_px - b.y_px);
        assert!(d <= tol_px, "frame {k}: {d} px from the in-memory frame");
        let truth = path_um(k);
        let e = (a.x_um - truth[0]).hypot(a.y_um - truth[1]);
        assert!(e <= 0.5, "frame {k}: {e} µm from the simulated truth");
    }
    assert!(matches!(
        src.wait_frame(Duration::from_secs(30)),
        Err(VisionError::EndOfStream { frames: N, .. })
    ));
    assert!(matches!(
        src.poll_frame(),
        Err(VisionError::EndOfStream { .. })
    ));

    // The same file through a platform file's [microscope] table.
    let table: toml::Table = toml::from_str(&format!(
        "source = \"capture\"\npath = \"{}\"\nscale_um_per_px = 1.0\ntimeout_s = 30",
        path.file_name().unwrap().to_str().unwrap()
    ))
    .unwrap();
    let mut src = frame_source_from_toml(&table, dir.path()).unwrap();
    assert!((src.frame_period_s().unwrap() - FRAME_TIME_S).abs() < 0.01);
    let first = src.wait_frame(Duration::from_secs(30)).unwrap().unwrap();
    assert_eq!(first.t_start_s(), 0.0);
}

#[test]
fn capture_errors_are_clear() {
    let dir = tempfile::tempdir().unwrap();
    let e = CaptureSource::open(
        CaptureTarget::File(dir.path().join("missing.avi")),
        CaptureConfig::default(),
    )
    .unwrap_err();
    assert!(
        e.to_string().contains("missing.avi") && e.to_string().contains("no such file"),
        "{e}"
    );
    let junk = dir.path().join("junk.avi");
    std::fs::write(&junk, b"not a video").unwrap();
    let e = CaptureSource::open(CaptureTarget::File(junk), CaptureConfig::default()).unwrap_err();
    assert!(e.to_string().contains("could not open"), "{e}");
    let bad = CaptureConfig {
        api: "directshow".into(),
        ..Default::default()
    };
    let e = CaptureSource::open(CaptureTarget::Device(0), bad).unwrap_err();
    assert!(e.to_string().contains("directshow"), "{e}");
    let t: toml::Table =
        toml::from_str("source = \"capture\"\ndevice = 0\npath = \"a.avi\"\nscale_um_per_px = 1")
            .unwrap();
    let e = match frame_source_from_toml(&t, dir.path()) {
        Ok(_) => panic!("a capture table with both `device` and `path` was accepted"),
        Err(e) => e,
    };
    assert!(e.to_string().contains("exactly one of"), "{e}");
}
