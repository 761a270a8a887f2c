//! SEM feedback adapters: the simulated microscope plus the template-matching localizer as the
//! closed loop's [`PositionSensor`] and as the sweeps' [`PositionProbe`]. This is what the paper's
//! controller sees: one position per frame (scan mode 1: every 1.3 s), timestamped with the
//! acquisition time of the tip's image line, with the frame's skew, noise and lost frames.
//!
//! Architecture invariant: the adapters read the stage's true position only to let the simulated
//! SEM draw the probe; what they return is what the localizer measured in the image.

use crate::axis::Axis;
use crate::characterize::{PositionProbe, ProbeError, ProbeSample};
use crate::mpc::{PositionSensor, SensorReading};
use crate::plant::{Drive, PlantError, Stage};
use crate::vision::{
    FrameSource, Localizer, LocalizerConfig, Measurement, SceneConfig, Sem, SemConfig, VisionError,
};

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

/// The simulated SEM and localizer as a closed-loop position sensor. Frames follow each other
/// without a gap from t = 0; during a frame the real stage is sampled every
/// `sample_every_lines` lines (at the events the loop advances it to), and at the end of the
/// frame the SEM scans those samples and the localizer measures the tip.
pub struct SemSensor {
    sem: Sem,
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
}

impl SemSensor {
    /// A sensor on a new SEM with `cfg` and `scene`; the probe template is cut from a clean
    /// render of the scene's probe.
    pub fn new(
        cfg: SemConfig,
        scene: SceneConfig,
        sample_every_lines: usize,
    ) -> Result<SemSensor, VisionError> {
        let mut sem = Sem::new(cfg, scene)?;
        let template = sem.probe_template(TEMPLATE_SIZE_PX, TEMPLATE_SIZE_PX)?;
        let localizer = Localizer::new(template, LocalizerConfig::default())?;
        let height = sem.config().height_px;
        Ok(SemSensor {
            line_period_s: sem.line_period_s(),
            frame_time_s: sem.config().effective_frame_time_s(),
            height,
            sample_every_lines: sample_every_lines.clamp(1, height),
            sem,
            localizer,
            frame_start_s: 0.0,
            next_line: 0,
            samples: Vec::with_capacity(height + 1),
            pending: None,
            measurements: Vec::new(),
            live: None,
        })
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
        let measured = self.sem.acquire(&mut replay).and_then(|frame| {
            let m = self.localizer.localize(&frame, None);
            if let Some(sink) = &self.live {
                sink.on_frame(&frame, m.as_ref().ok());
            }
            m
        });
        let end = self.frame_start_s + self.frame_time_s;
        let reading = match measured {
            Ok(m) if m.status.is_valid() => {
                self.measurements.push(m);
                SensorReading::Measured {
                    position_um: [m.x_um, m.y_um],
                    timestamp_s: m.t_s,
                }
            }
            Ok(m) => {
                self.measurements.push(m);
                SensorReading::Lost { timestamp_s: m.t_s }
            }
            Err(e) => {
                tracing::warn!(
                    "SEM frame at {:.2} s not localized: {e}",
                    self.frame_start_s
                );
                SensorReading::Lost { timestamp_s: end }
            }
        };
        self.frame_start_s = end;
        self.next_line = 0;
        self.samples.clear();
        reading
    }
}

impl PositionSensor for SemSensor {
    fn next_event_s(&self) -> f64 {
        let publish = self.pending.map_or(f64::INFINITY, |p| p.0);
        self.next_sample_s().min(publish)
    }

    fn poll(&mut self, stage: &dyn Stage) -> Option<SensorReading> {
        const EPS_S: f64 = 1e-9;
        let t = stage.time_s();
        while t >= self.next_sample_s() - EPS_S {
            if self.next_line >= self.height {
                let reading = self.finish_frame();
                self.pending = Some((self.frame_start_s + PROCESSING_LATENCY_S, reading));
                continue;
            }
            let p = stage.true_position_um()?;
            self.samples.push((t, [p[0], p[1]]));
            let last = self.height - 1;
            self.next_line = if self.next_line == last {
                self.height
            } else {
                (self.next_line + self.sample_every_lines).min(last)
            };
        }
        match self.pending {
            Some((at, reading)) if at <= t + EPS_S => {
                self.pending = None;
                Some(reading)
            }
            _ => None,
        }
    }
}

/// The simulated SEM and localizer as a sweep position probe (`source = "sem"`): frames are
/// scanned back to back over the window, one localized position per frame.
pub struct SemProbe {
    sem: Sem,
    localizer: Localizer,
}

impl SemProbe {
    pub fn new(cfg: SemConfig, scene: SceneConfig) -> Result<SemProbe, VisionError> {
        let mut sem = Sem::new(cfg, scene)?;
        let template = sem.probe_template(TEMPLATE_SIZE_PX, TEMPLATE_SIZE_PX)?;
        let localizer = Localizer::new(template, LocalizerConfig::default())?;
        Ok(SemProbe { sem, localizer })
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
        stage: &mut dyn Stage,
        axis: Axis,
        window_s: f64,
    ) -> Result<Vec<ProbeSample>, ProbeError> {
        let end = stage.time_s() + window_s;
        let mut out = Vec::new();
        loop {
            let frame = self.sem.acquire(stage).map_err(probe_err)?;
            let m = self.localizer.localize(&frame, None).map_err(probe_err)?;
            let value = match axis {
                Axis::X => m.x_um,
                _ => m.y_um,
            };
            out.push(ProbeSample {
                t_s: m.t_s,
                position_um: m.status.is_valid().then_some(value),
            });
            if stage.time_s() >= end - 1e-9 {
                break;
            }
        }
        Ok(out)
    }

    fn field_centre_um(&self, axis: Axis) -> Option<f64> {
        let c = self.sem.config();
        let o = c.origin_um();
        let centre = match axis {
            Axis::X => o[0] + c.width_px as f64 * c.scale_um_per_px / 2.0,
            _ => o[1] + c.height_px as f64 * c.scale_um_per_px / 2.0,
        };
        Some(centre)
    }
}
