//! Polynomial velocity maps F_h^d(a, f) of the stick-slip axes (paper §III, eq. 2): one bivariate
//! polynomial per axis and direction, fitted by least squares to sweep rows, with analytic
//! derivatives (for the LTV model, paper eq. 4), an inverse (desired speed → drive), a dead zone,
//! a defined behaviour outside the fitted domain, a fit report and a JSON map file with
//! provenance.
//!
//! Conventions (see `docs/velocity_map.md`):
//! - sign: forward velocities are positive, backward velocities negative (as measured);
//! - dead zone: F = 0 and ∂F = 0 for a < `dead_zone_v` (35 V by default, paper §III);
//! - outside the fitted box the inputs are clamped to the box: the value is that of the nearest
//!   edge point and the derivative along a clamped variable is zero;
//! - frequency ≤ 0 Hz means no drive: F = 0.

mod error;
mod file;
mod fit;
mod inverse;
mod poly;
mod rows;
mod set;
pub mod tables;

pub use error::{FitError, MapError, MapFileError};
pub use file::{
    sha256_file, sha256_hex, FitSummary, MapFile, MapRecord, Provenance, MAP_FORMAT,
    MAP_FORMAT_VERSION,
};
pub use fit::{
    fit_group, fit_sweep, CoefficientRow, CvCandidate, DegreeSelection, FitOutcome, FitReport,
    FitSettings, ResidualRow, Selection,
};
pub use inverse::{OperatingPoint, OperatingRule, INVERSE_SCAN_POINTS};
pub use poly::{Domain, VelocityMap, MAX_DEGREE};
pub use rows::SweepRow;
pub use set::MapSet;
pub use tables::{
    coefficient_frame, residual_frame, rows_from_frame, sweep_frame, SweepTableError,
    MAP_COEFFICIENTS_TABLE, MAP_RESIDUALS_TABLE, SWEEP_TABLE,
};

/// Default dead-zone threshold [V]: below it the map is zero (paper §III, "below 35 V the
/// velocity is considered equal to zero").
pub const DEFAULT_DEAD_ZONE_V: f64 = 35.0;
