//! Microscope feedback adapters: any [`FrameSource`] (the simulated SEM, a replayed or live
//! folder, a capture device) plus the template-matching localizer as the closed loop's
//! [`PositionSensor`] and as the sweeps' [`PositionProbe`]. This is what the paper's controller
//! sees: one position per frame (scan mode 1: every 1.3 s), timestamped with the acquisition
//! time of the tip's image line, with the frame's skew, noise and lost frames.
//!
//! Architecture invariant: the adapters hold a truth handle only when the frame source is a
//! simulation that has to draw the probe; what they return is what the localizer measured in
//! the image.

use crate::axis::Axis;
use crate::characterize::{PositionProbe, ProbeError, ProbeSample};
use crate::device::{Positioner, Truth, TruthHandle, World};
use crate::mpc::{PositionSensor, SensorError, SensorReading};
use crate::plant::{Drive, PlantError, Stage};
use crate::vision::{
    FrameSource, Localizer, LocalizerConfig, Measurement, SceneConfig, Sem, SemConfig, VisionError,
};

/// A frame source that can move to a worker thread.
pub type BoxedFrameSource = Box<dyn FrameSource + Send>;

/// Raster timing of a frame source in the loop's clock.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameTiming {
    /// Time between lines [s].
    pub line_period_s: f64,
    /// Time from line 0 of one frame to line 0 of the next [s].
    pub frame_time_s: f64,
    pub height_px: usize,
}

impl FrameTiming {
    /// The timing of a simulated SEM.
    pub fn of_sem(sem: &Sem) -> FrameTiming {
        FrameTiming {
            line_period_s: sem.line_period_s(),
            frame_time_s: sem.config().effective_frame_time_s(),
            height_px: sem.config().height_px,
        }
    }
}

/// A simulated SEM with the probe template cut from a clean render and the default localizer.
pub fn simulated_sem(cfg: SemConfig, scene: SceneConfig) -> Result<(Sem, Localizer), VisionError> {
    let mut sem = Sem::new(cfg, scene)?;
    let template = sem.probe_template(TEMPLATE_SIZE_PX, TEMPLATE_SIZE_PX)?;
    let localizer = Localizer::new(template, LocalizerConfig::default())?;
    Ok((sem, localizer))
}

/// Side of the square probe template cut from a clean render [px].
pub const TEMPLATE_SIZE_PX: usize = 41;

/// Time from the end of a frame to its measurement reaching the controller (image transfer and
/// matching) [s].
pub const PROCESSING_LATENCY_S: f64 = 0.05;

/// A stage that only replays sampled true positions (interpolated linearly in time): the SEM
/// scans it after the real stage has been sampled line by line by the closed loop.
struct SampledStage<'a> {
    samples: &'a [(f64, [f64; 2])],
    t_s: f64,
}

impl Stage for SampledStage<'_> {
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
        let s = self.samples;
        let i = s.partition_point(|(t, _)| *t <= self.t_s);
        let p = match i {
            0 => s.first()?.1,
            i if i >= s.len() => s.last()?.1,
            i => {
                let (ta, pa) = s[i - 1];
                let (tb, pb) = s[i];
                let w = if tb > ta {
                    (self.t_s - ta) / (tb - ta)
                } else {
                    0.0
                };
                [pa[0] + (pb[0] - pa[0]) * w, pa[1] + (pb[1] - pa[1]) * w]
            }
        };
        Some([p[0], p[1], 0.0])
    }
    fn max_frequency_hz(&self) -> f64 {
        f64::INFINITY
    }
}

/// A frame source and localizer as a closed-loop position sensor, in the loop's clock. Frames
/// follow each other without a gap from t = 0; with a truth handle (a simulated SEM) the true
/// position is sampled every `sample_every_lines` lines (at the events the loop advances to),
/// and at the end of the frame the source scans those samples and the localizer measures the
/// tip. Without truth the source is asked for its next frame at each frame end.
pub struct SemSensor {
    source: BoxedFrameSource,
    truth: Option<TruthHandle>,
    localizer: Localizer,
    line_period_s: f64,
    frame_time_s: f64,
    height: usize,
    sample_every_lines: usize,
    frame_start_s: f64,
    next_line: usize,
    samples: Vec<(f64, [f64; 2])>,
    pending: Option<(f64, SensorReading)>,
    measurements: Vec<Measurement>,
    live: Option<std::sync::Arc<dyn crate::live::LiveSink + Send + Sync>>,
    /// A live source (folder, capture): frames arrive on their own; their clock is mapped to
    /// the loop's by `clock_offset_s`.
    source_is_live: bool,
    /// Loop clock − frame clock [s]: the smallest (arrival time − frame end) seen so far, so a
    /// frame's tip line maps to at most its true age plus the fastest delivery (unsynchronized
    /// clocks: the SEM's and the controller's).
    clock_offset_s: Option<f64>,
}

impl SemSensor {
    /// A sensor on a new simulated SEM with `cfg` and `scene` drawing the probe at the true
    /// position of `truth`; the probe template is cut from a clean render of the scene's probe.
    pub fn simulated(
        cfg: SemConfig,
        scene: SceneConfig,
        sample_every_lines: usize,
        truth: TruthHandle,
    ) -> Result<SemSensor, VisionError> {
        let (sem, localizer) = simulated_sem(cfg, scene)?;
        let timing = FrameTiming::of_sem(&sem);
        Ok(SemSensor::new(
            Box::new(sem),
            localizer,
            timing,
            sample_every_lines,
            Some(truth),
        ))
    }

    /// A sensor on any frame source; `truth` only for a simulated source that draws the probe.
    pub fn new(
        source: BoxedFrameSource,
        localizer: Localizer,
        timing: FrameTiming,
        sample_every_lines: usize,
        truth: Option<TruthHandle>,
    ) -> SemSensor {
        let height = timing.height_px.max(1);
        SemSensor {
            line_period_s: timing.line_period_s,
            frame_time_s: timing.frame_time_s,
            height,
            sample_every_lines: sample_every_lines.clamp(1, height),
            localizer,
            frame_start_s: 0.0,
            next_line: 0,
            samples: Vec::with_capacity(height + 1),
            pending: None,
            measurements: Vec::new(),
            live: None,
            source_is_live: truth.is_none() && source.is_live(),
            clock_offset_s: None,
            source,
            truth,
        }
    }

    /// Localizes `frame` (shown to the live sink), records the measurement with its timestamp
    /// moved by `offset_s` onto the loop's clock, and returns the reading; a frame that cannot
    /// be localized is lost at `unlocalized_t_s`.
    fn read_frame(
        &mut self,
        frame: Result<crate::vision::Frame, VisionError>,
        offset_s: f64,
        unlocalized_t_s: f64,
    ) -> SensorReading {
        let m = frame.and_then(|frame| {
            let m = self.localizer.localize(&frame, None);
            if let Some(sink) = &self.live {
                sink.on_frame(&frame, m.as_ref().ok());
            }
            m
        });
        match m {
            Ok(mut m) => {
                m.t_s += offset_s;
                self.measurements.push(m);
                if m.status.is_valid() {
                    SensorReading::Measured {
                        position_um: [m.x_um, m.y_um],
                        timestamp_s: m.t_s,
                    }
                } else {
                    SensorReading::Lost { timestamp_s: m.t_s }
                }
            }
            Err(e) => {
                tracing::warn!("frame ending at {unlocalized_t_s:.2} s not localized: {e}");
                SensorReading::Lost {
                    timestamp_s: unlocalized_t_s,
                }
            }
        }
    }

    /// A frame from a live source that arrived at loop time `now_s`: its measurement with the
    /// timestamp in the loop's clock (§ latency compensation uses it).
    fn live_frame(&mut self, frame: crate::vision::Frame, now_s: f64) -> SensorReading {
        let frame_end_s = frame.t_start_s() + frame.duration_s();
        let offset = now_s - frame_end_s;
        let offset = *self
            .clock_offset_s
            .insert(self.clock_offset_s.map_or(offset, |o| o.min(offset)));
        self.read_frame(Ok(frame), offset, frame_end_s + offset)
    }

    /// Shows every scanned frame and its measurement to `sink` (live view).
    pub fn set_live(&mut self, sink: std::sync::Arc<dyn crate::live::LiveSink + Send + Sync>) {
        self.live = Some(sink);
    }

    /// Every localization so far (rows of the `localization` table).
    pub fn measurements(&self) -> &[Measurement] {
        &self.measurements
    }

    fn next_sample_s(&self) -> f64 {
        if self.next_line < self.height {
            self.frame_start_s + self.next_line as f64 * self.line_period_s
        } else {
            self.frame_start_s + self.frame_time_s
        }
    }

    fn finish_frame(&mut self) -> SensorReading {
        let mut replay = SampledStage {
            samples: &self.samples,
            t_s: self.frame_start_s,
        };
        let frame = self.source.acquire(&mut replay);
        let end = self.frame_start_s + self.frame_time_s;
        let reading = self.read_frame(frame, 0.0, end);
        self.frame_start_s = end;
        self.next_line = 0;
        self.samples.clear();
        reading
    }
}

impl PositionSensor for SemSensor {
    fn next_event_s(&self) -> f64 {
        if self.source_is_live {
            // Frames arrive on their own; the loop polls at least every 10 ms on a wall clock.
            return f64::INFINITY;
        }
        let publish = self.pending.map_or(f64::INFINITY, |p| p.0);
        self.next_sample_s().min(publish)
    }

    fn poll(&mut self, t: f64) -> Result<Option<SensorReading>, SensorError> {
        const EPS_S: f64 = 1e-9;
        if self.source_is_live {
            // The newest frame that arrived since the last poll (older ones are stale).
            let mut newest = None;
            while let Some(frame) = self
                .source
                .poll_frame()
                .map_err(|e| SensorError::Source(e.to_string()))?
            {
                newest = Some(frame);
            }
            return Ok(newest.map(|f| self.live_frame(f, t)));
        }
        while t >= self.next_sample_s() - EPS_S {
            if self.next_line >= self.height {
                let reading = self.finish_frame();
                self.pending = Some((self.frame_start_s + PROCESSING_LATENCY_S, reading));
                continue;
            }
            if let Some(truth) = &self.truth {
                let p = truth.true_position_um();
                self.samples.push((t, [p[0], p[1]]));
            }
            let last = self.height - 1;
            self.next_line = if self.next_line == last {
                self.height
            } else {
                (self.next_line + self.sample_every_lines).min(last)
            };
        }
        Ok(match self.pending {
            Some((at, reading)) if at <= t + EPS_S => {
                self.pending = None;
                Some(reading)
            }
            _ => None,
        })
    }
}

/// Field of view of a probe's images: world position of pixel (0, 0) and size [µm].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FieldGeometry {
    pub origin_um: [f64; 2],
    pub size_um: [f64; 2],
}

/// A frame source and localizer as a sweep position probe (`source = "sem"`): frames are
/// acquired back to back over the window (a simulated SEM scans while the run's clock
/// advances), one localized position per frame.
pub struct SemProbe {
    source: BoxedFrameSource,
    truth: Option<TruthHandle>,
    localizer: Localizer,
    field: Option<FieldGeometry>,
}

impl SemProbe {
    /// A probe on a new simulated SEM drawing the probe at the true position of `truth`.
    pub fn simulated(
        cfg: SemConfig,
        scene: SceneConfig,
        truth: TruthHandle,
    ) -> Result<SemProbe, VisionError> {
        let (sem, localizer) = simulated_sem(cfg, scene)?;
        let c = sem.config();
        let field = FieldGeometry {
            origin_um: c.origin_um(),
            size_um: [
                c.width_px as f64 * c.scale_um_per_px,
                c.height_px as f64 * c.scale_um_per_px,
            ],
        };
        Ok(SemProbe::new(
            Box::new(sem),
            localizer,
            Some(field),
            Some(truth),
        ))
    }

    /// A probe on any frame source; `truth` only for a simulated source that draws the probe.
    pub fn new(
        source: BoxedFrameSource,
        localizer: Localizer,
        field: Option<FieldGeometry>,
        truth: Option<TruthHandle>,
    ) -> SemProbe {
        SemProbe {
            source,
            truth,
            localizer,
            field,
        }
    }
}

fn probe_err(e: VisionError) -> ProbeError {
    ProbeError::Other {
        probe: "sem".into(),
        source: Box::new(e),
    }
}

impl PositionProbe for SemProbe {
    fn source(&self) -> &str {
        "sem"
    }

    fn measure(
        &mut self,
        stage: &mut dyn Positioner,
        axis: Axis,
        window_s: f64,
    ) -> Result<Vec<ProbeSample>, ProbeError> {
        let end = stage.now_s() + window_s;
        let mut out = Vec::new();
        let sample = |m: &Measurement| ProbeSample {
            t_s: m.t_s,
            position_um: m.status.is_valid().then_some(match axis {
                Axis::X => m.x_um,
                _ => m.y_um,
            }),
        };
        if self.truth.is_none() && self.source.is_live() {
            // Frames arrive on their own: keep the clock (and a hardware drive's bursts) going
            // in steps of 10 ms and localize every frame that arrives within the window. The
            // samples keep the frames' clock: a velocity is a slope, the offset cancels.
            // A zero window (`locate`) waits for the next frame; no frame within
            // `LIVE_FRAME_WAIT_S` past the window is an error naming the wait.
            const POLL_S: f64 = 0.01;
            const LIVE_FRAME_WAIT_S: f64 = 10.0;
            loop {
                while let Some(frame) = self.source.poll_frame().map_err(probe_err)? {
                    let m = self.localizer.localize(&frame, None).map_err(probe_err)?;
                    out.push(sample(&m));
                }
                let now = stage.now_s();
                if now >= end - 1e-9 && !out.is_empty() {
                    return Ok(out);
                }
                if now >= end + LIVE_FRAME_WAIT_S {
                    return Err(ProbeError::NoPosition(format!(
                        "no frame from the microscope within {:.1} s",
                        window_s + LIVE_FRAME_WAIT_S
                    )));
                }
                let dt = if now < end {
                    (end - now).min(POLL_S)
                } else {
                    POLL_S
                };
                stage.advance(dt)?;
            }
        }
        loop {
            let truth: Option<&dyn Truth> = self.truth.as_deref();
            let mut world = World::new(stage, truth);
            let acquired = self.source.acquire(&mut world);
            if let Some(e) = world.take_error() {
                return Err(ProbeError::Device(e));
            }
            let frame = acquired.map_err(probe_err)?;
            let m = self.localizer.localize(&frame, None).map_err(probe_err)?;
            out.push(sample(&m));
            if stage.now_s() >= end - 1e-9 {
                break;
            }
        }
        Ok(out)
    }

    fn field_centre_um(&self, axis: Axis) -> Option<f64> {
        let f = self.field?;
        let k = if axis == Axis::X { 0 } else { 1 };
        Some(f.origin_um[k] + f.size_um[k] / 2.0)
    }
}

/// Why a physical stage cannot be observed by the simulated SEM.
pub const SIM_MICROSCOPE_NEEDS_TRUTH: &str =
    "the simulated microscope draws the probe at the true position, which a physical stage does \
     not have: set [microscope] source to replay, folder or capture";

/// The frame source, localizer and raster timing of a platform's non-simulated microscope
/// (`[microscope] source = "replay" | "folder" | "capture"`).
///
/// The probe template is `template` (an image, its tip at `template_anchor_px` — default the
/// centre — or a `.json` written by `Template::save`), else it is cut (`template_size_px`, 41)
/// from the simulated SEM's probe, which is what the emulator's SEM draws; `localizer` holds
/// [`LocalizerConfig`] settings. The simulated `sim` microscope has no place here: it draws the
/// probe at the true position, which a physical stage does not have.
pub fn live_source(
    m: &crate::device::MicroscopeConfig,
) -> Result<(BoxedFrameSource, Localizer, FrameTiming), String> {
    use crate::device::MicroscopeConfig as M;
    let empty = toml::Table::new();
    let (table, base_dir) = match m {
        M::Live {
            table, base_dir, ..
        } => (table, base_dir.as_path()),
        _ => (&empty, std::path::Path::new(".")),
    };
    let localizer = live_localizer(table, base_dir)?;
    let default_sem = SemConfig::default();
    let mut timing = FrameTiming {
        line_period_s: default_sem.effective_frame_time_s() / default_sem.height_px as f64,
        frame_time_s: default_sem.effective_frame_time_s(),
        height_px: default_sem.height_px,
    };
    let source: BoxedFrameSource = match m {
        M::Sim { .. } => return Err(SIM_MICROSCOPE_NEEDS_TRUTH.into()),
        M::Live {
            table, base_dir, ..
        } => crate::vision::frame_source_from_toml(table, base_dir)
            .map_err(|e| format!("[microscope]: {e}"))?,
    };
    if let Some(p) = source.frame_period_s() {
        timing.frame_time_s = p;
        timing.line_period_s = p / timing.height_px as f64;
    }
    Ok((source, localizer, timing))
}

/// The localizer of a live microscope from the `[microscope]` keys `template`,
/// `template_anchor_px`, `template_size_px` and `localizer` (see [`live_source`]).
fn live_localizer(table: &toml::Table, base_dir: &std::path::Path) -> Result<Localizer, String> {
    let key = |k: &str| format!("[microscope] {k}");
    let config: LocalizerConfig = match table.get("localizer") {
        None => LocalizerConfig::default(),
        Some(v) => v
            .clone()
            .try_into()
            .map_err(|e| format!("{}: {e}", key("localizer")))?,
    };
    let anchor = match table.get("template_anchor_px") {
        None => None,
        Some(v) => {
            let a: Vec<f64> = v.clone().try_into().map_err(|e| {
                format!("{}: {e} (expected [x_px, y_px])", key("template_anchor_px"))
            })?;
            match a.as_slice() {
                [x, y] if x.is_finite() && y.is_finite() => Some([*x, *y]),
                _ => {
                    return Err(format!(
                        "{}: expected two finite numbers [x_px, y_px], found {v}",
                        key("template_anchor_px")
                    ))
                }
            }
        }
    };
    let template = match table.get("template") {
        Some(toml::Value::String(p)) => {
            let path = base_dir.join(p);
            let t = if path.extension().is_some_and(|e| e == "json") {
                crate::vision::Template::load_saved(&path)
            } else {
                crate::vision::Template::load(&path, anchor)
            };
            t.map_err(|e| format!("{}: {e}", key("template")))?
        }
        Some(v) => {
            return Err(format!(
                "{}: must be a file path, found {v}",
                key("template")
            ))
        }
        None => {
            let size = match table.get("template_size_px") {
                None => TEMPLATE_SIZE_PX,
                Some(toml::Value::Integer(n)) if (9..=401).contains(n) => *n as usize,
                Some(v) => {
                    return Err(format!(
                        "{}: must be an integer from 9 to 401, found {v}",
                        key("template_size_px")
                    ))
                }
            };
            let mut sem = Sem::new(SemConfig::default(), SceneConfig::default())
                .map_err(|e| e.to_string())?;
            sem.probe_template(size, size).map_err(|e| e.to_string())?
        }
    };
    Localizer::new(template, config).map_err(|e| format!("{}: {e}", key("localizer")))
}
