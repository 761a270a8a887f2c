//! The trial tables (`docs/scripting.md`, "Trials"): `steps` (one row per control step,
//! [`StepRecord`]), `trace` (the true trajectory every 0.1 s, [`TracePoint`]) and `trials` (one
//! summary row per trial, [`TrialSummary`]) — each table's name and columns defined once here,
//! with the function that builds its frame; writers and the report use these definitions.

use super::closed_loop::{StepRecord, TracePoint, TrialSummary};
use crate::store::{ColumnDef, TableDef};
use polars::prelude::*;

/// Column definitions of the trial tables (a name shared by two tables is one definition).
pub mod col {
    use crate::store::ColumnDef;
    pub use crate::store::{EXPERIMENT, TRIAL};

    pub const K: ColumnDef = ColumnDef::i64("k");
    pub const T_S: ColumnDef = ColumnDef::f64("t_s");
    pub const X_UM: ColumnDef = ColumnDef::f64("x_um");
    pub const Y_UM: ColumnDef = ColumnDef::f64("y_um");
    pub const X_TRUE_UM: ColumnDef = ColumnDef::f64("x_true_um");
    pub const Y_TRUE_UM: ColumnDef = ColumnDef::f64("y_true_um");
    pub const XS_UM: ColumnDef = ColumnDef::f64("xs_um");
    pub const YS_UM: ColumnDef = ColumnDef::f64("ys_um");
    pub const S_UM: ColumnDef = ColumnDef::f64("s_um");
    pub const ERR_UM: ColumnDef = ColumnDef::f64("err_um");
    pub const VX_UM_S: ColumnDef = ColumnDef::f64("vx_um_s");
    pub const VY_UM_S: ColumnDef = ColumnDef::f64("vy_um_s");
    pub const SPEED_UM_S: ColumnDef = ColumnDef::f64("speed_um_s");
    pub const AMPLITUDE_X_V: ColumnDef = ColumnDef::f64("amplitude_x_v");
    pub const FREQUENCY_X_HZ: ColumnDef = ColumnDef::f64("frequency_x_hz");
    pub const AMPLITUDE_Y_V: ColumnDef = ColumnDef::f64("amplitude_y_v");
    pub const FREQUENCY_Y_HZ: ColumnDef = ColumnDef::f64("frequency_y_hz");
    pub const DIR_X: ColumnDef = ColumnDef::str("dir_x");
    pub const DIR_Y: ColumnDef = ColumnDef::str("dir_y");
    pub const TH_S: ColumnDef = ColumnDef::f64("th_s");
    pub const CASE: ColumnDef = ColumnDef::i64("case");
    pub const RHO_UM: ColumnDef = ColumnDef::f64("rho_um");
    pub const RHO_TRUE_UM: ColumnDef = ColumnDef::f64("rho_true_um");
    pub const QP_STATUS: ColumnDef = ColumnDef::str("qp_status");
    pub const QP_DETAIL: ColumnDef = ColumnDef::str("qp_detail");
    pub const QP_ITERS: ColumnDef = ColumnDef::i64("qp_iters");
    pub const SOLVE_US: ColumnDef = ColumnDef::f64("solve_us");
    pub const STEP_US: ColumnDef = ColumnDef::f64("step_us");
    pub const MEASUREMENT_AGE_S: ColumnDef = ColumnDef::f64("measurement_age_s");
    pub const STOPPED: ColumnDef = ColumnDef::bool("stopped");
    pub const STOPPED_X: ColumnDef = ColumnDef::bool("stopped_x");
    pub const STOPPED_Y: ColumnDef = ColumnDef::bool("stopped_y");
    pub const MAP_GAIN_X: ColumnDef = ColumnDef::f64("map_gain_x");
    pub const MAP_GAIN_Y: ColumnDef = ColumnDef::f64("map_gain_y");
    pub const COMPUTE_S: ColumnDef = ColumnDef::f64("compute_s");
    pub const FRAME_AGE_S: ColumnDef = ColumnDef::f64("frame_age_s");
    pub const LATE_S: ColumnDef = ColumnDef::f64("late_s");
    pub const DEADLINE_MISS: ColumnDef = ColumnDef::bool("deadline_miss");

    pub const SEED: ColumnDef = ColumnDef::str("seed");
    pub const PATH: ColumnDef = ColumnDef::str("path");
    pub const OUTCOME: ColumnDef = ColumnDef::str("outcome");
    pub const MEAN_ERR_UM: ColumnDef = ColumnDef::f64("mean_err_um");
    pub const MAX_ERR_UM: ColumnDef = ColumnDef::f64("max_err_um");
    pub const MEAN_SPEED_UM_S: ColumnDef = ColumnDef::f64("mean_speed_um_s");
    pub const MEAN_MODEL_SPEED_UM_S: ColumnDef = ColumnDef::f64("mean_model_speed_um_s");
    pub const PROGRESS_SPEED_UM_S: ColumnDef = ColumnDef::f64("progress_speed_um_s");
    pub const END_DISTANCE_UM: ColumnDef = ColumnDef::f64("end_distance_um");
    pub const REASON: ColumnDef = ColumnDef::str("reason");
    pub const MIN_RHO_UM: ColumnDef = ColumnDef::f64("min_rho_um");
    pub const DURATION_S: ColumnDef = ColumnDef::f64("duration_s");
    pub const STEPS: ColumnDef = ColumnDef::i64("steps");
    pub const VIOLATIONS: ColumnDef = ColumnDef::i64("violations");
    pub const CLEARANCE_VIOLATIONS: ColumnDef = ColumnDef::i64("clearance_violations");
    pub const SAFE_STOPS: ColumnDef = ColumnDef::i64("safe_stops");
    pub const QP_FALLBACKS: ColumnDef = ColumnDef::i64("qp_fallbacks");
    pub const MEAN_SOLVE_US: ColumnDef = ColumnDef::f64("mean_solve_us");
    pub const MAX_SOLVE_US: ColumnDef = ColumnDef::f64("max_solve_us");
    pub const STOP_LATENCY_S: ColumnDef = ColumnDef::f64("stop_latency_s");
    pub const DEADLINE_MISSES: ColumnDef = ColumnDef::i64("deadline_misses");
}

use col::*;

/// `steps`: one row per control step of a trial.
pub const STEPS_TABLE: TableDef = TableDef {
    name: "steps",
    columns: &[
        EXPERIMENT,
        TRIAL,
        K,
        T_S,
        X_UM,
        Y_UM,
        X_TRUE_UM,
        Y_TRUE_UM,
        XS_UM,
        YS_UM,
        S_UM,
        ERR_UM,
        VX_UM_S,
        VY_UM_S,
        SPEED_UM_S,
        AMPLITUDE_X_V,
        FREQUENCY_X_HZ,
        AMPLITUDE_Y_V,
        FREQUENCY_Y_HZ,
        DIR_X,
        DIR_Y,
        TH_S,
        CASE,
        RHO_UM,
        RHO_TRUE_UM,
        QP_STATUS,
        QP_DETAIL,
        QP_ITERS,
        SOLVE_US,
        STEP_US,
        MEASUREMENT_AGE_S,
        STOPPED,
        STOPPED_X,
        STOPPED_Y,
        MAP_GAIN_X,
        MAP_GAIN_Y,
        COMPUTE_S,
        FRAME_AGE_S,
        LATE_S,
        DEADLINE_MISS,
    ],
};

/// `trace`: the true trajectory of a trial every 0.1 s.
pub const TRACE_TABLE: TableDef = TableDef {
    name: "trace",
    columns: &[
        EXPERIMENT,
        TRIAL,
        T_S,
        X_TRUE_UM,
        Y_TRUE_UM,
        ERR_UM,
        RHO_TRUE_UM,
    ],
};

/// `trials`: one summary row per trial.
pub const TRIALS_TABLE: TableDef = TableDef {
    name: "trials",
    columns: &[
        EXPERIMENT,
        TRIAL,
        SEED,
        PATH,
        OUTCOME,
        MEAN_ERR_UM,
        MAX_ERR_UM,
        MEAN_SPEED_UM_S,
        MEAN_MODEL_SPEED_UM_S,
        PROGRESS_SPEED_UM_S,
        END_DISTANCE_UM,
        REASON,
        MIN_RHO_UM,
        DURATION_S,
        STEPS,
        VIOLATIONS,
        CLEARANCE_VIOLATIONS,
        SAFE_STOPS,
        QP_FALLBACKS,
        MEAN_SOLVE_US,
        MAX_SOLVE_US,
        STOP_LATENCY_S,
        DEADLINE_MISSES,
    ],
};

/// The `steps` rows of experiment `exp`.
pub fn steps_frame(exp: &str, rows: &[StepRecord]) -> PolarsResult<DataFrame> {
    fn of<T>(rows: &[StepRecord], f: impl Fn(&StepRecord) -> T) -> Vec<T> {
        rows.iter().map(f).collect()
    }
    let f = |c: ColumnDef, g: fn(&StepRecord) -> f64| c.column(of(rows, g));
    let i = |c: ColumnDef, g: fn(&StepRecord) -> i64| c.column(of(rows, g));
    let b = |c: ColumnDef, g: fn(&StepRecord) -> bool| c.column(of(rows, g));
    let s = |c: ColumnDef, g: for<'r> fn(&'r StepRecord) -> &'r str| {
        c.column(rows.iter().map(g).collect::<Vec<&str>>())
    };
    STEPS_TABLE.frame(vec![
        EXPERIMENT.column(vec![exp; rows.len()]),
        i(TRIAL, |r| r.trial as i64),
        i(K, |r| r.k as i64),
        f(T_S, |r| r.t_s),
        f(X_UM, |r| r.x_um),
        f(Y_UM, |r| r.y_um),
        f(X_TRUE_UM, |r| r.x_true_um),
        f(Y_TRUE_UM, |r| r.y_true_um),
        f(XS_UM, |r| r.xs_um),
        f(YS_UM, |r| r.ys_um),
        f(S_UM, |r| r.s_um),
        f(ERR_UM, |r| r.err_um),
        f(VX_UM_S, |r| r.vx_um_s),
        f(VY_UM_S, |r| r.vy_um_s),
        f(SPEED_UM_S, |r| r.speed_um_s),
        f(AMPLITUDE_X_V, |r| r.amplitude_x_v),
        f(FREQUENCY_X_HZ, |r| r.frequency_x_hz),
        f(AMPLITUDE_Y_V, |r| r.amplitude_y_v),
        f(FREQUENCY_Y_HZ, |r| r.frequency_y_hz),
        s(DIR_X, |r| r.dir_x.as_str()),
        s(DIR_Y, |r| r.dir_y.as_str()),
        f(TH_S, |r| r.th_s),
        i(CASE, |r| r.case as i64),
        f(RHO_UM, |r| r.rho_um),
        f(RHO_TRUE_UM, |r| r.rho_true_um),
        s(QP_STATUS, |r| r.qp_status.as_str()),
        s(QP_DETAIL, |r| r.qp_detail.as_str()),
        i(QP_ITERS, |r| r.qp_iters as i64),
        f(SOLVE_US, |r| r.solve_us),
        f(STEP_US, |r| r.step_us),
        f(MEASUREMENT_AGE_S, |r| r.measurement_age_s),
        b(STOPPED, |r| r.stopped),
        b(STOPPED_X, |r| r.stopped_x),
        b(STOPPED_Y, |r| r.stopped_y),
        f(MAP_GAIN_X, |r| r.map_gain_x),
        f(MAP_GAIN_Y, |r| r.map_gain_y),
        f(COMPUTE_S, |r| r.compute_s),
        f(FRAME_AGE_S, |r| r.frame_age_s),
        f(LATE_S, |r| r.late_s),
        b(DEADLINE_MISS, |r| r.deadline_miss),
    ])
}

/// The `trace` rows of experiment `exp`.
pub fn trace_frame(exp: &str, rows: &[TracePoint]) -> PolarsResult<DataFrame> {
    let f =
        |c: ColumnDef, g: fn(&TracePoint) -> f64| c.column(rows.iter().map(g).collect::<Vec<_>>());
    TRACE_TABLE.frame(vec![
        EXPERIMENT.column(vec![exp; rows.len()]),
        TRIAL.column(rows.iter().map(|r| r.trial as i64).collect::<Vec<_>>()),
        f(T_S, |r| r.t_s),
        f(X_TRUE_UM, |r| r.x_true_um),
        f(Y_TRUE_UM, |r| r.y_true_um),
        f(ERR_UM, |r| r.err_um),
        f(RHO_TRUE_UM, |r| r.rho_true_um),
    ])
}

/// The `trials` row of trial `s` of experiment `exp`.
pub fn trials_frame(exp: &str, s: &TrialSummary) -> PolarsResult<DataFrame> {
    TRIALS_TABLE.frame(vec![
        EXPERIMENT.column([exp]),
        TRIAL.column([s.trial as i64]),
        SEED.column([s.seed.to_string()]),
        PATH.column([s.path.as_str()]),
        OUTCOME.column([s.outcome.as_str()]),
        MEAN_ERR_UM.column([s.mean_error_um]),
        MAX_ERR_UM.column([s.max_error_um]),
        MEAN_SPEED_UM_S.column([s.mean_speed_um_s]),
        MEAN_MODEL_SPEED_UM_S.column([s.mean_model_speed_um_s]),
        PROGRESS_SPEED_UM_S.column([s.progress_speed_um_s]),
        END_DISTANCE_UM.column([s.end_distance_um]),
        REASON.column([s.reason.as_str()]),
        MIN_RHO_UM.column([s.min_rho_um]),
        DURATION_S.column([s.duration_s]),
        STEPS.column([s.steps as i64]),
        VIOLATIONS.column([s.constraint_violations as i64]),
        CLEARANCE_VIOLATIONS.column([s.clearance_violations as i64]),
        SAFE_STOPS.column([s.safe_stops as i64]),
        QP_FALLBACKS.column([s.qp_fallbacks as i64]),
        MEAN_SOLVE_US.column([s.mean_solve_us]),
        MAX_SOLVE_US.column([s.max_solve_us]),
        STOP_LATENCY_S.column([s.stop_latency_s]),
        DEADLINE_MISSES.column([s.deadline_misses as i64]),
    ])
}
