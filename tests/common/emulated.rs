//! The emulated instrument of the hardware tests: `nanompc emulate smaract`'s emulator started
//! in the test process (protocol on a free loopback port, physics stage, simulated SEM writing
//! frames into a folder) and the shipped `emulated-smaract.toml` pointed at it.

use nanompc::instrument::emulator::{EmulatorConfig, FramesConfig};
use nanompc::instrument::Emulator;
use nanompc::vision::{SceneConfig, SemConfig};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// An emulator on a free loopback port writing SEM frames into `frames`.
pub fn emulator(frames: &Path, seed: u64) -> Emulator {
    let mut cfg = EmulatorConfig::new(seed);
    cfg.frames = Some(FramesConfig {
        dir: frames.to_path_buf(),
        sem: SemConfig::default(),
        scene: SceneConfig::default(),
        keep: 50,
    });
    Emulator::start("127.0.0.1:0", cfg).expect("emulator starts on loopback")
}

/// The shipped `emulated-smaract.toml` with the emulator's address and the frames folder,
/// written as `dir/platform.toml`.
pub fn platform_file(dir: &Path, emu: &Emulator, frames: &Path) -> PathBuf {
    let shipped =
        std::fs::read_to_string(root().join("characterization/platforms/emulated-smaract.toml"))
            .unwrap();
    let text = shipped
        .replace(
            "address = \"127.0.0.1:5000\"",
            &format!("address = \"{}\"", emu.local_addr()),
        )
        .replace(
            "path = \"../../target/emulated-sem\"",
            &format!("path = {:?}", frames.display().to_string()),
        );
    assert_ne!(
        text, shipped,
        "the shipped file has the keys the test rewrites"
    );
    let p = dir.join("platform.toml");
    std::fs::write(&p, text).unwrap();
    p
}

/// Waits (at most 20 s, a hang guard) until the emulator's SEM has written `n` frames.
pub fn wait_for_frames(emu: &Emulator, n: u64) {
    let t0 = Instant::now();
    while emu.frames_written() < n {
        assert!(t0.elapsed() < Duration::from_secs(20), "no SEM frames");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Stop commands (`:S<ch>`) the emulator received on channels 0 and 1.
pub fn stops(emu: &Emulator) -> u64 {
    emu.stop_count(0) + emu.stop_count(1)
}

/// Smallest distance [µm] from `c` to the polyline through `pts` (exact between samples).
pub fn min_distance_um(pts: &[[f64; 2]], c: [f64; 2]) -> f64 {
    let d = |p: [f64; 2]| (p[0] - c[0]).hypot(p[1] - c[1]);
    let mut min = pts.first().map_or(f64::INFINITY, |&p| d(p));
    for w in pts.windows(2) {
        let (a, b) = (w[0], w[1]);
        let ab = [b[0] - a[0], b[1] - a[1]];
        let len2 = ab[0] * ab[0] + ab[1] * ab[1];
        let t = if len2 > 0.0 {
            (((c[0] - a[0]) * ab[0] + (c[1] - a[1]) * ab[1]) / len2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        min = min.min(d([a[0] + t * ab[0], a[1] + t * ab[1]]));
    }
    min
}
