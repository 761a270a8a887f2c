//! The report's numbers, computed from the run's tables with polars group-bys: per (experiment,
//! trial) tracking error, speeds, min ρ, input-bound compliance and duration; per experiment the
//! aggregates over trials; per (axis, direction) the sweep and velocity-map fit quality.

use super::tables::{f64s, first_present, has, strs, RunData};
use super::ReportError;
use crate::axis::{Axis, Direction};
// The tables' definitions: trials (`steps`, `trace`, `trials`) and fit (`sweep`,
// `map_residuals`).
use crate::mpc::tables::{self as mt, col as tc};
use crate::store::{EXPERIMENT, TRIAL};
use crate::velocity_map::tables::{self as vt, col as vc};
use polars::prelude::*;
use serde::Serialize;
use std::collections::HashMap;

/// Slack when comparing stored inputs with their bounds [V or Hz]: values are stored as f64 and
/// a bound hit exactly may differ from it by rounding only.
pub const BOUND_TOL: f64 = 1e-9;

/// Input constraints checked for compliance: (15) a_x ∈ [34, 80] V, a_y ∈ [30, 80] V,
/// f ∈ [5, 20] Hz, and the increments (13) |Δa| ≤ 1 V, |Δf| ≤ 5 Hz per control step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct InputBounds {
    pub amplitude_x_v: (f64, f64),
    pub amplitude_y_v: (f64, f64),
    pub frequency_x_hz: (f64, f64),
    pub frequency_y_hz: (f64, f64),
    pub max_amplitude_step_v: f64,
    pub max_frequency_step_hz: f64,
}

impl InputBounds {
    /// The paper's values (13), (15).
    pub const PAPER: InputBounds = InputBounds {
        amplitude_x_v: (34.0, 80.0),
        amplitude_y_v: (30.0, 80.0),
        frequency_x_hz: (5.0, 20.0),
        frequency_y_hz: (5.0, 20.0),
        max_amplitude_step_v: 1.0,
        max_frequency_step_hz: 5.0,
    };
}

impl Default for InputBounds {
    fn default() -> Self {
        InputBounds::PAPER
    }
}

/// Metrics of one trial. `None`: the tables lack the columns needed.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TrialMetrics {
    pub experiment: String,
    pub trial: i64,
    /// From table `trials` (`completed`, `timeout`, `collision`, `stalled`).
    pub outcome: Option<String>,
    /// Control steps (rows of `steps`).
    pub steps: u64,
    /// Last minus first time stamp [s].
    pub duration_s: Option<f64>,
    /// Mean / max distance of the true tip to the path [µm] (`err_um`).
    pub mean_error_um: Option<f64>,
    pub max_error_um: Option<f64>,
    /// True path length / duration [µm/s] (the paper's ‖v‖).
    pub mean_speed_um_s: Option<f64>,
    /// Time mean of `speed_um_s` (map speed at the applied inputs, held between steps) [µm/s].
    pub mean_model_speed_um_s: Option<f64>,
    /// Arclength progress (last − first `s_um`) / duration [µm/s].
    pub progress_speed_um_s: Option<f64>,
    /// Smallest true ρ (`rho_true_um`, else `rho_um`) [µm]; None without obstacle.
    pub min_rho_um: Option<f64>,
    /// Steps with inputs applied (not `stopped`).
    pub applied_steps: Option<u64>,
    /// Applied steps with an input outside (15).
    pub bound_violations: Option<u64>,
    /// Consecutive applied steps whose increment exceeds (13).
    pub increment_violations: Option<u64>,
    /// Table the error, ρ and true speed come from (`trace`, `steps` or `trials`).
    pub source: String,
}

/// Aggregates of one experiment over its trials.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ExperimentMetrics {
    pub experiment: String,
    pub trials: u64,
    /// Trials whose outcome is `completed` (None: no outcomes recorded).
    pub completed: Option<u64>,
    /// Mean over trials of the per-trial mean error [µm].
    pub mean_error_um: Option<f64>,
    /// Worst error over all trials [µm].
    pub max_error_um: Option<f64>,
    /// Means over trials [µm/s].
    pub mean_speed_um_s: Option<f64>,
    pub mean_model_speed_um_s: Option<f64>,
    pub progress_speed_um_s: Option<f64>,
    /// Smallest ρ over all trials [µm].
    pub min_rho_um: Option<f64>,
    /// Smallest safety radius r_s of the experiment's obstacles [µm].
    pub r_s_um: Option<f64>,
    /// min ρ ≥ r_s (None without obstacle or ρ).
    pub clearance_ok: Option<bool>,
    pub applied_steps: Option<u64>,
    pub bound_violations: Option<u64>,
    pub increment_violations: Option<u64>,
    /// Mean and max trial duration [s] (the step completion time for a step experiment).
    pub mean_duration_s: Option<f64>,
    pub max_duration_s: Option<f64>,
}

/// Sweep and map-fit quality of one (axis, direction).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FitQuality {
    pub axis: String,
    pub direction: String,
    /// Sweep rows, distinct amplitudes and frequencies.
    pub points: u64,
    pub amplitudes: u64,
    pub frequencies: u64,
    /// Measured velocity of largest magnitude, signed [µm/s].
    pub extreme_velocity_um_s: Option<f64>,
    /// Mean R² of the position-vs-time regressions (`r2`).
    pub mean_regression_r2: Option<f64>,
    /// Where the fitted values come from (map file name or `map_residuals`).
    pub map_source: Option<String>,
    /// (deg_a, deg_f) of the map.
    pub degree: Option<(usize, usize)>,
    /// Rows compared with the map (amplitude ≥ dead zone).
    pub fitted_points: Option<u64>,
    /// Residual statistics, residual = measured − fitted [µm/s].
    pub rmse_um_s: Option<f64>,
    pub max_abs_residual_um_s: Option<f64>,
    pub r2: Option<f64>,
}

/// Names a hand-written `trials` table may use for `mean_err_um`, `max_err_um` and
/// `violations` (preferred when present).
const HAND_MEAN_ERROR_UM: &str = "mean_error_um";
const HAND_MAX_ERROR_UM: &str = "max_error_um";
const HAND_VIOLATIONS: &str = "constraint_violations";

fn finite(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}

fn get_f(df: &DataFrame, name: &str, i: usize) -> Option<f64> {
    f64s(df, name).and_then(|v| finite(v[i]))
}

fn get_u(df: &DataFrame, name: &str, i: usize) -> Option<u64> {
    get_f(df, name, i).map(|v| v as u64)
}

fn keys(df: &DataFrame) -> Vec<(String, i64)> {
    let e = strs(df, EXPERIMENT.name).unwrap_or_default();
    let t = f64s(df, TRIAL.name).unwrap_or_default();
    e.into_iter().zip(t).map(|(e, t)| (e, t as i64)).collect()
}

fn not_nan(name: &str) -> Expr {
    col(name).filter(col(name).is_not_nan())
}

/// Per-trial error, ρ, true path length and time span of a trajectory frame (`steps` or `trace`).
fn kinematics(df: &DataFrame) -> Result<DataFrame, ReportError> {
    let mut aggs = vec![len().alias("n")];
    if has(df, tc::T_S.name) {
        aggs.push(col(tc::T_S.name).min().alias("t0"));
        aggs.push(col(tc::T_S.name).max().alias("t1"));
    }
    if has(df, tc::ERR_UM.name) {
        aggs.push(not_nan(tc::ERR_UM.name).mean().alias("mean_error_um"));
        aggs.push(not_nan(tc::ERR_UM.name).max().alias("max_error_um"));
    }
    if let Some(rho) = first_present(df, &[tc::RHO_TRUE_UM.name, tc::RHO_UM.name]) {
        aggs.push(not_nan(rho).min().alias("min_rho_um"));
    }
    if has(df, tc::X_TRUE_UM.name) && has(df, tc::Y_TRUE_UM.name) {
        // Polyline length of the true positions, segment by segment within the trial.
        let dx = col(tc::X_TRUE_UM.name) - col(tc::X_TRUE_UM.name).shift(lit(1));
        let dy = col(tc::Y_TRUE_UM.name) - col(tc::Y_TRUE_UM.name).shift(lit(1));
        let d = (dx.pow(2.0) + dy.pow(2.0)).sqrt();
        aggs.push(
            d.clone()
                .filter(d.is_not_nan())
                .sum()
                .alias("true_length_um"),
        );
    }
    let mut lf = df.clone().lazy();
    if has(df, tc::T_S.name) {
        lf = lf.with_column(col(tc::T_S.name).cast(DataType::Float64));
    }
    Ok(lf
        .group_by_stable([col(EXPERIMENT.name), col(TRIAL.name)])
        .agg(aggs)
        .collect()?)
}

/// Per-trial speeds, progress and input compliance from `steps`.
fn step_aggregates(df: &DataFrame, b: &InputBounds) -> Result<DataFrame, ReportError> {
    let mut lf = df.clone().lazy();
    let mut aggs = vec![len().alias("steps")];
    if has(df, tc::T_S.name) {
        // Each speed is held until the next control instant: time mean = Σ v·Δt / Σ Δt.
        let dt = col(tc::T_S.name).shift(lit(-1)) - col(tc::T_S.name);
        if has(df, tc::SPEED_UM_S.name) {
            aggs.push(
                ((col(tc::SPEED_UM_S.name) * dt.clone()).sum() / dt.clone().sum())
                    .alias("mean_model_speed_um_s"),
            );
        }
        if has(df, tc::S_UM.name) {
            aggs.push(
                ((col(tc::S_UM.name).last() - col(tc::S_UM.name).first())
                    / (col(tc::T_S.name).max() - col(tc::T_S.name).min()))
                .alias("progress_speed_um_s"),
            );
        }
    }
    let inputs = [
        tc::AMPLITUDE_X_V.name,
        tc::FREQUENCY_X_HZ.name,
        tc::AMPLITUDE_Y_V.name,
        tc::FREQUENCY_Y_HZ.name,
    ];
    if inputs.iter().all(|c| has(df, c)) {
        // An axis is driven unless it is stopped (safe stop, path end, or switched off): per-axis
        // flags when the table has them, else the step-wide `stopped`.
        let driven = |per_axis: &str| {
            if has(df, per_axis) {
                col(per_axis).cast(DataType::Boolean).not()
            } else if has(df, tc::STOPPED.name) {
                col(tc::STOPPED.name).cast(DataType::Boolean).not()
            } else {
                lit(true)
            }
        };
        lf = lf.with_columns([
            driven(tc::STOPPED_X.name).alias("__on_x"),
            driven(tc::STOPPED_Y.name).alias("__on_y"),
        ]);
        let axes = [
            (
                "__on_x",
                inputs[0],
                b.amplitude_x_v,
                inputs[1],
                b.frequency_x_hz,
            ),
            (
                "__on_y",
                inputs[2],
                b.amplitude_y_v,
                inputs[3],
                b.frequency_y_hz,
            ),
        ];
        let mut outside = lit(false);
        let mut jump = lit(false);
        for (on, ca, (alo, ahi), cf, (flo, fhi)) in axes {
            let out_axis = col(ca)
                .lt(lit(alo - BOUND_TOL))
                .or(col(ca).gt(lit(ahi + BOUND_TOL)))
                .or(col(cf).lt(lit(flo - BOUND_TOL)))
                .or(col(cf).gt(lit(fhi + BOUND_TOL)));
            outside = outside.or(col(on).and(out_axis));
            // (13) compares an applied input with the previous applied one (not across a stop).
            let mut jump_axis = lit(false);
            for (c, max) in [(ca, b.max_amplitude_step_v), (cf, b.max_frequency_step_hz)] {
                let d = col(c) - col(c).shift(lit(1));
                jump_axis = jump_axis
                    .or(d.clone().gt(lit(max + BOUND_TOL)))
                    .or(d.lt(lit(-(max + BOUND_TOL))));
            }
            jump = jump.or(col(on).and(col(on).shift(lit(1))).and(jump_axis));
        }
        let applied = col("__on_x").or(col("__on_y"));
        aggs.push(applied.cast(DataType::UInt32).sum().alias("applied_steps"));
        aggs.push(
            outside
                .cast(DataType::UInt32)
                .sum()
                .alias("bound_violations"),
        );
        aggs.push(
            jump.cast(DataType::UInt32)
                .sum()
                .alias("increment_violations"),
        );
    }
    Ok(lf
        .group_by_stable([col(EXPERIMENT.name), col(TRIAL.name)])
        .agg(aggs)
        .collect()?)
}

/// Per-trial metrics of every trial in the run.
pub fn trial_metrics(
    run: &RunData,
    bounds: &InputBounds,
) -> Result<Vec<TrialMetrics>, ReportError> {
    let mut rows: Vec<TrialMetrics> = Vec::new();
    let mut index: HashMap<(String, i64), usize> = HashMap::new();
    let mut row_of = |rows: &mut Vec<TrialMetrics>, key: &(String, i64)| -> usize {
        *index.entry(key.clone()).or_insert_with(|| {
            rows.push(TrialMetrics {
                experiment: key.0.clone(),
                trial: key.1,
                outcome: None,
                steps: 0,
                duration_s: None,
                mean_error_um: None,
                max_error_um: None,
                mean_speed_um_s: None,
                mean_model_speed_um_s: None,
                progress_speed_um_s: None,
                min_rho_um: None,
                applied_steps: None,
                bound_violations: None,
                increment_violations: None,
                source: String::new(),
            });
            rows.len() - 1
        })
    };
    if let Some(steps) = &run.steps {
        let agg = step_aggregates(steps, bounds)?;
        for (i, key) in keys(&agg).iter().enumerate() {
            let idx = row_of(&mut rows, key);
            let r = &mut rows[idx];
            r.steps = get_u(&agg, "steps", i).unwrap_or(0);
            r.mean_model_speed_um_s = get_f(&agg, "mean_model_speed_um_s", i);
            r.progress_speed_um_s = get_f(&agg, "progress_speed_um_s", i);
            r.applied_steps = get_u(&agg, "applied_steps", i);
            r.bound_violations = get_u(&agg, "bound_violations", i);
            r.increment_violations = get_u(&agg, "increment_violations", i);
        }
    }
    // Error, ρ and true speed from the finest trajectory available.
    let traj = match (&run.trace, &run.steps) {
        (Some(t), _) if has(t, tc::ERR_UM.name) || has(t, tc::X_TRUE_UM.name) => {
            Some((t, mt::TRACE_TABLE.name))
        }
        (_, Some(s)) => Some((s, mt::STEPS_TABLE.name)),
        _ => None,
    };
    if let Some((df, source)) = traj {
        let agg = kinematics(df)?;
        for (i, key) in keys(&agg).iter().enumerate() {
            let idx = row_of(&mut rows, key);
            let r = &mut rows[idx];
            r.source = source.to_string();
            let duration = match (get_f(&agg, "t0", i), get_f(&agg, "t1", i)) {
                (Some(a), Some(b)) => Some(b - a),
                _ => None,
            };
            r.duration_s = duration;
            r.mean_error_um = get_f(&agg, "mean_error_um", i);
            r.max_error_um = get_f(&agg, "max_error_um", i);
            r.min_rho_um = get_f(&agg, "min_rho_um", i);
            r.mean_speed_um_s = match (get_f(&agg, "true_length_um", i), duration) {
                (Some(l), Some(d)) if d > 0.0 => Some(l / d),
                _ => None,
            };
        }
    }
    // Table `trials`: outcomes, and any metric the trajectories could not give.
    if let Some(t) = &run.trials {
        let pick = |names: &[&str], i: usize| -> Option<f64> {
            first_present(t, names).and_then(|n| get_f(t, n, i))
        };
        let outcomes = strs(t, tc::OUTCOME.name);
        for (i, key) in keys(t).iter().enumerate() {
            let idx = row_of(&mut rows, key);
            let r = &mut rows[idx];
            r.outcome = outcomes.as_ref().map(|o| o[i].clone());
            if r.source.is_empty() {
                r.source = mt::TRIALS_TABLE.name.into();
            }
            r.duration_s = r.duration_s.or(pick(&[tc::DURATION_S.name], i));
            r.mean_error_um = r
                .mean_error_um
                .or(pick(&[HAND_MEAN_ERROR_UM, tc::MEAN_ERR_UM.name], i));
            r.max_error_um = r
                .max_error_um
                .or(pick(&[HAND_MAX_ERROR_UM, tc::MAX_ERR_UM.name], i));
            r.mean_speed_um_s = r.mean_speed_um_s.or(pick(&[tc::MEAN_SPEED_UM_S.name], i));
            r.mean_model_speed_um_s = r
                .mean_model_speed_um_s
                .or(pick(&[tc::MEAN_MODEL_SPEED_UM_S.name], i));
            r.progress_speed_um_s = r
                .progress_speed_um_s
                .or(pick(&[tc::PROGRESS_SPEED_UM_S.name], i));
            r.min_rho_um = r.min_rho_um.or(pick(&[tc::MIN_RHO_UM.name], i));
            if r.steps == 0 {
                r.steps = pick(&[tc::STEPS.name], i).map_or(0, |v| v as u64);
            }
            if r.bound_violations.is_none() {
                r.bound_violations =
                    pick(&[HAND_VIOLATIONS, tc::VIOLATIONS.name], i).map(|v| v as u64);
            }
        }
    }
    rows.sort_by(|a, b| (&a.experiment, a.trial).cmp(&(&b.experiment, b.trial)));
    Ok(rows)
}

fn opt_series(name: &str, v: Vec<Option<f64>>) -> Column {
    Series::new(name.into(), v).into()
}

/// Aggregates per experiment (a polars group-by over the trial rows).
pub fn experiment_metrics(
    run: &RunData,
    trials: &[TrialMetrics],
) -> Result<Vec<ExperimentMetrics>, ReportError> {
    if trials.is_empty() {
        return Ok(Vec::new());
    }
    let f = |g: fn(&TrialMetrics) -> Option<f64>| trials.iter().map(g).collect::<Vec<_>>();
    let u = |g: fn(&TrialMetrics) -> Option<u64>| {
        trials
            .iter()
            .map(|t| g(t).map(|v| v as f64))
            .collect::<Vec<_>>()
    };
    let df = DataFrame::new_infer_height(vec![
        Column::new(
            EXPERIMENT.name.into(),
            trials
                .iter()
                .map(|t| t.experiment.clone())
                .collect::<Vec<_>>(),
        ),
        opt_series(
            "completed",
            trials
                .iter()
                .map(|t| t.outcome.as_ref().map(|o| (o == "completed") as u8 as f64))
                .collect(),
        ),
        opt_series("mean_error_um", f(|t| t.mean_error_um)),
        opt_series("max_error_um", f(|t| t.max_error_um)),
        opt_series("mean_speed_um_s", f(|t| t.mean_speed_um_s)),
        opt_series("mean_model_speed_um_s", f(|t| t.mean_model_speed_um_s)),
        opt_series("progress_speed_um_s", f(|t| t.progress_speed_um_s)),
        opt_series("min_rho_um", f(|t| t.min_rho_um)),
        opt_series("applied_steps", u(|t| t.applied_steps)),
        opt_series("bound_violations", u(|t| t.bound_violations)),
        opt_series("increment_violations", u(|t| t.increment_violations)),
        opt_series("duration_s", f(|t| t.duration_s)),
    ])?;
    // Sums of an all-null column are 0 in polars; count non-nulls to tell "none recorded".
    let counted = |name: &str| col(name).is_not_null().cast(DataType::UInt32).sum();
    let agg = df
        .lazy()
        .group_by_stable([col(EXPERIMENT.name)])
        .agg([
            len().alias("trials"),
            col("completed").sum().alias("completed"),
            counted("completed").alias("completed_n"),
            col("mean_error_um").mean(),
            col("max_error_um").max(),
            col("mean_speed_um_s").mean(),
            col("mean_model_speed_um_s").mean(),
            col("progress_speed_um_s").mean(),
            col("min_rho_um").min(),
            col("applied_steps").sum(),
            counted("applied_steps").alias("applied_n"),
            col("bound_violations").sum(),
            counted("bound_violations").alias("bound_n"),
            col("increment_violations").sum(),
            counted("increment_violations").alias("increment_n"),
            col("duration_s").mean().alias("mean_duration_s"),
            col("duration_s").max().alias("max_duration_s"),
        ])
        .sort([EXPERIMENT.name], Default::default())
        .collect()?;
    let names = strs(&agg, EXPERIMENT.name).unwrap_or_default();
    let mut out = Vec::new();
    for (i, experiment) in names.into_iter().enumerate() {
        let when_counted =
            |v: &str, n: &str| get_u(&agg, n, i).filter(|&n| n > 0).and(get_u(&agg, v, i));
        let r_s_um = run
            .obstacles_of(&experiment)
            .iter()
            .map(|o| o[3])
            .filter(|r| r.is_finite())
            .reduce(f64::min);
        let min_rho_um = get_f(&agg, "min_rho_um", i);
        out.push(ExperimentMetrics {
            trials: get_u(&agg, "trials", i).unwrap_or(0),
            completed: when_counted("completed", "completed_n"),
            mean_error_um: get_f(&agg, "mean_error_um", i),
            max_error_um: get_f(&agg, "max_error_um", i),
            mean_speed_um_s: get_f(&agg, "mean_speed_um_s", i),
            mean_model_speed_um_s: get_f(&agg, "mean_model_speed_um_s", i),
            progress_speed_um_s: get_f(&agg, "progress_speed_um_s", i),
            min_rho_um,
            r_s_um,
            clearance_ok: match (min_rho_um, r_s_um) {
                (Some(rho), Some(rs)) => Some(rho >= rs),
                _ => None,
            },
            applied_steps: when_counted("applied_steps", "applied_n"),
            bound_violations: when_counted("bound_violations", "bound_n"),
            increment_violations: when_counted("increment_violations", "increment_n"),
            mean_duration_s: get_f(&agg, "mean_duration_s", i),
            max_duration_s: get_f(&agg, "max_duration_s", i),
            experiment,
        });
    }
    Ok(out)
}

/// Residual statistics per (axis, direction) of a frame with `axis, direction, velocity_um_s`
/// and `fitted_um_s` (null where not fitted).
fn residual_stats(df: DataFrame) -> Result<DataFrame, ReportError> {
    let fitted = col(vc::FITTED_UM_S.name).is_not_null();
    let v = col(vc::VELOCITY_UM_S.name).filter(fitted.clone());
    let res = (col(vc::VELOCITY_UM_S.name) - col(vc::FITTED_UM_S.name)).filter(fitted.clone());
    Ok(df
        .lazy()
        .group_by_stable([col(vc::AXIS.name), col(vc::DIRECTION.name)])
        .agg([
            fitted.cast(DataType::UInt32).sum().alias("fitted_points"),
            res.clone().pow(2.0).mean().sqrt().alias("rmse_um_s"),
            res.clone()
                .pow(2.0)
                .max()
                .sqrt()
                .alias("max_abs_residual_um_s"),
            (lit(1.0) - res.pow(2.0).sum() / (v.clone() - v.mean()).pow(2.0).sum()).alias("r2"),
        ])
        .collect()?)
}

/// Sweep and fit quality per (axis, direction).
pub fn fit_quality(run: &RunData) -> Result<Vec<FitQuality>, ReportError> {
    let Some(sweep) = &run.sweep else {
        return Ok(Vec::new());
    };
    for c in [
        vc::AXIS.name,
        vc::DIRECTION.name,
        vc::AMPLITUDE_V.name,
        vc::FREQUENCY_HZ.name,
        vc::VELOCITY_UM_S.name,
    ] {
        if !has(sweep, c) {
            return Err(ReportError::Table {
                table: vt::SWEEP_TABLE.name.into(),
                reason: format!("missing column `{c}`"),
            });
        }
    }
    let sweep = sweep
        .clone()
        .lazy()
        .with_columns([
            col(vc::AXIS.name).cast(DataType::String),
            col(vc::DIRECTION.name).cast(DataType::String),
            col(vc::AMPLITUDE_V.name).cast(DataType::Float64),
            col(vc::FREQUENCY_HZ.name).cast(DataType::Float64),
            col(vc::VELOCITY_UM_S.name).cast(DataType::Float64),
        ])
        .collect()?;
    let mut aggs = vec![
        len().alias("points"),
        col(vc::AMPLITUDE_V.name).n_unique().alias("amplitudes"),
        col(vc::FREQUENCY_HZ.name).n_unique().alias("frequencies"),
        col(vc::VELOCITY_UM_S.name).max().alias("v_max"),
        col(vc::VELOCITY_UM_S.name).min().alias("v_min"),
    ];
    if has(&sweep, vc::R2.name) {
        aggs.push(not_nan(vc::R2.name).mean().alias("mean_regression_r2"));
    }
    let agg = sweep
        .clone()
        .lazy()
        .group_by_stable([col(vc::AXIS.name), col(vc::DIRECTION.name)])
        .agg(aggs)
        .sort(
            [vc::AXIS.name, vc::DIRECTION.name],
            SortMultipleOptions::default().with_order_descending_multi([false, true]),
        )
        .collect()?;
    // Fitted values: from the map file when present, else from table `map_residuals`.
    let (stats, source) = if let Some(m) = &run.maps {
        let axes = strs(&sweep, vc::AXIS.name).unwrap_or_default();
        let dirs = strs(&sweep, vc::DIRECTION.name).unwrap_or_default();
        let a = f64s(&sweep, vc::AMPLITUDE_V.name).unwrap_or_default();
        let f = f64s(&sweep, vc::FREQUENCY_HZ.name).unwrap_or_default();
        let fitted: Vec<Option<f64>> = (0..sweep.height())
            .map(|i| {
                let axis: Axis = axes[i].parse().ok()?;
                let dir: Direction = dirs[i].parse().ok()?;
                let map = m.maps.get(axis, dir)?;
                // Rows in the dead zone are not fitted (the map is 0 there by definition).
                (a[i] >= map.dead_zone_v()).then(|| map.velocity_um_s(a[i], f[i]))
            })
            .collect();
        let mut df = sweep.select([vc::AXIS.name, vc::DIRECTION.name, vc::VELOCITY_UM_S.name])?;
        df.with_column(Series::new(vc::FITTED_UM_S.name.into(), fitted).into())?;
        (Some(residual_stats(df)?), Some(m.file.clone()))
    } else if let Some(r) = &run.map_residuals {
        let ok = [
            vc::AXIS.name,
            vc::DIRECTION.name,
            vc::VELOCITY_UM_S.name,
            vc::FITTED_UM_S.name,
        ]
        .iter()
        .all(|c| has(r, c));
        if ok {
            let df = r
                .clone()
                .lazy()
                .select([
                    col(vc::AXIS.name).cast(DataType::String),
                    col(vc::DIRECTION.name).cast(DataType::String),
                    col(vc::VELOCITY_UM_S.name).cast(DataType::Float64),
                    col(vc::FITTED_UM_S.name).cast(DataType::Float64),
                ])
                .collect()?;
            (
                Some(residual_stats(df)?),
                Some(vt::MAP_RESIDUALS_TABLE.name.to_string()),
            )
        } else {
            (None, None)
        }
    } else {
        (None, None)
    };
    let stat_rows: HashMap<(String, String), usize> = stats
        .as_ref()
        .map(|s| {
            strs(s, vc::AXIS.name)
                .unwrap_or_default()
                .into_iter()
                .zip(strs(s, vc::DIRECTION.name).unwrap_or_default())
                .enumerate()
                .map(|(i, k)| (k, i))
                .collect()
        })
        .unwrap_or_default();
    let axes = strs(&agg, vc::AXIS.name).unwrap_or_default();
    let dirs = strs(&agg, vc::DIRECTION.name).unwrap_or_default();
    let mut out = Vec::new();
    for i in 0..agg.height() {
        let (vmax, vmin) = (get_f(&agg, "v_max", i), get_f(&agg, "v_min", i));
        let extreme = match (vmax, vmin) {
            (Some(hi), Some(lo)) => Some(if hi.abs() >= lo.abs() { hi } else { lo }),
            (a, b) => a.or(b),
        };
        let key = (axes[i].clone(), dirs[i].clone());
        let srow = stat_rows.get(&key).copied();
        let stat = |name: &str| srow.and_then(|j| get_f(stats.as_ref()?, name, j));
        let degree = run.maps.as_ref().and_then(|m| {
            let map = m.maps.get(key.0.parse().ok()?, key.1.parse().ok()?)?;
            Some(map.degree())
        });
        out.push(FitQuality {
            points: get_u(&agg, "points", i).unwrap_or(0),
            amplitudes: get_u(&agg, "amplitudes", i).unwrap_or(0),
            frequencies: get_u(&agg, "frequencies", i).unwrap_or(0),
            extreme_velocity_um_s: extreme,
            mean_regression_r2: get_f(&agg, "mean_regression_r2", i),
            map_source: srow.and(source.clone()),
            degree,
            fitted_points: stat("fitted_points").map(|v| v as u64),
            rmse_um_s: stat("rmse_um_s"),
            max_abs_residual_um_s: stat("max_abs_residual_um_s"),
            r2: stat("r2"),
            axis: key.0,
            direction: key.1,
        });
    }
    Ok(out)
}
