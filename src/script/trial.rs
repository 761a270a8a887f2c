//! Script access to closed-loop MPC trials (paper §VII): reference paths, obstacles, controller
//! settings, and trials that wire a stage, a position sensor, velocity maps and the two-layer
//! controller. Each trial is a seeded, resumable unit of work; repeated trials run in parallel
//! and give the same tables as sequential ones. Tables: `steps` and `trace` (partitioned by
//! experiment), `trials`, `paths`, `obstacles`.

use super::args::{self, fail, lib_err, Options, RhaiResult};
use super::session::SessionRef;
use super::stage::{derived_seed, StageHandle, StageSpec};
use super::{characterize::MapHandle, ScriptModule};
use crate::geometry::{Obstacle, Path, PathSpec};
use crate::mpc::{
    run_closed_loop, ClosedLoopConfig, Controller, IdealSensor, MpcConfig, MpcError,
    PositionSensor, TrialOutcome, TrialRun, TrialSummary, Watchdog,
};
use crate::velocity_map::{MapFile, MapSet};
use rhai::{Array, Dynamic, Engine, Map};
use std::rc::Rc;
use std::sync::{Arc, OnceLock};

/// The velocity maps shipped for the simulated platform (`characterization/maps/`), embedded so
/// that trials work from any folder.
pub fn default_maps() -> Arc<MapSet> {
    static MAPS: OnceLock<Arc<MapSet>> = OnceLock::new();
    MAPS.get_or_init(|| {
        let text = include_str!("../../characterization/maps/isir-robotex-sim.json");
        let file = MapFile::from_json(text, "characterization/maps/isir-robotex-sim.json")
            .expect("the shipped map file is valid");
        Arc::new(file.map_set().expect("the shipped maps are valid"))
    })
    .clone()
}

/// A reference path as a script value.
#[derive(Clone)]
pub struct PathHandle(pub Arc<Path>);

/// An obstacle disc as a script value.
#[derive(Clone)]
pub struct ObstacleHandle(pub Obstacle);

/// How each trial senses the tip position.
#[derive(Debug, Clone, Copy)]
pub enum SensorSpec {
    /// Timestamped true positions every `interval_s`, with noise, latency and loss.
    Ideal {
        interval_s: f64,
        noise_um: f64,
        latency_s: f64,
        loss_probability: f64,
    },
    /// The simulated SEM scanning the stage (obstacles drawn as particles) and the
    /// template-matching localizer: one position per frame, timestamped at the tip's line.
    Sem {
        scan_mode: u8,
        /// Pixel of the stage origin: chosen so that the path and obstacles sit in the middle
        /// of the field of view.
        tip_offset_px: [f64; 2],
        sample_every_lines: usize,
        dropout_probability: f64,
    },
}

/// Tip offset [px] that centres the bounding box of the path and obstacles in a 610 × 460 µm
/// field (1 µm/px).
fn centred_tip_offset_px(path: &Path, obstacles: &[Obstacle]) -> [f64; 2] {
    let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
    let mut add = |p: [f64; 2], r: f64| {
        for k in 0..2 {
            lo[k] = lo[k].min(p[k] - r);
            hi[k] = hi[k].max(p[k] + r);
        }
    };
    for p in path.samples_um() {
        add(*p, 0.0);
    }
    add([0.0, 0.0], 0.0);
    for o in obstacles {
        add(o.center_um(), o.r_s_um());
    }
    let defaults = crate::vision::SemConfig::default();
    let size = [defaults.width_px as f64, defaults.height_px as f64];
    [
        size[0] / 2.0 - (lo[0] + hi[0]) / 2.0,
        size[1] / 2.0 - (lo[1] + hi[1]) / 2.0,
    ]
}

/// A built sensor: kept concrete so that the SEM's localizations can be tabled after the trial.
#[allow(clippy::large_enum_variant)] // one per trial
enum Sensor {
    Ideal(IdealSensor),
    Sem(Box<crate::feedback::SemSensor>),
}

impl Sensor {
    fn as_dyn(&mut self) -> &mut dyn PositionSensor {
        match self {
            Sensor::Ideal(s) => s,
            Sensor::Sem(s) => s.as_mut(),
        }
    }

    fn localizations(&self) -> &[crate::vision::Measurement] {
        match self {
            Sensor::Ideal(_) => &[],
            Sensor::Sem(s) => s.measurements(),
        }
    }
}

impl SensorSpec {
    fn build(
        &self,
        seed: u64,
        obstacles: &[Obstacle],
        truth: crate::device::TruthHandle,
    ) -> Result<Sensor, MpcError> {
        match *self {
            SensorSpec::Sem {
                scan_mode,
                tip_offset_px,
                sample_every_lines,
                dropout_probability,
            } => {
                let cfg = crate::vision::SemConfig {
                    scan_mode,
                    tip_offset_px,
                    dropout_probability,
                    seed: derived_seed(seed, "sem"),
                    ..Default::default()
                };
                let scene = crate::vision::SceneConfig {
                    seed: derived_seed(seed, "scene"),
                    // The objects the obstacles' covering discs (radius r_c) surround.
                    particles: obstacles
                        .iter()
                        .map(|o| crate::vision::Particle::new(o.center_um(), 0.8 * o.r_c_um()))
                        .collect(),
                    ..Default::default()
                };
                let sensor =
                    crate::feedback::SemSensor::simulated(cfg, scene, sample_every_lines, truth)
                        .map_err(|e| MpcError::Solver(format!("SEM sensor: {e}")))?;
                Ok(Sensor::Sem(Box::new(sensor)))
            }
            SensorSpec::Ideal {
                interval_s,
                noise_um,
                latency_s,
                loss_probability,
            } => Ok(Sensor::Ideal(
                IdealSensor::new(truth, interval_s, noise_um, seed)?
                    .with_latency(latency_s)?
                    .with_loss_probability(loss_probability)?,
            )),
        }
    }
}

/// Where an experiment's trials run.
#[derive(Clone)]
pub(crate) enum StageChoice {
    /// A simulation: every trial builds its own copy (parallel, seeded per trial).
    Sim(StageSpec),
    /// The platform's physical stage, opened once for the run; trials run one after another.
    Run,
}

/// Everything one experiment's trials share.
#[derive(Clone)]
pub(crate) struct Experiment {
    pub(crate) name: String,
    pub(crate) path: Arc<Path>,
    pub(crate) obstacles: Vec<Obstacle>,
    pub(crate) maps: Arc<MapSet>,
    pub(crate) stage: StageChoice,
    /// Pace a simulated stage to the wall clock.
    pub(crate) realtime: bool,
    /// The platform's microscope (used on a physical stage).
    pub(crate) microscope: crate::device::MicroscopeConfig,
    pub(crate) sensor: SensorSpec,
    pub(crate) mpc: MpcConfig,
    pub(crate) closed_loop: ClosedLoopConfig,
}

/// One trial: its run and the SEM localizations its sensor made (empty for the ideal sensor).
pub(crate) type TrialOutput = (TrialRun, Vec<crate::vision::Measurement>);

/// Builds and runs trial `trial` with `seed` (stage, sensor and controller are all built here, so
/// trials are independent and can run on any thread). `extra` degrades the sensor's readings
/// further (campaigns).
pub(crate) fn run_one(
    exp: &Experiment,
    trial: u64,
    seed: u64,
    extra: Option<&super::campaign::SensorExtra>,
) -> Result<TrialOutput, MpcError> {
    let StageChoice::Sim(spec) = &exp.stage else {
        unreachable!("trials on the run's stage go through run_on_device")
    };
    let mut stage = spec.device(derived_seed(seed, "stage"))?;
    if exp.realtime {
        stage = stage.paced_to_wall_clock();
    }
    let truth = stage.truth();
    let mut sensor =
        exp.sensor
            .build(derived_seed(seed, "sensor"), &exp.obstacles, truth.clone())?;
    let run = run_built(
        exp,
        trial,
        seed,
        &mut stage,
        Some(truth.as_ref()),
        &mut sensor,
        extra,
    )?;
    Ok((run, sensor.localizations().to_vec()))
}

/// Runs trial `trial` on the run's physical stage, from where the stage is, with the platform's
/// microscope (no ground truth: the true-position columns are NaN).
fn run_on_device(
    exp: &Experiment,
    trial: u64,
    seed: u64,
    stage: &mut dyn crate::device::Positioner,
) -> Result<TrialOutput, MpcError> {
    let mut sensor = Sensor::Sem(Box::new(
        live_sensor(&exp.microscope).map_err(MpcError::Solver)?,
    ));
    let run = run_built(exp, trial, seed, stage, None, &mut sensor, None)?;
    Ok((run, sensor.localizations().to_vec()))
}

/// A sensor on the platform's (non-simulated) microscope.
fn live_sensor(m: &crate::device::MicroscopeConfig) -> Result<crate::feedback::SemSensor, String> {
    let (source, localizer, timing) = crate::feedback::live_source(m)?;
    Ok(crate::feedback::SemSensor::new(
        source, localizer, timing, 1, None,
    ))
}

/// Runs one closed-loop trial on built devices.
fn run_built(
    exp: &Experiment,
    trial: u64,
    seed: u64,
    stage: &mut dyn crate::device::Positioner,
    truth: Option<&dyn crate::device::Truth>,
    sensor: &mut Sensor,
    extra: Option<&super::campaign::SensorExtra>,
) -> Result<TrialRun, MpcError> {
    let mut controller = Controller::new(
        exp.mpc.clone(),
        exp.path.clone(),
        &exp.obstacles,
        exp.maps.clone(),
    )?;
    let mut config = exp.closed_loop.clone();
    config.trial = trial;
    config.seed = seed;
    if let (Sensor::Sem(s), Some(sink)) = (&mut *sensor, &exp.closed_loop.live.sink) {
        s.set_live(sink.clone());
    }
    match extra {
        Some(x) => {
            let mut degraded = x.wrap(sensor.as_dyn(), derived_seed(seed, "sensor-extra"))?;
            run_closed_loop(stage, truth, &mut degraded, &mut controller, &config)
        }
        None => run_closed_loop(stage, truth, sensor.as_dyn(), &mut controller, &config),
    }
}

pub(crate) fn summary_map(exp: &str, s: &TrialSummary) -> Map {
    let mut m = Map::new();
    m.insert("experiment".into(), exp.into());
    m.insert("trial".into(), (s.trial as i64).into());
    m.insert("outcome".into(), s.outcome.as_str().into());
    m.insert("mean_err_um".into(), s.mean_error_um.into());
    m.insert("max_err_um".into(), s.max_error_um.into());
    m.insert("mean_speed_um_s".into(), s.mean_speed_um_s.into());
    m.insert("progress_speed_um_s".into(), s.progress_speed_um_s.into());
    m.insert("end_distance_um".into(), s.end_distance_um.into());
    m.insert("reason".into(), s.reason.as_str().into());
    m.insert("min_rho_um".into(), s.min_rho_um.into());
    m.insert("duration_s".into(), s.duration_s.into());
    m.insert("steps".into(), (s.steps as i64).into());
    m.insert("violations".into(), (s.constraint_violations as i64).into());
    m
}

/// Rejects keys that are not fields of a serde struct (serde `default` structs accept typos
/// silently otherwise), then deserializes.
fn strict<T: serde::de::DeserializeOwned + serde::Serialize + Default>(
    map: &Map,
    func: &str,
    what: &str,
) -> RhaiResult<T> {
    let known = serde_json::to_value(T::default()).expect("serializes");
    let known: Vec<String> = known
        .as_object()
        .map(|o| o.keys().cloned().collect())
        .unwrap_or_default();
    if let Some(k) = map.keys().find(|k| !known.iter().any(|n| n == k.as_str())) {
        return fail(format!(
            "{func}(): unknown {what} setting `{k}` (known: {})",
            known.join(", ")
        ));
    }
    let json = super::to_json_plain(&Dynamic::from_map(map.clone()))
        .map_err(|t| format!("{func}(): {what}: {t}"))?;
    serde_json::from_value(json).map_err(|e| format!("{func}(): {what}: {e}").into())
}

/// The scan mode of a unit's simulated SEM: the script's `scan_mode`, else the platform's
/// `[microscope] scan_mode` (1 for a recorded or live microscope). On the platform's own
/// simulated stage the platform's microscope must be the simulated SEM
/// ([`crate::device::Platform::check_sim_microscope`]); a script's own `stage` goes with the
/// simulated SEM. (Shared by `trial()` and `sweep()`.)
pub(crate) fn sim_sem_scan_mode(
    o: &Options,
    platform: &crate::device::Platform,
    platform_stage: bool,
    func: &str,
) -> RhaiResult<u8> {
    if platform_stage {
        platform
            .check_sim_microscope()
            .map_err(|e| format!("{func}(): {e}"))?;
    }
    let default = platform.sim_scan_mode().unwrap_or(1) as usize;
    Ok(o.count_or("scan_mode", default, 9)?.max(1) as u8)
}

const TRIAL_OPTIONS: &[&str] = &[
    "experiment",
    "path",
    "obstacles",
    "maps",
    "stage",
    "sensor",
    "interval_s",
    "noise_um",
    "latency_s",
    "loss_probability",
    "scan_mode",
    "sample_every_lines",
    "controller",
    "max_duration_s",
    "export_qp_steps",
    "realtime",
    "max_lost_frames",
    "max_frame_age_s",
    "deadline_s",
];

pub(crate) fn experiment(session: &SessionRef, opts: &Map, func: &str) -> RhaiResult<Experiment> {
    let o = Options::new(opts, func, TRIAL_OPTIONS)?;
    let name = o.text_or("experiment", "trial")?;
    crate::store::validate_name("experiment", &name).map_err(lib_err(func))?;
    let path = match o
        .raw("path")
        .and_then(|v| v.clone().try_cast::<PathHandle>())
    {
        Some(p) => p.0,
        None => {
            return fail(format!(
                "{func}(): option `path` (a path from path()) is required"
            ))
        }
    };
    let mut obstacles = Vec::new();
    if let Some(v) = o.raw("obstacles") {
        let arr = v
            .clone()
            .into_array()
            .or_else(|_| fail(format!("{func}(): option `obstacles` must be an array")))?;
        for (i, x) in arr.into_iter().enumerate() {
            match x.try_cast::<ObstacleHandle>() {
                Some(h) => obstacles.push(h.0),
                None => {
                    return fail(format!(
                        "{func}(): obstacles[{i}] must be an obstacle (from obstacle())"
                    ))
                }
            }
        }
    }
    let maps = match o.raw("maps") {
        Some(v) => match v.clone().try_cast::<MapHandle>() {
            Some(m) => m.maps,
            None => return fail(format!("{func}(): option `maps` must be VelocityMaps")),
        },
        None => default_maps(),
    };
    let platform = session.borrow().devices.platform();
    let stage = match o.raw("stage") {
        Some(v) => match v.clone().try_cast::<StageHandle>() {
            Some(h) => StageChoice::Sim(h.spec),
            None => return fail(format!("{func}(): option `stage` must be a Stage")),
        },
        None => match platform.sim_stage() {
            Some(spec) => StageChoice::Sim(spec.clone()),
            None => StageChoice::Run,
        },
    };
    let realtime = o.bool_or("realtime", platform.realtime)?;
    let on_device = matches!(stage, StageChoice::Run);
    let platform_sim_stage = o.raw("stage").is_none() && !on_device;
    let sensor = match o.text_or("sensor", "ideal")?.as_str() {
        "ideal" => {
            let interval_s = o.num_or("interval_s", 1.3, 1e-3, 1e3, "s")?;
            SensorSpec::Ideal {
                interval_s,
                noise_um: o.num_or("noise_um", 0.1, 0.0, 1e3, "µm")?,
                latency_s: o.num_or("latency_s", interval_s / 2.0, 0.0, 1e3, "s")?,
                loss_probability: o.num_or("loss_probability", 0.0, 0.0, 0.99, "")?,
            }
        }
        "sem" => SensorSpec::Sem {
            scan_mode: sim_sem_scan_mode(&o, &platform, platform_sim_stage, func)?,
            tip_offset_px: centred_tip_offset_px(&path, &obstacles),
            sample_every_lines: o.count_or("sample_every_lines", 4, 460)?.max(1),
            dropout_probability: o.num_or("loss_probability", 0.0, 0.0, 0.99, "")?,
        },
        other => {
            return fail(format!(
                "{func}(): option `sensor` = `{other}` is unknown (expected ideal or sem)"
            ))
        }
    };
    let mut mpc: MpcConfig = match o.raw("controller") {
        Some(v) => match v.clone().try_cast::<Map>() {
            Some(m) => strict(&m, func, "controller")?,
            None => return fail(format!("{func}(): option `controller` must be a map")),
        },
        None => MpcConfig::default(),
    };
    mpc.validate().map_err(lib_err(func))?;
    fit_controller_to_maps(&mut mpc, &maps, &name, func)?;
    if on_device
        && matches!(
            platform.microscope,
            crate::device::MicroscopeConfig::Sim { .. }
        )
    {
        return fail(format!(
            "{func}(): {}: {}",
            platform.describe(),
            crate::feedback::SIM_MICROSCOPE_NEEDS_TRUTH
        ));
    }
    if on_device && o.text_or("sensor", "ideal")? == "ideal" {
        return fail(format!(
            "{func}(): sensor `ideal` reads the true position, which {} with stage driver `{}` \
             does not have: use sensor: \"sem\" (the platform's microscope)",
            platform.describe(),
            platform.stage_driver()
        ));
    }
    // On a wall clock the watchdog defaults to: 5 lost frames, frames older than 5 frame periods,
    // steps applied more than 0.5 s late (hardware only). Off in simulated time.
    let wall = on_device || realtime;
    let frame_s = match sensor {
        SensorSpec::Ideal { interval_s, .. } => interval_s,
        SensorSpec::Sem { scan_mode, .. } => crate::vision::SemConfig {
            scan_mode,
            ..Default::default()
        }
        .effective_frame_time_s(),
    };
    let watchdog = Watchdog {
        max_lost_frames: match o.raw("max_lost_frames") {
            Some(_) => Some(o.count_or("max_lost_frames", 5, 1_000_000)?.max(1) as u32),
            None => wall.then_some(5),
        },
        max_frame_age_s: match o.num_opt("max_frame_age_s", 1e-3, 1e6, "s")? {
            Some(a) => Some(a),
            None => wall.then_some(5.0 * frame_s),
        },
        deadline_s: match o.num_opt("deadline_s", 1e-3, 1e6, "s")? {
            Some(d) => Some(d),
            None => on_device.then_some(0.5),
        },
    };
    let mut closed_loop = ClosedLoopConfig {
        max_duration_s: o.num_opt("max_duration_s", 1.0, 1e6, "s")?,
        watchdog,
        live: session.borrow().live.clone(),
        ..ClosedLoopConfig::default()
    };
    if let Some(steps) = o.nums_opt("export_qp_steps", 0.0, 1e9, "")? {
        closed_loop.export_qp_steps = steps.iter().map(|&k| k as u64).collect();
        closed_loop.export_dir = Some(session.borrow().run().dir().join("qp").join(&name));
    }
    Ok(Experiment {
        name,
        path,
        obstacles,
        maps,
        stage,
        realtime,
        microscope: platform.microscope.clone(),
        sensor,
        mpc,
        closed_loop,
    })
}

/// Checks the maps against the controller's input box (15), both axes and directions, or —
/// with `fit_bounds_to_map` — shrinks the controller's bounds to the maps' box, logging it.
fn fit_controller_to_maps(
    mpc: &mut MpcConfig,
    maps: &MapSet,
    experiment: &str,
    func: &str,
) -> RhaiResult<()> {
    if mpc.fit_bounds_to_map {
        for note in mpc.fit_bounds_to_maps(maps).map_err(lib_err(func))? {
            tracing::warn!(target: "trial", "{func}(): experiment {experiment}: {note}");
        }
        Ok(())
    } else {
        mpc.check_map_coverage(maps).map_err(lib_err(func))
    }
}

/// A number with `digits` decimals, or "–" when it does not exist (NaN, missing).
fn fmt_num(v: Option<f64>, digits: usize) -> String {
    match v {
        Some(x) if x.is_finite() => format!("{x:.digits$}"),
        _ => "–".into(),
    }
}

/// One line summarising trial results (the maps `trial()` returns): outcome counts, mean and
/// worst error, mean speed, min ρ ("–" without obstacles), mean duration.
pub fn trials_summary(results: &[Map]) -> String {
    let num = |m: &Map, k: &str| m.get(k).and_then(|v| v.as_float().ok());
    let n = results.len();
    let mut counts: Vec<(String, usize)> = Vec::new();
    for r in results {
        let o = r
            .get("outcome")
            .map(|v| v.to_string())
            .unwrap_or_else(|| "unknown".into());
        match counts.iter_mut().find(|(k, _)| *k == o) {
            Some((_, c)) => *c += 1,
            None => counts.push((o, 1)),
        }
    }
    let done = counts
        .iter()
        .find(|(k, _)| k == "completed")
        .map_or(0, |c| c.1);
    let others: Vec<String> = counts
        .iter()
        .filter(|(k, _)| k != "completed")
        .map(|(k, c)| format!("{c} {k}"))
        .collect();
    let finite = |k: &str| -> Vec<f64> {
        results
            .iter()
            .filter_map(|r| num(r, k))
            .filter(|x| x.is_finite())
            .collect()
    };
    let mean = |k: &str| {
        let v = finite(k);
        (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
    };
    let fold = |k: &str, f: fn(f64, f64) -> f64| finite(k).into_iter().reduce(f);
    let mut line = format!("{done}/{n} completed");
    if !others.is_empty() {
        line.push_str(&format!(" ({})", others.join(", ")));
    }
    line.push_str(&format!(
        ", mean error {} µm, worst {} µm, mean speed {} µm/s, min ρ {} µm, mean end distance {} \
         µm, mean duration {} s",
        fmt_num(mean("mean_err_um"), 2),
        fmt_num(fold("max_err_um", f64::max), 2),
        fmt_num(mean("mean_speed_um_s"), 2),
        fmt_num(fold("min_rho_um", f64::min), 1),
        fmt_num(mean("end_distance_um"), 2),
        fmt_num(mean("duration_s"), 1),
    ));
    line
}

/// Records the experiment's path and obstacles once (for figures and analysis).
fn record_geometry(session: &SessionRef, exp: &Experiment) -> RhaiResult<()> {
    let mut s = session.borrow_mut();
    let already = s
        .table_ref(crate::geometry::tables::PATHS_TABLE.name)
        .map(|t| {
            t.frame()
                .ok()
                .and_then(|f| {
                    f.column(crate::geometry::tables::col::EXPERIMENT.name)
                        .ok()
                        .map(|c| {
                            c.str()
                                .map(|c| c.iter().any(|v| v == Some(exp.name.as_str())))
                                .unwrap_or(false)
                        })
                })
                .unwrap_or(false)
        })
        .unwrap_or(false);
    if already || s.in_unit() {
        return Ok(());
    }
    use crate::geometry::tables::{self, OBSTACLES_TABLE, PATHS_TABLE};
    let df = tables::paths_frame(&exp.name, &exp.path).map_err(lib_err("trial"))?;
    s.append_frame(PATHS_TABLE.name, PATHS_TABLE.name, df)
        .map_err(lib_err("trial"))?;
    if !exp.obstacles.is_empty() {
        let df = tables::obstacles_frame(&exp.name, &exp.obstacles).map_err(lib_err("trial"))?;
        s.append_frame(OBSTACLES_TABLE.name, OBSTACLES_TABLE.name, df)
            .map_err(lib_err("trial"))?;
    }
    Ok(())
}

pub(crate) fn append_run(
    session: &SessionRef,
    exp: &str,
    run: &TrialRun,
    trial: u64,
    localizations: &[crate::vision::Measurement],
) -> RhaiResult<()> {
    use crate::mpc::tables::{self, STEPS_TABLE, TRACE_TABLE, TRIALS_TABLE};
    use crate::vision::TRIAL_LOCALIZATION_TABLE;
    let steps = tables::steps_frame(exp, &run.steps).map_err(lib_err("trial"))?;
    let trace = tables::trace_frame(exp, &run.trace).map_err(lib_err("trial"))?;
    let summary = tables::trials_frame(exp, &run.summary).map_err(lib_err("trial"))?;
    let mut tables = vec![
        (STEPS_TABLE.name, steps),
        (TRACE_TABLE.name, trace),
        (TRIALS_TABLE.name, summary),
    ];
    if !localizations.is_empty() {
        let df = crate::vision::tables::trial_localization_frame(exp, trial, localizations)
            .map_err(lib_err("trial"))?;
        tables.push((TRIAL_LOCALIZATION_TABLE.name, df));
    }
    {
        let mut s = session.borrow_mut();
        for (name, df) in tables {
            s.append_frame(name, name, df).map_err(lib_err("trial"))?;
        }
    }
    partition_trial_tables(session)
}

/// Declares the per-step trial tables partitioned by experiment (also when every trial was
/// reused from unit records, so a resumed or merged run writes the same layout).
pub(crate) fn partition_trial_tables(session: &SessionRef) -> RhaiResult<()> {
    let mut s = session.borrow_mut();
    for name in [
        crate::mpc::tables::STEPS_TABLE.name,
        crate::mpc::tables::TRACE_TABLE.name,
        crate::vision::TRIAL_LOCALIZATION_TABLE.name,
    ] {
        if s.table_ref(name).is_some() {
            s.set_partition(name, name, "experiment")
                .map_err(lib_err("trial"))?;
        }
    }
    Ok(())
}

/// Runs trials `0..n` of an experiment: each a unit of work `trial/<experiment>/<i>` seeded by
/// (run seed, key), run by the session's unit runner ([`super::units::run_units`]).
fn run_experiment(session: &SessionRef, n: usize, opts: &Map, func: &str) -> RhaiResult<Array> {
    let exp = experiment(session, opts, func)?;
    record_geometry(session, &exp)?;
    let run_seed = session.borrow().seed;
    let keys: Vec<String> = (0..n).map(|i| format!("trial/{}/{i}", exp.name)).collect();
    let mut results: Vec<Option<Dynamic>> = vec![None; n];
    let seed_of = |i: usize| derived_seed(run_seed, &keys[i]);
    // Ctrl-C ends a trial as an interrupt (not committed: resume re-runs it, so a resumed run
    // equals an uninterrupted one). An aborted trial is committed (what the stage did is kept);
    // an abort by the watchdog or a device fault then ends the run's work with the reason,
    // while a stop request only ends the trial it stopped.
    let run = |i: usize| -> Result<TrialOutput, String> {
        run_one(&exp, i as u64, seed_of(i), None).map_err(|e| e.to_string())
    };
    let mut on_device = |i: usize| -> Result<TrialOutput, String> {
        let mut s = session.borrow_mut();
        let stage = s.devices.stage().map_err(|e| e.to_string())?;
        run_on_device(&exp, i as u64, seed_of(i), stage).map_err(|e| e.to_string())
    };
    let work = match exp.stage {
        StageChoice::Sim(_) => super::units::Work::PerUnitCopies(&run),
        StageChoice::Run => super::units::Work::OnRunDevices(&mut on_device),
    };
    let mut values: Vec<Option<Dynamic>> = vec![None; n];
    super::units::run_units(
        session,
        func,
        &keys,
        work,
        &mut |i, json| results[i] = Some(super::from_json_exact(&json)),
        &mut |i, (run, localizations): TrialOutput| {
            let s = &run.summary;
            if s.outcome != TrialOutcome::Completed {
                tracing::warn!(
                    target: "trial",
                    "{func}(): experiment {} trial {i}: {}: {}",
                    exp.name,
                    s.outcome.as_str(),
                    s.reason
                );
            }
            append_run(session, &exp.name, &run, i as u64, &localizations)?;
            let value = Dynamic::from_map(summary_map(&exp.name, s));
            let json = super::to_json_exact(&value).expect("plain summary");
            values[i] = Some(value);
            let abort = (s.outcome == TrialOutcome::Aborted
                && !exp.closed_loop.live.stop_requested())
            .then(|| format!("trial {i} aborted: {}", s.reason));
            Ok((json, abort))
        },
    )?;
    // After every unit: declaring the layout reads the tables, which adds held rows (the
    // order of reused units' rows is kept only while units are still pending).
    partition_trial_tables(session)?;
    let results: Array = results
        .into_iter()
        .zip(values)
        .map(|(r, v)| r.or(v).expect("every trial ran"))
        .collect();
    let maps: Vec<Map> = results
        .iter()
        .filter_map(|r| r.clone().try_cast::<Map>())
        .collect();
    tracing::info!(
        target: "trial",
        "{func}(): experiment {}: {}",
        exp.name,
        trials_summary(&maps)
    );
    Ok(results)
}

fn xy(v: &Dynamic, func: &str, arg: &str) -> RhaiResult<[f64; 2]> {
    let arr = v
        .clone()
        .into_array()
        .ok()
        .filter(|a| a.len() == 2)
        .ok_or_else(|| format!("{func}(): `{arg}` must be a point [x_um, y_um]"))?;
    Ok([
        args::num(&arr[0], func, arg)?,
        args::num(&arr[1], func, arg)?,
    ])
}

pub struct TrialModule;

impl ScriptModule for TrialModule {
    fn name(&self) -> &'static str {
        "trial"
    }

    fn register(&self, engine: &mut Engine, session: &SessionRef) {
        engine
            .register_type_with_name::<PathHandle>("Path")
            .register_type_with_name::<ObstacleHandle>("Obstacle");
        reg!(
            engine,
            "path",
            ["spec: map", "Path"],
            |spec: Map| -> RhaiResult<PathHandle> {
                let json = super::to_json_plain(&Dynamic::from_map(spec))
                    .map_err(|t| format!("path(): {t}"))?;
                let spec: PathSpec =
                    serde_json::from_value(json).map_err(|e| format!("path(): {e}"))?;
                Ok(PathHandle(Arc::new(
                    Path::from_spec(spec).map_err(lib_err("path"))?,
                )))
            }
        );
        reg!(
            engine,
            "path_points",
            ["points: array", "smooth: bool", "Path"],
            |points: Array, smooth: bool| -> RhaiResult<PathHandle> {
                let pts = points
                    .iter()
                    .enumerate()
                    .map(|(i, p)| xy(p, "path_points", &format!("points[{i}]")))
                    .collect::<RhaiResult<Vec<_>>>()?;
                let p = if smooth {
                    Path::smooth(pts)
                } else {
                    Path::polyline(pts)
                };
                Ok(PathHandle(Arc::new(p.map_err(lib_err("path_points"))?)))
            }
        );
        reg!(
            engine,
            "length_um",
            ["path: Path", "float"],
            |p: &mut PathHandle| p.0.length_um()
        );
        reg!(
            engine,
            "point_at",
            ["path: Path", "s_um: number", "array"],
            |p: &mut PathHandle, s: Dynamic| -> RhaiResult<Array> {
                let s = args::num(&s, "point_at", "s_um")?;
                let q = p.0.point_at(s);
                Ok(vec![q[0].into(), q[1].into()])
            }
        );
        reg!(
            engine,
            "distance_um",
            ["path: Path", "point: array", "float"],
            |p: &mut PathHandle, q: Dynamic| -> RhaiResult<f64> {
                Ok(p.0.distance_um(xy(&q, "distance_um", "point")?))
            }
        );
        reg!(
            engine,
            "obstacle",
            [
                "center_um: array",
                "r_c_um: number",
                "r_s_um: number",
                "Obstacle"
            ],
            |c: Dynamic, r_c: Dynamic, r_s: Dynamic| -> RhaiResult<ObstacleHandle> {
                let c = xy(&c, "obstacle", "center_um")?;
                let r_c = args::num(&r_c, "obstacle", "r_c_um")?;
                let r_s = args::num(&r_s, "obstacle", "r_s_um")?;
                Ok(ObstacleHandle(
                    Obstacle::new(c, r_c, r_s).map_err(lib_err("obstacle"))?,
                ))
            }
        );
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "trial",
            ["options: map", "map"],
            move |opts: Map| -> RhaiResult<Map> {
                let sess = s.upgrade().expect("session");
                let mut out = run_experiment(&sess, 1, &opts, "trial")?;
                Ok(out.remove(0).cast::<Map>())
            }
        );
        reg!(
            engine,
            "trials_summary",
            ["results: array", "string"],
            |results: Array| -> RhaiResult<String> {
                let maps = results
                    .into_iter()
                    .enumerate()
                    .map(|(i, r)| {
                        r.try_cast::<Map>().ok_or_else(|| {
                            format!("trials_summary(): results[{i}] must be a trial summary map")
                                .into()
                        })
                    })
                    .collect::<RhaiResult<Vec<Map>>>()?;
                Ok(trials_summary(&maps))
            }
        );
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "trials",
            ["n: int", "options: map", "array"],
            move |n: Dynamic, opts: Map| -> RhaiResult<Array> {
                let n = args::count(&n, "trials", "n", 10_000)?;
                run_experiment(&s.upgrade().expect("session"), n, &opts, "trials")
            }
        );
    }
}
