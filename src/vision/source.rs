//! Where frames come from: the [`FrameSource`] trait that the trial loop is written against, the
//! replay of recorded frames from a folder (PNG/TIFF, 8 or 16 bit, timestamps in a sidecar file),
//! a recorder that writes such folders, so real recordings and simulated runs are localized
//! by the same code, and [`frame_source_from_toml`] for the platform file's `[microscope]` table.
//!
//! Two kinds of sources, one trait: *on-demand* sources (the simulated SEM, a replay) make a frame
//! when asked, on the stage clock; *live* sources ([`FrameSource::is_live`]: a watched folder, a
//! video capture) receive frames on their own in wall-clock time and never touch the stage. Every
//! frame carries its acquisition time (`t_start_s` of line 0) and line period, so a consumer
//! never has to guess when a frame was taken.
//!
//! Folder layout: image files plus an index, either `frames.csv` (header with columns `file`,
//! `t_s` and optionally `line_period_s`; comma-separated, no quoting, `#` comments) or
//! `frames.json` (an array of `{"file": …, "t_s": …, "line_period_s": …}`). `file` is relative
//! to the folder; `t_s` is the acquisition time of line 0.

use super::folder::{FolderConfig, FolderSource};
use super::frame::{BitDepth, Frame};
use super::{check_positive, check_range, VisionError};
use crate::plant::Stage;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// A source of SEM frames.
pub trait FrameSource {
    /// Returns the next frame. A simulated microscope scans it while advancing `stage` through
    /// the scan (the stage clock ends at the end of the frame); a replay returns the next
    /// recorded frame; a live source waits for it up to its configured timeout
    /// ([`VisionError::FrameTimeout`] after that) and ignores the stage.
    fn acquire(&mut self, stage: &mut dyn Stage) -> Result<Frame, VisionError>;
    /// Waits at most `timeout` for the next frame without a stage: `Ok(None)` means "no new
    /// frame yet" (not an error); `Duration::ZERO` polls without blocking. Live sources and
    /// replays implement it; the default (sources that need a stage to scan) is
    /// [`VisionError::OnDemandSource`].
    fn wait_frame(&mut self, timeout: Duration) -> Result<Option<Frame>, VisionError> {
        let _ = timeout;
        Err(VisionError::OnDemandSource)
    }
    /// [`FrameSource::wait_frame`] without blocking.
    fn poll_frame(&mut self) -> Result<Option<Frame>, VisionError> {
        self.wait_frame(Duration::ZERO)
    }
    /// Whether frames arrive on their own in wall-clock time (folder, capture) rather than
    /// being made on demand on the stage clock (simulated SEM, replay).
    fn is_live(&self) -> bool {
        false
    }
    /// Nominal time between frames [s], when known.
    fn frame_period_s(&self) -> Option<f64> {
        None
    }
}

/// Settings common to live sources (folder, capture): calibration, line timing, timeout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LiveConfig {
    /// Pixel size [µm/px] (the microscope's calibration; required in a platform file).
    pub scale_um_per_px: f64,
    /// World position [µm] of the centre of pixel (0, 0).
    pub origin_um: [f64; 2],
    /// Scan time of one frame [s]: lines are spread evenly over it (line period = frame time /
    /// height) and it is the nominal frame period. `None`: unknown (instantaneous frames).
    pub frame_time_s: Option<f64>,
    /// Line period [s], instead of `frame_time_s` (a folder sidecar's value wins over both).
    pub line_period_s: Option<f64>,
    /// Required frame size [width, height] px; when `None`, the first frame sets it.
    pub expected_size_px: Option<[usize; 2]>,
    /// Added to every time stamp [s] (e.g. minus the Unix time of the run clock's zero).
    pub t_offset_s: f64,
    /// How long `acquire` waits for a new frame before `FrameTimeout` [s].
    pub timeout_s: f64,
}

impl Default for LiveConfig {
    fn default() -> Self {
        LiveConfig {
            scale_um_per_px: 1.0,
            origin_um: [0.0, 0.0],
            frame_time_s: None,
            line_period_s: None,
            expected_size_px: None,
            t_offset_s: 0.0,
            timeout_s: 5.0,
        }
    }
}

impl LiveConfig {
    pub fn validate(&self) -> Result<(), VisionError> {
        check_positive("scale_um_per_px", self.scale_um_per_px, 1.0e4, " µm/px")?;
        check_range("origin_x_um", self.origin_um[0], -1.0e9, 1.0e9, " µm")?;
        check_range("origin_y_um", self.origin_um[1], -1.0e9, 1.0e9, " µm")?;
        if let Some(t) = self.frame_time_s {
            check_positive("frame_time_s", t, 1.0e4, " s")?;
        }
        if let Some(lp) = self.line_period_s {
            check_range("line_period_s", lp, 0.0, 1.0e3, " s")?;
        }
        if self.frame_time_s.is_some() && self.line_period_s.is_some() {
            return Err(VisionError::InvalidSetting {
                field: "line_period_s".into(),
                reason: "give either `frame_time_s` or `line_period_s`, not both".into(),
            });
        }
        check_range("t_offset_s", self.t_offset_s, -1.0e12, 1.0e12, " s")?;
        check_positive("timeout_s", self.timeout_s, 1.0e5, " s")?;
        Ok(())
    }

    /// Line period [s] of a frame of `height_px` lines: `line_period_s`, else
    /// `frame_time_s / height`, else 0.
    pub fn line_period_s(&self, height_px: usize) -> f64 {
        match (self.line_period_s, self.frame_time_s) {
            (Some(lp), _) => lp,
            (None, Some(t)) => t / height_px as f64,
            (None, None) => 0.0,
        }
    }

    /// A calibrated frame whose line 0 was acquired at `t_line0_s + t_offset_s`; checks its size
    /// against `size_px` (set by the first frame when unset).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn frame(
        &self,
        width: usize,
        height: usize,
        pixels: Vec<f32>,
        t_line0_s: f64,
        line_period_s: f64,
        size_px: &mut Option<[usize; 2]>,
        origin: &Path,
    ) -> Result<Frame, VisionError> {
        match *size_px {
            Some([w, h]) if (w, h) != (width, height) => {
                return Err(VisionError::WrongFrameSize {
                    path: origin.display().to_string(),
                    expected_w: w,
                    expected_h: h,
                    found_w: width,
                    found_h: height,
                })
            }
            Some(_) => {}
            None => *size_px = Some([width, height]),
        }
        Frame::new(
            width,
            height,
            pixels,
            self.scale_um_per_px,
            self.origin_um,
            t_line0_s + self.t_offset_s,
            line_period_s,
        )
        .map_err(|e| VisionError::UnreadableFrame {
            path: origin.display().to_string(),
            reason: e.to_string(),
        })
    }
}

/// How recorded frames are interpreted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReplayConfig {
    /// Pixel size [µm/px].
    pub scale_um_per_px: f64,
    /// World position [µm] of the centre of pixel (0, 0).
    pub origin_um: [f64; 2],
    /// Line period [s] for entries without one in the index (0 = instantaneous frames).
    pub line_period_s: f64,
    /// Required frame size [width, height] px; when `None`, the first frame sets it.
    pub expected_size_px: Option<[usize; 2]>,
    /// Advance the stage clock to the end of each returned frame (when it is behind).
    pub advance_stage: bool,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        ReplayConfig {
            scale_um_per_px: 1.0,
            origin_um: [0.0, 0.0],
            line_period_s: 0.0,
            expected_size_px: None,
            advance_stage: false,
        }
    }
}

/// One index entry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReplayEntry {
    pub file: String,
    pub t_s: f64,
    #[serde(default)]
    pub line_period_s: Option<f64>,
}

/// Recorded frames replayed in index order.
#[derive(Debug, Clone)]
pub struct ReplayFolder {
    dir: PathBuf,
    entries: Vec<ReplayEntry>,
    config: ReplayConfig,
    next: usize,
    size_px: Option<[usize; 2]>,
}

impl ReplayFolder {
    /// Reads the index (`frames.csv`, else `frames.json`) of `dir` and checks that every listed
    /// file exists. Images are decoded when acquired.
    pub fn open(dir: &Path, config: ReplayConfig) -> Result<ReplayFolder, VisionError> {
        check_positive("scale_um_per_px", config.scale_um_per_px, 1.0e4, " µm/px")?;
        check_range("line_period_s", config.line_period_s, 0.0, 1.0e4, " s")?;
        let csv = dir.join("frames.csv");
        let json = dir.join("frames.json");
        let entries = if csv.is_file() {
            parse_csv(&csv)?
        } else if json.is_file() {
            let text = std::fs::read_to_string(&json).map_err(|e| VisionError::Sidecar {
                path: json.display().to_string(),
                line: 0,
                reason: e.to_string(),
            })?;
            serde_json::from_str::<Vec<ReplayEntry>>(&text).map_err(|e| VisionError::Sidecar {
                path: json.display().to_string(),
                line: e.line(),
                reason: e.to_string(),
            })?
        } else {
            return Err(VisionError::Sidecar {
                path: dir.display().to_string(),
                line: 0,
                reason: "no frames.csv or frames.json in the folder".into(),
            });
        };
        let index = if csv.is_file() { csv } else { json };
        for (k, e) in entries.iter().enumerate() {
            let bad = |reason: String| VisionError::Sidecar {
                path: index.display().to_string(),
                line: k + 2,
                reason,
            };
            if !e.t_s.is_finite() {
                return Err(bad(format!("t_s = {} is not finite", e.t_s)));
            }
            if let Some(lp) = e.line_period_s {
                if !lp.is_finite() || lp < 0.0 {
                    return Err(bad(format!("line_period_s = {lp} must be ≥ 0")));
                }
            }
            if !dir.join(&e.file).is_file() {
                return Err(VisionError::UnreadableFrame {
                    path: dir.join(&e.file).display().to_string(),
                    reason: "listed in the index but not found".into(),
                });
            }
        }
        let size_px = config.expected_size_px;
        Ok(ReplayFolder {
            dir: dir.to_path_buf(),
            entries,
            config,
            next: 0,
            size_px,
        })
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
    pub fn entries(&self) -> &[ReplayEntry] {
        &self.entries
    }
    /// Frames returned so far.
    pub fn position(&self) -> usize {
        self.next
    }
    /// Starts again at the first frame.
    pub fn rewind(&mut self) {
        self.next = 0;
    }

    /// Loads the next frame without touching any stage.
    pub fn next_frame(&mut self) -> Result<Frame, VisionError> {
        let e = self
            .entries
            .get(self.next)
            .ok_or(VisionError::EndOfReplay(self.entries.len()))?;
        let path = self.dir.join(&e.file);
        let lp = e.line_period_s.unwrap_or(self.config.line_period_s);
        let frame = Frame::load(
            &path,
            self.config.scale_um_per_px,
            self.config.origin_um,
            e.t_s,
            lp,
        )?;
        match self.size_px {
            Some([w, h]) if (w, h) != (frame.width(), frame.height()) => {
                return Err(VisionError::WrongFrameSize {
                    path: path.display().to_string(),
                    expected_w: w,
                    expected_h: h,
                    found_w: frame.width(),
                    found_h: frame.height(),
                })
            }
            Some(_) => {}
            None => self.size_px = Some([frame.width(), frame.height()]),
        }
        self.next += 1;
        Ok(frame)
    }
}

impl FrameSource for ReplayFolder {
    fn acquire(&mut self, stage: &mut dyn Stage) -> Result<Frame, VisionError> {
        let frame = self.next_frame()?;
        if self.config.advance_stage {
            let dt = frame.t_start_s() + frame.duration_s() - stage.time_s();
            if dt > 0.0 {
                stage.advance(dt)?;
            }
        }
        Ok(frame)
    }

    /// The next recorded frame at once; after the last one `EndOfReplay`.
    fn wait_frame(&mut self, _timeout: Duration) -> Result<Option<Frame>, VisionError> {
        self.next_frame().map(Some)
    }

    fn frame_period_s(&self) -> Option<f64> {
        let n = self.entries.len();
        (n >= 2).then(|| (self.entries[n - 1].t_s - self.entries[0].t_s) / (n - 1) as f64)
    }
}

fn parse_csv(path: &Path) -> Result<Vec<ReplayEntry>, VisionError> {
    let text = std::fs::read_to_string(path).map_err(|e| VisionError::Sidecar {
        path: path.display().to_string(),
        line: 0,
        reason: e.to_string(),
    })?;
    let err = |line: usize, reason: String| VisionError::Sidecar {
        path: path.display().to_string(),
        line,
        reason,
    };
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(k, l)| (k + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'));
    let (hline, header) = lines
        .next()
        .ok_or_else(|| err(1, "empty index (expected a header `file,t_s`)".into()))?;
    let cols: Vec<&str> = header.split(',').map(str::trim).collect();
    let find = |name: &str| cols.iter().position(|c| *c == name);
    let (Some(ci_file), Some(ci_t)) = (find("file"), find("t_s")) else {
        return Err(err(
            hline,
            format!("header `{header}` lacks the columns `file` and `t_s`"),
        ));
    };
    let ci_lp = find("line_period_s");
    let mut out = Vec::new();
    for (ln, l) in lines {
        let f: Vec<&str> = l.split(',').map(str::trim).collect();
        if f.len() != cols.len() {
            return Err(err(
                ln,
                format!("{} fields, header has {}", f.len(), cols.len()),
            ));
        }
        let num = |i: usize, name: &str| {
            f[i].parse::<f64>()
                .map_err(|_| err(ln, format!("{name} = `{}` is not a number", f[i])))
        };
        out.push(ReplayEntry {
            file: f[ci_file].to_string(),
            t_s: num(ci_t, "t_s")?,
            line_period_s: match ci_lp {
                Some(i) if !f[i].is_empty() => Some(num(i, "line_period_s")?),
                _ => None,
            },
        });
    }
    Ok(out)
}

/// Writes frames as PNG files plus a `frames.csv` index that [`ReplayFolder`] reads back.
#[derive(Debug)]
pub struct FrameRecorder {
    dir: PathBuf,
    depth: BitDepth,
    count: usize,
}

impl FrameRecorder {
    /// Creates `dir` (and parents) and a fresh `frames.csv` index.
    pub fn create(dir: &Path, depth: BitDepth) -> Result<FrameRecorder, VisionError> {
        let werr = |p: &Path, e: std::io::Error| VisionError::Write {
            path: p.display().to_string(),
            reason: e.to_string(),
        };
        std::fs::create_dir_all(dir).map_err(|e| werr(dir, e))?;
        let index = dir.join("frames.csv");
        std::fs::write(&index, "file,t_s,line_period_s\n").map_err(|e| werr(&index, e))?;
        Ok(FrameRecorder {
            dir: dir.to_path_buf(),
            depth,
            count: 0,
        })
    }

    /// Saves `frame` as `frame_NNNNNN.png` and appends it to the index; returns the file path.
    pub fn record(&mut self, frame: &Frame) -> Result<PathBuf, VisionError> {
        let name = format!("frame_{:06}.png", self.count);
        let path = self.dir.join(&name);
        frame.save_png(&path, self.depth)?;
        let index = self.dir.join("frames.csv");
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(&index)
            .and_then(|mut f| {
                writeln!(
                    f,
                    "{name},{:?},{:?}",
                    frame.t_start_s(),
                    frame.line_period_s()
                )?;
                Ok(f)
            })
            .map_err(|e| VisionError::Write {
                path: index.display().to_string(),
                reason: e.to_string(),
            })?;
        f.flush().map_err(|e| VisionError::Write {
            path: index.display().to_string(),
            reason: e.to_string(),
        })?;
        self.count += 1;
        Ok(path)
    }

    pub fn frames_recorded(&self) -> usize {
        self.count
    }
}

/// Keys of the `[microscope]` table that belong to the platform loader (the localizer's set-up),
/// not to a frame source: [`frame_source_from_toml`] accepts them whatever the source.
pub const MICROSCOPE_COMMON_KEYS: &[&str] = &[
    "source",
    "template",
    "template_anchor_px",
    "template_size_px",
    "localizer",
];

fn setting(field: &str, reason: impl Into<String>) -> VisionError {
    VisionError::InvalidSetting {
        field: field.into(),
        reason: reason.into(),
    }
}

/// Settings of type `T` from a map whose keys must be `T`'s fields (those of `T::default()`
/// serialized, so flattened parts count) or `also`; `context` names the table (or function) in
/// errors: `context.key`.
pub fn settings_from_map<T>(
    map: serde_json::Map<String, serde_json::Value>,
    context: &str,
    also: &[&str],
) -> Result<T, VisionError>
where
    T: Serialize + serde::de::DeserializeOwned + Default,
{
    let fields: Vec<String> = match serde_json::to_value(T::default()) {
        Ok(serde_json::Value::Object(m)) => m.keys().cloned().collect(),
        _ => Vec::new(),
    };
    for key in map.keys() {
        if !fields.contains(key) && !also.contains(&key.as_str()) {
            let mut allowed: Vec<&str> = also.to_vec();
            allowed.extend(fields.iter().map(String::as_str));
            return Err(setting(
                &format!("{context}.{key}"),
                format!("unknown key; allowed: {}", allowed.join(", ")),
            ));
        }
    }
    let mut map = map;
    map.retain(|k, _| fields.contains(k));
    serde_json::from_value(serde_json::Value::Object(map))
        .map_err(|e| setting(context, e.to_string()))
}

/// A path key of the table, relative to `base_dir` unless absolute.
fn path_key(
    map: &serde_json::Map<String, serde_json::Value>,
    key: &str,
    base_dir: &Path,
) -> Result<Option<PathBuf>, VisionError> {
    match map.get(key) {
        None => Ok(None),
        Some(serde_json::Value::String(p)) => Ok(Some(base_dir.join(p))),
        Some(v) => Err(setting(
            &format!("microscope.{key}"),
            format!("must be a path string, found {v}"),
        )),
    }
}

/// The frame source named by a platform file's `[microscope]` table (`source = "folder"`,
/// `"replay"` or `"capture"`; `"sim"` is built by the platform loader). Relative paths are
/// relative to `base_dir` (the platform file's folder). Keys besides the source's settings and
/// [`MICROSCOPE_COMMON_KEYS`] are refused, naming the key and the allowed ones; live sources need
/// `scale_um_per_px` (a silent 1 µm/px would be wrong on any real microscope).
pub fn frame_source_from_toml(
    table: &toml::Table,
    base_dir: &Path,
) -> Result<Box<dyn FrameSource + Send>, VisionError> {
    let kind = match table.get("source") {
        Some(toml::Value::String(s)) => s.clone(),
        Some(v) => {
            return Err(setting(
                "microscope.source",
                format!("must be a string, found {v}"),
            ))
        }
        None => {
            return Err(setting(
                "microscope.source",
                "missing (one of sim, replay, folder, capture)",
            ))
        }
    };
    let mut map = match serde_json::to_value(table) {
        Ok(serde_json::Value::Object(m)) => m,
        _ => return Err(setting("microscope", "not representable as settings")),
    };
    map.retain(|k, _| !MICROSCOPE_COMMON_KEYS.contains(&k.as_str()));
    let context = "microscope";
    let need = |key: &str| {
        setting(
            &format!("microscope.{key}"),
            format!("required for source = \"{kind}\""),
        )
    };
    match kind.as_str() {
        "folder" => {
            let dir = path_key(&map, "path", base_dir)?.ok_or_else(|| need("path"))?;
            if !map.contains_key("scale_um_per_px") {
                return Err(need("scale_um_per_px"));
            }
            let cfg: FolderConfig = settings_from_map(map, context, &["path"])?;
            Ok(Box::new(FolderSource::open(&dir, cfg)?))
        }
        "replay" => {
            let dir = path_key(&map, "path", base_dir)?.ok_or_else(|| need("path"))?;
            let cfg: ReplayConfig = settings_from_map(map, context, &["path"])?;
            Ok(Box::new(ReplayFolder::open(&dir, cfg)?))
        }
        "capture" => {
            if !map.contains_key("scale_um_per_px") {
                return Err(need("scale_um_per_px"));
            }
            capture_from_map(map, base_dir, context)
        }
        "sim" => Err(setting(
            "microscope.source",
            "`sim` is built by the platform loader from the simulated SEM's settings, not here",
        )),
        other => Err(setting(
            "microscope.source",
            format!("`{other}` is unknown (expected sim, replay, folder or capture)"),
        )),
    }
}

#[cfg(feature = "opencv")]
fn capture_from_map(
    map: serde_json::Map<String, serde_json::Value>,
    base_dir: &Path,
    context: &str,
) -> Result<Box<dyn FrameSource + Send>, VisionError> {
    use super::capture::{CaptureConfig, CaptureSource, CaptureTarget};
    let file = path_key(&map, "path", base_dir)?;
    let device = match map.get("device") {
        None => None,
        Some(v) => Some(
            v.as_u64()
                .filter(|d| *d <= i32::MAX as u64)
                .ok_or_else(|| {
                    setting(
                        "microscope.device",
                        format!("must be a device index ≥ 0, found {v}"),
                    )
                })? as i32,
        ),
    };
    let url = match map.get("url") {
        None => None,
        Some(serde_json::Value::String(u)) => Some(u.clone()),
        Some(v) => {
            return Err(setting(
                "microscope.url",
                format!("must be a string, found {v}"),
            ))
        }
    };
    let target = match (file, device, url) {
        (Some(p), None, None) => CaptureTarget::File(p),
        (None, Some(d), None) => CaptureTarget::Device(d),
        (None, None, Some(u)) => CaptureTarget::Url(u),
        _ => {
            return Err(setting(
                "microscope.path",
                "source = \"capture\" needs exactly one of `path` (video file), `device` (index) or `url` (stream)",
            ))
        }
    };
    let cfg: CaptureConfig = settings_from_map(map, context, &["path", "device", "url"])?;
    Ok(Box::new(CaptureSource::open(target, cfg)?))
}

#[cfg(not(feature = "opencv"))]
fn capture_from_map(
    _map: serde_json::Map<String, serde_json::Value>,
    _base_dir: &Path,
    _context: &str,
) -> Result<Box<dyn FrameSource + Send>, VisionError> {
    Err(setting(
        "microscope.source",
        "`capture` needs OpenCV: rebuild with `cargo build --release --features opencv` \
         (needs libopencv-dev clang libclang-dev)",
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(w: usize, h: usize, t: f64, v: f32) -> Frame {
        let px = (0..w * h)
            .map(|i| ((i % 7) as f32 / 7.0 + v).min(1.0))
            .collect();
        Frame::new(w, h, px, 1.0, [0.0; 2], t, 0.001).unwrap()
    }

    #[test]
    fn record_then_replay_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let mut rec = FrameRecorder::create(dir.path(), BitDepth::Sixteen).unwrap();
        for k in 0..3 {
            rec.record(&frame(12, 8, 1.3 * k as f64, 0.1 * k as f32))
                .unwrap();
        }
        let mut rp = ReplayFolder::open(dir.path(), ReplayConfig::default()).unwrap();
        assert_eq!(rp.len(), 3);
        for k in 0..3 {
            let f = rp.next_frame().unwrap();
            assert_eq!(f.t_start_s(), 1.3 * k as f64);
            assert_eq!(f.line_period_s(), 0.001);
            let want = frame(12, 8, 0.0, 0.1 * k as f32);
            for (a, b) in want.pixels().iter().zip(f.pixels()) {
                assert!((a - b).abs() < 1e-4);
            }
        }
        assert!(matches!(rp.next_frame(), Err(VisionError::EndOfReplay(3))));
        rp.rewind();
        assert!(rp.next_frame().is_ok());
    }

    #[test]
    fn json_index_and_wrong_sizes() {
        let dir = tempfile::tempdir().unwrap();
        frame(12, 8, 0.0, 0.0)
            .save_png(&dir.path().join("a.png"), BitDepth::Eight)
            .unwrap();
        frame(10, 8, 0.0, 0.0)
            .save_png(&dir.path().join("b.png"), BitDepth::Eight)
            .unwrap();
        std::fs::write(
            dir.path().join("frames.json"),
            r#"[{"file": "a.png", "t_s": 0.5}, {"file": "b.png", "t_s": 1.8, "line_period_s": 0.01}]"#,
        )
        .unwrap();
        let mut rp = ReplayFolder::open(dir.path(), ReplayConfig::default()).unwrap();
        assert_eq!(rp.next_frame().unwrap().t_start_s(), 0.5);
        let e = rp.next_frame().unwrap_err();
        assert!(
            matches!(e, VisionError::WrongFrameSize { found_w: 10, .. }),
            "{e}"
        );
        let cfg = ReplayConfig {
            expected_size_px: Some([610, 460]),
            ..ReplayConfig::default()
        };
        let mut rp = ReplayFolder::open(dir.path(), cfg).unwrap();
        assert!(rp
            .next_frame()
            .unwrap_err()
            .to_string()
            .contains("expected 610 x 460"));
    }

    #[test]
    fn bad_indexes_are_clear_errors() {
        let dir = tempfile::tempdir().unwrap();
        assert!(ReplayFolder::open(dir.path(), ReplayConfig::default())
            .unwrap_err()
            .to_string()
            .contains("no frames.csv"));
        std::fs::write(dir.path().join("frames.csv"), "name,time\nx.png,0\n").unwrap();
        let e = ReplayFolder::open(dir.path(), ReplayConfig::default()).unwrap_err();
        assert!(e.to_string().contains("lacks the columns"), "{e}");
        std::fs::write(dir.path().join("frames.csv"), "file,t_s\nx.png,zero\n").unwrap();
        let e = ReplayFolder::open(dir.path(), ReplayConfig::default()).unwrap_err();
        assert!(
            e.to_string().contains("line 2") && e.to_string().contains("not a number"),
            "{e}"
        );
        std::fs::write(dir.path().join("frames.csv"), "file,t_s\nmissing.png,0\n").unwrap();
        let e = ReplayFolder::open(dir.path(), ReplayConfig::default()).unwrap_err();
        assert!(matches!(e, VisionError::UnreadableFrame { .. }), "{e}");
        std::fs::write(dir.path().join("bad.png"), b"garbage").unwrap();
        std::fs::write(dir.path().join("frames.csv"), "file,t_s\nbad.png,0\n").unwrap();
        let mut rp = ReplayFolder::open(dir.path(), ReplayConfig::default()).unwrap();
        assert!(matches!(
            rp.next_frame(),
            Err(VisionError::UnreadableFrame { .. })
        ));
    }
}
