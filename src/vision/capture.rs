//! The `capture` frame source (cargo feature `opencv`): frames from OpenCV's `VideoCapture` — a
//! frame grabber (device index), a video file or a network stream (URL) — as grey [`Frame`]s
//! with the configured µm/px calibration.
//!
//! Invariants:
//! * A reader thread owns the `VideoCapture` and hands converted frames over through a bounded
//!   queue, so waiting has a timeout and polling never blocks. A video file is read completely and
//!   in order (the reader waits while the queue is full, then `EndOfStream`); a live device or
//!   stream keeps only the newest `queue_frames` frames (the oldest are dropped and counted), so a
//!   slow consumer is never handed stale images.
//! * Grey levels: 8-bit images are divided by 255, 16-bit by 65535; colour (BGR/BGRA) is converted
//!   to luminance by OpenCV (`COLOR_BGR2GRAY`, 0.299 R + 0.587 G + 0.114 B), which leaves a
//!   grey image stored as colour unchanged.
//! * Time stamps: in a video file frame k's line 0 is at `t_offset_s + k · period` (period =
//!   `frame_time_s`, else 1 / the file's frame rate); live frames are stamped with the wall clock
//!   (seconds since the Unix epoch) when the frame was read, taken as the end of the scan.
//! * Dropping the source stops and joins the reader thread.

use super::folder::unix_s;
use super::source::LiveConfig;
use super::{check_positive, Frame, FrameSource, VisionError};
use crate::plant::Stage;
use opencv::core::{Mat, MatTraitConst, Vector, CV_16U, CV_8U};
use opencv::prelude::{MatTraitConstManual, VideoCaptureTrait, VideoCaptureTraitConst};
use opencv::{imgproc, videoio};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant, SystemTime};

/// What `VideoCapture` opens.
#[derive(Debug, Clone, PartialEq)]
pub enum CaptureTarget {
    /// A frame grabber / camera by index (`/dev/videoN` with V4L2).
    Device(i32),
    /// A video file; read once, in order, then `EndOfStream`.
    File(PathBuf),
    /// A network stream (`rtsp://…`, `http://…`) or any other OpenCV/GStreamer source string.
    Url(String),
}

impl std::fmt::Display for CaptureTarget {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CaptureTarget::Device(i) => write!(f, "capture device {i}"),
            CaptureTarget::File(p) => write!(f, "capture file {}", p.display()),
            CaptureTarget::Url(u) => write!(f, "capture stream {u}"),
        }
    }
}

/// Settings of a [`CaptureSource`] (also the `[microscope]` keys of `source = "capture"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct CaptureConfig {
    /// Calibration, line timing and timeout (the keys common to live sources).
    #[serde(flatten)]
    pub frames: LiveConfig,
    /// OpenCV back end: `any`, `ffmpeg`, `gstreamer` or `v4l2`.
    pub api: String,
    /// Frames kept for a consumer that is behind (1 … 64).
    pub queue_frames: usize,
}

impl Default for CaptureConfig {
    fn default() -> Self {
        CaptureConfig {
            frames: LiveConfig::default(),
            api: "any".into(),
            queue_frames: 4,
        }
    }
}

impl CaptureConfig {
    pub fn validate(&self) -> Result<(), VisionError> {
        self.frames.validate()?;
        self.api_preference()?;
        if !(1..=64).contains(&self.queue_frames) {
            return Err(VisionError::OutOfRange {
                field: "queue_frames",
                value: self.queue_frames as f64,
                allowed: "1 to 64".into(),
            });
        }
        Ok(())
    }

    fn api_preference(&self) -> Result<i32, VisionError> {
        Ok(match self.api.as_str() {
            "any" => videoio::CAP_ANY,
            "ffmpeg" => videoio::CAP_FFMPEG,
            "gstreamer" => videoio::CAP_GSTREAMER,
            "v4l2" => videoio::CAP_V4L2,
            other => {
                return Err(VisionError::InvalidSetting {
                    field: "api".into(),
                    reason: format!(
                        "`{other}` is unknown (expected any, ffmpeg, gstreamer or v4l2)"
                    ),
                })
            }
        })
    }
}

enum Item {
    Frame(Frame),
    /// This frame could not be used (e.g. another size); later frames may be fine.
    Failed(VisionError),
    /// The capture cannot go on.
    Fatal(VisionError),
    End,
}

#[derive(Default)]
struct Queue {
    items: VecDeque<Item>,
    dropped: usize,
}

struct Shared {
    queue: Mutex<Queue>,
    changed: Condvar,
    stop: AtomicBool,
}

impl Shared {
    fn lock(&self) -> std::sync::MutexGuard<'_, Queue> {
        self.queue.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// Frames from an OpenCV `VideoCapture`; see the module documentation.
pub struct CaptureSource {
    target: CaptureTarget,
    cfg: CaptureConfig,
    shared: Arc<Shared>,
    reader: Option<std::thread::JoinHandle<()>>,
    /// Frame rate the file or device reports [1/s] (0 when unknown).
    fps: f64,
    delivered: usize,
    ended: bool,
}

impl std::fmt::Debug for CaptureSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CaptureSource")
            .field("target", &self.target)
            .field("delivered", &self.delivered)
            .finish()
    }
}

fn cv_failed(target: &CaptureTarget, e: opencv::Error) -> VisionError {
    VisionError::SourceFailed {
        frame_source: target.to_string(),
        reason: format!("opencv: {e}"),
    }
}

/// Opens the capture (in the reader thread: OpenCV objects stay on one thread).
fn open_capture(
    target: &CaptureTarget,
    cfg: &CaptureConfig,
) -> Result<videoio::VideoCapture, VisionError> {
    let api = cfg.api_preference()?;
    let timeout_ms = (cfg.frames.timeout_s * 1000.0).round() as i32;
    let params = Vector::<i32>::from_slice(&[
        videoio::CAP_PROP_OPEN_TIMEOUT_MSEC,
        timeout_ms,
        videoio::CAP_PROP_READ_TIMEOUT_MSEC,
        timeout_ms,
    ]);
    let cap = match target {
        CaptureTarget::Device(i) => videoio::VideoCapture::new(*i, api),
        CaptureTarget::File(p) => {
            if !p.is_file() {
                return Err(VisionError::SourceFailed {
                    frame_source: target.to_string(),
                    reason: "no such file".into(),
                });
            }
            videoio::VideoCapture::from_file(p.as_os_str(), api)
        }
        CaptureTarget::Url(u) => videoio::VideoCapture::from_file_with_params(u, api, &params),
    }
    .map_err(|e| cv_failed(target, e))?;
    if !cap.is_opened().map_err(|e| cv_failed(target, e))? {
        return Err(VisionError::SourceFailed {
            frame_source: target.to_string(),
            reason: format!(
                "OpenCV could not open it (api `{}`: missing device, unsupported codec or \
                 unreachable stream)",
                cfg.api
            ),
        });
    }
    Ok(cap)
}

/// Grey levels 0..1 of an 8- or 16-bit image with 1, 3 (BGR) or 4 (BGRA) channels.
pub fn mat_to_grey(mat: &Mat) -> Result<(usize, usize, Vec<f32>), opencv::Error> {
    let grey = match mat.channels() {
        1 => mat.try_clone()?,
        n => {
            let code = if n == 4 {
                imgproc::COLOR_BGRA2GRAY
            } else {
                imgproc::COLOR_BGR2GRAY
            };
            let mut g = Mat::default();
            imgproc::cvt_color_def(mat, &mut g, code)?;
            g
        }
    };
    let grey = if grey.is_continuous() {
        grey
    } else {
        grey.try_clone()?
    };
    let (w, h) = (grey.cols() as usize, grey.rows() as usize);
    let pixels = match grey.depth() {
        CV_8U => grey
            .data_typed::<u8>()?
            .iter()
            .map(|&v| v as f32 / 255.0)
            .collect(),
        CV_16U => grey
            .data_typed::<u16>()?
            .iter()
            .map(|&v| v as f32 / 65535.0)
            .collect(),
        d => {
            return Err(opencv::Error::new(
                opencv::core::StsUnsupportedFormat,
                format!("image depth {d} (only 8- and 16-bit unsigned images are frames)"),
            ))
        }
    };
    Ok((w, h, pixels))
}

/// The reader thread: reads, converts and queues frames until the end, an error or `stop`.
fn read_loop(
    mut cap: videoio::VideoCapture,
    target: CaptureTarget,
    cfg: CaptureConfig,
    period_s: Option<f64>,
    shared: Arc<Shared>,
) {
    let is_file = matches!(target, CaptureTarget::File(_));
    let origin = Path::new("");
    let name = target.to_string();
    let mut size_px = cfg.frames.expected_size_px;
    let mut mat = Mat::default();
    let mut k = 0usize;
    while !shared.stop.load(Ordering::Relaxed) {
        let item = match cap.read(&mut mat) {
            Ok(true) => {
                let read_at = SystemTime::now();
                mat_to_grey(&mat)
                    .map_err(|e| cv_failed(&target, e))
                    .and_then(|(w, h, px)| {
                        let lp = cfg.frames.line_period_s(h);
                        let t0 = match (is_file, period_s) {
                            (true, Some(p)) => k as f64 * p,
                            (true, None) => 0.0,
                            (false, _) => unix_s(read_at) - h as f64 * lp,
                        };
                        cfg.frames
                            .frame(w, h, px, t0, lp, &mut size_px, origin)
                            .map_err(|e| VisionError::SourceFailed {
                                frame_source: format!("{name}, frame {k}"),
                                reason: e.to_string(),
                            })
                    })
                    .map_or_else(Item::Failed, Item::Frame)
            }
            Ok(false) if is_file => Item::End,
            Ok(false) => Item::Fatal(VisionError::SourceFailed {
                frame_source: name.clone(),
                reason: "stopped delivering frames (device unplugged or stream ended)".into(),
            }),
            Err(e) => Item::Fatal(cv_failed(&target, e)),
        };
        k += 1;
        let last = matches!(item, Item::Fatal(_) | Item::End);
        let mut q = shared.lock();
        if is_file {
            while q.items.len() >= cfg.queue_frames && !shared.stop.load(Ordering::Relaxed) {
                q = shared
                    .changed
                    .wait_timeout(q, Duration::from_millis(100))
                    .unwrap_or_else(|p| p.into_inner())
                    .0;
            }
        } else if q.items.len() >= cfg.queue_frames {
            q.items.pop_front();
            q.dropped += 1;
        }
        q.items.push_back(item);
        drop(q);
        shared.changed.notify_all();
        if last {
            break;
        }
    }
}

impl CaptureSource {
    /// Opens `target` and starts reading; fails when OpenCV cannot open it.
    pub fn open(target: CaptureTarget, cfg: CaptureConfig) -> Result<CaptureSource, VisionError> {
        cfg.validate()?;
        let shared = Arc::new(Shared {
            queue: Mutex::new(Queue::default()),
            changed: Condvar::new(),
            stop: AtomicBool::new(false),
        });
        let (tx, rx) = std::sync::mpsc::channel();
        let reader = {
            let name = target.to_string();
            let (target, cfg, shared) = (target.clone(), cfg.clone(), shared.clone());
            std::thread::Builder::new()
                .name("nanompc-capture".into())
                .spawn(move || {
                    let cap = match open_capture(&target, &cfg) {
                        Ok(c) => c,
                        Err(e) => {
                            let _ = tx.send(Err(e));
                            return;
                        }
                    };
                    let fps = cap.get(videoio::CAP_PROP_FPS).unwrap_or(0.0);
                    let fps = if fps.is_finite() && fps > 0.0 {
                        fps
                    } else {
                        0.0
                    };
                    let period_s = cfg.frames.frame_time_s.or((fps > 0.0).then(|| 1.0 / fps));
                    if tx.send(Ok(fps)).is_ok() {
                        read_loop(cap, target, cfg, period_s, shared);
                    }
                })
                .map_err(|e| VisionError::SourceFailed {
                    frame_source: name,
                    reason: format!("cannot start the reader thread: {e}"),
                })?
        };
        let fps = match rx.recv() {
            Ok(r) => r,
            Err(_) => Err(VisionError::SourceFailed {
                frame_source: target.to_string(),
                reason: "the reader thread ended while opening".into(),
            }),
        };
        let fps = match fps {
            Ok(f) => f,
            Err(e) => {
                let _ = reader.join();
                return Err(e);
            }
        };
        if matches!(target, CaptureTarget::File(_))
            && cfg.frames.frame_time_s.is_none()
            && fps == 0.0
        {
            tracing::warn!(
                "{target}: no frame rate in the file and no `frame_time_s`; all frames get t = 0"
            );
        }
        Ok(CaptureSource {
            target,
            cfg,
            shared,
            reader: Some(reader),
            fps,
            delivered: 0,
            ended: false,
        })
    }

    pub fn target(&self) -> &CaptureTarget {
        &self.target
    }
    /// Frame rate reported by OpenCV [1/s] (0 when unknown).
    pub fn reported_fps(&self) -> f64 {
        self.fps
    }
    /// Frames delivered so far.
    pub fn delivered(&self) -> usize {
        self.delivered
    }
    /// Live frames dropped because the consumer was `queue_frames` behind.
    pub fn dropped(&self) -> usize {
        self.shared.lock().dropped
    }

    /// Waits at most `timeout` for the next frame; `Ok(None)`: none yet.
    pub fn next_frame(&mut self, timeout: Duration) -> Result<Option<Frame>, VisionError> {
        if self.ended {
            return Err(self.end_error());
        }
        let deadline = Instant::now() + timeout;
        let mut q = self.shared.lock();
        loop {
            if let Some(item) = q.items.pop_front() {
                drop(q);
                self.shared.changed.notify_all();
                return match item {
                    Item::Frame(f) => {
                        self.delivered += 1;
                        Ok(Some(f))
                    }
                    Item::Failed(e) => Err(e),
                    Item::Fatal(e) => {
                        self.ended = true;
                        Err(e)
                    }
                    Item::End => {
                        self.ended = true;
                        Err(self.end_error())
                    }
                };
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            q = self
                .shared
                .changed
                .wait_timeout(q, deadline - now)
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
    }

    fn end_error(&self) -> VisionError {
        VisionError::EndOfStream {
            frame_source: self.target.to_string(),
            frames: self.delivered,
        }
    }
}

impl Drop for CaptureSource {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        self.shared.changed.notify_all();
        if let Some(r) = self.reader.take() {
            let _ = r.join();
        }
    }
}

impl FrameSource for CaptureSource {
    /// Waits up to `timeout_s` for the next frame; the stage is not touched.
    fn acquire(&mut self, _stage: &mut dyn Stage) -> Result<Frame, VisionError> {
        let timeout = Duration::from_secs_f64(self.cfg.frames.timeout_s);
        self.next_frame(timeout)?
            .ok_or_else(|| VisionError::FrameTimeout {
                frame_source: self.target.to_string(),
                waited_s: timeout.as_secs_f64(),
                detail: format!("{} frames so far", self.delivered),
            })
    }

    fn wait_frame(&mut self, timeout: Duration) -> Result<Option<Frame>, VisionError> {
        self.next_frame(timeout)
    }

    fn is_live(&self) -> bool {
        true
    }

    fn frame_period_s(&self) -> Option<f64> {
        self.cfg
            .frames
            .frame_time_s
            .or((self.fps > 0.0).then(|| 1.0 / self.fps))
    }
}

/// Writes frames (all of one size) as an 8-bit grey video with `VideoWriter`, codec `fourcc`
/// (e.g. `*b"FFV1"`), at `fps` frames per second; `Ok(false)` when OpenCV has no such codec here.
/// Used by tests and to turn recorded frames into a video for the `capture` source.
pub fn write_video(
    path: &Path,
    fourcc: [u8; 4],
    fps: f64,
    frames: &[Frame],
) -> Result<bool, VisionError> {
    check_positive("fps", fps, 1.0e4, " 1/s")?;
    let werr = |e: opencv::Error| VisionError::Write {
        path: path.display().to_string(),
        reason: format!("opencv: {e}"),
    };
    let Some(first) = frames.first() else {
        return Err(VisionError::Write {
            path: path.display().to_string(),
            reason: "no frames to write".into(),
        });
    };
    let (w, h) = (first.width(), first.height());
    let code = videoio::VideoWriter::fourcc(
        fourcc[0] as char,
        fourcc[1] as char,
        fourcc[2] as char,
        fourcc[3] as char,
    )
    .map_err(werr)?;
    let size = opencv::core::Size::new(w as i32, h as i32);
    let mut writer = match videoio::VideoWriter::new(path.as_os_str(), code, fps, size, false) {
        Ok(wr) => wr,
        Err(_) => return Ok(false),
    };
    use opencv::prelude::{VideoWriterTrait, VideoWriterTraitConst};
    if !writer.is_opened().map_err(werr)? {
        return Ok(false);
    }
    for (k, f) in frames.iter().enumerate() {
        if (f.width(), f.height()) != (w, h) {
            return Err(VisionError::WrongFrameSize {
                path: format!("{} (frame {k})", path.display()),
                expected_w: w,
                expected_h: h,
                found_w: f.width(),
                found_h: f.height(),
            });
        }
        let data: Vec<u8> = f
            .pixels()
            .iter()
            .map(|&v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
            .collect();
        let mat = Mat::new_rows_cols_with_data(h as i32, w as i32, &data).map_err(werr)?;
        writer.write(&mat).map_err(werr)?;
    }
    writer.release().map_err(werr)?;
    Ok(true)
}
