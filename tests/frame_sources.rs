//! The live `folder` frame source and the `[microscope]` table: frames written by another thread
//! while the source waits (atomic temp + rename, and a slow non-atomic writer), 8- and 16-bit PNG
//! and TIFF, sidecar and mtime time stamps, order, timeouts, damaged and temporary files, and
//! localization of folder frames equal to that of the same frames in memory.

use image::{ImageBuffer, Luma};
use nanompc::device::testing::{AnalyticVelocityModel, KinematicStage};
use nanompc::feedback::TEMPLATE_SIZE_PX;
use nanompc::plant::Stage;
use nanompc::vision::folder::is_frame_file;
use nanompc::vision::source::LiveConfig;
use nanompc::vision::{
    frame_source_from_toml, BitDepth, FolderConfig, FolderSource, Frame, FrameSource, Localizer,
    LocalizerConfig, SceneConfig, Sem, SemConfig, Timestamps, VisionError,
};
use std::path::Path;
use std::time::{Duration, SystemTime};

/// A test-double stage: live sources must not touch its clock.
fn still_stage() -> KinematicStage<AnalyticVelocityModel> {
    KinematicStage::new(AnalyticVelocityModel::paper_like(), [0.0, 0.0])
}

/// Long enough that a healthy test never hits it; a broken source fails instead of hanging.
const GENEROUS: Duration = Duration::from_secs(20);

fn sem(seed: u64) -> Sem {
    let cfg = SemConfig {
        seed,
        noise_sigma: Some(0.05),
        ..Default::default()
    };
    Sem::new(
        cfg,
        SceneConfig {
            seed,
            ..Default::default()
        },
    )
    .unwrap()
}

/// Folder settings with the simulated SEM's calibration.
fn calibrated(sem: &Sem, timestamps: Timestamps) -> FolderConfig {
    FolderConfig {
        frames: LiveConfig {
            scale_um_per_px: sem.config().scale_um_per_px,
            origin_um: sem.config().origin_um(),
            line_period_s: Some(sem.line_period_s()),
            timeout_s: GENEROUS.as_secs_f64(),
            ..Default::default()
        },
        timestamps,
        // Generous: only the damaged-file test wants files given up quickly.
        corrupt_after_s: 30.0,
        ..Default::default()
    }
}

#[derive(Debug, Clone, Copy)]
enum Format {
    Png,
    Tiff,
}

/// The bytes of `frame` encoded as an 8- or 16-bit grey PNG or TIFF.
fn encode(frame: &Frame, depth: BitDepth, format: Format) -> Vec<u8> {
    let (w, h) = (frame.width() as u32, frame.height() as u32);
    let fmt = match format {
        Format::Png => image::ImageFormat::Png,
        Format::Tiff => image::ImageFormat::Tiff,
    };
    let mut out = std::io::Cursor::new(Vec::new());
    match depth {
        BitDepth::Eight => {
            let d = frame
                .pixels()
                .iter()
                .map(|&v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
                .collect();
            ImageBuffer::<Luma<u8>, Vec<u8>>::from_raw(w, h, d)
                .unwrap()
                .write_to(&mut out, fmt)
                .unwrap();
        }
        BitDepth::Sixteen => {
            let d = frame
                .pixels()
                .iter()
                .map(|&v| (v.clamp(0.0, 1.0) * 65535.0).round() as u16)
                .collect();
            ImageBuffer::<Luma<u16>, Vec<u16>>::from_raw(w, h, d)
                .unwrap()
                .write_to(&mut out, fmt)
                .unwrap();
        }
    }
    out.into_inner()
}

fn ext(format: Format) -> &'static str {
    match format {
        Format::Png => "png",
        Format::Tiff => "tiff",
    }
}

fn sidecar_json(frame: &Frame) -> String {
    format!(
        r#"{{"t_s": {:?}, "line_period_s": {:?}, "detector": "SE2"}}"#,
        frame.t_start_s(),
        frame.line_period_s()
    )
}

/// Writes `bytes` to `<path>.tmp`, then renames it to `path` (how the emulator writes).
fn write_atomic(path: &Path, bytes: &[u8]) {
    let tmp = path.with_extension(format!(
        "{}.tmp",
        path.extension().unwrap().to_str().unwrap()
    ));
    std::fs::write(&tmp, bytes).unwrap();
    std::fs::rename(&tmp, path).unwrap();
}

/// Image first, then its sidecar: the harder order for the reader.
fn write_frame_atomic(dir: &Path, name: &str, frame: &Frame, depth: BitDepth, format: Format) {
    write_atomic(
        &dir.join(format!("{name}.{}", ext(format))),
        &encode(frame, depth, format),
    );
    write_atomic(
        &dir.join(format!("{name}.json")),
        sidecar_json(frame).as_bytes(),
    );
}

fn localizer(sem: &mut Sem) -> Localizer {
    let t = sem
        .probe_template(TEMPLATE_SIZE_PX, TEMPLATE_SIZE_PX)
        .unwrap();
    Localizer::new(t, LocalizerConfig::default()).unwrap()
}

fn max_abs_diff(a: &Frame, b: &Frame) -> f32 {
    assert_eq!((a.width(), a.height()), (b.width(), b.height()));
    a.pixels()
        .iter()
        .zip(b.pixels())
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// A stage path the writer "moves" the probe along, one position per frame.
fn path_um(k: usize) -> [f64; 2] {
    [-30.0 + 7.3 * k as f64, 12.0 - 4.1 * k as f64]
}

#[test]
fn frames_written_while_waiting_arrive_in_order_and_localize_like_in_memory() {
    const N: usize = 6;
    let dir = tempfile::tempdir().unwrap();
    let mut m = sem(3);
    let frames: Vec<Frame> = (0..N)
        .map(|k| m.render_static(path_um(k), 1.3 * k as f64).unwrap())
        .collect();
    let mut src = FolderSource::open(dir.path(), calibrated(&m, Timestamps::Sidecar)).unwrap();
    assert!(src.is_live() && src.is_watched());
    assert!(src.poll_frame().unwrap().is_none(), "empty folder");
    let writer = {
        let (dir, frames) = (dir.path().to_path_buf(), frames.clone());
        std::thread::spawn(move || {
            for (k, f) in frames.iter().enumerate() {
                std::thread::sleep(Duration::from_millis(40));
                write_frame_atomic(
                    &dir,
                    &format!("frame_{k:04}"),
                    f,
                    BitDepth::Sixteen,
                    Format::Png,
                );
            }
        })
    };
    let mut live = localizer(&mut m);
    let mut mem = localizer(&mut m);
    let mut stage = still_stage();
    for (k, want) in frames.iter().enumerate() {
        let got = src.acquire(&mut stage).unwrap();
        assert_eq!(
            stage.time_s(),
            0.0,
            "a live source never moves the stage clock"
        );
        assert_eq!(got.t_start_s(), want.t_start_s(), "frame {k}: sidecar time");
        assert_eq!(got.line_period_s(), want.line_period_s());
        assert!(
            max_abs_diff(&got, want) <= 0.5 / 65535.0 + 1e-6,
            "frame {k}"
        );
        let a = live.localize(&got, None).unwrap();
        let b = mem.localize(want, None).unwrap();
        assert!(a.status.is_valid() && b.status.is_valid(), "frame {k}");
        // 16-bit quantization moves the peak by far less than 0.01 px.
        assert!(
            (a.x_px - b.x_px).abs() < 0.01 && (a.y_px - b.y_px).abs() < 0.01,
            "frame {k}: {a:?} vs {b:?}"
        );
        assert!((a.x_um - b.x_um).abs() < 0.01 && (a.y_um - b.y_um).abs() < 0.01);
        // t_s = t_start + y_px · line period: the same up to the 0.01 px.
        assert!((a.t_s - b.t_s).abs() < 0.01 * got.line_period_s());
        assert!((a.x_um - path_um(k)[0]).abs() < 0.5 && (a.y_um - path_um(k)[1]).abs() < 0.5);
        assert_eq!(a.x_true_um, None, "folder frames carry no truth");
    }
    writer.join().unwrap();
    assert_eq!(
        (src.delivered(), src.rejected(), src.stale_dropped()),
        (N, 0, 0)
    );
    assert!(src
        .wait_frame(Duration::from_millis(100))
        .unwrap()
        .is_none());
}

#[test]
fn a_slow_non_atomic_writer_is_never_read_half_written() {
    const N: usize = 3;
    let dir = tempfile::tempdir().unwrap();
    let mut m = sem(4);
    let frames: Vec<Frame> = (0..N)
        .map(|k| m.render_static(path_um(k), 2.0 * k as f64).unwrap())
        .collect();
    // Pauses longer than `settle_s`: the reader sees stable but truncated files and must retry.
    let cfg = FolderConfig {
        settle_s: 0.01,
        ..calibrated(&m, Timestamps::Sidecar)
    };
    let mut src = FolderSource::open(dir.path(), cfg).unwrap();
    let writer = {
        let (dir, frames) = (dir.path().to_path_buf(), frames.clone());
        std::thread::spawn(move || {
            use std::io::Write;
            for (k, f) in frames.iter().enumerate() {
                let format = [Format::Png, Format::Tiff][k % 2];
                write_atomic(
                    &dir.join(format!("slow_{k}.json")),
                    sidecar_json(f).as_bytes(),
                );
                let bytes = encode(f, BitDepth::Sixteen, format);
                let mut file =
                    std::fs::File::create(dir.join(format!("slow_{k}.{}", ext(format)))).unwrap();
                for chunk in bytes.chunks(bytes.len() / 8 + 1) {
                    file.write_all(chunk).unwrap();
                    file.flush().unwrap();
                    std::thread::sleep(Duration::from_millis(40));
                }
            }
        })
    };
    for (k, want) in frames.iter().enumerate() {
        let got = src.wait_frame(GENEROUS).unwrap().expect("a frame");
        assert_eq!(got.t_start_s(), want.t_start_s(), "frame {k}");
        assert!(
            max_abs_diff(&got, want) <= 0.5 / 65535.0 + 1e-6,
            "frame {k} is complete"
        );
    }
    writer.join().unwrap();
    assert_eq!((src.delivered(), src.rejected()), (N, 0));
}

#[test]
fn eight_and_sixteen_bit_png_and_tiff_with_sidecars() {
    let dir = tempfile::tempdir().unwrap();
    let mut m = sem(5);
    let cases = [
        (BitDepth::Eight, Format::Png, 0.5 / 255.0),
        (BitDepth::Sixteen, Format::Png, 0.5 / 65535.0),
        (BitDepth::Eight, Format::Tiff, 0.5 / 255.0),
        (BitDepth::Sixteen, Format::Tiff, 0.5 / 65535.0),
    ];
    let mut want = Vec::new();
    for (k, (depth, format, _)) in cases.iter().enumerate() {
        let f = m.render_static(path_um(k), 10.0 + k as f64).unwrap();
        write_frame_atomic(dir.path(), &format!("f{k}"), &f, *depth, *format);
        want.push(f);
    }
    let cfg = FolderConfig {
        include_existing: true,
        ..calibrated(&m, Timestamps::Auto)
    };
    let mut src = FolderSource::open(dir.path(), cfg).unwrap();
    let mut loc = localizer(&mut m);
    for (k, (depth, format, tol)) in cases.iter().enumerate() {
        let got = src.wait_frame(GENEROUS).unwrap().expect("a frame");
        assert_eq!(got.t_start_s(), 10.0 + k as f64, "{depth:?} {format:?}");
        assert!(
            max_abs_diff(&got, &want[k]) <= *tol as f32 + 1e-6,
            "{depth:?} {format:?}"
        );
        let a = loc.localize(&got, None).unwrap();
        assert!(
            (a.x_um - path_um(k)[0]).abs() < 0.5,
            "{depth:?} {format:?}: {a:?}"
        );
    }
}

#[test]
fn frames_are_delivered_in_time_stamp_order_and_older_ones_dropped() {
    let dir = tempfile::tempdir().unwrap();
    let mut m = sem(6);
    let mut src = FolderSource::open(dir.path(), calibrated(&m, Timestamps::Sidecar)).unwrap();
    // Written together, in the wrong order: the source sorts them by time stamp.
    for (name, t) in [("c", 3.0), ("a", 1.0), ("b", 2.0)] {
        let f = m.render_static([0.0, 0.0], t).unwrap();
        write_frame_atomic(dir.path(), name, &f, BitDepth::Eight, Format::Png);
    }
    let ts: Vec<f64> = (0..3)
        .map(|_| src.wait_frame(GENEROUS).unwrap().unwrap().t_start_s())
        .collect();
    assert_eq!(ts, [1.0, 2.0, 3.0]);
    // A frame older than one already delivered would make time go backwards: dropped.
    let old = m.render_static([0.0, 0.0], 2.5).unwrap();
    write_frame_atomic(dir.path(), "late", &old, BitDepth::Eight, Format::Png);
    let newer = m.render_static([0.0, 0.0], 4.0).unwrap();
    write_frame_atomic(dir.path(), "newer", &newer, BitDepth::Eight, Format::Png);
    let f = src.wait_frame(GENEROUS).unwrap().unwrap();
    assert_eq!(f.t_start_s(), 4.0);
    assert_eq!(src.stale_dropped(), 1);
}

/// Sets the modification time of a file.
fn set_mtime(path: &Path, t: SystemTime) {
    std::fs::File::options()
        .write(true)
        .open(path)
        .unwrap()
        .set_modified(t)
        .unwrap();
}

#[test]
fn without_a_sidecar_the_modification_time_is_the_end_of_the_scan() {
    let dir = tempfile::tempdir().unwrap();
    let mut m = sem(7);
    let f = m.render_static([0.0, 0.0], 0.0).unwrap();
    let h = f.height() as f64;
    let lp = m.line_period_s();
    const UNIX_S: f64 = 1_700_000_000.25;
    let mtime = SystemTime::UNIX_EPOCH + Duration::from_secs_f64(UNIX_S);
    for (timestamps, sidecar_wait_s) in [(Timestamps::Mtime, 0.5), (Timestamps::Auto, 0.05)] {
        let sub = dir.path().join(format!("{timestamps:?}"));
        std::fs::create_dir(&sub).unwrap();
        let mut cfg = calibrated(&m, timestamps);
        cfg.sidecar_wait_s = sidecar_wait_s;
        cfg.frames.t_offset_s = -1_700_000_000.0;
        let mut src = FolderSource::open(&sub, cfg).unwrap();
        let tmp = sub.join("x.png.tmp");
        std::fs::write(&tmp, encode(&f, BitDepth::Sixteen, Format::Png)).unwrap();
        set_mtime(&tmp, mtime);
        std::fs::rename(&tmp, sub.join("x.png")).unwrap();
        if timestamps == Timestamps::Mtime {
            // A sidecar is ignored when the time stamps are set to `mtime`.
            write_atomic(&sub.join("x.json"), br#"{"t_s": 99.0}"#);
        }
        let got = src.wait_frame(GENEROUS).unwrap().expect("a frame");
        let want = 0.25 - h * lp;
        assert!(
            (got.t_start_s() - want).abs() < 1e-5,
            "{timestamps:?}: {} vs {want}",
            got.t_start_s()
        );
    }
}

#[test]
fn auto_time_stamps_wait_for_a_sidecar_written_after_the_image() {
    let dir = tempfile::tempdir().unwrap();
    let mut m = sem(8);
    let mut cfg = calibrated(&m, Timestamps::Auto);
    cfg.sidecar_wait_s = 10.0;
    let mut src = FolderSource::open(dir.path(), cfg).unwrap();
    let f = m.render_static([0.0, 0.0], 42.0).unwrap();
    write_atomic(
        &dir.path().join("a.png"),
        &encode(&f, BitDepth::Eight, Format::Png),
    );
    assert!(src
        .wait_frame(Duration::from_millis(150))
        .unwrap()
        .is_none());
    write_atomic(&dir.path().join("a.json"), sidecar_json(&f).as_bytes());
    assert_eq!(src.wait_frame(GENEROUS).unwrap().unwrap().t_start_s(), 42.0);
}

#[test]
fn timeouts_temporary_names_damaged_files_and_wrong_sizes() {
    let dir = tempfile::tempdir().unwrap();
    let mut m = sem(9);
    let mut cfg = calibrated(&m, Timestamps::Sidecar);
    cfg.frames.timeout_s = 0.3;
    cfg.corrupt_after_s = 0.2;
    let mut src: Box<dyn FrameSource + Send> =
        Box::new(FolderSource::open(dir.path(), cfg).unwrap());
    // Nothing yet: `None` from a wait, a clear error from `acquire`.
    assert!(src.poll_frame().unwrap().is_none());
    assert!(src.wait_frame(Duration::from_millis(50)).unwrap().is_none());
    let mut stage = still_stage();
    let e = src.acquire(&mut stage).unwrap_err();
    assert!(matches!(e, VisionError::FrameTimeout { .. }), "{e}");
    let msg = e.to_string();
    assert!(
        msg.contains(&dir.path().display().to_string()) && msg.contains("0.3 s"),
        "{msg}"
    );
    // Temporary names and dotfiles are never read, even when they hold a valid image.
    let f = m.render_static([0.0, 0.0], 1.0).unwrap();
    let png = encode(&f, BitDepth::Eight, Format::Png);
    for name in ["t.png.tmp", ".hidden.png", "t.png.part", "t.png~"] {
        assert!(!is_frame_file(name));
        std::fs::write(dir.path().join(name), &png).unwrap();
    }
    std::fs::write(dir.path().join("t.json"), sidecar_json(&f)).unwrap();
    std::fs::write(dir.path().join("hidden.json"), sidecar_json(&f)).unwrap();
    // A stable file that never decodes is skipped after `corrupt_after_s`, and named later.
    std::fs::write(dir.path().join("broken.png"), b"\x89PNG\r\n\x1a\n garbage").unwrap();
    std::fs::write(dir.path().join("broken.json"), sidecar_json(&f)).unwrap();
    assert!(src
        .wait_frame(Duration::from_millis(800))
        .unwrap()
        .is_none());
    let e = src.acquire(&mut stage).unwrap_err().to_string();
    assert!(e.contains("broken.png") && e.contains("skipped"), "{e}");
    // An image without its required sidecar is skipped too.
    write_atomic(&dir.path().join("lonely.png"), &png);
    assert!(src
        .wait_frame(Duration::from_millis(800))
        .unwrap()
        .is_none());
    // The first frame sets the size; another size is an error naming both sizes, and the next
    // frame comes normally.
    let g = m.render_static([0.0, 0.0], 6.0).unwrap();
    write_frame_atomic(dir.path(), "good", &g, BitDepth::Eight, Format::Png);
    assert_eq!(src.wait_frame(GENEROUS).unwrap().unwrap().t_start_s(), 6.0);
    let small = Frame::new(20, 10, vec![0.5; 200], 1.0, [0.0; 2], 7.0, 0.0).unwrap();
    write_frame_atomic(dir.path(), "small", &small, BitDepth::Eight, Format::Png);
    let e = src.wait_frame(GENEROUS).unwrap_err();
    assert!(
        matches!(
            e,
            VisionError::WrongFrameSize {
                found_w: 20,
                expected_w: 610,
                ..
            }
        ),
        "{e}"
    );
    let g = m.render_static([0.0, 0.0], 8.0).unwrap();
    write_frame_atomic(dir.path(), "good2", &g, BitDepth::Eight, Format::Png);
    assert_eq!(src.wait_frame(GENEROUS).unwrap().unwrap().t_start_s(), 8.0);
}

#[test]
fn files_present_at_open_are_skipped_unless_asked_for() {
    let dir = tempfile::tempdir().unwrap();
    let mut m = sem(10);
    let f = m.render_static([0.0, 0.0], 1.0).unwrap();
    write_frame_atomic(dir.path(), "old", &f, BitDepth::Eight, Format::Png);
    let mut src = FolderSource::open(dir.path(), calibrated(&m, Timestamps::Sidecar)).unwrap();
    assert!(src
        .wait_frame(Duration::from_millis(200))
        .unwrap()
        .is_none());
    let cfg = FolderConfig {
        include_existing: true,
        ..calibrated(&m, Timestamps::Sidecar)
    };
    let mut src = FolderSource::open(dir.path(), cfg).unwrap();
    assert_eq!(src.wait_frame(GENEROUS).unwrap().unwrap().t_start_s(), 1.0);
}

#[test]
fn microscope_table_builds_folder_and_replay_sources() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir(dir.path().join("live")).unwrap();
    let mut m = sem(11);
    let table: toml::Table = toml::from_str(
        r#"
        source = "folder"
        path = "live"
        scale_um_per_px = 0.5
        origin_um = [-152.5, -115]
        frame_time_s = 1.3
        timeout_s = 10
        timestamps = "sidecar"
        template = "probe.png"
        "#,
    )
    .unwrap();
    let mut src = frame_source_from_toml(&table, dir.path()).unwrap();
    assert!(src.is_live());
    assert_eq!(src.frame_period_s(), Some(1.3));
    let f = m.render_static([0.0, 0.0], 7.0).unwrap();
    write_frame_atomic(
        &dir.path().join("live"),
        "a",
        &f,
        BitDepth::Eight,
        Format::Png,
    );
    let got = src.wait_frame(GENEROUS).unwrap().unwrap();
    assert_eq!(got.scale_um_per_px(), 0.5);
    assert_eq!(got.origin_um(), [-152.5, -115.0]);
    assert_eq!(got.t_start_s(), 7.0);

    // A replay of recorded frames: on demand, not live.
    let mut rec =
        nanompc::vision::FrameRecorder::create(&dir.path().join("rec"), BitDepth::Eight).unwrap();
    rec.record(&f).unwrap();
    let table: toml::Table =
        toml::from_str("source = \"replay\"\npath = \"rec\"\nscale_um_per_px = 2.0").unwrap();
    let mut rp = frame_source_from_toml(&table, dir.path()).unwrap();
    assert!(!rp.is_live());
    assert_eq!(rp.poll_frame().unwrap().unwrap().scale_um_per_px(), 2.0);
    assert!(matches!(rp.poll_frame(), Err(VisionError::EndOfReplay(1))));

    let err = |text: &str| {
        let t: toml::Table = toml::from_str(text).unwrap();
        match frame_source_from_toml(&t, dir.path()) {
            Ok(_) => panic!("accepted: {text}"),
            Err(e) => e.to_string(),
        }
    };
    let e = err("source = \"folder\"\npath = \"live\"\nscale_um_per_px = 1\nsettle_ms = 5");
    assert!(
        e.contains("microscope.settle_ms") && e.contains("settle_s"),
        "{e}"
    );
    let e = err("source = \"folder\"\npath = \"live\"");
    assert!(
        e.contains("scale_um_per_px") && e.contains("required"),
        "{e}"
    );
    let e = err("source = \"folder\"\npath = \"nowhere\"\nscale_um_per_px = 1");
    assert!(e.contains("does not exist"), "{e}");
    let e = err("source = \"folder\"\npath = \"live\"\nscale_um_per_px = -1");
    assert!(e.contains("scale_um_per_px = -1 is out of range"), "{e}");
    let e = err("source = \"folder\"\npath = \"live\"\nscale_um_per_px = 1\ntimestamps = \"exif\"");
    assert!(e.contains("exif"), "{e}");
    let e = err("source = \"sim\"");
    assert!(e.contains("platform loader"), "{e}");
    let e = err("source = \"camera\"");
    assert!(e.contains("`camera` is unknown"), "{e}");
    let e = err("path = \"live\"");
    assert!(
        e.contains("microscope.source") && e.contains("missing"),
        "{e}"
    );
    let e = err("source = \"capture\"\ndevice = 0");
    assert!(e.contains("scale_um_per_px"), "{e}");
    #[cfg(not(feature = "opencv"))]
    {
        let e = err("source = \"capture\"\ndevice = 0\nscale_um_per_px = 1");
        assert!(e.contains("--features opencv"), "{e}");
    }
}

#[test]
fn on_demand_sources_cannot_be_polled() {
    let mut m = sem(12);
    assert!(!m.is_live());
    assert!(matches!(m.poll_frame(), Err(VisionError::OnDemandSource)));
}
