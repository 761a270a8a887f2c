//! The campaign tables (`docs/scripting.md`, "Campaigns"), shared by `campaign()` (the writer,
//! `script::campaign`) and the report: `scenarios` (one row per trial: the fixed columns of
//! [`SCENARIOS_TABLE`], then the values a campaign's closure records under `scenario`),
//! `scenario_obstacles` (the obstacles of each trial) and `clearance` (the exact clearance of
//! each trial's true trajectory, [`Clearance`], computed by [`exact_clearance`]) — each table's
//! name and columns defined once here. All join with `trials` on (`experiment`, `trial`).

use crate::geometry::path::{norm, segment_distance, sub, Vec2};
use crate::geometry::Obstacle;
use crate::mpc::TrialRun;
use crate::store::{TableDef, Value};

/// Column definitions of the campaign tables (a name shared with another table is that table's
/// definition).
pub mod col {
    /// The obstacle columns are those of `obstacles` (`geometry::tables`).
    pub use crate::geometry::tables::col::{CX_UM, CY_UM, R_C_UM, R_S_UM};
    /// The seed is that of `trials` (`mpc::tables`).
    pub use crate::mpc::tables::col::SEED;
    use crate::store::ColumnDef;
    pub use crate::store::{EXPERIMENT, TRIAL};

    // `scenarios`
    pub const PATH_KIND: ColumnDef = ColumnDef::str("path_kind");
    pub const PATH_LENGTH_UM: ColumnDef = ColumnDef::f64("path_length_um");
    /// The reference path of the trial as JSON (a `PathSpec`).
    pub const PATH_SPEC: ColumnDef = ColumnDef::str("path_spec");
    pub const DESIRED_SPEED_UM_S: ColumnDef = ColumnDef::f64("desired_speed_um_s");
    /// `ideal` or `sem`.
    pub const SENSOR: ColumnDef = ColumnDef::str("sensor");
    /// SEM scan mode (0 for the ideal sensor).
    pub const SCAN_MODE: ColumnDef = ColumnDef::i64("scan_mode");
    /// Reading interval of the ideal sensor, frame time of the SEM.
    pub const FRAME_S: ColumnDef = ColumnDef::f64("frame_s");
    /// Total reading noise and latency (the sensor's plus the campaign's extra).
    pub const NOISE_UM: ColumnDef = ColumnDef::f64("noise_um");
    pub const LATENCY_S: ColumnDef = ColumnDef::f64("latency_s");
    pub const EXTRA_NOISE_UM: ColumnDef = ColumnDef::f64("extra_noise_um");
    pub const EXTRA_LATENCY_S: ColumnDef = ColumnDef::f64("extra_latency_s");
    pub const LOSS_PROBABILITY: ColumnDef = ColumnDef::f64("loss_probability");
    pub const N_OBSTACLES: ColumnDef = ColumnDef::i64("n_obstacles");
    /// Smallest distance of an obstacle centre to the path (NaN without obstacles).
    pub const MIN_OFFSET_UM: ColumnDef = ColumnDef::f64("min_offset_um");
    pub const MIN_R_C_UM: ColumnDef = ColumnDef::f64("min_r_c_um");
    pub const MAX_R_S_UM: ColumnDef = ColumnDef::f64("max_r_s_um");
    /// Some two safety discs overlap.
    pub const OVERLAPPING: ColumnDef = ColumnDef::bool("overlapping");
    /// Plant gain scales (`plant_gain_scale`), x+, x−, y+, y−.
    pub const GAIN_X_FORWARD: ColumnDef = ColumnDef::f64("gain_x_forward");
    pub const GAIN_X_BACKWARD: ColumnDef = ColumnDef::f64("gain_x_backward");
    pub const GAIN_Y_FORWARD: ColumnDef = ColumnDef::f64("gain_y_forward");
    pub const GAIN_Y_BACKWARD: ColumnDef = ColumnDef::f64("gain_y_backward");
    /// The physics stage's realism (NaN on an ideal stage).
    pub const STEP_VARIATION_REL: ColumnDef = ColumnDef::f64("step_variation_rel");
    pub const DRIFT_RATE_SIGMA_NM_S: ColumnDef = ColumnDef::f64("drift_rate_sigma_nm_s");
    /// Map scales of the controller's model (`map_scale`), x+, x−, y+, y−.
    pub const MAP_X_FORWARD: ColumnDef = ColumnDef::f64("map_x_forward");
    pub const MAP_X_BACKWARD: ColumnDef = ColumnDef::f64("map_x_backward");
    pub const MAP_Y_FORWARD: ColumnDef = ColumnDef::f64("map_y_forward");
    pub const MAP_Y_BACKWARD: ColumnDef = ColumnDef::f64("map_y_backward");

    // `scenario_obstacles`
    pub const OBSTACLE: ColumnDef = ColumnDef::i64("obstacle");
    /// Distance of the obstacle centre to the path.
    pub const OFFSET_UM: ColumnDef = ColumnDef::f64("offset_um");

    // `clearance`
    pub const MIN_RHO_EXACT_UM: ColumnDef = ColumnDef::f64("min_rho_exact_um");
    pub const MIN_MARGIN_UM: ColumnDef = ColumnDef::f64("min_margin_um");
    pub const MIN_MARGIN_SAMPLES_UM: ColumnDef = ColumnDef::f64("min_margin_samples_um");
    pub const NEAREST_OBSTACLE: ColumnDef = ColumnDef::i64("nearest_obstacle");
    pub const COLLISION_EXACT: ColumnDef = ColumnDef::bool("collision_exact");
}

use col::*;

/// `scenarios`: one row per trial, every parameter it ran with — these fixed columns, then the
/// campaign's own `scenario` values (sorted by name; every campaign of a run records the same
/// ones, as they are columns of one table).
pub const SCENARIOS_TABLE: TableDef = TableDef {
    name: "scenarios",
    columns: &[
        EXPERIMENT,
        TRIAL,
        SEED,
        PATH_KIND,
        PATH_LENGTH_UM,
        PATH_SPEC,
        DESIRED_SPEED_UM_S,
        SENSOR,
        SCAN_MODE,
        FRAME_S,
        NOISE_UM,
        LATENCY_S,
        EXTRA_NOISE_UM,
        EXTRA_LATENCY_S,
        LOSS_PROBABILITY,
        N_OBSTACLES,
        MIN_OFFSET_UM,
        MIN_R_C_UM,
        MAX_R_S_UM,
        OVERLAPPING,
        GAIN_X_FORWARD,
        GAIN_X_BACKWARD,
        GAIN_Y_FORWARD,
        GAIN_Y_BACKWARD,
        STEP_VARIATION_REL,
        DRIFT_RATE_SIGMA_NM_S,
        MAP_X_FORWARD,
        MAP_X_BACKWARD,
        MAP_Y_FORWARD,
        MAP_Y_BACKWARD,
    ],
};

/// `scenario_obstacles`: the obstacles of each trial.
pub const SCENARIO_OBSTACLES_TABLE: TableDef = TableDef {
    name: "scenario_obstacles",
    columns: &[
        EXPERIMENT, TRIAL, OBSTACLE, CX_UM, CY_UM, R_C_UM, R_S_UM, OFFSET_UM,
    ],
};

/// `clearance`: the exact clearance of each trial ([`Clearance`]).
pub const CLEARANCE_TABLE: TableDef = TableDef {
    name: "clearance",
    columns: &[
        EXPERIMENT,
        TRIAL,
        MIN_RHO_EXACT_UM,
        MIN_MARGIN_UM,
        MIN_MARGIN_SAMPLES_UM,
        NEAREST_OBSTACLE,
        COLLISION_EXACT,
    ],
};

/// Exact clearance of a true trajectory: the trajectory is the polyline through its samples
/// (trace every 0.1 s and the control instants, in time order) and each obstacle's ρ is the
/// segment-to-point distance, so a pass between two samples is not missed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Clearance {
    /// Smallest ρ over the trajectory [µm] (NaN without obstacles).
    pub min_rho_um: f64,
    /// Smallest ρ − r_s over obstacles and the trajectory [µm] (< 0: the safety disc was entered).
    pub min_margin_um: f64,
    /// The same at the samples only [µm].
    pub min_margin_samples_um: f64,
    /// Index of the obstacle of `min_margin_um` (−1 without obstacles).
    pub obstacle: i64,
    /// Some ρ < r_c (a collision) between or at samples.
    pub collision: bool,
}

/// The true trajectory of a trial: trace samples and control instants, in time order.
pub fn true_trajectory(run: &TrialRun) -> Vec<(f64, Vec2)> {
    let mut pts: Vec<(f64, Vec2)> = run
        .trace
        .iter()
        .map(|p| (p.t_s, [p.x_true_um, p.y_true_um]))
        .chain(
            run.steps
                .iter()
                .map(|s| (s.t_s, [s.x_true_um, s.y_true_um])),
        )
        .filter(|(t, p)| t.is_finite() && p[0].is_finite() && p[1].is_finite())
        .collect();
    pts.sort_by(|a, b| a.0.total_cmp(&b.0));
    pts
}

/// [`Clearance`] of the trajectory `pts` ((t_s, position) in time order) with respect to
/// `obstacles`.
pub fn exact_clearance(pts: &[(f64, Vec2)], obstacles: &[Obstacle]) -> Clearance {
    let mut c = Clearance {
        min_rho_um: f64::NAN,
        min_margin_um: f64::NAN,
        min_margin_samples_um: f64::NAN,
        obstacle: -1,
        collision: false,
    };
    for (k, o) in obstacles.iter().enumerate() {
        let centre = o.center_um();
        let sampled = pts
            .iter()
            .map(|(_, p)| norm(sub(*p, centre)))
            .fold(f64::INFINITY, f64::min);
        let exact = pts
            .windows(2)
            .map(|w| segment_distance(w[0].1, w[1].1, centre))
            .fold(sampled, f64::min);
        if !(exact >= c.min_rho_um) {
            c.min_rho_um = exact;
        }
        if !(exact - o.r_s_um() >= c.min_margin_um) {
            c.min_margin_um = exact - o.r_s_um();
            c.obstacle = k as i64;
        }
        // f64::min ignores the initial NaN.
        c.min_margin_samples_um = c.min_margin_samples_um.min(sampled - o.r_s_um());
        c.collision |= exact < o.r_c_um();
    }
    c
}

/// The `scenario_obstacles` row of obstacle `k` of trial `trial` of campaign `exp`, whose
/// centre is `offset_um` from the trial's path.
pub fn scenario_obstacle_row(
    exp: &str,
    trial: u64,
    k: usize,
    o: &Obstacle,
    offset_um: f64,
) -> Vec<(String, Value)> {
    let c = o.center_um();
    SCENARIO_OBSTACLES_TABLE.row(vec![
        Value::Str(exp.into()),
        Value::I64(trial as i64),
        Value::I64(k as i64),
        Value::F64(c[0]),
        Value::F64(c[1]),
        Value::F64(o.r_c_um()),
        Value::F64(o.r_s_um()),
        Value::F64(offset_um),
    ])
}

/// The `clearance` row of trial `trial` of campaign `exp`.
pub fn clearance_row(exp: &str, trial: u64, c: &Clearance) -> Vec<(String, Value)> {
    CLEARANCE_TABLE.row(vec![
        Value::Str(exp.into()),
        Value::I64(trial as i64),
        Value::F64(c.min_rho_um),
        Value::F64(c.min_margin_um),
        Value::F64(c.min_margin_samples_um),
        Value::I64(c.obstacle),
        Value::Bool(c.collision),
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pass_between_two_samples_counts_exactly() {
        // Two samples 10 µm apart, on either side of an obstacle centred 20.5 µm off the chord:
        // each sample is ≈ 21.1 µm away, the closest point of the segment 20.5 µm (r_s = 21).
        let pts = [(0.0, [-5.0, 0.0]), (0.1, [5.0, 0.0])];
        let o = Obstacle::new([0.0, 20.5], 18.0, 21.0).unwrap();
        let c = exact_clearance(&pts, &[o]);
        assert!((c.min_rho_um - 20.5).abs() < 1e-12);
        assert!((c.min_margin_um + 0.5).abs() < 1e-12, "{c:?}");
        assert!(c.min_margin_samples_um > 0.0, "{c:?}");
        assert_eq!(c.obstacle, 0);
        assert!(!c.collision);
        let none = exact_clearance(&pts, &[]);
        assert!(none.min_rho_um.is_nan() && none.obstacle == -1);
    }
}
