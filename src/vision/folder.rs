//! The `folder` frame source: frames that SEM software writes into a folder (PNG or TIFF, 8 or
//! 16 bit grey), picked up live while the writer keeps adding files.
//!
//! Invariants:
//! * A file is read only once it is *stable* — its size and modification time unchanged for
//!   `settle_s` — and it decodes completely; a file that is still growing, or that is stable but
//!   does not decode yet (a writer pausing mid-file), is retried, and only given up (skipped with
//!   a warning, counted in [`FolderSource::rejected`]) after `corrupt_after_s` of stability.
//!   Temporary names are never read: dotfiles and any name whose extension is not `png`, `tif` or
//!   `tiff` (`a.png.tmp`, `a.png.part`, `a.png~`) are ignored, so writers that write a temporary
//!   name and rename it are picked up at the rename.
//! * Every file is delivered at most once; files present when the source opens are skipped unless
//!   `include_existing` is set.
//! * Frames are delivered in order of time stamp: files that become ready together are sorted,
//!   and a frame older than the last delivered one is dropped (counted in
//!   [`FolderSource::stale_dropped`]), so time stamps never go backwards.
//! * Time stamps: `t_s` of a sidecar `<name>.json` (`{"t_s": …, "line_period_s": …}`, the
//!   acquisition time of line 0, any other keys ignored), else the file's modification time in
//!   seconds since the Unix epoch, taken as the end of the scan (line 0 = mtime − height ·
//!   line period). `t_offset_s` is added to both.
//! * The `notify` watcher (inotify on Linux) only wakes the source up; what counts is a scan of
//!   the folder, so missed events (network file systems) cost at most `poll_interval_s`.

use super::frame::read_grey;
use super::source::LiveConfig;
use super::{check_positive, check_range, Frame, VisionError};
use crate::plant::Stage;
use notify::Watcher;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError};
use std::time::{Duration, Instant, SystemTime};

/// Where a folder frame's time stamp comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Timestamps {
    /// The sidecar when there is one. Before the first frame, an image without a sidecar waits
    /// `sidecar_wait_s` for one; the first frame then fixes the choice for the whole run (a
    /// folder does not mix clocks).
    #[default]
    Auto,
    /// Always the sidecar; an image waits for it (and is skipped after `corrupt_after_s`).
    Sidecar,
    /// Always the modification time (sidecars are ignored).
    Mtime,
}

/// Settings of a [`FolderSource`] (also the `[microscope]` keys of `source = "folder"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct FolderConfig {
    /// Calibration, line timing and timeout (the keys common to live sources).
    #[serde(flatten)]
    pub frames: LiveConfig,
    pub timestamps: Timestamps,
    /// A file must keep its size and modification time this long before it is read [s].
    pub settle_s: f64,
    /// A stable file that still does not decode (or lacks its sidecar) is skipped after this [s].
    pub corrupt_after_s: f64,
    /// `timestamps = "auto"`, first frame: how long a stable image waits for its sidecar [s].
    pub sidecar_wait_s: f64,
    /// Rescan interval when no file-system event arrives [s].
    pub poll_interval_s: f64,
    /// Also deliver the image files already in the folder when it is opened.
    pub include_existing: bool,
}

impl Default for FolderConfig {
    fn default() -> Self {
        FolderConfig {
            frames: LiveConfig::default(),
            timestamps: Timestamps::Auto,
            settle_s: 0.05,
            corrupt_after_s: 2.0,
            sidecar_wait_s: 0.5,
            poll_interval_s: 0.25,
            include_existing: false,
        }
    }
}

impl FolderConfig {
    pub fn validate(&self) -> Result<(), VisionError> {
        self.frames.validate()?;
        check_range("settle_s", self.settle_s, 0.0, 60.0, " s")?;
        check_positive("corrupt_after_s", self.corrupt_after_s, 3600.0, " s")?;
        check_range("sidecar_wait_s", self.sidecar_wait_s, 0.0, 60.0, " s")?;
        check_positive("poll_interval_s", self.poll_interval_s, 60.0, " s")?;
        Ok(())
    }
}

/// A sidecar `<name>.json`: acquisition time of line 0 and optionally the line period.
#[derive(Debug, Clone, Copy, Deserialize)]
struct Sidecar {
    t_s: f64,
    #[serde(default)]
    line_period_s: Option<f64>,
}

/// Whether `name` is an image the source reads (not a dotfile or a temporary name).
pub fn is_frame_file(name: &str) -> bool {
    if name.starts_with('.') {
        return false;
    }
    let Some((_, ext)) = name.rsplit_once('.') else {
        return false;
    };
    ["png", "tif", "tiff"]
        .iter()
        .any(|e| ext.eq_ignore_ascii_case(e))
}

/// The sidecar path of an image: same stem, extension `json`.
pub fn sidecar_path(image: &Path) -> PathBuf {
    image.with_extension("json")
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum FileStatus {
    /// Seen, not yet delivered or given up.
    Pending,
    /// Delivered, skipped at open, or given up.
    Done,
}

#[derive(Debug)]
struct FileState {
    len: u64,
    mtime: SystemTime,
    stable_since: Instant,
    status: FileStatus,
}

/// A folder watched for new frames; see the module documentation for the rules.
pub struct FolderSource {
    dir: PathBuf,
    cfg: FolderConfig,
    /// Keeps the inotify watch alive; `None` when it could not be set up (polling only).
    watcher: Option<notify::RecommendedWatcher>,
    events: Option<Receiver<notify::Result<notify::Event>>>,
    files: HashMap<OsString, FileState>,
    /// Decoded frames not yet delivered, with the file name (ties in time are broken by name).
    ready: Vec<(Frame, OsString)>,
    /// Errors to report before further frames (a frame of the wrong size).
    errors: Vec<VisionError>,
    /// `timestamps = "auto"` after the first frame: whether it used a sidecar.
    uses_sidecar: Option<bool>,
    last_t_s: Option<f64>,
    size_px: Option<[usize; 2]>,
    delivered: usize,
    stale_dropped: usize,
    rejected: usize,
    last_problem: Option<String>,
}

impl std::fmt::Debug for FolderSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FolderSource")
            .field("dir", &self.dir)
            .field("delivered", &self.delivered)
            .field("pending", &self.pending())
            .finish()
    }
}

impl FolderSource {
    /// Starts watching `dir` (which must exist). Files already there are skipped unless
    /// `cfg.include_existing`.
    pub fn open(dir: &Path, cfg: FolderConfig) -> Result<FolderSource, VisionError> {
        cfg.validate()?;
        if !dir.is_dir() {
            return Err(VisionError::SourceFailed {
                frame_source: format!("folder {}", dir.display()),
                reason: "the folder does not exist (create it, or check `path`)".into(),
            });
        }
        let (tx, rx) = mpsc::channel();
        let watcher = notify::recommended_watcher(tx).and_then(|mut w| {
            w.watch(dir, notify::RecursiveMode::NonRecursive)?;
            Ok(w)
        });
        let (watcher, events) = match watcher {
            Ok(w) => (Some(w), Some(rx)),
            Err(e) => {
                tracing::warn!(
                    "folder {}: no file-system notifications ({e}); polling every {} s",
                    dir.display(),
                    cfg.poll_interval_s
                );
                (None, None)
            }
        };
        let size_px = cfg.frames.expected_size_px;
        let mut src = FolderSource {
            dir: dir.to_path_buf(),
            cfg,
            watcher,
            events,
            files: HashMap::new(),
            ready: Vec::new(),
            errors: Vec::new(),
            uses_sidecar: None,
            last_t_s: None,
            size_px,
            delivered: 0,
            stale_dropped: 0,
            rejected: 0,
            last_problem: None,
        };
        if !src.cfg.include_existing {
            let now = Instant::now();
            for (name, len, mtime) in src.list()? {
                src.files.insert(
                    name,
                    FileState {
                        len,
                        mtime,
                        stable_since: now,
                        status: FileStatus::Done,
                    },
                );
            }
        }
        Ok(src)
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }
    pub fn config(&self) -> &FolderConfig {
        &self.cfg
    }
    /// Frames delivered so far.
    pub fn delivered(&self) -> usize {
        self.delivered
    }
    /// Frames dropped because they were older than a frame already delivered.
    pub fn stale_dropped(&self) -> usize {
        self.stale_dropped
    }
    /// Files given up: stable but undecodable, or without their required sidecar.
    pub fn rejected(&self) -> usize {
        self.rejected
    }
    /// Image files seen but not yet delivered (still being written, or decoded and waiting).
    pub fn pending(&self) -> usize {
        self.ready.len()
            + self
                .files
                .values()
                .filter(|f| f.status == FileStatus::Pending)
                .count()
    }
    /// Whether file-system notifications work (otherwise the folder is polled).
    pub fn is_watched(&self) -> bool {
        self.watcher.is_some()
    }

    fn name(&self) -> String {
        format!("folder {}", self.dir.display())
    }

    /// Image files of the folder with size and modification time.
    fn list(&self) -> Result<Vec<(OsString, u64, SystemTime)>, VisionError> {
        let failed = |e: std::io::Error| VisionError::SourceFailed {
            frame_source: self.name(),
            reason: e.to_string(),
        };
        let mut out = Vec::new();
        for entry in std::fs::read_dir(&self.dir).map_err(failed)? {
            let Ok(entry) = entry else { continue };
            let name = entry.file_name();
            if !name.to_str().is_some_and(is_frame_file) {
                continue;
            }
            // Follows symbolic links; a file removed since read_dir is simply not there.
            let Ok(meta) = std::fs::metadata(entry.path()) else {
                continue;
            };
            if meta.is_file() {
                let mtime = meta.modified().unwrap_or(SystemTime::UNIX_EPOCH);
                out.push((name, meta.len(), mtime));
            }
        }
        Ok(out)
    }

    /// Looks at the folder once: new and changed files, and pending files that are now stable
    /// and decode.
    fn scan(&mut self) -> Result<(), VisionError> {
        let now = Instant::now();
        let listed = self.list()?;
        let present: std::collections::HashSet<&OsString> = listed.iter().map(|e| &e.0).collect();
        self.files.retain(|name, _| present.contains(name));
        let mut stable = Vec::new();
        for (name, len, mtime) in &listed {
            let st = self.files.entry(name.clone()).or_insert(FileState {
                len: *len,
                mtime: *mtime,
                stable_since: now,
                status: FileStatus::Pending,
            });
            if st.status == FileStatus::Done {
                continue;
            }
            if (st.len, st.mtime) != (*len, *mtime) {
                // Still being written: wait until it stops changing.
                st.len = *len;
                st.mtime = *mtime;
                st.stable_since = now;
                continue;
            }
            let age_s = now.duration_since(st.stable_since).as_secs_f64();
            if *len > 0 && age_s >= self.cfg.settle_s {
                stable.push((name.clone(), *len, *mtime, age_s));
            }
        }
        for (name, len, mtime, age_s) in stable {
            match self.try_read(&name, len, mtime, age_s) {
                Ok(None) => {}
                Ok(Some(frame)) => {
                    self.mark_done(&name);
                    self.ready.push((frame, name));
                }
                Err(Retry::Later(reason)) if age_s < self.cfg.corrupt_after_s => {
                    tracing::debug!("{}: {name:?} not ready: {reason}", self.name());
                }
                Err(Retry::Later(reason)) => {
                    self.mark_done(&name);
                    self.rejected += 1;
                    let msg = format!(
                        "{}: skipped after {:.1} s: {reason}",
                        self.dir.join(&name).display(),
                        age_s
                    );
                    tracing::warn!("{msg}");
                    self.last_problem = Some(msg);
                }
                Err(Retry::Never(e)) => {
                    self.mark_done(&name);
                    self.errors.push(e);
                }
            }
        }
        Ok(())
    }

    fn mark_done(&mut self, name: &OsString) {
        if let Some(st) = self.files.get_mut(name) {
            st.status = FileStatus::Done;
        }
    }

    /// Reads a stable file: `Ok(None)` = wait a little longer for a sidecar.
    fn try_read(
        &mut self,
        name: &OsString,
        len: u64,
        mtime: SystemTime,
        age_s: f64,
    ) -> Result<Option<Frame>, Retry> {
        let path = self.dir.join(name);
        let side = sidecar_path(&path);
        let want_sidecar = match (self.cfg.timestamps, self.uses_sidecar) {
            (Timestamps::Mtime, _) | (Timestamps::Auto, Some(false)) => false,
            (Timestamps::Sidecar, _) | (Timestamps::Auto, Some(true)) => true,
            (Timestamps::Auto, None) => {
                if side.is_file() {
                    true
                } else if age_s < self.cfg.settle_s + self.cfg.sidecar_wait_s {
                    return Ok(None);
                } else {
                    false
                }
            }
        };
        let sidecar = if want_sidecar {
            Some(read_sidecar(&side).map_err(Retry::Later)?)
        } else {
            None
        };
        let (w, h, pixels) = read_grey(&path).map_err(|e| Retry::Later(e.to_string()))?;
        // The file must not have changed while it was decoded.
        match std::fs::metadata(&path) {
            Ok(m) if m.len() == len && m.modified().ok() == Some(mtime) => {}
            _ => return Err(Retry::Later("changed while being read".into())),
        }
        let lp = sidecar
            .and_then(|s| s.line_period_s)
            .unwrap_or_else(|| self.cfg.frames.line_period_s(h));
        let t_line0_s = match sidecar {
            Some(s) => s.t_s,
            None => unix_s(mtime) - h as f64 * lp,
        };
        let frame = self
            .cfg
            .frames
            .frame(w, h, pixels, t_line0_s, lp, &mut self.size_px, &path)
            .map_err(Retry::Never)?;
        if self.cfg.timestamps == Timestamps::Auto && self.uses_sidecar.is_none() {
            self.uses_sidecar = Some(want_sidecar);
        }
        Ok(Some(frame))
    }

    /// The oldest decoded frame that is not older than the last delivered one.
    fn pop_ready(&mut self) -> Option<Frame> {
        self.ready.sort_by(|a, b| {
            b.0.t_start_s()
                .total_cmp(&a.0.t_start_s())
                .then_with(|| b.1.cmp(&a.1))
        });
        while let Some((frame, name)) = self.ready.pop() {
            if let Some(last) = self.last_t_s {
                if frame.t_start_s() < last {
                    self.stale_dropped += 1;
                    let msg = format!(
                        "{}: dropped, its time stamp {} s is older than the last frame's {} s",
                        self.dir.join(&name).display(),
                        frame.t_start_s(),
                        last
                    );
                    tracing::warn!("{msg}");
                    self.last_problem = Some(msg);
                    continue;
                }
            }
            self.last_t_s = Some(frame.t_start_s());
            self.delivered += 1;
            return Some(frame);
        }
        None
    }

    /// Waits at most `timeout` for the next frame; `Ok(None)`: none yet.
    pub fn next_frame(&mut self, timeout: Duration) -> Result<Option<Frame>, VisionError> {
        let deadline = Instant::now() + timeout;
        loop {
            if !self.errors.is_empty() {
                return Err(self.errors.remove(0));
            }
            self.scan()?;
            if !self.errors.is_empty() {
                return Err(self.errors.remove(0));
            }
            if let Some(f) = self.pop_ready() {
                return Ok(Some(f));
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            let any_pending = self.files.values().any(|f| f.status == FileStatus::Pending);
            let step = if any_pending {
                // Look again soon: a pending file becomes stable after `settle_s`.
                Duration::from_secs_f64((self.cfg.settle_s / 2.0).max(0.005))
            } else {
                Duration::from_secs_f64(self.cfg.poll_interval_s)
            };
            let wait = step.min(deadline - now);
            self.wait_for_event(wait);
        }
    }

    /// Sleeps until a file-system event or `wait`, then drains queued events.
    fn wait_for_event(&mut self, wait: Duration) {
        let Some(rx) = &self.events else {
            std::thread::sleep(wait);
            return;
        };
        match rx.recv_timeout(wait) {
            Ok(_) | Err(RecvTimeoutError::Timeout) => while rx.try_recv().is_ok() {},
            Err(RecvTimeoutError::Disconnected) => {
                tracing::warn!(
                    "{}: the file-system watcher stopped; polling instead",
                    self.name()
                );
                self.events = None;
                self.watcher = None;
                std::thread::sleep(wait);
            }
        }
    }

    /// The next frame within `timeout_s`, else [`VisionError::FrameTimeout`] naming the folder,
    /// the frames so far and the last problem (a skipped or dropped file).
    pub fn next_or_timeout(&mut self) -> Result<Frame, VisionError> {
        let timeout = Duration::from_secs_f64(self.cfg.frames.timeout_s);
        self.next_frame(timeout)?
            .ok_or_else(|| self.timeout_error(timeout))
    }

    /// The error `acquire` gives when no frame came within `waited`.
    fn timeout_error(&self, waited: Duration) -> VisionError {
        let mut detail = format!(
            "{} frames so far, {} files still being written",
            self.delivered,
            self.pending()
        );
        if let Some(p) = &self.last_problem {
            detail.push_str(&format!("; last problem: {p}"));
        }
        VisionError::FrameTimeout {
            frame_source: self.name(),
            waited_s: waited.as_secs_f64(),
            detail,
        }
    }
}

/// Why a stable file was not turned into a frame.
enum Retry {
    /// Maybe later (still incomplete, sidecar missing or partial): retried until `corrupt_after_s`.
    Later(String),
    /// Never: reported to the caller.
    Never(VisionError),
}

fn read_sidecar(path: &Path) -> Result<Sidecar, String> {
    let text =
        std::fs::read_to_string(path).map_err(|e| format!("sidecar {}: {e}", path.display()))?;
    let s: Sidecar = serde_json::from_str(&text)
        .map_err(|e| format!("sidecar {}: {e} (expected {{\"t_s\": …}})", path.display()))?;
    if !s.t_s.is_finite()
        || s.line_period_s
            .is_some_and(|lp| !lp.is_finite() || lp < 0.0)
    {
        return Err(format!(
            "sidecar {}: t_s must be finite and line_period_s ≥ 0",
            path.display()
        ));
    }
    Ok(s)
}

/// Seconds since the Unix epoch (negative before it).
pub(crate) fn unix_s(t: SystemTime) -> f64 {
    match t.duration_since(SystemTime::UNIX_EPOCH) {
        Ok(d) => d.as_secs_f64(),
        Err(e) => -e.duration().as_secs_f64(),
    }
}

impl super::FrameSource for FolderSource {
    /// Waits up to `timeout_s` for the next frame; the stage is not touched.
    fn acquire(&mut self, _stage: &mut dyn Stage) -> Result<Frame, VisionError> {
        self.next_or_timeout()
    }

    fn wait_frame(&mut self, timeout: Duration) -> Result<Option<Frame>, VisionError> {
        self.next_frame(timeout)
    }

    fn is_live(&self) -> bool {
        true
    }

    fn frame_period_s(&self) -> Option<f64> {
        self.cfg.frames.frame_time_s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn temporary_names_are_not_frames() {
        for ok in ["a.png", "frame_001.PNG", "x.tif", "y.TIFF", "a.b.png"] {
            assert!(is_frame_file(ok), "{ok}");
        }
        for no in [
            ".a.png",
            "a.png.tmp",
            "a.png.part",
            "a.png~",
            "a.json",
            "png",
            "a.jpg",
            "a",
        ] {
            assert!(!is_frame_file(no), "{no}");
        }
        assert_eq!(
            sidecar_path(Path::new("/d/f_01.png")),
            Path::new("/d/f_01.json")
        );
    }

    #[test]
    fn settings_are_validated_with_their_names() {
        let bad = FolderConfig {
            settle_s: -1.0,
            ..Default::default()
        };
        assert!(bad.validate().unwrap_err().to_string().contains("settle_s"));
        let e = FolderSource::open(Path::new("/nonexistent/frames"), FolderConfig::default())
            .unwrap_err();
        assert!(e.to_string().contains("does not exist"), "{e}");
    }
}
