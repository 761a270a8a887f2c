//! The sweep runner: executes a [`SweepPlan`] unit by unit on any [`Positioner`] (no truth) with any
//! [`PositionProbe`], keeping the probe inside the field of view (re-centring with measured
//! feedback when the next unit could leave it), skipping units already completed (resume) and
//! reporting each completed `sweep` row through a callback.
//!
//! Per unit: locate → re-centre if needed → drive (a, f, direction) → settle → measure over the
//! window → stop and wait one period → check the samples stayed in the field → regression slope.

use super::estimate::{estimate_velocity, EstimateError};
use super::plan::{PlanError, SweepPlan, SweepUnit};
use super::probe::{PositionProbe, ProbeError};
use crate::axis::{Axis, Direction};
use crate::device::{DeviceError, Positioner};
use crate::plant::{Drive, PlantError};
use crate::velocity_map::SweepRow;
use std::ops::ControlFlow;

/// A unit that was measured.
#[derive(Debug, Clone, PartialEq)]
pub struct CompletedUnit {
    pub unit: SweepUnit,
    pub row: SweepRow,
    /// Samples lost during the window.
    pub n_dropped: usize,
    /// Re-centring moves made before this unit.
    pub recentre_moves: u32,
}

/// Result of a sweep run.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SweepOutcome {
    /// Completed units in execution order.
    pub completed: Vec<CompletedUnit>,
    /// Units skipped because the skip predicate said they were done.
    pub skipped: usize,
    /// True if the callback asked to stop.
    pub cancelled: bool,
}

impl SweepOutcome {
    /// The `sweep` table rows of the completed units.
    pub fn rows(&self) -> Vec<SweepRow> {
        self.completed.iter().map(|c| c.row.clone()).collect()
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SweepError {
    #[error(transparent)]
    Plan(#[from] PlanError),
    #[error("{context}: {source}")]
    Plant {
        context: String,
        #[source]
        source: PlantError,
    },
    #[error("{context}: {source}")]
    Device {
        context: String,
        #[source]
        source: DeviceError,
    },
    #[error("{context}: position probe: {source}")]
    Probe {
        context: String,
        #[source]
        source: ProbeError,
    },
    #[error("unit {key}: velocity estimate: {source}")]
    Estimate {
        key: String,
        #[source]
        source: EstimateError,
    },
    #[error(
        "unit {key}: the probe left the field of view along {axis} (position {offset_um:.1} µm \
         from the centre, half extent {half_extent_um} µm): the stage is faster than \
         max_speed_um_s = {max_speed_um_s} µm/s"
    )]
    LeftField {
        key: String,
        axis: Axis,
        offset_um: f64,
        half_extent_um: f64,
        max_speed_um_s: f64,
    },
    #[error("unit {key}: cannot re-centre the probe along {axis}: {reason}")]
    Recentre {
        key: String,
        axis: Axis,
        reason: String,
    },
}

struct AxisState {
    centre_um: Option<f64>,
    /// Observed re-centring speed per direction (forward, backward) [µm/s].
    recentre_speed_um_s: [f64; 2],
}

fn dir_index(d: Direction) -> usize {
    match d {
        Direction::Forward => 0,
        Direction::Backward => 1,
    }
}

/// Runs `plan` on `stage`, measuring with `probe`. Units whose key satisfies `skip` are not run
/// (resume). `on_row` is called after each completed unit; returning `ControlFlow::Break(())`
/// stops the sweep after that unit (`cancelled` is then set). The probe must start inside the
/// field of view; unless the probe knows the field centre, its position at the first unit of an
/// axis is taken as the centre.
pub fn run_sweep(
    plan: &SweepPlan,
    stage: &mut dyn Positioner,
    probe: &mut dyn PositionProbe,
    skip: &dyn Fn(&str) -> bool,
    on_row: &mut dyn FnMut(&CompletedUnit) -> ControlFlow<()>,
) -> Result<SweepOutcome, SweepError> {
    let units = plan.units()?;
    precheck(plan, stage)?;
    let mut states: Vec<AxisState> = Axis::ALL
        .iter()
        .map(|_| AxisState {
            centre_um: None,
            recentre_speed_um_s: [plan.max_speed_um_s; 2],
        })
        .collect();
    let mut out = SweepOutcome::default();
    for unit in units {
        if skip(&unit.key) {
            out.skipped += 1;
            continue;
        }
        let key = unit.key.clone();
        let probe_err = |source| SweepError::Probe {
            context: format!("unit {key}"),
            source,
        };
        let plant_err = |source| SweepError::Plant {
            context: format!("unit {key}"),
            source,
        };
        let dev_err = |source| SweepError::Device {
            context: format!("unit {key}"),
            source,
        };
        let axis = unit.axis;
        let state = &mut states[axis.index()];
        let centre = match state.centre_um {
            Some(c) => c,
            None => {
                let c = match probe.field_centre_um(axis) {
                    Some(c) => c,
                    None => probe.locate(stage, axis).map_err(probe_err)?,
                };
                state.centre_um = Some(c);
                c
            }
        };
        let moves = ensure_fits(plan, stage, probe, &unit, centre, state)?;

        let drive = Drive::new(
            unit.amplitude_v,
            unit.frequency_hz,
            unit.direction,
            stage.max_frequency_hz(),
        )
        .map_err(plant_err)?;
        stage.set_drive(axis, drive).map_err(dev_err)?;
        stage.advance(plan.settle_s).map_err(dev_err)?;
        let samples = probe
            .measure(stage, axis, plan.window_s)
            .map_err(probe_err)?;
        stage.stop(axis).map_err(dev_err)?;
        // The stop takes effect at the end of the current period.
        stage.advance(1.0 / unit.frequency_hz).map_err(dev_err)?;

        let half = plan.field_of_view.extent_um(axis) / 2.0;
        if let Some(off) = samples
            .iter()
            .filter_map(|s| s.position_um)
            .map(|p| p - centre)
            .find(|o| o.abs() > half)
        {
            return Err(SweepError::LeftField {
                key,
                axis,
                offset_um: off,
                half_extent_um: half,
                max_speed_um_s: plan.max_speed_um_s,
            });
        }
        let est = estimate_velocity(&samples).map_err(|source| SweepError::Estimate {
            key: key.clone(),
            source,
        })?;
        let row = SweepRow::new(
            axis,
            unit.direction,
            unit.amplitude_v,
            unit.frequency_hz,
            unit.repeat,
            est.velocity_um_s,
            est.velocity_se_um_s,
            est.r2,
            est.n_samples as u32,
            plan.window_s,
            probe.source(),
        );
        let done = CompletedUnit {
            unit,
            row,
            n_dropped: est.n_dropped,
            recentre_moves: moves,
        };
        let flow = on_row(&done);
        out.completed.push(done);
        if flow.is_break() {
            out.cancelled = true;
            break;
        }
    }
    Ok(out)
}

/// Axes and drive values the stage must accept, checked before anything moves.
fn precheck(plan: &SweepPlan, stage: &dyn Positioner) -> Result<(), SweepError> {
    for &axis in &plan.axes {
        if !stage.axes().contains(&axis) {
            return Err(SweepError::Plant {
                context: "sweep plan".into(),
                source: PlantError::NoSuchAxis(axis),
            });
        }
    }
    let max_f = stage.max_frequency_hz();
    let rc = &plan.recentre;
    let mut checks: Vec<(String, f64, f64)> = plan
        .frequencies_hz
        .iter()
        .map(|&f| {
            (
                "sweep plan `frequencies_hz`".to_string(),
                plan.amplitudes_v[0],
                f,
            )
        })
        .collect();
    checks.push((
        "sweep plan `recentre`".into(),
        rc.amplitude_v,
        rc.frequency_hz,
    ));
    for (context, a, f) in checks {
        Drive::new(a, f, Direction::Forward, max_f)
            .map_err(|source| SweepError::Plant { context, source })?;
    }
    Ok(())
}

/// Makes sure the unit's worst-case excursion stays inside the usable field, moving the probe
/// towards the start point −sign·travel/2 (excursion centred on the field) when it would not.
/// Returns the number of moves made.
fn ensure_fits(
    plan: &SweepPlan,
    stage: &mut dyn Positioner,
    probe: &mut dyn PositionProbe,
    unit: &SweepUnit,
    centre: f64,
    state: &mut AxisState,
) -> Result<u32, SweepError> {
    let axis = unit.axis;
    let key = &unit.key;
    let plant_err = |source| SweepError::Plant {
        context: format!("unit {key}: re-centring"),
        source,
    };
    let dev_err = |source| SweepError::Device {
        context: format!("unit {key}: re-centring"),
        source,
    };
    let probe_err = |source| SweepError::Probe {
        context: format!("unit {key}: re-centring"),
        source,
    };
    let half = plan.field_of_view.usable_um(axis) / 2.0;
    let travel = plan.unit_travel_um(unit.frequency_hz);
    let s = unit.direction.sign();
    let fits = |p: f64| p.abs() <= half && (p + s * travel).abs() <= half;
    let rc = plan.recentre;
    let mut p = probe.locate(stage, axis).map_err(probe_err)? - centre;
    let mut moves = 0;
    while !fits(p) {
        if moves == rc.max_moves {
            return Err(SweepError::Recentre {
                key: key.clone(),
                axis,
                reason: format!(
                    "still {p:.1} µm from the centre after {moves} moves (the unit needs a start \
                     within the usable field minus its {travel:.1} µm travel)"
                ),
            });
        }
        let target = -s * travel / 2.0;
        let err = target - p;
        let d = Direction::from_sign(err);
        let speed = state.recentre_speed_um_s[dir_index(d)];
        let duration = err.abs() / speed;
        let drive = Drive::new(rc.amplitude_v, rc.frequency_hz, d, stage.max_frequency_hz())
            .map_err(plant_err)?;
        stage.set_drive(axis, drive).map_err(dev_err)?;
        stage.advance(duration).map_err(dev_err)?;
        stage.stop(axis).map_err(dev_err)?;
        stage.advance(1.0 / rc.frequency_hz).map_err(dev_err)?;
        let p_new = probe.locate(stage, axis).map_err(probe_err)? - centre;
        let moved = (p_new - p) * d.sign();
        // Less than 1 % of the intended move: the stage is not responding to this drive.
        if !(moved > 0.01 * err.abs()) {
            return Err(SweepError::Recentre {
                key: key.clone(),
                axis,
                reason: format!(
                    "a {:.1} s {d} move at {} V, {} Hz moved {:.2} µm of {:.1} µm",
                    duration,
                    rc.amplitude_v,
                    rc.frequency_hz,
                    moved + 0.0, // prints −0 as 0
                    err.abs()
                ),
            });
        }
        state.recentre_speed_um_s[dir_index(d)] = moved / duration;
        p = p_new;
        moves += 1;
    }
    Ok(moves)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::axis::VelocityModel;
    use crate::characterize::probe::TruthProbe;
    use crate::device::testing::{sweep_stage, AnalyticVelocityModel};
    use std::collections::HashSet;

    /// The truth probe without noise measures the kinematic stage's constant velocity exactly,
    /// up to rounding of the regression over ~100 samples.
    const EXACT_VELOCITY_TOL_UM_S: f64 = 1e-9;

    fn small_plan() -> SweepPlan {
        SweepPlan {
            axes: vec![Axis::Y],
            frequencies_hz: vec![5.0, 20.0],
            amplitudes_v: vec![40.0, 90.0],
            ..SweepPlan::default()
        }
    }

    #[test]
    fn measures_true_velocities_and_stays_in_field() {
        let plan = SweepPlan::default();
        let mut stage = sweep_stage();
        let mut probe = TruthProbe::new(stage.truth(), 10.0, 0.0, 0).unwrap();
        let out = run_sweep(&plan, &mut stage, &mut probe, &|_| false, &mut |_| {
            ControlFlow::Continue(())
        })
        .unwrap();
        assert_eq!(out.completed.len(), 220);
        let truth = AnalyticVelocityModel::sweep_like();
        for c in &out.completed {
            let u = &c.unit;
            let v = truth.velocity_um_s(u.axis, u.direction, u.amplitude_v, u.frequency_hz);
            assert!(
                (c.row.velocity_um_s - v).abs() < EXACT_VELOCITY_TOL_UM_S,
                "{}: {} vs {v}",
                u.key,
                c.row.velocity_um_s
            );
            assert_eq!(c.row.n_samples, 101);
            assert_eq!(c.row.source, "truth");
        }
        // The forward/backward asymmetry forces re-centring now and then.
        assert!(out.completed.iter().any(|c| c.recentre_moves > 0));
        // Every measured position stayed in the field around the start (0 µm).
        let p = stage.truth().true_position_um();
        assert!(p[0].abs() <= 305.0 && p[1].abs() <= 230.0, "{p:?}");
    }

    #[test]
    fn skip_set_and_cancel_support_resume() {
        let plan = small_plan();
        let mut stage = sweep_stage();
        let mut probe = TruthProbe::new(stage.truth(), 10.0, 0.05, 3).unwrap();
        let mut seen = 0;
        let first = run_sweep(&plan, &mut stage, &mut probe, &|_| false, &mut |_| {
            seen += 1;
            if seen == 3 {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        })
        .unwrap();
        assert!(first.cancelled);
        assert_eq!(first.completed.len(), 3);
        let done: HashSet<String> = first.completed.iter().map(|c| c.unit.key.clone()).collect();
        let rest = run_sweep(
            &plan,
            &mut stage,
            &mut probe,
            &|k| done.contains(k),
            &mut |_| ControlFlow::Continue(()),
        )
        .unwrap();
        assert_eq!(rest.skipped, 3);
        assert_eq!(rest.completed.len(), plan.unit_count() - 3);
        assert!(rest.completed.iter().all(|c| !done.contains(&c.unit.key)));
    }

    #[test]
    fn too_fast_stage_is_detected() {
        // Declared 5 µm/s bound; the stage reaches 17 µm/s and travels 550 µm in 32 s.
        let plan = SweepPlan {
            max_speed_um_s: 5.0,
            window_s: 30.0,
            ..small_plan()
        };
        let mut stage = sweep_stage();
        let mut probe = TruthProbe::new(stage.truth(), 10.0, 0.0, 0).unwrap();
        let e = run_sweep(&plan, &mut stage, &mut probe, &|_| false, &mut |_| {
            ControlFlow::Continue(())
        })
        .unwrap_err();
        assert!(matches!(e, SweepError::LeftField { .. }), "{e}");
    }

    #[test]
    fn immobile_axis_cannot_be_recentred() {
        // 5 V lies in the stage's 10 V dead zone: re-centring moves nothing.
        let plan = SweepPlan {
            recentre: crate::characterize::RecentreSettings {
                amplitude_v: 5.0,
                ..Default::default()
            },
            ..small_plan()
        };
        let mut stage = sweep_stage();
        let mut probe = TruthProbe::new(stage.truth(), 10.0, 0.0, 0).unwrap();
        let e = run_sweep(&plan, &mut stage, &mut probe, &|_| false, &mut |_| {
            ControlFlow::Continue(())
        })
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("cannot re-centre") && e.contains("moved 0.00 µm"),
            "{e}"
        );
    }

    #[test]
    fn lost_samples_are_dropped_and_counted() {
        let plan = small_plan();
        let mut stage = sweep_stage();
        let mut probe = TruthProbe::new(stage.truth(), 10.0, 0.0, 9)
            .unwrap()
            .with_loss_probability(0.2)
            .unwrap();
        let out = run_sweep(&plan, &mut stage, &mut probe, &|_| false, &mut |_| {
            ControlFlow::Continue(())
        })
        .unwrap();
        let truth = AnalyticVelocityModel::sweep_like();
        for c in &out.completed {
            assert_eq!(c.row.n_samples as usize + c.n_dropped, 101);
            let u = &c.unit;
            let v = truth.velocity_um_s(u.axis, u.direction, u.amplitude_v, u.frequency_hz);
            assert!((c.row.velocity_um_s - v).abs() < EXACT_VELOCITY_TOL_UM_S);
        }
        assert!(out.completed.iter().any(|c| c.n_dropped > 0));
    }
}
