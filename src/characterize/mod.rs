//! Velocity characterization sweeps (paper §III): a plan over frequency × amplitude per axis and
//! direction, the field-of-view constraint, velocity estimation from measured positions (slope
//! of a linear regression, as in the paper's reference [21]), position probes, and the sweep
//! runner that yields `sweep` table rows ([`SweepRow`]) unit by unit, with resume by unit key.

mod estimate;
mod plan;
mod probe;
mod runner;

pub use crate::velocity_map::SweepRow;
pub use estimate::{estimate_velocity, EstimateError, VelocityEstimate, MIN_SAMPLES};
pub use plan::{
    unit_key, FieldOfView, PlanError, RecentreSettings, SweepOrder, SweepPlan, SweepUnit,
    PAPER_AMPLITUDES_V, PAPER_FREQUENCIES_HZ,
};
pub use probe::{PositionProbe, ProbeError, ProbeSample, TruthProbe};
pub use runner::{run_sweep, CompletedUnit, SweepError, SweepOutcome};
