//! The simulated SEM: scan modes, raster acquisition and noise. A frame is a raster: line y is
//! acquired at `t_start + y·line_period`, and the stage is advanced line by line so a moving probe
//! appears skewed, exactly as on the ZEISS EVO of the paper (§II: mode 1 = 1.3 s, mode 5 = 15 s).
//!
//! Image formation per line: the static world (substrate + particles, blurred once by the beam
//! spot) is sampled with the current drift and the line's jitter; the probe silhouette is blended
//! on top at the stage's true position; then brightness/contrast, detector noise (Gaussian, or
//! Poisson shot noise) and clipping to full scale.
//!
//! Probe templates are cut from a seed-free plain render and cached process-wide by the rest of
//! the configuration, so a cached template is bit-identical to a fresh one.

use super::frame::{check_size, Frame};
use super::matcher::Template;
use super::scene::{draw_particles, ProbeShape, SceneConfig, Substrate};
use super::source::FrameSource;
use super::{check_positive, check_range, VisionError};
use crate::plant::Stage;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Poisson, StandardNormal};
use serde::{Deserialize, Serialize};

/// Frame time of scan mode 1 [s] (paper §II).
pub const MODE1_FRAME_TIME_S: f64 = 1.3;
/// Frame time of scan mode 5 [s] (paper §II).
pub const MODE5_FRAME_TIME_S: f64 = 15.0;
/// Detector noise σ of scan mode 1, full scale (assumption: DESIGN §3 gives 0.05–0.1 at these
/// dwell times).
pub const MODE1_NOISE_SIGMA: f64 = 0.08;
/// Margin of the pre-rendered world tile around the view [px]: drift and jitter up to this are
/// served without re-rendering the tile.
const TILE_MARGIN_PX: usize = 24;
/// The band around the probe outline kept by a masked probe template [px]: pixels whose signed
/// distance d to the outline satisfies −inside_px ≤ d ≤ outside_px.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MaskBand {
    pub inside_px: f64,
    pub outside_px: f64,
}

impl Default for MaskBand {
    /// 2 px inside, 3 px outside: covers the blurred edge (≈ 3 σ of the default beam blur) and
    /// keeps the bias lowest among the bands measured (docs/vision.md).
    fn default() -> Self {
        MaskBand {
            inside_px: 2.0,
            outside_px: 3.0,
        }
    }
}
/// Smallest blur σ used for the probe edge [px] (a sharper edge would alias when point-sampled).
const MIN_EDGE_BLUR_PX: f64 = 0.05;

/// Probe templates already cut, by their inputs (see [`Sem::probe_template_with_band`]).
static TEMPLATE_CACHE: std::sync::Mutex<Vec<(String, Template)>> =
    std::sync::Mutex::new(Vec::new());
/// Distinct microscopes remembered by the cache (oldest dropped first).
const TEMPLATE_CACHE_ENTRIES: usize = 16;

/// SEM scan mode 1..9 (1 fastest and noisiest).
///
/// Frame times: modes 1 and 5 are the paper's 1.3 s and 15 s; the others are an assumption, a
/// geometric progression through those two, T(m) = 1.3 s · (15/1.3)^((m−1)/4):
/// 1.3, 2.40, 4.42, 8.14, 15.0, 27.6, 50.9, 93.8, 173 s. Noise falls with dwell time as
/// σ(m) = 0.08 · √(1.3 s / T(m)) (shot-noise scaling).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ScanMode(u8);

impl ScanMode {
    pub fn new(mode: u8) -> Result<ScanMode, VisionError> {
        if !(1..=9).contains(&mode) {
            return Err(VisionError::OutOfRange {
                field: "scan_mode",
                value: mode as f64,
                allowed: "1 to 9".into(),
            });
        }
        Ok(ScanMode(mode))
    }
    pub fn number(self) -> u8 {
        self.0
    }
    /// Time to scan one full frame [s].
    pub fn frame_time_s(self) -> f64 {
        let ratio = MODE5_FRAME_TIME_S / MODE1_FRAME_TIME_S;
        MODE1_FRAME_TIME_S * ratio.powf((self.0 as f64 - 1.0) / 4.0)
    }
    /// Detector noise σ (full scale) at this mode's dwell time.
    pub fn noise_sigma(self) -> f64 {
        MODE1_NOISE_SIGMA * (MODE1_FRAME_TIME_S / self.frame_time_s()).sqrt()
    }
}

/// Settings of the simulated microscope. All fields have defaults (`SemConfig::default()`,
/// serde `default`), and [`SemConfig::validate`] checks every one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SemConfig {
    /// Image width [px] (paper: 610).
    pub width_px: usize,
    /// Image height [px] (paper: 460).
    pub height_px: usize,
    /// Pixel size [µm/px] (paper: 1).
    pub scale_um_per_px: f64,
    /// Pixel coordinate of the tip when the stage is at (x, y) = (0, 0) µm; the tip is drawn at
    /// `tip_offset_px + stage_xy_um / scale`.
    pub tip_offset_px: [f64; 2],
    /// Scan mode 1..9 (sets frame time and noise unless overridden).
    pub scan_mode: u8,
    /// Frame time override [s].
    pub frame_time_s: Option<f64>,
    /// Noise σ override (full scale 0..1). Without it σ = 0.08·√(1.3 s / frame time).
    pub noise_sigma: Option<f64>,
    /// Probability that a frame is lost to a beam/detector glitch: the scan takes its time but
    /// the image holds only noise around the substrate mean (the localizer reports `lost`).
    pub dropout_probability: f64,
    /// Poisson shot noise instead of Gaussian: counts ~ Poisson(I / σ²), so σ is the relative
    /// noise at full-scale signal.
    pub poisson_noise: bool,
    /// Beam spot Gaussian σ [px] (blur ≈ 1 px: default FWHM = 2.355 · 0.6 ≈ 1.4 px).
    pub beam_blur_px: f64,
    /// σ of the horizontal shift of each line [px].
    pub line_jitter_px: f64,
    /// The stage is advanced and read every this many lines (and at the last line); positions
    /// in between are interpolated linearly. 1 = every line (exact); larger values cut the number
    /// of `Stage::advance` calls per frame for expensive physics stages.
    pub stage_sample_lines: usize,
    /// Slow drift of the whole image [µm/s] (x, y), linear in time from the first frame.
    pub drift_um_s: [f64; 2],
    /// Added to the signal (full scale).
    pub brightness: f64,
    /// Gain around mid-grey: out = contrast·(I − 0.5) + 0.5 + brightness.
    pub contrast: f64,
    /// Seed of noise, jitter (ChaCha8).
    pub seed: u64,
}

impl Default for SemConfig {
    fn default() -> Self {
        SemConfig {
            width_px: 610,
            height_px: 460,
            scale_um_per_px: 1.0,
            tip_offset_px: [305.0, 230.0],
            scan_mode: 1,
            frame_time_s: None,
            noise_sigma: None,
            dropout_probability: 0.0,
            poisson_noise: false,
            beam_blur_px: 0.6,
            line_jitter_px: 0.1,
            stage_sample_lines: 1,
            drift_um_s: [0.0, 0.0],
            brightness: 0.0,
            contrast: 1.0,
            seed: 1,
        }
    }
}

impl SemConfig {
    /// Checks every setting, naming the field and its allowed range.
    pub fn validate(&self) -> Result<(), VisionError> {
        check_size(self.width_px, self.height_px)?;
        check_positive("scale_um_per_px", self.scale_um_per_px, 1.0e4, " µm/px")?;
        check_range(
            "tip_offset_px[0]",
            self.tip_offset_px[0],
            -1.0e6,
            1.0e6,
            " px",
        )?;
        check_range(
            "tip_offset_px[1]",
            self.tip_offset_px[1],
            -1.0e6,
            1.0e6,
            " px",
        )?;
        ScanMode::new(self.scan_mode)?;
        if let Some(t) = self.frame_time_s {
            check_positive("frame_time_s", t, 1.0e5, " s")?;
        }
        if let Some(s) = self.noise_sigma {
            check_range("noise_sigma", s, 0.0, 1.0, "")?;
        }
        check_range(
            "dropout_probability",
            self.dropout_probability,
            0.0,
            1.0,
            "",
        )?;
        check_range("beam_blur_px", self.beam_blur_px, 0.0, 10.0, " px")?;
        if self.stage_sample_lines == 0 || self.stage_sample_lines > self.height_px {
            return Err(VisionError::OutOfRange {
                field: "stage_sample_lines",
                value: self.stage_sample_lines as f64,
                allowed: format!("1 to height_px = {}", self.height_px),
            });
        }
        check_range("line_jitter_px", self.line_jitter_px, 0.0, 10.0, " px")?;
        check_range("drift_um_s[0]", self.drift_um_s[0], -100.0, 100.0, " µm/s")?;
        check_range("drift_um_s[1]", self.drift_um_s[1], -100.0, 100.0, " µm/s")?;
        check_range("brightness", self.brightness, -1.0, 1.0, "")?;
        check_range("contrast", self.contrast, 0.0, 10.0, "")?;
        Ok(())
    }

    pub fn mode(&self) -> Result<ScanMode, VisionError> {
        ScanMode::new(self.scan_mode)
    }
    /// Effective frame time [s] (override or scan mode).
    pub fn effective_frame_time_s(&self) -> f64 {
        self.frame_time_s.unwrap_or_else(|| {
            ScanMode::new(self.scan_mode)
                .map(|m| m.frame_time_s())
                .unwrap_or(MODE1_FRAME_TIME_S)
        })
    }
    /// Effective noise σ: the override, else σ = 0.08·√(1.3 s / effective frame time) (equal to
    /// [`ScanMode::noise_sigma`] when the frame time is the mode's).
    pub fn effective_noise_sigma(&self) -> f64 {
        self.noise_sigma.unwrap_or_else(|| {
            MODE1_NOISE_SIGMA * (MODE1_FRAME_TIME_S / self.effective_frame_time_s()).sqrt()
        })
    }
    /// World position [µm] of the centre of pixel (0, 0).
    pub fn origin_um(&self) -> [f64; 2] {
        [
            -self.tip_offset_px[0] * self.scale_um_per_px,
            -self.tip_offset_px[1] * self.scale_um_per_px,
        ]
    }
}

/// What a render applies on top of the clean image.
#[derive(Debug, Clone, Copy)]
struct Effects {
    noise: bool,
    jitter: bool,
    drift: bool,
}

/// The simulated microscope; a [`FrameSource`] that scans the scene while advancing a [`Stage`].
#[derive(Debug, Clone)]
pub struct Sem {
    cfg: SemConfig,
    scene: SceneConfig,
    substrate: Substrate,
    probe: ProbeShape,
    /// Blurred world tile (substrate + particles), sampled at the pixel pitch.
    tile: Vec<f32>,
    tile_w: usize,
    tile_h: usize,
    /// World position of tile sample (0, 0) [µm].
    tile_origin_um: [f64; 2],
    rng: ChaCha8Rng,
    drift_t0_s: Option<f64>,
    frames: u64,
}

impl Sem {
    /// Validates both configurations and pre-renders the static world.
    pub fn new(cfg: SemConfig, scene: SceneConfig) -> Result<Sem, VisionError> {
        cfg.validate()?;
        scene.validate()?;
        let substrate = Substrate::new(scene.seed, &scene.substrate);
        let probe = ProbeShape::new(&scene.probe);
        let rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        let mut sem = Sem {
            tile_w: cfg.width_px + 2 * TILE_MARGIN_PX,
            tile_h: cfg.height_px + 2 * TILE_MARGIN_PX,
            cfg,
            scene,
            substrate,
            probe,
            tile: Vec::new(),
            tile_origin_um: [0.0; 2],
            rng,
            drift_t0_s: None,
            frames: 0,
        };
        sem.render_tile([0.0, 0.0]);
        Ok(sem)
    }

    pub fn config(&self) -> &SemConfig {
        &self.cfg
    }
    pub fn scene(&self) -> &SceneConfig {
        &self.scene
    }
    /// Frames acquired so far.
    pub fn frames_acquired(&self) -> u64 {
        self.frames
    }
    /// Pixel coordinate at which the tip is drawn for stage position `stage_xy_um` (no drift).
    pub fn tip_px(&self, stage_xy_um: [f64; 2]) -> [f64; 2] {
        let o = self.cfg.origin_um();
        let s = self.cfg.scale_um_per_px;
        [(stage_xy_um[0] - o[0]) / s, (stage_xy_um[1] - o[1]) / s]
    }

    /// Renders the tile of the static world for an image shift of `shift_px` (drift).
    fn render_tile(&mut self, shift_px: [f64; 2]) {
        let s = self.cfg.scale_um_per_px;
        let o = self.cfg.origin_um();
        let m = TILE_MARGIN_PX as f64;
        let sx = shift_px[0].round();
        let sy = shift_px[1].round();
        // Tile sample (i, j) is world point origin + (i − m − sx, j − m − sy)·scale.
        self.tile_origin_um = [o[0] - (m + sx) * s, o[1] - (m + sy) * s];
        let mut tile = self
            .substrate
            .tile(self.tile_origin_um, s, self.tile_w, self.tile_h);
        draw_particles(
            &mut tile,
            &self.scene.particles,
            self.tile_origin_um,
            s,
            self.tile_w,
            self.tile_h,
        );
        gaussian_blur(&mut tile, self.tile_w, self.tile_h, self.cfg.beam_blur_px);
        self.tile = tile;
    }

    /// Core raster loop: `pos_at(y, t)` gives the true stage (x, y) [µm] for line y at time t.
    fn render_with(
        &mut self,
        t_start_s: f64,
        line_period_s: f64,
        fx: Effects,
        mut pos_at: impl FnMut(usize, f64) -> Result<[f64; 2], VisionError>,
    ) -> Result<Frame, VisionError> {
        let w = self.cfg.width_px;
        let h = self.cfg.height_px;
        let s = self.cfg.scale_um_per_px;
        let origin = self.cfg.origin_um();
        let blur_um = self.cfg.beam_blur_px.max(MIN_EDGE_BLUR_PX) * s;
        let margin_um = 6.0 * blur_um + s;
        let sigma = self.cfg.effective_noise_sigma();
        let gain = self.cfg.contrast;
        let offset = 0.5 - 0.5 * gain + self.cfg.brightness;
        let poisson_n = if sigma > 0.0 {
            1.0 / (sigma * sigma)
        } else {
            0.0
        };
        let t0 = *self.drift_t0_s.get_or_insert(t_start_s);
        // A lost frame (glitch): drawn only when enabled, so p = 0 leaves the noise stream as is.
        let dropout = fx.noise
            && self.cfg.dropout_probability > 0.0
            && self.rng.random::<f64>() < self.cfg.dropout_probability;
        let mut pixels = vec![0.0f32; w * h];
        let mut truth = Vec::with_capacity(h);
        for y in 0..h {
            let t = t_start_s + y as f64 * line_period_s;
            let pos = pos_at(y, t)?;
            truth.push(pos);
            // Image shift of this line [px]: drift (whole image) + jitter (this line, along x).
            let mut shift = if fx.drift {
                [
                    self.cfg.drift_um_s[0] * (t - t0) / s,
                    self.cfg.drift_um_s[1] * (t - t0) / s,
                ]
            } else {
                [0.0, 0.0]
            };
            if fx.jitter && self.cfg.line_jitter_px > 0.0 {
                let j: f64 = self.rng.sample(StandardNormal);
                shift[0] += j * self.cfg.line_jitter_px;
            }
            let row = &mut pixels[y * w..(y + 1) * w];
            if dropout {
                row.fill(self.scene.substrate.mean as f32);
            } else {
                self.sample_world_row(y, shift, row);
            }
            // Probe: point of pixel (c, y) relative to the tip, in µm.
            let y_rel = origin[1] + (y as f64 - shift[1]) * s - pos[1];
            let span = if dropout {
                None
            } else {
                self.probe.line_span(y_rel, margin_um)
            };
            if let Some((lo, hi)) = span {
                // x_rel(c) = origin_x + (c − shift_x)·s − pos_x.
                let c_of = |x_rel: f64| (x_rel + pos[0] - origin[0]) / s + shift[0];
                let c0 = c_of(lo).floor().max(0.0);
                let c1 = c_of(hi).ceil().min((w - 1) as f64);
                if c0 <= c1 {
                    for c in c0 as usize..=c1 as usize {
                        let x_rel = origin[0] + (c as f64 - shift[0]) * s - pos[0];
                        let (cover, level) = self.probe.shade([x_rel, y_rel], blur_um);
                        let v = &mut row[c];
                        *v = (*v as f64 * (1.0 - cover) + level * cover) as f32;
                    }
                }
            }
            // Brightness/contrast, noise, clipping to the detector range.
            for v in row.iter_mut() {
                let signal = (offset + gain * *v as f64).max(0.0);
                let out = if !fx.noise || sigma == 0.0 {
                    signal
                } else if self.cfg.poisson_noise {
                    let lambda = signal * poisson_n;
                    if lambda > 0.0 {
                        let k: f64 = Poisson::new(lambda)
                            .map(|p| p.sample(&mut self.rng))
                            .unwrap_or(lambda);
                        k / poisson_n
                    } else {
                        0.0
                    }
                } else {
                    let z: f32 = self.rng.sample(StandardNormal);
                    signal + sigma * z as f64
                };
                *v = out.clamp(0.0, 1.0) as f32;
            }
        }
        Frame::new(w, h, pixels, s, origin, t_start_s, line_period_s)?.with_line_truth(truth)
    }

    /// Fills `row` (image line y) with the blurred static world shifted by `shift_px`
    /// (bilinear interpolation of the tile).
    fn sample_world_row(&mut self, y: usize, shift_px: [f64; 2], row: &mut [f32]) {
        let m = TILE_MARGIN_PX as f64;
        // Tile column of image column c: c + m + (tile shift) − shift; re-render the tile when
        // the shift leaves the margin.
        let tile_shift = [
            (self.cfg.origin_um()[0] - self.tile_origin_um[0]) / self.cfg.scale_um_per_px - m,
            (self.cfg.origin_um()[1] - self.tile_origin_um[1]) / self.cfg.scale_um_per_px - m,
        ];
        let rel = [shift_px[0] - tile_shift[0], shift_px[1] - tile_shift[1]];
        if rel[0].abs() > m - 2.0 || rel[1].abs() > m - 2.0 {
            self.render_tile(shift_px);
            return self.sample_world_row(y, shift_px, row);
        }
        let tx = m - rel[0];
        let ty = y as f64 + m - rel[1];
        let ix = tx.floor();
        let iy = ty.floor();
        let fx = (tx - ix) as f32;
        let fy = (ty - iy) as f32;
        let (ix, iy) = (ix as usize, iy as usize);
        let tw = self.tile_w;
        let r0 = &self.tile[iy * tw + ix..iy * tw + ix + row.len() + 1];
        let r1 = &self.tile[(iy + 1) * tw + ix..(iy + 1) * tw + ix + row.len() + 1];
        for (c, v) in row.iter_mut().enumerate() {
            let top = r0[c] + (r0[c + 1] - r0[c]) * fx;
            let bot = r1[c] + (r1[c + 1] - r1[c]) * fx;
            *v = top + (bot - top) * fy;
        }
    }

    /// A frame with the probe at a fixed stage position (no stage needed): all effects on,
    /// timed as a scan starting at `t_start_s`.
    pub fn render_static(
        &mut self,
        stage_xy_um: [f64; 2],
        t_start_s: f64,
    ) -> Result<Frame, VisionError> {
        let lp = self.line_period_s();
        let fx = Effects {
            noise: true,
            jitter: true,
            drift: true,
        };
        let f = self.render_with(t_start_s, lp, fx, |_, _| Ok(stage_xy_um))?;
        self.frames += 1;
        Ok(f)
    }

    /// A noiseless frame (no noise, jitter or drift; brightness/contrast applied) with the probe
    /// at `stage_xy_um`: the reference image templates are cut from. Does not consume random
    /// draws, so it does not change later noisy frames.
    pub fn render_clean(&mut self, stage_xy_um: [f64; 2]) -> Result<Frame, VisionError> {
        let fx = Effects {
            noise: false,
            jitter: false,
            drift: false,
        };
        let saved_t0 = self.drift_t0_s;
        let lp = self.line_period_s();
        let f = self.render_with(0.0, lp, fx, |_, _| Ok(stage_xy_um));
        self.drift_t0_s = saved_t0;
        f
    }

    /// A probe template of `width_px × height_px` cut from a clean render with the stage at
    /// (0, 0), masked to the default [`MaskBand`] around the outline; see
    /// [`Sem::probe_template_with_band`].
    pub fn probe_template(
        &mut self,
        width_px: usize,
        height_px: usize,
    ) -> Result<Template, VisionError> {
        self.probe_template_with_band(width_px, height_px, Some(MaskBand::default()))
    }

    /// A probe template cut from a clean render with the stage at (0, 0): the window is centred
    /// a third of its size from the tip along the beam, so it holds the apex, both tip edges and
    /// the start of the beam; its anchor is the tip point.
    ///
    /// The probe is rendered on a uniform substrate (the texture mean, no particles), so the
    /// template holds no background texture: a textured background would pull the match towards
    /// the place the template was cut from, and would match the bare substrate once the probe has
    /// left.
    ///
    /// With `band = Some(b)` only pixels in the band `b` around the silhouette outline take
    /// part in the correlation: the edges carry the position, and objects a few pixels away from
    /// the probe (an obstacle being bypassed) no longer enter the score. A mask covering the
    /// whole probe interior biased the match in proportion to the noise; a thin band, slightly
    /// narrower inside than outside, did not. `None` gives an unmasked template, which next to a
    /// bright particle can lock onto the particle with a high score. Measurements in
    /// docs/vision.md.
    pub fn probe_template_with_band(
        &mut self,
        width_px: usize,
        height_px: usize,
        band: Option<MaskBand>,
    ) -> Result<Template, VisionError> {
        if let Some(b) = band {
            check_range("mask band inside_px", b.inside_px, 0.0, 1.0e3, " px")?;
            check_range("mask band outside_px", b.outside_px, 0.0, 1.0e3, " px")?;
        }
        let mut plain_scene = self.scene.clone();
        plain_scene.substrate.amplitude = 0.0;
        plain_scene.particles.clear();
        // The plain render uses neither seed (no texture, no noise), so the template is a
        // function of the rest of the configuration: every unit of a sweep or a trial set with
        // the same microscope shares one render (exact f64 round-trip in the JSON key).
        let mut key_cfg = self.cfg.clone();
        key_cfg.seed = 0;
        let mut key_scene = plain_scene.clone();
        key_scene.seed = 0;
        let key = serde_json::to_string(&(&key_cfg, &key_scene, width_px, height_px, band))
            .map_err(|e| VisionError::InvalidSetting {
                field: "probe template".into(),
                reason: e.to_string(),
            })?;
        let cache = || TEMPLATE_CACHE.lock().unwrap_or_else(|p| p.into_inner());
        if let Some((_, t)) = cache().iter().find(|(k, _)| *k == key) {
            return Ok(t.clone());
        }
        let t = self.cut_probe_template(plain_scene, width_px, height_px, band)?;
        let mut c = cache();
        if c.len() == TEMPLATE_CACHE_ENTRIES {
            c.remove(0);
        }
        c.push((key, t.clone()));
        Ok(t)
    }

    /// The probe template of [`Sem::probe_template_with_band`], rendered (no cache).
    fn cut_probe_template(
        &self,
        plain_scene: SceneConfig,
        width_px: usize,
        height_px: usize,
        band: Option<MaskBand>,
    ) -> Result<Template, VisionError> {
        let mut plain = Sem::new(self.cfg.clone(), plain_scene)?;
        let frame = plain.render_clean([0.0, 0.0])?;
        let tip = self.tip_px([0.0, 0.0]);
        let th = self.scene.probe.body_direction_deg.to_radians();
        let reach = width_px.min(height_px) as f64 / 3.0;
        let centre = [tip[0] + th.cos() * reach, tip[1] + th.sin() * reach];
        let left = (centre[0] - width_px as f64 / 2.0).round();
        let top = (centre[1] - height_px as f64 / 2.0).round();
        if left < 0.0 || top < 0.0 {
            return Err(VisionError::TemplateWindow {
                reason: format!("at ({left}, {top}) starts outside the image"),
            });
        }
        let (left, top) = (left as usize, top as usize);
        let template = Template::from_frame(&frame, left, top, width_px, height_px, tip)?;
        let Some(band) = band else {
            return Ok(template);
        };
        // Pixel (c, r) shows the world point origin + (c, r)·scale; the tip is at world (0, 0).
        // Keep the band −inside ≤ signed distance to the outline ≤ outside.
        let s = self.cfg.scale_um_per_px;
        let o = self.cfg.origin_um();
        let mut mask = Vec::with_capacity(width_px * height_px);
        for r in top..top + height_px {
            for c in left..left + width_px {
                let p = [o[0] + c as f64 * s, o[1] + r as f64 * s];
                let sd = self.probe.signed_distance(p);
                mask.push(sd <= band.outside_px * s && sd >= -band.inside_px * s);
            }
        }
        template.with_mask(mask)
    }

    /// Time between lines [s] = frame time / height.
    pub fn line_period_s(&self) -> f64 {
        self.cfg.effective_frame_time_s() / self.cfg.height_px as f64
    }
}

impl FrameSource for Sem {
    /// Scans one frame starting at the stage clock: before each line the stage is advanced to
    /// that line's time and its true position is read; after the last line the stage is advanced
    /// to the end of the frame, so consecutive frames follow each other without a gap.
    fn acquire(&mut self, stage: &mut dyn Stage) -> Result<Frame, VisionError> {
        let t0 = stage.time_s();
        let lp = self.line_period_s();
        let fx = Effects {
            noise: true,
            jitter: true,
            drift: true,
        };
        let k = self.cfg.stage_sample_lines;
        let h = self.cfg.height_px;
        let mut sample = |y: usize| -> Result<[f64; 2], VisionError> {
            let dt = t0 + y as f64 * lp - stage.time_s();
            if dt > 0.0 {
                stage.advance(dt)?;
            }
            let p = stage
                .true_position_um()
                .ok_or(VisionError::NoTruePosition)?;
            Ok([p[0], p[1]])
        };
        let frame = if k == 1 {
            self.render_with(t0, lp, fx, |y, _| sample(y))?
        } else {
            // Sample every k-th line (and the last one), interpolate linearly in between.
            let mut lines: Vec<usize> = (0..h).step_by(k).collect();
            if lines.last() != Some(&(h - 1)) {
                lines.push(h - 1);
            }
            let mut samples = Vec::with_capacity(lines.len());
            for &y in &lines {
                samples.push((y, sample(y)?));
            }
            let mut seg = 0;
            self.render_with(t0, lp, fx, |y, _| {
                while seg + 1 < samples.len() && samples[seg + 1].0 < y {
                    seg += 1;
                }
                let (ya, pa) = samples[seg];
                let Some(&(yb, pb)) = samples.get(seg + 1) else {
                    return Ok(pa);
                };
                let w = (y as f64 - ya as f64) / (yb - ya) as f64;
                Ok([pa[0] + (pb[0] - pa[0]) * w, pa[1] + (pb[1] - pa[1]) * w])
            })?
        };
        let t_end = t0 + self.cfg.effective_frame_time_s();
        let dt = t_end - stage.time_s();
        if dt > 0.0 {
            stage.advance(dt)?;
        }
        self.frames += 1;
        Ok(frame)
    }

    fn frame_period_s(&self) -> Option<f64> {
        Some(self.cfg.effective_frame_time_s())
    }
}

/// In-place separable Gaussian blur with σ = `sigma_px` (edges clamped).
pub(crate) fn gaussian_blur(img: &mut [f32], w: usize, h: usize, sigma_px: f64) {
    if sigma_px <= 0.0 {
        return;
    }
    let r = (3.0 * sigma_px).ceil() as usize;
    let mut k: Vec<f32> = (0..=2 * r)
        .map(|i| {
            let d = i as f64 - r as f64;
            (-0.5 * d * d / (sigma_px * sigma_px)).exp() as f32
        })
        .collect();
    let sum: f32 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= sum);
    let mut tmp = vec![0.0f32; w * h];
    let ri = r as isize;
    for y in 0..h {
        let src = &img[y * w..(y + 1) * w];
        let dst = &mut tmp[y * w..(y + 1) * w];
        for (x, d) in dst.iter_mut().enumerate() {
            let mut acc = 0.0;
            for (i, kv) in k.iter().enumerate() {
                let xx = (x as isize + i as isize - ri).clamp(0, w as isize - 1) as usize;
                acc += kv * src[xx];
            }
            *d = acc;
        }
    }
    for y in 0..h {
        for x in 0..w {
            let mut acc = 0.0;
            for (i, kv) in k.iter().enumerate() {
                let yy = (y as isize + i as isize - ri).clamp(0, h as isize - 1) as usize;
                acc += kv * tmp[yy * w + x];
            }
            img[y * w + x] = acc;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scan_modes_follow_the_paper_and_noise_falls() {
        assert!((ScanMode::new(1).unwrap().frame_time_s() - 1.3).abs() < 1e-12);
        assert!((ScanMode::new(5).unwrap().frame_time_s() - 15.0).abs() < 1e-9);
        let mut last = (0.0, f64::INFINITY);
        for m in 1..=9 {
            let mode = ScanMode::new(m).unwrap();
            assert!(mode.frame_time_s() > last.0 && mode.noise_sigma() < last.1);
            last = (mode.frame_time_s(), mode.noise_sigma());
        }
        assert!(ScanMode::new(0).is_err() && ScanMode::new(10).is_err());
    }

    #[test]
    fn every_setting_is_validated() {
        type Spoil = Box<dyn Fn(&mut SemConfig)>;
        let bad: Vec<(&str, Spoil)> = vec![
            ("width_px", Box::new(|c| c.width_px = 0)),
            ("scale_um_per_px", Box::new(|c| c.scale_um_per_px = -1.0)),
            (
                "tip_offset_px[1]",
                Box::new(|c| c.tip_offset_px[1] = f64::NAN),
            ),
            ("scan_mode", Box::new(|c| c.scan_mode = 12)),
            ("frame_time_s", Box::new(|c| c.frame_time_s = Some(0.0))),
            ("noise_sigma", Box::new(|c| c.noise_sigma = Some(2.0))),
            (
                "dropout_probability",
                Box::new(|c| c.dropout_probability = 1.5),
            ),
            ("beam_blur_px", Box::new(|c| c.beam_blur_px = 50.0)),
            ("line_jitter_px", Box::new(|c| c.line_jitter_px = -0.1)),
            ("stage_sample_lines", Box::new(|c| c.stage_sample_lines = 0)),
            ("drift_um_s[0]", Box::new(|c| c.drift_um_s[0] = 1e3)),
            ("brightness", Box::new(|c| c.brightness = 3.0)),
            ("contrast", Box::new(|c| c.contrast = -1.0)),
        ];
        for (field, f) in bad {
            let mut c = SemConfig::default();
            f(&mut c);
            let e = Sem::new(c, SceneConfig::default()).unwrap_err().to_string();
            assert!(e.contains(field), "{field}: {e}");
        }
    }

    #[test]
    fn cached_probe_templates_equal_fresh_renders_whatever_the_seeds() {
        let cut = |sem_seed: u64, scene_seed: u64| {
            let cfg = SemConfig {
                seed: sem_seed,
                ..Default::default()
            };
            let scene = SceneConfig {
                seed: scene_seed,
                ..Default::default()
            };
            let sem = Sem::new(cfg, scene).unwrap();
            let mut plain = sem.scene.clone();
            plain.substrate.amplitude = 0.0;
            plain.particles.clear();
            let fresh = sem
                .cut_probe_template(plain, 40, 40, Some(MaskBand::default()))
                .unwrap();
            (sem, fresh)
        };
        let (mut a, fresh_a) = cut(1, 2);
        let (mut b, fresh_b) = cut(7, 99);
        assert_eq!(fresh_a, fresh_b, "the plain render uses no seed");
        assert_eq!(a.probe_template(40, 40).unwrap(), fresh_a);
        assert_eq!(
            b.probe_template(40, 40).unwrap(),
            fresh_a,
            "served from the cache"
        );
        // Another microscope (contrast) is another entry.
        let mut c = Sem::new(
            SemConfig {
                contrast: 0.7,
                ..Default::default()
            },
            SceneConfig::default(),
        )
        .unwrap();
        assert_ne!(c.probe_template(40, 40).unwrap(), fresh_a);
    }

    #[test]
    fn same_seed_same_frame_bit_for_bit() {
        let mut a = Sem::new(SemConfig::default(), SceneConfig::default()).unwrap();
        let mut b = Sem::new(SemConfig::default(), SceneConfig::default()).unwrap();
        let fa = a.render_static([3.0, -2.0], 0.0).unwrap();
        let fb = b.render_static([3.0, -2.0], 0.0).unwrap();
        assert_eq!(fa, fb);
        let c = SemConfig {
            seed: 2,
            ..SemConfig::default()
        };
        let fc = Sem::new(c, SceneConfig::default())
            .unwrap()
            .render_static([3.0, -2.0], 0.0)
            .unwrap();
        assert_ne!(fa.pixels(), fc.pixels());
    }

    #[test]
    fn noise_sigma_is_as_configured() {
        let cfg = SemConfig {
            noise_sigma: Some(0.05),
            line_jitter_px: 0.0,
            ..SemConfig::default()
        };
        let mut sem = Sem::new(cfg, SceneConfig::default()).unwrap();
        let clean = sem.render_clean([0.0, 0.0]).unwrap();
        let noisy = sem.render_static([0.0, 0.0], 0.0).unwrap();
        let (mut s1, mut s2, mut n) = (0.0, 0.0, 0.0);
        for (a, b) in clean.pixels().iter().zip(noisy.pixels()) {
            // Skip pixels where clipping at 0 or 1 would bias the estimate.
            if *a > 0.25 && *a < 0.75 {
                let d = (*b - *a) as f64;
                s1 += d;
                s2 += d * d;
                n += 1.0;
            }
        }
        let sd = (s2 / n - (s1 / n).powi(2)).sqrt();
        // 1 % tolerance: > 100 000 samples give a standard error of ≈ 0.2 %.
        assert!((sd - 0.05).abs() < 0.0005, "σ = {sd}");
    }

    #[test]
    fn drift_shifts_the_image() {
        let cfg = SemConfig {
            noise_sigma: Some(0.0),
            line_jitter_px: 0.0,
            drift_um_s: [2.0, 0.0],
            ..SemConfig::default()
        };
        let mut sem = Sem::new(cfg, SceneConfig::default()).unwrap();
        let f0 = sem.render_static([0.0, 0.0], 0.0).unwrap();
        // 5 s later the drift is 10 µm = 10 px to the right, line for line (same line times).
        let f1 = sem.render_static([0.0, 0.0], 5.0).unwrap();
        let mut max_diff = 0.0f32;
        for y in 0..100 {
            for x in 20..300 {
                max_diff = max_diff.max((f1.pixel(x + 10, y) - f0.pixel(x, y)).abs());
            }
        }
        assert!(max_diff < 1e-5, "{max_diff}");
    }
}
