//! Simulated scanning electron microscope and probe localization: the only position feedback of
//! the paper is template matching on SEM frames (paper §II, §VII), so the controller must see
//! what a SEM gives — latency, noise, raster skew and lost frames.
//!
//! * [`scene`]: the world seen by the microscope (textured substrate, AFM probe, particles), in µm.
//! * [`sem`]: the simulated microscope (scan modes, raster acquisition from a [`Stage`], noise).
//! * [`source`]: the [`FrameSource`] trait used by the trial loop, replay of recorded frames from a
//!   folder, a recorder that writes such folders, and the `[microscope]` platform table.
//! * [`folder`]: live frames that SEM software writes into a folder (`notify`).
//! * `capture` (feature `opencv`): frames from OpenCV's `VideoCapture` (grabber, file, stream).
//! * [`frame`]: the [`Frame`] type (pixels, scale, line timing) and PNG/TIFF input/output.
//! * [`matcher`]: templates and the [`TemplateMatcher`] backends (zero-mean normalized
//!   cross-correlation, OpenCV's `TM_CCOEFF_NORMED`).
//! * [`localizer`]: tracking with sub-pixel refinement, full-frame re-acquisition, `lost` status,
//!   and the rows of the `localization` table.
//! * [`tables`]: the `localization` and `trial_localization` tables (definitions and frames).
//! * [`obstacles`]: particles detected on a frame as covering discs (centre, r_c).
//!
//! Coordinates: image pixel (c, r) has its centre at pixel coordinate (c, r); columns grow with
//! world x, rows grow with world y. World (= stage) coordinates in µm of a pixel coordinate p are
//! `origin_um + p · scale_um_per_px`, see [`Frame::px_to_um`].
//!
//! [`Stage`]: crate::plant::Stage

#[cfg(feature = "opencv")]
pub mod capture;
pub mod folder;
pub mod frame;
pub mod localizer;
pub mod matcher;
pub mod obstacles;
#[cfg(feature = "opencv")]
pub mod opencv_matcher;
pub mod scene;
pub mod sem;
pub mod source;
pub mod tables;

#[cfg(feature = "opencv")]
pub use capture::{CaptureConfig, CaptureSource, CaptureTarget};
pub use folder::{FolderConfig, FolderSource, Timestamps};
pub use frame::{BitDepth, Frame};
pub use localizer::{
    LocalizationRow, LocalizationStatus, Localizer, LocalizerConfig, Measurement, Subpixel,
};
pub use matcher::{PureRustMatcher, ScoreMap, SearchRegion, Template, TemplateMatcher};
pub use obstacles::{detect_obstacles, CoveringDisc, DetectedObstacle, DetectionConfig};
#[cfg(feature = "opencv")]
pub use opencv_matcher::OpenCvMatcher;
pub use scene::{Particle, ProbeConfig, SceneConfig, SubstrateConfig};
pub use sem::{MaskBand, ScanMode, Sem, SemConfig};
pub use source::{
    frame_source_from_toml, FrameRecorder, FrameSource, ReplayConfig, ReplayFolder,
    MICROSCOPE_COMMON_KEYS,
};
pub use tables::{LOCALIZATION_TABLE, TRIAL_LOCALIZATION_TABLE};

use crate::plant::PlantError;

/// Errors of the vision layer: invalid settings, unreadable or inconsistent frames and
/// templates, end of a replay, and faults of the stage driven during a scan.
#[derive(Debug, thiserror::Error)]
pub enum VisionError {
    #[error("{field} = {value} is out of range: allowed {allowed}")]
    OutOfRange {
        field: &'static str,
        value: f64,
        allowed: String,
    },
    #[error("invalid vision setting `{field}`: {reason}")]
    InvalidSetting { field: String, reason: String },
    #[error("cannot read frame {path}: {reason}")]
    UnreadableFrame { path: String, reason: String },
    #[error("frame {path} is {found_w} x {found_h} px, expected {expected_w} x {expected_h} px")]
    WrongFrameSize {
        path: String,
        expected_w: usize,
        expected_h: usize,
        found_w: usize,
        found_h: usize,
    },
    #[error("cannot write {path}: {reason}")]
    Write { path: String, reason: String },
    #[error("invalid frame index {path}: line {line}: {reason}")]
    Sidecar {
        path: String,
        line: usize,
        reason: String,
    },
    #[error("the template is empty (0 pixels)")]
    EmptyTemplate,
    #[error("the template has constant intensity: normalized correlation is undefined")]
    FlatTemplate,
    #[error(
        "template of {template_w} x {template_h} px is larger than the image of {image_w} x {image_h} px"
    )]
    TemplateLargerThanImage {
        template_w: usize,
        template_h: usize,
        image_w: usize,
        image_h: usize,
    },
    #[error("the template window {reason}")]
    TemplateWindow { reason: String },
    #[error("replay finished: all {0} recorded frames were returned")]
    EndOfReplay(usize),
    #[error("{frame_source}: no new frame within {waited_s} s ({detail})")]
    FrameTimeout {
        frame_source: String,
        waited_s: f64,
        detail: String,
    },
    #[error("{frame_source}: end of the stream after {frames} frames")]
    EndOfStream { frame_source: String, frames: usize },
    #[error("{frame_source}: {reason}")]
    SourceFailed {
        frame_source: String,
        reason: String,
    },
    #[error(
        "this frame source makes frames on demand from a stage (acquire); it has no frames of its own to wait for"
    )]
    OnDemandSource,
    #[error("the stage reports no true position; the simulated SEM needs it to render the probe")]
    NoTruePosition,
    #[error("stage fault during the scan: {0}")]
    Stage(#[from] PlantError),
    #[error("matching backend: {0}")]
    Backend(String),
}

/// Checks that `value` is finite and inside `[lo, hi]`, naming `field` in the error.
pub(crate) fn check_range(
    field: &'static str,
    value: f64,
    lo: f64,
    hi: f64,
    unit: &str,
) -> Result<(), VisionError> {
    if !value.is_finite() || value < lo || value > hi {
        return Err(VisionError::OutOfRange {
            field,
            value,
            allowed: format!("{lo} to {hi}{unit}"),
        });
    }
    Ok(())
}

/// Checks that `value` is finite and strictly positive and at most `hi`.
pub(crate) fn check_positive(
    field: &'static str,
    value: f64,
    hi: f64,
    unit: &str,
) -> Result<(), VisionError> {
    if !value.is_finite() || value <= 0.0 || value > hi {
        return Err(VisionError::OutOfRange {
            field,
            value,
            allowed: format!("greater than 0 and at most {hi}{unit}"),
        });
    }
    Ok(())
}
