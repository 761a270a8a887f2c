//! The paper's figures built from a run's tables: Fig. 2 velocity maps with the sweep points,
//! Fig. 5 eight-shape trajectories and repeatability, Fig. 6 tracking error and speed over time,
//! Fig. 7 obstacle trials with the r_c and r_s circles, Fig. 8 their repeatability, Fig. 9 ρ(t)
//! with r_s, Fig. 10 the sawtooth inputs with the bounds (15). Each builder returns a
//! [`FigureSpec`] or [`ReportError::FigureUnavailable`] naming what is missing.

use super::canvas::{color, Disc, FigureSpec, HLine, Line, Markers, Panel, Stroke};
use super::metrics::{trial_metrics, InputBounds};
use super::tables::{f64s, first_present, has, per_trial, strs, RunData};
use super::ReportError;
use crate::axis::{Axis, Direction, VelocityModel};
// Columns of the trial tables (`steps`, `trace`, `trials`).
use crate::mpc::tables::{col as tc, STEPS_TABLE};
use crate::store::TableDef;
use crate::velocity_map::tables::{col as vc, MAP_RESIDUALS_TABLE, SWEEP_TABLE};
use plotters::style::{RGBColor, BLACK};
use polars::prelude::DataFrame;

/// The figures the report draws, by paper number.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum FigureId {
    /// Fig. 2: velocity maps per axis and direction with the sweep points.
    VelocityMaps,
    /// Fig. 5: eight-shape trajectories of all trials and their repeatability.
    EightTrajectories,
    /// Fig. 6: tracking error and speed over time.
    EightErrorSpeed,
    /// Fig. 7: obstacle trials with obstacle and safety circles.
    ObstacleTrials,
    /// Fig. 8: repeatability of the obstacle trials.
    ObstacleRepeatability,
    /// Fig. 9: ρ(t) with the r_s line.
    Rho,
    /// Fig. 10: sawtooth inputs with their bounds (15).
    Inputs,
}

impl FigureId {
    pub const ALL: [FigureId; 7] = [
        FigureId::VelocityMaps,
        FigureId::EightTrajectories,
        FigureId::EightErrorSpeed,
        FigureId::ObstacleTrials,
        FigureId::ObstacleRepeatability,
        FigureId::Rho,
        FigureId::Inputs,
    ];

    /// The paper's figure number.
    pub fn number(self) -> u32 {
        match self {
            FigureId::VelocityMaps => 2,
            FigureId::EightTrajectories => 5,
            FigureId::EightErrorSpeed => 6,
            FigureId::ObstacleTrials => 7,
            FigureId::ObstacleRepeatability => 8,
            FigureId::Rho => 9,
            FigureId::Inputs => 10,
        }
    }

    pub fn from_number(n: u32) -> Result<FigureId, ReportError> {
        FigureId::ALL
            .into_iter()
            .find(|f| f.number() == n)
            .ok_or(ReportError::UnknownFigure(n))
    }

    /// File stem under `<run>/figures/`.
    pub fn file_stem(self) -> &'static str {
        match self {
            FigureId::VelocityMaps => "fig02_velocity_maps",
            FigureId::EightTrajectories => "fig05_eight_trajectories",
            FigureId::EightErrorSpeed => "fig06_error_speed",
            FigureId::ObstacleTrials => "fig07_obstacle_trials",
            FigureId::ObstacleRepeatability => "fig08_obstacle_repeatability",
            FigureId::Rho => "fig09_rho",
            FigureId::Inputs => "fig10_inputs",
        }
    }

    /// One-line description (report.md captions).
    pub fn caption(self) -> &'static str {
        match self {
            FigureId::VelocityMaps => "Velocity maps per axis and direction with the sweep points",
            FigureId::EightTrajectories => {
                "Eight-shape trajectories of all trials and repeatability"
            }
            FigureId::EightErrorSpeed => "Tracking error and speed over time, all trials",
            FigureId::ObstacleTrials => {
                "Obstacle trials with obstacle (r_c) and safety (r_s) circles"
            }
            FigureId::ObstacleRepeatability => {
                "Repeatability of the obstacle trials near the obstacle"
            }
            FigureId::Rho => "Distance ρ from the tip to the obstacle centre, with r_s",
            FigureId::Inputs => "Sawtooth inputs a_x, f_x, a_y, f_y with the bounds (15)",
        }
    }
}

/// Builds the description of figure `id` from the run's tables.
pub fn build(run: &RunData, id: FigureId, bounds: &InputBounds) -> Result<FigureSpec, ReportError> {
    match id {
        FigureId::VelocityMaps => velocity_maps(run),
        FigureId::EightTrajectories => eight_trajectories(run),
        FigureId::EightErrorSpeed => error_speed(run),
        FigureId::ObstacleTrials => obstacle_trials(run, false),
        FigureId::ObstacleRepeatability => obstacle_trials(run, true),
        FigureId::Rho => rho(run),
        FigureId::Inputs => inputs(run, bounds),
    }
}

fn unavailable<T>(id: FigureId, reason: impl Into<String>) -> Result<T, ReportError> {
    Err(ReportError::FigureUnavailable {
        figure: id.number(),
        reason: reason.into(),
    })
}

/// [`unavailable`]: the run has no table `def`.
fn no_table<T>(id: FigureId, def: TableDef) -> Result<T, ReportError> {
    unavailable(id, format!("no `{}` table in this run", def.name))
}

const REFERENCE: RGBColor = RGBColor(20, 20, 20);
const BOUND: RGBColor = RGBColor(200, 30, 30);
const OBSTACLE: RGBColor = RGBColor(240, 200, 40);
const SAFETY: RGBColor = RGBColor(200, 30, 30);
const MAP_SAMPLES: usize = 120;
/// Legends list trials one by one up to this many; beyond it one entry says how many.
const MAX_TRIAL_LEGEND: usize = 10;

fn trial_label(i: usize, n: usize, trial: i64) -> Option<String> {
    if n <= MAX_TRIAL_LEGEND {
        Some(format!("trial {trial}"))
    } else if i == 0 {
        Some(format!("{n} trials"))
    } else {
        None
    }
}

fn zip(x: &[f64], y: &[f64]) -> Vec<(f64, f64)> {
    x.iter().copied().zip(y.iter().copied()).collect()
}

/// Times relative to the first finite one.
fn relative(t: &[f64]) -> Vec<f64> {
    let t0 = t.iter().copied().find(|v| v.is_finite()).unwrap_or(0.0);
    t.iter().map(|v| v - t0).collect()
}

/// A value held from each instant to the next (staircase).
fn staircase(t: &[f64], v: &[f64]) -> Vec<(f64, f64)> {
    let mut out = Vec::with_capacity(2 * t.len());
    for i in 0..t.len() {
        out.push((t[i], v[i]));
        if let Some(&next) = t.get(i + 1) {
            out.push((next, v[i]));
        }
    }
    out
}

/// Per-trial frames of an experiment's trajectory: `trace` when it covers the experiment and has
/// positions, else `steps`.
fn trajectory_frames(
    run: &RunData,
    experiment: &str,
    need: &[&str],
) -> Result<Vec<(i64, DataFrame)>, ReportError> {
    if let Some(trace) = &run.trace {
        if need.iter().all(|c| has(trace, c)) {
            let parts = per_trial(trace, experiment)?;
            if !parts.is_empty() {
                return Ok(parts);
            }
        }
    }
    match &run.steps {
        Some(steps) => per_trial(steps, experiment),
        None => Ok(Vec::new()),
    }
}

/// True positions when recorded (simulation), else the controller's estimate.
fn xy(df: &DataFrame) -> Option<Vec<(f64, f64)>> {
    for (x, y) in [
        (tc::X_TRUE_UM.name, tc::Y_TRUE_UM.name),
        (tc::X_UM.name, tc::Y_UM.name),
    ] {
        if let (Some(xs), Some(ys)) = (f64s(df, x), f64s(df, y)) {
            if xs.iter().any(|v| v.is_finite()) {
                return Some(zip(&xs, &ys));
            }
        }
    }
    None
}

fn reference_line(points: Option<Vec<(f64, f64)>>) -> Option<Line> {
    points.map(|points| Line {
        label: Some("reference".into()),
        points,
        color: REFERENCE,
        width: 3,
        stroke: Stroke::Solid,
    })
}

/// A radius for a legend: at most two decimals, none when whole (20 µm, 17.87 µm).
fn short(v: f64) -> f64 {
    (v * 100.0).round() / 100.0
}

/// Obstacle (r_c, filled) and safety (r_s, dashed) discs of (cx, cy, r_c, r_s) [µm].
fn obstacle_discs(obstacles: &[[f64; 4]]) -> Vec<Disc> {
    let mut out = Vec::new();
    for (i, o) in obstacles.iter().enumerate() {
        out.push(Disc {
            label: (i == 0).then(|| format!("obstacle r_c = {} µm", short(o[2]))),
            center: (o[0], o[1]),
            radius: o[2],
            color: OBSTACLE,
            filled: true,
            stroke: Stroke::Solid,
        });
        out.push(Disc {
            label: (i == 0).then(|| format!("safety r_s = {} µm", short(o[3]))),
            center: (o[0], o[1]),
            radius: o[3],
            color: SAFETY,
            filled: false,
            stroke: Stroke::Dashed,
        });
    }
    out
}

/// Fig. 2: measured velocity against frequency, one colour per amplitude, with the fitted map
/// (lines) from the map file or `map_residuals`.
fn velocity_maps(run: &RunData) -> Result<FigureSpec, ReportError> {
    let id = FigureId::VelocityMaps;
    let Some(sweep) = &run.sweep else {
        return no_table(id, SWEEP_TABLE);
    };
    let needed = [
        vc::AXIS,
        vc::DIRECTION,
        vc::AMPLITUDE_V,
        vc::FREQUENCY_HZ,
        vc::VELOCITY_UM_S,
    ];
    let (Some(axes), Some(dirs), Some(a), Some(f), Some(v)) = (
        strs(sweep, vc::AXIS.name),
        strs(sweep, vc::DIRECTION.name),
        f64s(sweep, vc::AMPLITUDE_V.name),
        f64s(sweep, vc::FREQUENCY_HZ.name),
        f64s(sweep, vc::VELOCITY_UM_S.name),
    ) else {
        let names: Vec<&str> = needed.iter().map(|c| c.name).collect();
        return unavailable(
            id,
            format!(
                "table `{}` lacks one of {}",
                SWEEP_TABLE.name,
                names.join(", ")
            ),
        );
    };
    let mut amplitudes: Vec<f64> = a.iter().copied().filter(|x| x.is_finite()).collect();
    amplitudes.sort_by(f64::total_cmp);
    amplitudes.dedup();
    let f_lo = f.iter().copied().fold(f64::INFINITY, f64::min);
    let f_hi = f.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let residuals = run.map_residuals.as_ref().filter(|r| {
        [
            vc::AXIS,
            vc::DIRECTION,
            vc::AMPLITUDE_V,
            vc::FREQUENCY_HZ,
            vc::FITTED_UM_S,
        ]
        .iter()
        .all(|c| has(r, c.name))
    });
    let mut panels = Vec::new();
    let mut source = format!(
        "points only: no map file or `{}` table",
        MAP_RESIDUALS_TABLE.name
    );
    for axis in Axis::ALL {
        for dir in Direction::BOTH {
            let rows: Vec<usize> = (0..sweep.height())
                .filter(|&i| axes[i] == axis.as_str() && dirs[i] == dir.as_str())
                .collect();
            if rows.is_empty() {
                continue;
            }
            let mut panel = Panel {
                title: format!("{axis} axis, {dir}"),
                x_label: "frequency f [Hz]".into(),
                y_label: format!("velocity v_{axis} [µm/s]"),
                ..Default::default()
            };
            for (k, &amp) in amplitudes.iter().enumerate() {
                let pts: Vec<(f64, f64)> = rows
                    .iter()
                    .filter(|&&i| a[i] == amp)
                    .map(|&i| (f[i], v[i]))
                    .collect();
                if pts.is_empty() {
                    continue;
                }
                panel.markers.push(Markers {
                    label: Some(format!("{amp} V")),
                    points: pts,
                    color: color(k),
                    size: 4,
                });
                let curve: Option<Vec<(f64, f64)>> = if let Some(m) = &run.maps {
                    m.maps.get(axis, dir).map(|_| {
                        (0..=MAP_SAMPLES)
                            .map(|j| {
                                let fq = f_lo + (f_hi - f_lo) * j as f64 / MAP_SAMPLES as f64;
                                (fq, m.maps.velocity_um_s(axis, dir, amp, fq))
                            })
                            .collect()
                    })
                } else {
                    residuals.and_then(|r| {
                        let (ra, rd) = (strs(r, vc::AXIS.name)?, strs(r, vc::DIRECTION.name)?);
                        let (rampl, rf, rv) = (
                            f64s(r, vc::AMPLITUDE_V.name)?,
                            f64s(r, vc::FREQUENCY_HZ.name)?,
                            f64s(r, vc::FITTED_UM_S.name)?,
                        );
                        let mut pts: Vec<(f64, f64)> = (0..r.height())
                            .filter(|&i| {
                                ra[i] == axis.as_str() && rd[i] == dir.as_str() && rampl[i] == amp
                            })
                            .map(|i| (rf[i], rv[i]))
                            .collect();
                        pts.sort_by(|p, q| p.0.total_cmp(&q.0));
                        pts.dedup_by(|p, q| p.0 == q.0);
                        (!pts.is_empty()).then_some(pts)
                    })
                };
                if let Some(points) = curve {
                    panel.lines.push(Line {
                        label: None,
                        points,
                        color: color(k),
                        width: 2,
                        stroke: Stroke::Solid,
                    });
                }
            }
            panels.push(panel);
        }
    }
    if let Some(m) = &run.maps {
        source = format!("lines: map from {}", m.file);
    } else if residuals.is_some() {
        source = format!("lines: fitted values from `{}`", MAP_RESIDUALS_TABLE.name);
    }
    Ok(FigureSpec {
        number: id.number(),
        title: format!("Fig. 2 — velocity maps (points: sweep; {source})"),
        columns: 2,
        panel_size: (820, 560),
        panels,
    })
}

/// Eight-shape experiments, or every experiment without obstacles when none is an eight.
/// Campaigns (each trial with its own path and obstacles) are neither.
fn path_experiments(run: &RunData) -> Vec<String> {
    let campaigns = run.campaign_experiments();
    let eight: Vec<String> = run
        .eight_experiments()
        .into_iter()
        .filter(|e| !campaigns.contains(e))
        .collect();
    if !eight.is_empty() {
        return eight;
    }
    let obstacle = run.obstacle_experiments();
    run.experiments()
        .into_iter()
        .filter(|e| !obstacle.contains(e) && !campaigns.contains(e))
        .collect()
}

/// "`a`, `b`".
fn quoted(names: &[String]) -> String {
    names
        .iter()
        .map(|e| format!("`{e}`"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// Why Figs. 5–6 have no experiment.
fn no_path_experiment(run: &RunData) -> String {
    let mut reason = String::from("no path-following experiment (without obstacles) in `steps`");
    let campaigns = run.campaign_experiments();
    if !campaigns.is_empty() {
        reason.push_str(&format!(
            "; campaign experiments ({}) have a path and obstacles per trial: Figs. 7 and 9 \
             show their worst trial",
            quoted(&campaigns)
        ));
    }
    reason
}

/// Fig. 5: (a) trajectories over the reference; (b) tracking error along the path, every trial.
fn eight_trajectories(run: &RunData) -> Result<FigureSpec, ReportError> {
    let id = FigureId::EightTrajectories;
    if run.steps.is_none() {
        return no_table(id, STEPS_TABLE);
    }
    let experiments = path_experiments(run);
    if experiments.is_empty() {
        return unavailable(id, no_path_experiment(run));
    }
    let mut panels = Vec::new();
    for exp in &experiments {
        let frames = trajectory_frames(run, exp, &[tc::X_TRUE_UM.name, tc::Y_TRUE_UM.name])?;
        let mut traj = Panel {
            title: format!("(a) {exp}: trajectories"),
            x_label: "x [µm]".into(),
            y_label: "y [µm]".into(),
            equal_aspect: true,
            ..Default::default()
        };
        traj.lines.extend(reference_line(run.path_of(exp)));
        let n = frames.len();
        for (i, (trial, df)) in frames.iter().enumerate() {
            if let Some(points) = xy(df) {
                traj.lines.push(Line {
                    label: trial_label(i, n, *trial),
                    points,
                    color: color(i),
                    width: 1,
                    stroke: Stroke::Solid,
                });
            }
        }
        let mut rep = Panel {
            title: format!("(b) {exp}: repeatability, error along the path"),
            x_label: "arclength s [µm]".into(),
            y_label: "tracking error e [µm]".into(),
            ..Default::default()
        };
        let steps = per_trial(run.steps.as_ref().expect("checked"), exp)?;
        let n = steps.len();
        for (i, (trial, df)) in steps.iter().enumerate() {
            if let (Some(s), Some(e)) = (f64s(df, tc::S_UM.name), f64s(df, tc::ERR_UM.name)) {
                rep.lines.push(Line {
                    label: trial_label(i, n, *trial),
                    points: zip(&s, &e),
                    color: color(i),
                    width: 1,
                    stroke: Stroke::Solid,
                });
            }
        }
        if let Some(mean) = binned_mean(&rep.lines, REPEAT_BINS) {
            rep.lines.push(Line {
                label: Some("mean over trials".into()),
                points: mean,
                color: BLACK,
                width: 3,
                stroke: Stroke::Solid,
            });
        }
        panels.push(traj);
        panels.push(rep);
    }
    Ok(FigureSpec {
        number: id.number(),
        title: "Fig. 5 — path following: trajectories (true tip) and repeatability".into(),
        columns: 2,
        panel_size: (900, 640),
        panels,
    })
}

/// Arclength bins of the across-trial mean in Fig. 5(b).
const REPEAT_BINS: usize = 120;

/// Mean over lines of each line's mean y in `bins` equal x bins (bins no line reaches are
/// skipped); None with fewer than two lines.
fn binned_mean(lines: &[Line], bins: usize) -> Option<Vec<(f64, f64)>> {
    if lines.len() < 2 || bins == 0 {
        return None;
    }
    let xs = lines
        .iter()
        .flat_map(|l| l.points.iter())
        .filter(|p| p.0.is_finite() && p.1.is_finite());
    let (lo, hi) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
        (a.min(p.0), b.max(p.0))
    });
    if !(hi > lo) {
        return None;
    }
    let width = (hi - lo) / bins as f64;
    let mut total = vec![(0.0f64, 0usize); bins];
    for l in lines {
        let mut per = vec![(0.0f64, 0usize); bins];
        for &(x, y) in l
            .points
            .iter()
            .filter(|p| p.0.is_finite() && p.1.is_finite())
        {
            let b = (((x - lo) / width) as usize).min(bins - 1);
            per[b].0 += y;
            per[b].1 += 1;
        }
        for (t, p) in total.iter_mut().zip(per) {
            if p.1 > 0 {
                t.0 += p.0 / p.1 as f64;
                t.1 += 1;
            }
        }
    }
    Some(
        total
            .iter()
            .enumerate()
            .filter(|(_, t)| t.1 > 0)
            .map(|(i, t)| (lo + (i as f64 + 0.5) * width, t.0 / t.1 as f64))
            .collect(),
    )
}

/// Fig. 6: (a) tracking error against time, (b) speed ‖v‖ against time, every trial.
fn error_speed(run: &RunData) -> Result<FigureSpec, ReportError> {
    let id = FigureId::EightErrorSpeed;
    let Some(steps) = &run.steps else {
        return no_table(id, STEPS_TABLE);
    };
    let experiments = path_experiments(run);
    if experiments.is_empty() {
        return unavailable(id, no_path_experiment(run));
    }
    let metrics = trial_metrics(run, &InputBounds::PAPER)?;
    let mut panels = Vec::new();
    for exp in &experiments {
        let mut err = Panel {
            title: format!("(a) {exp}: tracking error"),
            x_label: "time t [s]".into(),
            y_label: "tracking error e [µm]".into(),
            ..Default::default()
        };
        let frames = trajectory_frames(run, exp, &[tc::ERR_UM.name])?;
        let n = frames.len();
        for (i, (trial, df)) in frames.iter().enumerate() {
            if let (Some(t), Some(e)) = (f64s(df, tc::T_S.name), f64s(df, tc::ERR_UM.name)) {
                err.lines.push(Line {
                    label: trial_label(i, n, *trial),
                    points: zip(&relative(&t), &e),
                    color: color(i),
                    width: 1,
                    stroke: Stroke::Solid,
                });
            }
        }
        let mut speed = Panel {
            title: format!("(b) {exp}: speed ‖v‖ (map at applied inputs)"),
            x_label: "time t [s]".into(),
            y_label: "speed ‖v‖ [µm/s]".into(),
            ..Default::default()
        };
        let parts = per_trial(steps, exp)?;
        let n = parts.len();
        for (i, (trial, df)) in parts.iter().enumerate() {
            if let (Some(t), Some(v)) = (f64s(df, tc::T_S.name), f64s(df, tc::SPEED_UM_S.name)) {
                speed.lines.push(Line {
                    label: trial_label(i, n, *trial),
                    points: staircase(&relative(&t), &v),
                    color: color(i),
                    width: 1,
                    stroke: Stroke::Solid,
                });
            }
        }
        let true_speeds: Vec<f64> = metrics
            .iter()
            .filter(|m| &m.experiment == exp)
            .filter_map(|m| m.mean_speed_um_s)
            .collect();
        if !true_speeds.is_empty() {
            let mean = true_speeds.iter().sum::<f64>() / true_speeds.len() as f64;
            speed.hlines.push(HLine {
                label: Some(format!("mean true ‖v‖ = {mean:.2} µm/s")),
                y: mean,
                color: BLACK,
                stroke: Stroke::Dashed,
            });
        }
        panels.push(err);
        panels.push(speed);
    }
    Ok(FigureSpec {
        number: id.number(),
        title: "Fig. 6 — tracking error and speed over time".into(),
        columns: 2,
        panel_size: (900, 520),
        panels,
    })
}

/// Why no obstacle experiment of figure `id` is drawn, naming the tables looked at.
fn no_obstacle_experiment(run: &RunData, id: FigureId) -> String {
    let campaigns = run.campaign_experiments();
    if campaigns.is_empty() {
        return "no obstacle experiment (no `obstacles` or `scenario_obstacles` rows, no \
                experiment named *obstacle*)"
            .into();
    }
    let names = quoted(&campaigns);
    match id {
        FigureId::ObstacleRepeatability => format!(
            "only campaign experiments ({names}): every trial has its own path and obstacles \
             (table `scenario_obstacles`), so there is no shared obstacle to overlay the trials \
             at; Figs. 7 and 9 show the worst trial and the robustness section the min ρ − r_s \
             of every trial"
        ),
        _ => format!(
            "campaign experiments ({names}) have no trial with obstacles in `scenario_obstacles`"
        ),
    }
}

/// Experiments drawn in figure `id`: those with shared obstacles, and for Figs. 7 and 9 the
/// campaigns (their worst trial, with that trial's obstacles from `scenario_obstacles`).
fn obstacle_list(run: &RunData, id: FigureId) -> Result<Vec<ObstacleExperiment>, ReportError> {
    if run.steps.is_none() {
        return no_table(id, STEPS_TABLE);
    }
    let mut out: Vec<ObstacleExperiment> = run
        .obstacle_experiments()
        .into_iter()
        .map(|name| ObstacleExperiment {
            obstacles: run.obstacles_of(&name),
            name,
            worst: None,
        })
        .collect();
    if id != FigureId::ObstacleRepeatability {
        for name in run.campaign_experiments() {
            let Some((trial, margin_um)) = run.worst_campaign_trial(&name) else {
                continue;
            };
            out.push(ObstacleExperiment {
                obstacles: run.scenario_obstacles_of(&name, trial),
                worst: Some(WorstTrial {
                    trial,
                    margin_um,
                    trials: run.trials_of(&name),
                }),
                name,
            });
        }
    }
    if out.is_empty() {
        return unavailable(id, no_obstacle_experiment(run, id));
    }
    Ok(out)
}

/// The trial of a campaign shown in Figs. 7 and 9.
struct WorstTrial {
    trial: i64,
    /// Exact min ρ − r_s of the trial (`clearance`) [µm], NaN without `clearance`.
    margin_um: f64,
    /// Trials of the campaign.
    trials: usize,
}

/// An experiment of Figs. 7–9 with the obstacles drawn: shared by its trials, or those of the
/// campaign's worst trial.
struct ObstacleExperiment {
    name: String,
    /// (cx, cy, r_c, r_s) [µm].
    obstacles: Vec<[f64; 4]>,
    worst: Option<WorstTrial>,
}

impl ObstacleExperiment {
    /// Per-trial frames of `need`: every trial, or the campaign's worst trial alone.
    fn frames(&self, run: &RunData, need: &[&str]) -> Result<Vec<(i64, DataFrame)>, ReportError> {
        let mut frames = trajectory_frames(run, &self.name, need)?;
        if let Some(w) = &self.worst {
            frames.retain(|f| f.0 == w.trial);
        }
        Ok(frames)
    }

    /// "(a) name: …" for a campaign's worst trial, None for a shared-obstacle experiment.
    fn worst_title(&self, letter: char) -> Option<String> {
        let w = self.worst.as_ref()?;
        let margin = if w.margin_um.is_finite() {
            format!(", exact min ρ − r_s = {:.2} µm", w.margin_um)
        } else {
            String::new()
        };
        Some(format!(
            "({letter}) campaign {}: worst trial {} of {}{margin}",
            self.name, w.trial, w.trials
        ))
    }

    fn reference(&self, run: &RunData) -> Option<Line> {
        reference_line(match &self.worst {
            Some(w) => run.scenario_path_of(&self.name, w.trial),
            None => run.path_of(&self.name),
        })
    }
}

/// Fig. 7 (first trial, whole path; a campaign's worst trial) and Fig. 8 (all trials, zoomed on
/// the obstacles).
fn obstacle_trials(run: &RunData, repeatability: bool) -> Result<FigureSpec, ReportError> {
    let id = if repeatability {
        FigureId::ObstacleRepeatability
    } else {
        FigureId::ObstacleTrials
    };
    let experiments = obstacle_list(run, id)?;
    let mut panels = Vec::new();
    for (k, exp) in experiments.iter().enumerate() {
        let letter = (b'a' + (k % 26) as u8) as char;
        let frames = exp.frames(run, &[tc::X_TRUE_UM.name, tc::Y_TRUE_UM.name])?;
        let discs = obstacle_discs(&exp.obstacles);
        let name = &exp.name;
        let mut panel = Panel {
            title: exp.worst_title(letter).unwrap_or_else(|| {
                if repeatability {
                    format!(
                        "({letter}) {name}: {} trials near the obstacle",
                        frames.len()
                    )
                } else {
                    format!(
                        "({letter}) {name}: trial {}",
                        frames.first().map_or(0, |f| f.0)
                    )
                }
            }),
            x_label: "x [µm]".into(),
            y_label: "y [µm]".into(),
            equal_aspect: true,
            discs: discs.clone(),
            ..Default::default()
        };
        panel.lines.extend(exp.reference(run));
        let shown = if repeatability {
            frames.len()
        } else {
            1.min(frames.len())
        };
        for (i, (trial, df)) in frames.iter().take(shown).enumerate() {
            if let Some(points) = xy(df) {
                panel.lines.push(Line {
                    label: if repeatability {
                        trial_label(i, shown, *trial)
                    } else {
                        Some("tip (true)".into())
                    },
                    points,
                    color: color(i),
                    width: if repeatability { 1 } else { 2 },
                    stroke: Stroke::Solid,
                });
            }
        }
        if repeatability && !discs.is_empty() {
            // Window: the obstacles' safety discs widened to the outer avoidance circle r_h1 = 3 r_c.
            let obs = &exp.obstacles;
            let reach = |o: &[f64; 4]| (3.0 * o[2]).max(o[3]) * 1.3;
            let x0 = obs
                .iter()
                .map(|o| o[0] - reach(o))
                .fold(f64::INFINITY, f64::min);
            let x1 = obs
                .iter()
                .map(|o| o[0] + reach(o))
                .fold(f64::NEG_INFINITY, f64::max);
            let y0 = obs
                .iter()
                .map(|o| o[1] - reach(o))
                .fold(f64::INFINITY, f64::min);
            let y1 = obs
                .iter()
                .map(|o| o[1] + reach(o))
                .fold(f64::NEG_INFINITY, f64::max);
            panel.x_range = Some((x0, x1));
            panel.y_range = Some((y0, y1));
        }
        panels.push(panel);
    }
    let title = if repeatability {
        "Fig. 8 — obstacle avoidance repeatability (all trials)"
    } else {
        "Fig. 7 — obstacle avoidance: obstacle (r_c, filled) and safety circle (r_s, dashed)"
    };
    Ok(FigureSpec {
        number: id.number(),
        title: title.into(),
        columns: experiments.len().min(2),
        panel_size: (900, 680),
        panels,
    })
}

/// Fig. 9: ρ(t) of every trial (a campaign's worst trial), with r_s (and r_c).
fn rho(run: &RunData) -> Result<FigureSpec, ReportError> {
    let id = FigureId::Rho;
    let experiments = obstacle_list(run, id)?;
    let mut panels = Vec::new();
    for (k, exp) in experiments.iter().enumerate() {
        let letter = (b'a' + (k % 26) as u8) as char;
        let frames = exp.frames(run, &[tc::RHO_TRUE_UM.name])?;
        let name = &exp.name;
        let mut panel = Panel {
            title: exp
                .worst_title(letter)
                .unwrap_or_else(|| format!("({letter}) {name}")),
            x_label: "time t [s]".into(),
            y_label: "distance ρ [µm]".into(),
            ..Default::default()
        };
        let n = frames.len();
        for (i, (trial, df)) in frames.iter().enumerate() {
            let Some(col) = first_present(df, &[tc::RHO_TRUE_UM.name, tc::RHO_UM.name]) else {
                continue;
            };
            if let (Some(t), Some(r)) = (f64s(df, tc::T_S.name), f64s(df, col)) {
                panel.lines.push(Line {
                    label: trial_label(i, n, *trial),
                    points: zip(&relative(&t), &r),
                    color: color(i),
                    width: 1,
                    stroke: Stroke::Solid,
                });
            }
        }
        let mut radii: Vec<(f64, f64)> = exp.obstacles.iter().map(|o| (o[3], o[2])).collect();
        radii.sort_by(|a, b| a.0.total_cmp(&b.0));
        radii.dedup();
        for (rs, rc) in radii {
            panel.hlines.push(HLine {
                label: Some(format!("r_s = {} µm", short(rs))),
                y: rs,
                color: SAFETY,
                stroke: Stroke::Dashed,
            });
            panel.hlines.push(HLine {
                label: Some(format!("r_c = {} µm", short(rc))),
                y: rc,
                color: RGBColor(120, 90, 0),
                stroke: Stroke::Dotted,
            });
        }
        if panel.lines.is_empty() {
            return unavailable(
                id,
                format!("experiment `{name}` has no ρ column (rho_true_um, rho_um)"),
            );
        }
        panels.push(panel);
    }
    Ok(FigureSpec {
        number: id.number(),
        title: "Fig. 9 — distance ρ between the tip and the obstacle centre".into(),
        columns: experiments.len().min(2),
        panel_size: (900, 520),
        panels,
    })
}

/// Fig. 10: a_x, f_x, a_y, f_y of every trial (applied steps) with the bounds (15).
fn inputs(run: &RunData, b: &InputBounds) -> Result<FigureSpec, ReportError> {
    let id = FigureId::Inputs;
    let Some(steps) = &run.steps else {
        return no_table(id, STEPS_TABLE);
    };
    let cols = [
        tc::AMPLITUDE_X_V.name,
        tc::FREQUENCY_X_HZ.name,
        tc::AMPLITUDE_Y_V.name,
        tc::FREQUENCY_Y_HZ.name,
    ];
    if let Some(c) = cols.iter().find(|c| !has(steps, c)) {
        let steps = STEPS_TABLE.name;
        return unavailable(id, format!("table `{steps}` lacks column `{c}`"));
    }
    let mut experiments = run.obstacle_experiments();
    if experiments.is_empty() {
        experiments = run.experiments();
    }
    let meta = [
        ("a_x", "amplitude a_x [V]", b.amplitude_x_v),
        ("f_x", "frequency f_x [Hz]", b.frequency_x_hz),
        ("a_y", "amplitude a_y [V]", b.amplitude_y_v),
        ("f_y", "frequency f_y [Hz]", b.frequency_y_hz),
    ];
    let mut panels = Vec::new();
    let mut letter = b'a';
    for exp in &experiments {
        let parts = per_trial(steps, exp)?;
        let n = parts.len();
        for (c, (name, ylabel, (lo, hi))) in cols.iter().zip(meta) {
            let mut panel = Panel {
                title: format!("({}) {exp}: {name}", letter as char),
                x_label: "time t [s]".into(),
                y_label: ylabel.into(),
                ..Default::default()
            };
            letter = letter.saturating_add(1);
            for (i, (trial, df)) in parts.iter().enumerate() {
                let (Some(t), Some(mut v)) = (f64s(df, tc::T_S.name), f64s(df, c)) else {
                    continue;
                };
                // Per-axis stop flags (x columns: stopped_x, y columns: stopped_y) when present.
                let flag = if c.contains("_x_") {
                    tc::STOPPED_X.name
                } else {
                    tc::STOPPED_Y.name
                };
                if let Some(stopped) = f64s(df, flag).or_else(|| f64s(df, tc::STOPPED.name)) {
                    // A stopped axis applies no sawtooth: break the line there.
                    for (x, s) in v.iter_mut().zip(stopped) {
                        if s != 0.0 {
                            *x = f64::NAN;
                        }
                    }
                }
                panel.lines.push(Line {
                    label: if i == 0 {
                        Some(if n == 1 {
                            format!("trial {trial}")
                        } else {
                            format!("{n} trials")
                        })
                    } else {
                        None
                    },
                    points: staircase(&relative(&t), &v),
                    color: color(i),
                    width: 1,
                    stroke: Stroke::Solid,
                });
            }
            // Bounds and data in view, with headroom above for the legend.
            let (dmin, dmax) = panel
                .lines
                .iter()
                .flat_map(|l| l.points.iter().map(|p| p.1))
                .filter(|v| v.is_finite())
                .fold((lo, hi), |(a, b), v| (a.min(v), b.max(v)));
            let span = (dmax - dmin).max(1e-9);
            panel.y_range = Some((dmin - 0.08 * span, dmax + 0.30 * span));
            panel.hlines.push(HLine {
                label: Some(format!("bounds (15): [{lo}, {hi}]")),
                y: lo,
                color: BOUND,
                stroke: Stroke::Dashed,
            });
            panel.hlines.push(HLine {
                label: None,
                y: hi,
                color: BOUND,
                stroke: Stroke::Dashed,
            });
            panels.push(panel);
        }
    }
    Ok(FigureSpec {
        number: id.number(),
        title: format!(
            "Fig. 10 — sawtooth inputs with bounds (15); |Δa| ≤ {} V, |Δf| ≤ {} Hz per step",
            b.max_amplitude_step_v, b.max_frequency_step_hz
        ),
        columns: 4,
        panel_size: (560, 400),
        panels,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn figure_numbers_round_trip() {
        for f in FigureId::ALL {
            assert_eq!(FigureId::from_number(f.number()).unwrap(), f);
        }
        assert!(matches!(
            FigureId::from_number(3),
            Err(ReportError::UnknownFigure(3))
        ));
    }

    #[test]
    fn binned_mean_averages_trials_per_bin() {
        let line = |pts: Vec<(f64, f64)>| Line {
            label: None,
            points: pts,
            color: BLACK,
            width: 1,
            stroke: Stroke::Solid,
        };
        let lines = [
            line(vec![(0.0, 1.0), (0.4, 3.0), (1.0, 5.0)]),
            line(vec![(0.1, 3.0), (0.9, 7.0)]),
        ];
        // Bin 0 = [0, 0.5): trial means 2 and 3 → 2.5; bin 1: 5 and 7 → 6.
        assert_eq!(
            binned_mean(&lines, 2).unwrap(),
            vec![(0.25, 2.5), (0.75, 6.0)]
        );
        assert!(binned_mean(&lines[..1], 2).is_none());
    }

    #[test]
    fn staircase_holds_each_value_until_the_next_instant() {
        let s = staircase(&[0.0, 2.0, 5.0], &[1.0, 3.0, 4.0]);
        assert_eq!(
            s,
            vec![(0.0, 1.0), (2.0, 1.0), (2.0, 3.0), (5.0, 3.0), (5.0, 4.0)]
        );
    }
}
