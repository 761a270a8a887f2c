//! One SEM frame: grey-level pixels at full scale [0, 1], pixel scale and placement in world
//! (stage) coordinates, and the raster timing (line y is acquired at `t_start_s + y·line_period_s`).
//! Also reading frames from PNG/TIFF files (8 or 16 bit) and writing them as PNG.

use super::{check_positive, check_range, VisionError};
use image::{ImageBuffer, Luma};
use std::path::Path;

/// Largest accepted frame side [px] (guards against absurd allocations from bad settings).
pub const MAX_FRAME_SIDE_PX: usize = 16_384;

/// Bit depth used when writing a frame as PNG.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BitDepth {
    Eight,
    Sixteen,
}

/// A grey-level frame with its geometry and raster timing.
///
/// Invariants (checked by [`Frame::new`]): `pixels.len() == width · height`, both sides ≥ 1,
/// finite pixel values, `scale_um_per_px > 0`, `line_period_s ≥ 0`.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    width: usize,
    height: usize,
    pixels: Vec<f32>,
    scale_um_per_px: f64,
    origin_um: [f64; 2],
    t_start_s: f64,
    line_period_s: f64,
    line_truth_um: Option<Vec<[f64; 2]>>,
}

impl Frame {
    /// Builds a frame from row-major pixels (full scale 0..1). `origin_um` is the world position
    /// of the centre of pixel (0, 0).
    pub fn new(
        width: usize,
        height: usize,
        pixels: Vec<f32>,
        scale_um_per_px: f64,
        origin_um: [f64; 2],
        t_start_s: f64,
        line_period_s: f64,
    ) -> Result<Frame, VisionError> {
        check_size(width, height)?;
        if pixels.len() != width * height {
            return Err(VisionError::InvalidSetting {
                field: "pixels".into(),
                reason: format!(
                    "{} values given for a {width} x {height} frame ({} expected)",
                    pixels.len(),
                    width * height
                ),
            });
        }
        // Chunked so the common all-finite case vectorizes; the position only on failure.
        let all_finite = pixels
            .chunks(64)
            .all(|c| c.iter().fold(true, |ok, v| ok & v.is_finite()));
        if let Some(i) = (!all_finite)
            .then(|| pixels.iter().position(|v| !v.is_finite()))
            .flatten()
        {
            return Err(VisionError::InvalidSetting {
                field: "pixels".into(),
                reason: format!("pixel {i} is not finite"),
            });
        }
        check_positive("scale_um_per_px", scale_um_per_px, 1.0e6, " µm/px")?;
        check_range("origin_x_um", origin_um[0], -1.0e9, 1.0e9, " µm")?;
        check_range("origin_y_um", origin_um[1], -1.0e9, 1.0e9, " µm")?;
        check_range("t_start_s", t_start_s, -1.0e12, 1.0e12, " s")?;
        check_range("line_period_s", line_period_s, 0.0, 1.0e6, " s")?;
        Ok(Frame {
            width,
            height,
            pixels,
            scale_um_per_px,
            origin_um,
            t_start_s,
            line_period_s,
            line_truth_um: None,
        })
    }

    /// Attaches the true stage position [µm] (x, y) at the time of every line (simulation only).
    pub fn with_line_truth(mut self, truth_um: Vec<[f64; 2]>) -> Result<Frame, VisionError> {
        if truth_um.len() != self.height {
            return Err(VisionError::InvalidSetting {
                field: "line_truth_um".into(),
                reason: format!("{} lines given, frame has {}", truth_um.len(), self.height),
            });
        }
        self.line_truth_um = Some(truth_um);
        Ok(self)
    }

    pub fn width(&self) -> usize {
        self.width
    }
    pub fn height(&self) -> usize {
        self.height
    }
    /// Row-major pixels, full scale 0..1.
    pub fn pixels(&self) -> &[f32] {
        &self.pixels
    }
    pub fn pixel(&self, x: usize, y: usize) -> f32 {
        self.pixels[y * self.width + x]
    }
    pub fn row(&self, y: usize) -> &[f32] {
        &self.pixels[y * self.width..(y + 1) * self.width]
    }
    pub fn scale_um_per_px(&self) -> f64 {
        self.scale_um_per_px
    }
    /// World position [µm] of the centre of pixel (0, 0).
    pub fn origin_um(&self) -> [f64; 2] {
        self.origin_um
    }
    /// Time [s] at which line 0 was acquired.
    pub fn t_start_s(&self) -> f64 {
        self.t_start_s
    }
    /// Time between two consecutive lines [s] (0 for an instantaneous frame).
    pub fn line_period_s(&self) -> f64 {
        self.line_period_s
    }
    /// Total acquisition time of the frame [s] (`height · line_period_s`).
    pub fn duration_s(&self) -> f64 {
        self.height as f64 * self.line_period_s
    }
    /// Acquisition time [s] of (possibly fractional) line `y_px`: `t_start + y · line_period`.
    pub fn line_time_s(&self, y_px: f64) -> f64 {
        self.t_start_s + y_px * self.line_period_s
    }
    /// True stage positions [µm] per line, when the frame was simulated.
    pub fn line_truth_um(&self) -> Option<&[[f64; 2]]> {
        self.line_truth_um.as_deref()
    }
    /// True stage position [µm] at (fractional) line `y_px`, linearly interpolated between lines
    /// and clamped to the frame.
    pub fn truth_at_line_um(&self, y_px: f64) -> Option<[f64; 2]> {
        let truth = self.line_truth_um.as_ref()?;
        let y = y_px.clamp(0.0, (self.height - 1) as f64);
        let i0 = y.floor() as usize;
        let i1 = (i0 + 1).min(self.height - 1);
        let w = y - i0 as f64;
        Some([
            truth[i0][0] * (1.0 - w) + truth[i1][0] * w,
            truth[i0][1] * (1.0 - w) + truth[i1][1] * w,
        ])
    }
    /// World position [µm] of pixel coordinate `p_px`: `origin + p · scale`.
    pub fn px_to_um(&self, p_px: [f64; 2]) -> [f64; 2] {
        [
            self.origin_um[0] + p_px[0] * self.scale_um_per_px,
            self.origin_um[1] + p_px[1] * self.scale_um_per_px,
        ]
    }
    /// Pixel coordinate of world position `p_um`.
    pub fn um_to_px(&self, p_um: [f64; 2]) -> [f64; 2] {
        [
            (p_um[0] - self.origin_um[0]) / self.scale_um_per_px,
            (p_um[1] - self.origin_um[1]) / self.scale_um_per_px,
        ]
    }

    /// Reads a grey-level frame from a PNG or TIFF file (8 or 16 bit; colour images are
    /// converted to luminance). Values are scaled to full scale 0..1.
    pub fn load(
        path: &Path,
        scale_um_per_px: f64,
        origin_um: [f64; 2],
        t_start_s: f64,
        line_period_s: f64,
    ) -> Result<Frame, VisionError> {
        let (width, height, pixels) = read_grey(path)?;
        Frame::new(
            width,
            height,
            pixels,
            scale_um_per_px,
            origin_um,
            t_start_s,
            line_period_s,
        )
    }

    /// Writes the frame as a grey PNG (values clamped to 0..1 and rounded to the bit depth),
    /// atomically.
    pub fn save_png(&self, path: &Path, depth: BitDepth) -> Result<(), VisionError> {
        let w = self.width as u32;
        let h = self.height as u32;
        match depth {
            BitDepth::Eight => {
                let data: Vec<u8> = self
                    .pixels
                    .iter()
                    .map(|&v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
                    .collect();
                let img = ImageBuffer::<Luma<u8>, _>::from_raw(w, h, data)
                    .expect("buffer length matches the frame size");
                write_png_atomic(path, |f| img.write_to(f, image::ImageFormat::Png))
            }
            BitDepth::Sixteen => {
                let data: Vec<u16> = self
                    .pixels
                    .iter()
                    .map(|&v| (v.clamp(0.0, 1.0) * 65535.0).round() as u16)
                    .collect();
                let img = ImageBuffer::<Luma<u16>, _>::from_raw(w, h, data)
                    .expect("buffer length matches the frame size");
                write_png_atomic(path, |f| img.write_to(f, image::ImageFormat::Png))
            }
        }
    }
}

/// Writes an image file atomically (temporary, fsync, rename): a killed run leaves no half file.
fn write_png_atomic(
    path: &Path,
    encode: impl FnOnce(&mut std::fs::File) -> image::ImageResult<()>,
) -> Result<(), VisionError> {
    crate::store::parquet::write_file_atomic(path, |f| encode(f).map_err(std::io::Error::other))
        .map_err(|e| VisionError::Write {
            path: path.display().to_string(),
            reason: match e {
                crate::store::StoreError::Io { source, .. } => source.to_string(),
                other => other.to_string(),
            },
        })
}

pub(crate) fn check_size(width: usize, height: usize) -> Result<(), VisionError> {
    for (field, v) in [("width_px", width), ("height_px", height)] {
        if v == 0 || v > MAX_FRAME_SIDE_PX {
            return Err(VisionError::OutOfRange {
                field,
                value: v as f64,
                allowed: format!("1 to {MAX_FRAME_SIDE_PX} px"),
            });
        }
    }
    Ok(())
}

/// Reads an image file as grey levels 0..1: (width, height, row-major pixels).
pub(crate) fn read_grey(path: &Path) -> Result<(usize, usize, Vec<f32>), VisionError> {
    let img = image::open(path).map_err(|e| VisionError::UnreadableFrame {
        path: path.display().to_string(),
        reason: e.to_string(),
    })?;
    let grey = img.to_luma32f();
    let (w, h) = grey.dimensions();
    if w == 0 || h == 0 {
        return Err(VisionError::UnreadableFrame {
            path: path.display().to_string(),
            reason: "the image has no pixels".into(),
        });
    }
    Ok((w as usize, h as usize, grey.into_raw()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(w: usize, h: usize) -> Frame {
        let px = (0..w * h).map(|i| (i % 97) as f32 / 96.0).collect();
        Frame::new(w, h, px, 0.5, [-10.0, 20.0], 3.0, 0.01).unwrap()
    }

    #[test]
    fn geometry_and_timing() {
        let f = ramp(8, 5);
        assert_eq!(f.px_to_um([2.0, 4.0]), [-9.0, 22.0]);
        assert_eq!(f.um_to_px([-9.0, 22.0]), [2.0, 4.0]);
        assert!((f.line_time_s(2.5) - 3.025).abs() < 1e-12);
        assert!((f.duration_s() - 0.05).abs() < 1e-12);
        assert!(f.truth_at_line_um(1.0).is_none());
    }

    #[test]
    fn invalid_frames_are_rejected() {
        assert!(Frame::new(0, 5, vec![], 1.0, [0.0; 2], 0.0, 0.0).is_err());
        let e = Frame::new(2, 2, vec![0.0; 3], 1.0, [0.0; 2], 0.0, 0.0).unwrap_err();
        assert!(e.to_string().contains("3 values"), "{e}");
        let e = Frame::new(2, 2, vec![0.0; 4], 0.0, [0.0; 2], 0.0, 0.0).unwrap_err();
        assert!(e.to_string().contains("scale_um_per_px"), "{e}");
        assert!(Frame::new(1, 1, vec![f32::NAN], 1.0, [0.0; 2], 0.0, 0.0).is_err());
    }

    #[test]
    fn png_round_trip_8_and_16_bit() {
        let dir = tempfile::tempdir().unwrap();
        let f = ramp(13, 7);
        for (depth, tol) in [
            (BitDepth::Eight, 0.5 / 255.0),
            (BitDepth::Sixteen, 0.5 / 65535.0),
        ] {
            let p = dir.path().join(format!("{depth:?}.png"));
            f.save_png(&p, depth).unwrap();
            let g = Frame::load(&p, 0.5, [-10.0, 20.0], 3.0, 0.01).unwrap();
            assert_eq!((g.width(), g.height()), (13, 7));
            for (a, b) in f.pixels().iter().zip(g.pixels()) {
                assert!((a - b).abs() <= tol + 1e-7, "{depth:?}: {a} vs {b}");
            }
        }
    }

    #[test]
    fn reads_16_bit_tiff() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("f.tiff");
        let data: Vec<u16> = (0..6 * 4).map(|i| (i * 2700) as u16).collect();
        ImageBuffer::<Luma<u16>, _>::from_raw(6, 4, data.clone())
            .unwrap()
            .save_with_format(&p, image::ImageFormat::Tiff)
            .unwrap();
        let f = Frame::load(&p, 1.0, [0.0; 2], 0.0, 0.0).unwrap();
        assert_eq!((f.width(), f.height()), (6, 4));
        for (a, &b) in f.pixels().iter().zip(&data) {
            // Exact 16-bit levels, up to f32 rounding of the division by 65535.
            assert!((a - b as f32 / 65535.0).abs() < 1e-6);
        }
    }

    #[test]
    fn unreadable_file_is_a_clear_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("junk.png");
        std::fs::write(&p, b"not a png").unwrap();
        let e = Frame::load(&p, 1.0, [0.0; 2], 0.0, 0.0).unwrap_err();
        assert!(matches!(e, VisionError::UnreadableFrame { .. }), "{e}");
        let e = Frame::load(&dir.path().join("missing.png"), 1.0, [0.0; 2], 0.0, 0.0);
        assert!(e.is_err());
    }
}
