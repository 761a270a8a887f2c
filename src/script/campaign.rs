//! Randomized scenario campaigns: `campaign(name, n, |i, rng| { ...trial options... })` runs
//! trials 0..n−1 of experiment `name`, each with the options its closure draws from its own
//! seeded stream, and records every drawn parameter in table `scenarios` (joinable with `trials`
//! on `experiment, trial`), the obstacles of each scenario in `scenario_obstacles`, and the exact
//! clearance along the true trajectory in `clearance` (the tables' definitions and the clearance:
//! `crate::campaign`).
//!
//! Invariants: trial `i` is the unit of work `campaign/<name>/<i>`; its options are drawn from the
//! stream `campaign/<name>/<i>` (the same as `rng("campaign/<name>/<i>")`) and its simulation is
//! seeded by (run seed, key), so a trial's scenario and result do not depend on which other trials
//! run, in which order, on how many threads, after a resume or in which shard. The closure runs
//! on the script thread; the trials run in parallel (rayon) and are committed in index order.

use super::args::{self, fail, lib_err, RhaiResult};
use super::core::ScriptRng;
use super::session::SessionRef;
use super::stage::{derived_seed, StageSpec};
use super::trial::{self, Experiment, SensorSpec, StageChoice, TrialOutput};
use super::ScriptModule;
use crate::axis::{Axis, Direction};
use crate::campaign::{
    clearance_row, exact_clearance, scenario_obstacle_row, true_trajectory, Clearance,
    CLEARANCE_TABLE, SCENARIOS_TABLE, SCENARIO_OBSTACLES_TABLE,
};
use crate::mpc::{MpcError, PositionSensor, SensorError, SensorReading};
use crate::store::Value;
use crate::velocity_map::{MapSet, VelocityMap};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rhai::{Array, Dynamic, Engine, FnPtr, Map, NativeCallContext};
use std::collections::VecDeque;
use std::rc::Rc;
use std::sync::Arc;

/// Kind recorded for the campaign tables.
const KIND: &str = "campaign";

/// Options a campaign closure may return on top of the trial options.
const EXTRA_OPTIONS: &[&str] = &[
    "plant_gain_scale",
    "step_variation_rel",
    "drift_rate_sigma_nm_s",
    "map_scale",
    "extra_noise_um",
    "extra_latency_s",
    "scenario",
];

/// The (axis, direction) order of the four-element scale arrays: x+, x−, y+, y−.
const PLANE_DIRS: [(Axis, Direction, &str); 4] = [
    (Axis::X, Direction::Forward, "x_forward"),
    (Axis::X, Direction::Backward, "x_backward"),
    (Axis::Y, Direction::Forward, "y_forward"),
    (Axis::Y, Direction::Backward, "y_backward"),
];

/// Degradation added to any sensor's readings: Gaussian noise per axis and a publication delay
/// (the reading keeps its timestamp, as a slower image transfer would).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct SensorExtra {
    pub noise_um: f64,
    pub latency_s: f64,
}

impl SensorExtra {
    /// Wraps `inner`; draws from a ChaCha8 stream seeded with `seed`.
    pub(crate) fn wrap<'a>(
        &self,
        inner: &'a mut dyn PositionSensor,
        seed: u64,
    ) -> Result<Degraded<'a>, MpcError> {
        let bad = |field, value| MpcError::OutOfRange {
            field,
            value,
            allowed: "finite, ≥ 0".into(),
        };
        if !(self.noise_um.is_finite() && self.noise_um >= 0.0) {
            return Err(bad("noise_um", self.noise_um));
        }
        let noise = Normal::new(0.0, self.noise_um).map_err(|_| bad("noise_um", self.noise_um))?;
        if !(self.latency_s.is_finite() && self.latency_s >= 0.0) {
            return Err(bad("latency_s", self.latency_s));
        }
        Ok(Degraded {
            inner,
            latency_s: self.latency_s,
            noise,
            rng: ChaCha8Rng::seed_from_u64(seed),
            pending: VecDeque::new(),
        })
    }
}

/// A sensor whose readings are delayed and noisier than `inner`'s.
pub(crate) struct Degraded<'a> {
    inner: &'a mut dyn PositionSensor,
    latency_s: f64,
    noise: Normal<f64>,
    rng: ChaCha8Rng,
    pending: VecDeque<(f64, SensorReading)>,
}

impl PositionSensor for Degraded<'_> {
    fn next_event_s(&self) -> f64 {
        let publish = self.pending.front().map_or(f64::INFINITY, |p| p.0);
        self.inner.next_event_s().min(publish)
    }

    fn poll(&mut self, t: f64) -> Result<Option<SensorReading>, SensorError> {
        const EPS_S: f64 = 1e-9;
        if let Some(r) = self.inner.poll(t)? {
            let r = match r {
                SensorReading::Measured {
                    position_um,
                    timestamp_s,
                } => SensorReading::Measured {
                    position_um: [
                        position_um[0] + self.noise.sample(&mut self.rng),
                        position_um[1] + self.noise.sample(&mut self.rng),
                    ],
                    timestamp_s,
                },
                lost => lost,
            };
            self.pending.push_back((t + self.latency_s, r));
        }
        let mut out = None;
        while self.pending.front().is_some_and(|p| p.0 <= t + EPS_S) {
            out = self.pending.pop_front().map(|p| p.1);
        }
        Ok(out)
    }
}

/// A map set whose plane maps are `scale` (x+, x−, y+, y−) times those of `maps` (the
/// controller's model with a known bias; other axes unchanged).
fn scaled_maps(maps: &MapSet, scale: [f64; 4]) -> Result<MapSet, crate::velocity_map::MapError> {
    let mut out = MapSet::new();
    for m in maps.iter() {
        let k = PLANE_DIRS
            .iter()
            .position(|(a, d, _)| *a == m.axis() && *d == m.direction())
            .map_or(1.0, |i| scale[i]);
        let c: Vec<Vec<f64>> = m
            .coefficients()
            .iter()
            .map(|row| row.iter().map(|v| v * k).collect())
            .collect();
        let scaled = VelocityMap::new(m.axis(), m.direction(), &c, *m.domain(), m.dead_zone_v())?;
        out.insert(scaled);
    }
    Ok(out)
}

/// What a campaign closure drew beyond the trial options.
struct Drawn {
    exp: Experiment,
    extra: Option<SensorExtra>,
    gain_scale: [f64; 4],
    map_scale: [f64; 4],
    scenario: Map,
}

fn scale4(v: Option<&Dynamic>, key: &str) -> RhaiResult<[f64; 4]> {
    let Some(v) = v else {
        return Ok([1.0; 4]);
    };
    let arr = v.clone().into_array().ok().filter(|a| a.len() == 4);
    let Some(arr) = arr else {
        return fail(format!(
            "campaign(): option `{key}` must be an array of 4 scale factors [x_forward, \
             x_backward, y_forward, y_backward]"
        ));
    };
    let mut out = [1.0; 4];
    for (o, x) in out.iter_mut().zip(&arr) {
        *o = args::num_in(x, "campaign", key, 0.2, 5.0, "")?;
    }
    Ok(out)
}

/// Turns the closure's options into the trial's experiment plus the campaign-only settings.
fn draw(session: &SessionRef, name: &str, opts: Map) -> RhaiResult<Drawn> {
    if opts.contains_key("experiment") {
        return fail(
            "campaign(): the options must not set `experiment` (it is the campaign's name)",
        );
    }
    let mut trial_opts = opts.clone();
    for k in EXTRA_OPTIONS {
        trial_opts.remove(*k);
    }
    trial_opts.insert("experiment".into(), name.into());
    let mut exp = trial::experiment(session, &trial_opts, "campaign")?;
    if matches!(exp.stage, StageChoice::Run) {
        return fail(
            "campaign(): randomized trials need a simulated stage (each trial builds its own \
             copy); the platform's stage is physical: pass `stage: stage(...)` or run without \
             --platform",
        );
    }
    let gain_scale = scale4(opts.get("plant_gain_scale"), "plant_gain_scale")?;
    let map_scale = scale4(opts.get("map_scale"), "map_scale")?;
    let num = |k: &str, hi: f64, unit: &str| {
        opts.get(k)
            .map(|v| args::num_in(v, "campaign", k, 0.0, hi, unit))
            .transpose()
    };
    let step_variation = num("step_variation_rel", 0.2, "")?;
    let drift = num("drift_rate_sigma_nm_s", 1e4, "nm/s")?;
    let changes_plant = gain_scale != [1.0; 4] || step_variation.is_some() || drift.is_some();
    if changes_plant {
        let StageChoice::Sim(StageSpec::Physics(p)) = &exp.stage else {
            return fail(
                "campaign(): plant_gain_scale, step_variation_rel and drift_rate_sigma_nm_s need \
                 the physics stage",
            );
        };
        let mut p = (**p).clone();
        for (k, (axis, dir, _)) in PLANE_DIRS.iter().enumerate() {
            let ax = &mut p.axes[axis.index()];
            ax.directions[crate::plant::params::dir_index(*dir)].gain_nm_per_v *= gain_scale[k];
        }
        if let Some(v) = step_variation {
            p.realism.step_variation_rel = v;
        }
        if let Some(v) = drift {
            p.realism.drift_rate_sigma_nm_s = v;
        }
        p.validate().map_err(lib_err("campaign"))?;
        exp.stage = StageChoice::Sim(StageSpec::Physics(Arc::new(p)));
    }
    if map_scale != [1.0; 4] {
        exp.maps = Arc::new(scaled_maps(&exp.maps, map_scale).map_err(lib_err("campaign"))?);
    }
    let extra_noise = num("extra_noise_um", 100.0, "µm")?;
    let extra_latency = num("extra_latency_s", 100.0, "s")?;
    let extra = (extra_noise.is_some() || extra_latency.is_some()).then(|| SensorExtra {
        noise_um: extra_noise.unwrap_or(0.0),
        latency_s: extra_latency.unwrap_or(0.0),
    });
    let scenario = match opts.get("scenario") {
        None => Map::new(),
        Some(v) => match v.clone().try_cast::<Map>() {
            Some(m) => m,
            None => return fail("campaign(): option `scenario` must be a map of plain values"),
        },
    };
    Ok(Drawn {
        exp,
        extra,
        gain_scale,
        map_scale,
        scenario,
    })
}

fn scenario_value(v: &Dynamic, key: &str) -> RhaiResult<Value> {
    if let Ok(x) = v.as_float() {
        Ok(Value::F64(x))
    } else if let Ok(i) = v.as_int() {
        Ok(Value::I64(i))
    } else if let Ok(b) = v.as_bool() {
        Ok(Value::Bool(b))
    } else if v.is_string() {
        Ok(Value::Str(v.to_string()))
    } else {
        fail(format!(
            "campaign(): scenario value `{key}` must be int, float, bool or string, got {}",
            v.type_name()
        ))
    }
}

/// The `scenarios` row of one trial: every parameter the trial ran with (the columns of
/// [`SCENARIOS_TABLE`], then the closure's `scenario` values sorted by name).
fn scenario_row(d: &Drawn, trial: u64, seed: u64) -> RhaiResult<Vec<(String, Value)>> {
    let e = &d.exp;
    let extra = d.extra.unwrap_or(SensorExtra {
        noise_um: 0.0,
        latency_s: 0.0,
    });
    let (sensor, mode, frame_s, noise, latency, loss) = match e.sensor {
        SensorSpec::Ideal {
            interval_s,
            noise_um,
            latency_s,
            loss_probability,
        } => (
            "ideal",
            0,
            interval_s,
            noise_um,
            latency_s,
            loss_probability,
        ),
        SensorSpec::Sem {
            scan_mode,
            dropout_probability,
            ..
        } => {
            let cfg = crate::vision::SemConfig {
                scan_mode,
                ..Default::default()
            };
            let frame = cfg.effective_frame_time_s();
            (
                "sem",
                scan_mode as i64,
                frame,
                0.0,
                0.0,
                dropout_probability,
            )
        }
    };
    let ob = &e.obstacles;
    let fold = |f: &dyn Fn(&crate::geometry::Obstacle) -> f64, min: bool| {
        ob.iter()
            .map(f)
            .fold(f64::NAN, |a, b| match (a.is_nan(), min) {
                (true, _) => b,
                (false, true) => a.min(b),
                (false, false) => a.max(b),
            })
    };
    let overlapping = ob
        .iter()
        .enumerate()
        .any(|(i, a)| ob[i + 1..].iter().any(|b| a.safety_overlaps(b)));
    let realism = match &e.stage {
        StageChoice::Sim(StageSpec::Physics(p)) => Some(p.realism),
        _ => None,
    };
    let spec = serde_json::to_string(e.path.spec()).expect("path specs serialize");
    let mut values = vec![
        Value::Str(e.name.clone()),
        Value::I64(trial as i64),
        Value::Str(seed.to_string()),
        Value::Str(e.path.spec().kind().to_string()),
        Value::F64(e.path.length_um()),
        Value::Str(spec),
        Value::F64(e.mpc.desired_speed_um_s),
        Value::Str(sensor.into()),
        Value::I64(mode),
        Value::F64(frame_s),
        Value::F64(noise + extra.noise_um),
        Value::F64(latency + extra.latency_s),
        Value::F64(extra.noise_um),
        Value::F64(extra.latency_s),
        Value::F64(loss),
        Value::I64(ob.len() as i64),
        Value::F64(fold(&|o| e.path.distance_um(o.center_um()), true)),
        Value::F64(fold(&|o| o.r_c_um(), true)),
        Value::F64(fold(&|o| o.r_s_um(), false)),
        Value::Bool(overlapping),
    ];
    // x+, x−, y+, y− (PLANE_DIRS), the order of the `gain_…` and `map_…` columns.
    values.extend(d.gain_scale.map(Value::F64));
    values.push(Value::F64(
        realism.map_or(f64::NAN, |r| r.step_variation_rel),
    ));
    values.push(Value::F64(
        realism.map_or(f64::NAN, |r| r.drift_rate_sigma_nm_s),
    ));
    values.extend(d.map_scale.map(Value::F64));
    let mut row = SCENARIOS_TABLE.row(values);
    let mut keys: Vec<_> = d.scenario.keys().cloned().collect();
    keys.sort();
    for k in keys {
        if SCENARIOS_TABLE.column(k.as_str()).is_some() {
            return fail(format!(
                "campaign(): scenario value `{k}` clashes with a recorded column of that name"
            ));
        }
        crate::store::validate_name("column", &k).map_err(lib_err("campaign"))?;
        let v = scenario_value(&d.scenario[&k], &k)?;
        row.push((k.to_string(), v));
    }
    Ok(row)
}

/// Appends the campaign rows of one finished trial (inside its unit of work).
fn append_campaign_rows(
    session: &SessionRef,
    d: &Drawn,
    trial: u64,
    seed: u64,
    clearance: &Clearance,
) -> RhaiResult<()> {
    let row = scenario_row(d, trial, seed)?;
    let name = d.exp.name.as_str();
    let mut s = session.borrow_mut();
    let push = |s: &mut super::Session, table: &str, row: Vec<(String, Value)>| {
        s.table(table, KIND)
            .and_then(|t| t.push_row(row))
            .map_err(lib_err("campaign"))
    };
    push(&mut s, SCENARIOS_TABLE.name, row)?;
    for (k, o) in d.exp.obstacles.iter().enumerate() {
        let offset_um = d.exp.path.distance_um(o.center_um());
        let row = scenario_obstacle_row(name, trial, k, o, offset_um);
        push(&mut s, SCENARIO_OBSTACLES_TABLE.name, row)?;
    }
    push(
        &mut s,
        CLEARANCE_TABLE.name,
        clearance_row(name, trial, clearance),
    )
}

/// The trial indices of `n`: an int (0..n−1) or an array of indices (to re-run some alone).
fn indices(n: &Dynamic) -> RhaiResult<Vec<usize>> {
    const MAX: i64 = 10_000_000;
    if let Ok(arr) = n.clone().into_array() {
        return arr
            .iter()
            .enumerate()
            .map(|(k, v)| args::count(v, "campaign", &format!("n[{k}]"), MAX))
            .collect();
    }
    Ok((0..args::count(n, "campaign", "n", MAX)?).collect())
}

/// Unit key of trial `i` of campaign `name` (also the name of its scenario stream).
pub fn unit_key(name: &str, i: usize) -> String {
    format!("campaign/{name}/{i}")
}

fn run_campaign(
    ctx: &NativeCallContext,
    session: &SessionRef,
    name: &str,
    n: &Dynamic,
    f: &FnPtr,
) -> RhaiResult<Array> {
    crate::store::validate_name("experiment", name).map_err(lib_err("campaign"))?;
    let idx = indices(n)?;
    let run_seed = session.borrow().seed;
    let keys: Vec<String> = idx.iter().map(|&i| unit_key(name, i)).collect();
    let mut results: Vec<Option<Dynamic>> = vec![None; idx.len()];
    // Scenarios are drawn on the script thread (the closure is a script value), each pending
    // trial's from its own stream, before the trials run; reused trials are not drawn again.
    let drawn: std::cell::RefCell<Vec<Option<Drawn>>> =
        std::cell::RefCell::new((0..keys.len()).map(|_| None).collect());
    // What the workers need of each draw (the `scenario` maps are script values, not Sync).
    type Job = (Experiment, Option<SensorExtra>);
    let jobs: std::sync::OnceLock<Vec<Option<Job>>> = std::sync::OnceLock::new();
    let seed_of = |k: usize| derived_seed(run_seed, &keys[k]);
    let mut prepare = |pending: &[usize]| -> RhaiResult<()> {
        let mut d = drawn.borrow_mut();
        for &k in pending {
            let rng = ScriptRng::stream(run_seed, &keys[k]);
            let opts: Dynamic = f.call_within_context(ctx, (idx[k] as i64, rng))?;
            let Some(opts) = opts.try_cast::<Map>() else {
                return fail(format!(
                    "campaign(): the closure must return a map of trial options (trial {})",
                    idx[k]
                ));
            };
            d[k] = Some(draw(session, name, opts)?);
        }
        let _ = jobs.set(
            d.iter()
                .map(|x| x.as_ref().map(|x| (x.exp.clone(), x.extra)))
                .collect(),
        );
        Ok(())
    };
    let run = |k: usize| -> Result<TrialOutput, String> {
        let (exp, extra) = jobs
            .get()
            .and_then(|j| j[k].as_ref())
            .expect("drawn before running");
        trial::run_one(exp, idx[k] as u64, seed_of(k), extra.as_ref()).map_err(|e| e.to_string())
    };
    let mut values: Vec<Option<Dynamic>> = vec![None; keys.len()];
    super::units::run_units_prepared(
        session,
        "campaign",
        &keys,
        &mut prepare,
        super::units::Work::PerUnitCopies(&run),
        &mut |k, json| results[k] = Some(super::from_json_exact(&json)),
        &mut |k, (run, localizations): TrialOutput| {
            let d = drawn.borrow();
            let d = d[k].as_ref().expect("drawn");
            let i = idx[k] as u64;
            let clearance = exact_clearance(&true_trajectory(&run), &d.exp.obstacles);
            trial::append_run(session, name, &run, i, &localizations)?;
            append_campaign_rows(session, d, i, seed_of(k), &clearance)?;
            let mut summary = trial::summary_map(name, &run.summary);
            summary.insert("min_margin_um".into(), clearance.min_margin_um.into());
            let value = Dynamic::from_map(summary);
            let json = super::to_json_exact(&value).expect("plain summary");
            values[k] = Some(value);
            Ok((json, None))
        },
    )?;
    // After every unit, so the held rows of reused units keep their order.
    trial::partition_trial_tables(session)?;
    Ok(results
        .into_iter()
        .zip(values)
        .map(|(r, v)| r.or(v).expect("every trial ran"))
        .collect())
}

pub struct CampaignModule;

impl ScriptModule for CampaignModule {
    fn name(&self) -> &'static str {
        "campaign"
    }

    fn register(&self, engine: &mut Engine, session: &SessionRef) {
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "campaign",
            [
                "name: string",
                "n: int or array",
                "draw: Fn(i, rng)",
                "array"
            ],
            move |ctx: NativeCallContext, name: &str, n: Dynamic, f: FnPtr| -> RhaiResult<Array> {
                run_campaign(&ctx, &s.upgrade().expect("session"), name, &n, &f)
            }
        );
        let s = Rc::downgrade(session);
        reg!(engine, "sharded", ["bool"], move || -> bool {
            let sess = s.upgrade().expect("session");
            let sharded = sess.borrow().run().manifest().shard.is_some();
            sharded
        });
        reg!(
            engine,
            "choice",
            ["rng: Rng", "items: array", "?"],
            |r: &mut ScriptRng, items: Array| -> RhaiResult<Dynamic> {
                if items.is_empty() {
                    return fail("choice(): argument `items` must not be empty");
                }
                let k = r.generator().random_range(0..items.len());
                Ok(items[k].clone())
            }
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_scale_columns_of_scenarios_are_in_plane_dirs_order() {
        let names = SCENARIOS_TABLE.column_names();
        for prefix in ["gain", "map"] {
            let first = names
                .iter()
                .position(|n| *n == format!("{prefix}_x_forward"))
                .unwrap();
            let labels: Vec<String> = PLANE_DIRS
                .iter()
                .map(|(_, _, l)| format!("{prefix}_{l}"))
                .collect();
            assert_eq!(names[first..first + 4], labels);
        }
    }

    struct Every(f64, f64);
    impl PositionSensor for Every {
        fn next_event_s(&self) -> f64 {
            self.0
        }
        fn poll(&mut self, t: f64) -> Result<Option<SensorReading>, SensorError> {
            Ok((t >= self.0 - 1e-12).then(|| {
                let t = self.0;
                self.0 += self.1;
                SensorReading::Measured {
                    position_um: [1.0, 2.0],
                    timestamp_s: t,
                }
            }))
        }
    }

    #[test]
    fn degraded_readings_arrive_later_with_their_timestamp() {
        let mut inner = Every(1.0, 1.0);
        let extra = SensorExtra {
            noise_um: 0.0,
            latency_s: 0.4,
        };
        let mut s = extra.wrap(&mut inner, 1).unwrap();
        assert!(
            s.poll(1.0).unwrap().is_none(),
            "held back by the extra latency"
        );
        assert!((s.next_event_s() - 1.4).abs() < 1e-12);
        match s.poll(1.4).unwrap() {
            Some(SensorReading::Measured {
                position_um,
                timestamp_s,
            }) => {
                assert_eq!(position_um, [1.0, 2.0]);
                assert_eq!(timestamp_s, 1.0);
            }
            other => panic!("{other:?}"),
        }
        let bad = SensorExtra {
            noise_um: -1.0,
            latency_s: 0.0,
        };
        assert!(bad.wrap(&mut inner, 1).is_err());
    }
}
