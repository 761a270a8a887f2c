//! The emulated instrument of the hardware tests: `nanompc emulate smaract`'s emulator started
//! in the test process (protocol on a free loopback port, physics stage, simulated SEM writing
//! frames into a folder) and the shipped `emulated-smaract.toml` pointed at it.

use super::root;
use nanompc::instrument::emulator::{EmulatorConfig, FramesConfig, TruthLogConfig};
use nanompc::instrument::Emulator;
use nanompc::vision::{SceneConfig, SemConfig};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// An emulator on a free loopback port writing SEM frames into `frames`.
pub fn emulator(frames: &Path, seed: u64) -> Emulator {
    emulator_with_truth(frames, seed, None)
}

/// [`emulator`], logging its true trajectory to `truth` (every 10 ms and at every command).
pub fn emulator_with_truth(frames: &Path, seed: u64, truth: Option<&Path>) -> Emulator {
    emulator_with(frames, seed, truth, |_| {})
}

/// [`emulator_with_truth`] with the configuration changed by `change` (fault injection).
pub fn emulator_with(
    frames: &Path,
    seed: u64,
    truth: Option<&Path>,
    change: impl FnOnce(&mut EmulatorConfig),
) -> Emulator {
    let mut cfg = EmulatorConfig::new(seed);
    cfg.truth_log = truth.map(|path| TruthLogConfig {
        path: path.to_path_buf(),
        period_s: 0.01,
    });
    cfg.frames = Some(FramesConfig {
        dir: frames.to_path_buf(),
        sem: SemConfig::default(),
        scene: SceneConfig::default(),
        keep: 50,
    });
    change(&mut cfg);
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

/// Stop commands (`:S<ch>`) the emulator received on channels 0 (x) and 1 (y).
pub fn stops(emu: &Emulator) -> [u64; 2] {
    [emu.stop_count(0), emu.stop_count(1)]
}

/// Every channel of x and y got more stops than `before`.
pub fn assert_more_stops_on_each_channel(emu: &Emulator, before: [u64; 2]) {
    let after = stops(emu);
    for ch in 0..2 {
        assert!(
            after[ch] > before[ch],
            "channel {ch}: stops {before:?} → {after:?}"
        );
    }
}
