//! Script access to stages: create the simulated physics stage (default platform or a parameter
//! file) or an ideal stage that moves by a velocity map, drive and stop axes, read true
//! positions, and log trajectories into the `trajectory` table.

use super::args::{self, fail, lib_err, Options, RhaiResult};
use super::session::SessionRef;
use super::{stream_seed, ScriptModule};
use crate::axis::{Axis, Direction};
use crate::plant::{self, trajectory_frame, Drive, PlatformParams, Stage, TRAJECTORY_TABLE};
use rhai::{Dynamic, Engine, Map};
use std::cell::RefCell;
use std::rc::Rc;
use std::sync::Arc;

/// How to build a stage: trials and sweep points build their own from this, seeded per unit.
pub use crate::device::SimSpec as StageSpec;

/// A stage as a script value: the live stage and the spec it was built from.
#[derive(Clone)]
pub struct StageHandle {
    pub stage: Rc<RefCell<Box<dyn Stage>>>,
    pub spec: StageSpec,
    pub seed: u64,
}

/// Seed for a named purpose, derived from the run seed (independent streams).
pub fn derived_seed(run_seed: u64, name: &str) -> u64 {
    let bytes = stream_seed(run_seed, name);
    u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes"))
}

pub fn parse_axis(v: &Dynamic, func: &str) -> RhaiResult<Axis> {
    let s = args::text(v, func, "axis")?;
    s.parse::<Axis>()
        .or_else(|e| fail(format!("{func}(): {e}")))
}

pub fn parse_direction(s: &str, func: &str) -> RhaiResult<Direction> {
    s.parse::<Direction>()
        .or_else(|e| fail(format!("{func}(): {e}")))
}

fn position_map(stage: &dyn Stage) -> Map {
    let mut m = Map::new();
    let p = stage.true_position_um().unwrap_or([f64::NAN; 3]);
    m.insert("x_um".into(), p[0].into());
    m.insert("y_um".into(), p[1].into());
    m.insert("z_um".into(), p[2].into());
    m.insert("t_s".into(), stage.time_s().into());
    m
}

const STAGE_OPTIONS: &[&str] = &[
    "kind",
    "platform",
    "map",
    "seed",
    "stream",
    "max_frequency_hz",
];
const DRIVE_OPTIONS: &[&str] = &[
    "amplitude_v",
    "frequency_hz",
    "direction",
    "duration_s",
    "log_period_s",
];

fn make_stage(session: &SessionRef, opts: &Map) -> RhaiResult<StageHandle> {
    let o = Options::new(opts, "stage", STAGE_OPTIONS)?;
    let sess = session.borrow();
    let seed = match o.raw("seed") {
        Some(v) => args::count(v, "stage", "seed", i64::MAX)? as u64,
        None => derived_seed(sess.seed, &o.text_or("stream", "stage")?),
    };
    let kind = o.text_opt("kind")?;
    let platform = sess.devices.platform();
    let spec = match kind.as_deref().unwrap_or("physics") {
        // No options naming the stage: the platform's (simulated) stage.
        "physics" if kind.is_none() && o.text_opt("platform")?.is_none() => {
            match platform.sim_stage() {
                Some(spec) => spec.clone(),
                None => {
                    return fail(format!(
                        "stage(): {} has a physical `{}` stage, which trial() and sweep() drive; \
                         stage() gives a simulated stage (kind: \"physics\" or \"ideal\")",
                        platform.describe(),
                        platform.stage_driver()
                    ))
                }
            }
        }
        "physics" => {
            let params = match o.text_opt("platform")? {
                Some(p) => {
                    PlatformParams::from_file(&sess.resolve_path(&p)).map_err(lib_err("stage"))?
                }
                None => PlatformParams::default_platform(),
            };
            StageSpec::Physics(Arc::new(params))
        }
        "ideal" => {
            let Some(map) = o.text_opt("map")? else {
                return fail("stage(): an ideal stage needs option `map` (a velocity map file)");
            };
            let maps = crate::velocity_map::MapSet::load(sess.resolve_path(&map))
                .map_err(lib_err("stage"))?;
            StageSpec::Ideal {
                model: Arc::new(maps),
                max_frequency_hz: o.num_or("max_frequency_hz", 1000.0, 1e-3, 1e6, "Hz")?,
            }
        }
        other => {
            return fail(format!(
                "stage(): option `kind` = `{other}` is unknown (expected physics or ideal)"
            ))
        }
    };
    let stage: Box<dyn Stage> = spec.build(seed).map_err(lib_err("stage"))?;
    Ok(StageHandle {
        stage: Rc::new(RefCell::new(stage)),
        spec,
        seed,
    })
}

pub struct StageModule;

impl ScriptModule for StageModule {
    fn name(&self) -> &'static str {
        "stage"
    }

    fn register(&self, engine: &mut Engine, session: &SessionRef) {
        engine.register_type_with_name::<StageHandle>("Stage");
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "stage",
            ["Stage"],
            move || -> RhaiResult<StageHandle> {
                make_stage(&s.upgrade().expect("session"), &Map::new())
            }
        );
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "stage",
            ["options: map", "Stage"],
            move |opts: Map| -> RhaiResult<StageHandle> {
                make_stage(&s.upgrade().expect("session"), &opts)
            }
        );
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "drive",
            ["stage: Stage", "axis: string", "options: map", "float"],
            move |h: &mut StageHandle, axis: Dynamic, opts: Map| -> RhaiResult<f64> {
                let axis = parse_axis(&axis, "drive")?;
                let o = Options::new(&opts, "drive", DRIVE_OPTIONS)?;
                let max_f = h.stage.borrow().max_frequency_hz();
                let a = o.num_or("amplitude_v", f64::NAN, 0.0, plant::MAX_AMPLITUDE_V, "V")?;
                let f = o.num_or("frequency_hz", f64::NAN, 0.0, max_f, "Hz")?;
                if a.is_nan() || f.is_nan() {
                    return fail("drive(): options `amplitude_v` and `frequency_hz` are required");
                }
                let dir = parse_direction(&o.text_or("direction", "forward")?, "drive")?;
                let duration_s = o.num_or("duration_s", 1.0, 0.0, 1e6, "s")?;
                let log_s = o.num_or("log_period_s", 0.05, 1e-6, 1e6, "s")?;
                let drive = Drive::new(a, f, dir, max_f).map_err(lib_err("drive"))?;
                let rows = {
                    let mut st = h.stage.borrow_mut();
                    plant::drive_for(st.as_mut(), axis, drive, duration_s, log_s)
                        .map_err(lib_err("drive"))?
                };
                let end = rows.last().map_or(f64::NAN, |r| r.x_um);
                let df = trajectory_frame(&rows).map_err(lib_err("drive"))?;
                let sess = s.upgrade().expect("session");
                sess.borrow_mut()
                    .append_frame(TRAJECTORY_TABLE.name, TRAJECTORY_TABLE.name, df)
                    .map_err(lib_err("drive"))?;
                Ok(end)
            }
        );
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "record",
            [
                "stage: Stage",
                "axis: string",
                "duration_s: number",
                "log_period_s: number",
                "float"
            ],
            move |h: &mut StageHandle,
                  axis: Dynamic,
                  duration_s: Dynamic,
                  log_s: Dynamic|
                  -> RhaiResult<f64> {
                let axis = parse_axis(&axis, "record")?;
                let duration_s = args::num_in(&duration_s, "record", "duration_s", 0.0, 1e6, "s")?;
                let log_s = args::num_in(&log_s, "record", "log_period_s", 1e-6, 1e6, "s")?;
                let rows = {
                    let mut st = h.stage.borrow_mut();
                    plant::record(st.as_mut(), axis, duration_s, log_s)
                        .map_err(lib_err("record"))?
                };
                let end = rows.last().map_or(f64::NAN, |r| r.x_um);
                let df = trajectory_frame(&rows).map_err(lib_err("record"))?;
                let sess = s.upgrade().expect("session");
                sess.borrow_mut()
                    .append_frame(TRAJECTORY_TABLE.name, TRAJECTORY_TABLE.name, df)
                    .map_err(lib_err("record"))?;
                Ok(end)
            }
        );
        reg!(
            engine,
            "stop",
            ["stage: Stage", "axis: string", "()"],
            |h: &mut StageHandle, axis: Dynamic| -> RhaiResult<()> {
                let axis = parse_axis(&axis, "stop")?;
                h.stage.borrow_mut().stop(axis).map_err(lib_err("stop"))
            }
        );
        reg!(
            engine,
            "advance",
            ["stage: Stage", "duration_s: number", "()"],
            |h: &mut StageHandle, dt: Dynamic| -> RhaiResult<()> {
                let dt = args::num_in(&dt, "advance", "duration_s", 0.0, 1e6, "s")?;
                h.stage.borrow_mut().advance(dt).map_err(lib_err("advance"))
            }
        );
        reg!(
            engine,
            "position",
            ["stage: Stage", "map"],
            |h: &mut StageHandle| -> Map { position_map(h.stage.borrow().as_ref()) }
        );
        reg!(
            engine,
            "time_s",
            ["stage: Stage", "float"],
            |h: &mut StageHandle| -> f64 { h.stage.borrow().time_s() }
        );
    }
}
