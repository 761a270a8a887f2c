//! Script access to velocity characterization and maps: run sweep plans (each operating point a
//! resumable unit of work, points measured in parallel), fit polynomial maps from a `sweep`
//! table or Parquet file, save/load map files, evaluate maps, their derivatives and inverses.

use super::args::{self, fail, lib_err, Options, RhaiResult};
use super::session::SessionRef;
use super::stage::{derived_seed, parse_axis, parse_direction, StageHandle, StageSpec};
use super::ScriptModule;
use crate::axis::{Axis, Direction, VelocityModel};
use crate::characterize::{run_sweep, PositionProbe, SweepPlan, TruthProbe};
use crate::store::parquet;
use crate::velocity_map::{
    coefficient_frame, fit_sweep, residual_frame, rows_from_frame, sweep_frame, DegreeSelection,
    FitSettings, MapFile, MapSet, Provenance, SweepRow, MAP_COEFFICIENTS_TABLE,
    MAP_RESIDUALS_TABLE, SWEEP_TABLE,
};
use polars::prelude::DataFrame;
use rhai::{Array, Dynamic, Engine, Map};
use std::ops::ControlFlow;
use std::path::Path;
use std::rc::Rc;
use std::sync::Arc;

/// How each sweep point measures positions (each point builds its own probe, seeded per unit).
#[derive(Debug, Clone, Copy)]
pub enum ProbeSpec {
    /// The stage's true position sampled at a fixed rate, with optional noise and loss.
    Truth {
        rate_hz: f64,
        noise_um: f64,
        loss_probability: f64,
    },
    /// The simulated SEM and localizer (as in the paper): one position per frame.
    Sem { scan_mode: u8 },
}

impl ProbeSpec {
    fn build(
        &self,
        seed: u64,
        truth: crate::device::TruthHandle,
    ) -> Result<Box<dyn PositionProbe>, String> {
        match *self {
            ProbeSpec::Sem { scan_mode } => {
                let cfg = crate::vision::SemConfig {
                    scan_mode,
                    seed: derived_seed(seed, "sem"),
                    // The stage moves < 0.1 µm in 4 lines (11 ms) at ≤ 25 µm/s: interpolating
                    // between samples changes nothing visible and saves stage queries.
                    stage_sample_lines: 4,
                    ..Default::default()
                };
                let scene = crate::vision::SceneConfig {
                    seed: derived_seed(seed, "scene"),
                    ..Default::default()
                };
                Ok(Box::new(
                    crate::feedback::SemProbe::simulated(cfg, scene, truth)
                        .map_err(|e| e.to_string())?,
                ))
            }
            ProbeSpec::Truth {
                rate_hz,
                noise_um,
                loss_probability,
            } => Ok(Box::new(
                TruthProbe::new(truth, rate_hz, noise_um, seed)
                    .and_then(|p| p.with_loss_probability(loss_probability))
                    .map_err(|e| e.to_string())?,
            )),
        }
    }
}

/// Measures one unit of `plan` (by key) on a fresh stage and probe seeded by the unit key: units
/// are independent of each other, so they run in parallel and a resumed sweep equals an
/// uninterrupted one.
fn measure_unit(
    plan: &SweepPlan,
    stage: &StageSpec,
    probe: &ProbeSpec,
    run_seed: u64,
    key: &str,
    flags: &StopFlags,
) -> Result<SweepRow, String> {
    let mut st = stage
        .device(derived_seed(run_seed, &format!("{key}/stage")))
        .map_err(|e| e.to_string())?;
    let mut pr = probe.build(derived_seed(run_seed, &format!("{key}/probe")), st.truth())?;
    measure_on(plan, &mut st, pr.as_mut(), key, flags)
}

/// The run's interrupt flag and stop request.
type StopFlags = (
    std::sync::Arc<std::sync::atomic::AtomicBool>,
    std::sync::Arc<std::sync::atomic::AtomicBool>,
);

/// Measures unit `key` of `plan` on `stage` (from where it is) with `probe`; Ctrl-C or a stop
/// request stops it at the next clock advance.
fn measure_on(
    plan: &SweepPlan,
    stage: &mut dyn crate::device::Positioner,
    probe: &mut dyn PositionProbe,
    key: &str,
    flags: &StopFlags,
) -> Result<SweepRow, String> {
    let mut st = crate::device::Interruptible::new(stage, flags.0.clone(), flags.1.clone());
    let mut row = None;
    run_sweep(plan, &mut st, probe, &|k| k != key, &mut |done| {
        row = Some(done.row.clone());
        ControlFlow::Break(())
    })
    .map_err(|e| e.to_string())?;
    row.ok_or_else(|| format!("unit {key} produced no row"))
}

/// A probe on the platform's (non-simulated) microscope, for a sweep on its physical stage.
fn live_probe(
    platform: &crate::device::Platform,
    source: &str,
) -> RhaiResult<Box<dyn PositionProbe>> {
    if source != "sem" {
        return fail(format!(
            "sweep(): source `{source}` reads the true position, which {} with stage driver `{}` \
             does not have: use source: \"sem\" (the platform's microscope)",
            platform.describe(),
            platform.stage_driver()
        ));
    }
    let (src, localizer, _) =
        crate::feedback::live_source(&platform.microscope).map_err(|e| format!("sweep(): {e}"))?;
    // The field of view is known only from the frames (their origin and scale).
    let field = None;
    Ok(Box::new(crate::feedback::SemProbe::new(
        src, localizer, field, None,
    )))
}

const SWEEP_OPTIONS: &[&str] = &[
    "source",
    "rate_hz",
    "noise_um",
    "loss_probability",
    "scan_mode",
    "stage",
    "table",
];

fn run_sweep_script(session: &SessionRef, plan: Map, opts: Map) -> RhaiResult<i64> {
    let json = super::to_json_plain(&Dynamic::from_map(plan))
        .map_err(|t| format!("sweep(): plan: {t}"))?;
    let plan: SweepPlan =
        serde_json::from_value(json).map_err(|e| format!("sweep(): plan: {e}"))?;
    plan.validate().map_err(lib_err("sweep"))?;
    let o = Options::new(&opts, "sweep", SWEEP_OPTIONS)?;
    let source = o.text_or("source", "truth")?;
    let platform = session.borrow().devices.platform();
    let platform_sim_stage = o.raw("stage").is_none() && platform.sim_stage().is_some();
    let probe = match source.as_str() {
        "truth" => ProbeSpec::Truth {
            rate_hz: o.num_or("rate_hz", 10.0, 1e-3, 1e5, "Hz")?,
            noise_um: o.num_or("noise_um", 0.0, 0.0, 1e3, "µm")?,
            loss_probability: o.num_or("loss_probability", 0.0, 0.0, 0.99, "")?,
        },
        "sem" => ProbeSpec::Sem {
            scan_mode: super::trial::sim_sem_scan_mode(&o, &platform, platform_sim_stage, "sweep")?,
        },
        other => {
            return fail(format!(
                "sweep(): option `source` = `{other}` is unknown (expected truth or sem)"
            ))
        }
    };
    // None: the platform's physical stage (opened once, units one after another).
    let stage: Option<StageSpec> = match o.raw("stage") {
        Some(v) => match v.clone().try_cast::<StageHandle>() {
            Some(h) => Some(h.spec),
            None => return fail("sweep(): option `stage` must be a Stage (from stage())"),
        },
        None => platform.sim_stage().cloned(),
    };
    let mut live = match stage {
        Some(_) => None,
        None => Some(live_probe(&platform, &source)?),
    };
    let flags: StopFlags = {
        let s = session.borrow();
        (s.interrupt.clone(), s.stop_request.clone())
    };
    let table = o.text_or("table", SWEEP_TABLE.name)?;
    let units = plan.units().map_err(lib_err("sweep"))?;
    let run_seed = session.borrow().seed;
    session.borrow_mut().set_expected_units(units.len() as u64);
    let keys: Vec<String> = units.iter().map(|u| u.key.clone()).collect();
    let run = |i: usize| match &stage {
        Some(spec) => measure_unit(&plan, spec, &probe, run_seed, &keys[i], &flags),
        None => Err("no simulated stage".into()),
    };
    let mut on_device = |i: usize| -> Result<SweepRow, String> {
        let probe = live.as_mut().expect("a live probe for the physical stage");
        let mut s = session.borrow_mut();
        let st = s.devices.stage().map_err(|e| e.to_string())?;
        measure_on(&plan, st, probe.as_mut(), &keys[i], &flags)
    };
    let work = match stage {
        Some(_) => super::units::Work::PerUnitCopies(&run),
        None => super::units::Work::OnRunDevices(&mut on_device),
    };
    super::units::run_units(
        session,
        "sweep",
        &keys,
        work,
        &mut |_, _| {},
        &mut |_, row: SweepRow| {
            let df = sweep_frame(std::slice::from_ref(&row)).map_err(lib_err("sweep"))?;
            session
                .borrow_mut()
                .append_frame(&table, SWEEP_TABLE.name, df)
                .map_err(lib_err("sweep"))?;
            Ok((serde_json::Value::Null, None))
        },
    )?;
    Ok(units.len() as i64)
}

/// A fitted or loaded set of velocity maps, as a script value.
#[derive(Clone)]
pub struct MapHandle {
    pub file: Arc<MapFile>,
    pub maps: Arc<MapSet>,
}

const FIT_OPTIONS: &[&str] = &["degree", "dead_zone_v", "max_degree", "folds", "cv_seed"];

/// Fit settings from script options: `degree: [a, f]` fixes the degrees; otherwise k-fold
/// cross-validation up to `max_degree: [a, f]` (default 3 × 3).
pub fn fit_settings(opts: &Map, func: &str) -> RhaiResult<FitSettings> {
    let o = Options::new(opts, func, FIT_OPTIONS)?;
    let mut settings = FitSettings::default();
    let pair = |key: &str| -> RhaiResult<Option<(usize, usize)>> {
        match o.nums_opt(key, 0.0, 3.0, "")? {
            None => Ok(None),
            Some(v) if v.len() == 2 && v.iter().all(|x| x.fract() == 0.0) => {
                Ok(Some((v[0] as usize, v[1] as usize)))
            }
            Some(_) => fail(format!(
                "{func}(): option `{key}` must be two integers [degree_a, degree_f] from 0 to 3"
            )),
        }
    };
    if let Some((a, f)) = pair("degree")? {
        settings = FitSettings::fixed(a, f);
    } else if let DegreeSelection::CrossValidation {
        max_deg_a,
        max_deg_f,
        folds,
        seed,
    } = settings.degree
    {
        let (max_a, max_f) = pair("max_degree")?.unwrap_or((max_deg_a, max_deg_f));
        settings.degree = DegreeSelection::CrossValidation {
            max_deg_a: max_a,
            max_deg_f: max_f,
            folds: o.count_or("folds", folds, 100)?,
            seed: o.count_or("cv_seed", seed as usize, i64::MAX)? as u64,
        };
    }
    settings.dead_zone_v = o.num_or("dead_zone_v", settings.dead_zone_v, 0.0, 150.0, "V")?;
    settings.validate().map_err(lib_err(func))?;
    Ok(settings)
}

/// Reads a sweep table from a file: Parquet (recognized by its `PAR1` magic), or else CSV with
/// a header row naming the same columns (lab tools often write CSV; labels stay text, every
/// other column is a number). The error says which format was expected when the file is
/// neither.
pub fn read_sweep_file(path: &Path) -> Result<DataFrame, String> {
    use std::io::Read;
    let mut magic = [0u8; 4];
    let is_parquet = std::fs::File::open(path)
        .and_then(|mut f| f.read_exact(&mut magic))
        .map(|()| &magic == b"PAR1");
    match is_parquet {
        Err(e) if e.kind() != std::io::ErrorKind::UnexpectedEof => {
            Err(format!("{}: {e}", path.display()))
        }
        Ok(true) => parquet::read_file(path).map_err(|e| super::error::chain(&e)),
        _ => read_sweep_csv(path),
    }
}

fn read_sweep_csv(path: &Path) -> Result<DataFrame, String> {
    use crate::store::Dtype;
    use polars::prelude::Column;
    let expected = || {
        format!(
            "{}: expected a Parquet sweep table, or a CSV file whose header row names its \
             columns ({}); this file is not Parquet",
            path.display(),
            SWEEP_TABLE.column_names().join(", ")
        )
    };
    let mut reader = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_path(path)
        .map_err(|e| format!("{}, and as CSV: {e}", expected()))?;
    let header = reader
        .headers()
        .map_err(|e| format!("{}, and as CSV: {e}", expected()))?
        .clone();
    let index = SWEEP_TABLE
        .columns
        .iter()
        .map(|c| {
            header
                .iter()
                .position(|h| h == c.name)
                .ok_or_else(|| format!("{}, and as CSV it has no `{}` column", expected(), c.name))
        })
        .collect::<Result<Vec<usize>, String>>()?;
    let mut cells: Vec<Vec<String>> = vec![Vec::new(); SWEEP_TABLE.columns.len()];
    for record in reader.records() {
        let record = record.map_err(|e| format!("{}: CSV: {e}", path.display()))?;
        for (c, &i) in index.iter().enumerate() {
            cells[c].push(record.get(i).unwrap_or_default().to_string());
        }
    }
    let height = cells[0].len();
    // Labels stay text; every other column is read as a number (counts are checked by
    // `rows_from_frame`, which names the column and the row).
    let columns = SWEEP_TABLE
        .columns
        .iter()
        .zip(cells)
        .map(|(c, values)| {
            if c.dtype == Dtype::Str {
                return Ok(c.column(values));
            }
            let numbers = values
                .iter()
                .enumerate()
                .map(|(row, v)| {
                    v.parse::<f64>().map_err(|_| {
                        format!(
                            "{}: column `{}`, data row {}: `{v}` is not a number",
                            path.display(),
                            c.name,
                            row + 1
                        )
                    })
                })
                .collect::<Result<Vec<f64>, String>>()?;
            Ok(Column::new(c.name.into(), numbers))
        })
        .collect::<Result<Vec<Column>, String>>()?;
    DataFrame::new(height, columns).map_err(|e| format!("{}: {e}", path.display()))
}

/// Fits maps to the sweep rows of `df` (read from `file`, whose provenance is recorded).
pub fn fit_frame(
    df: &DataFrame,
    file: &Path,
    settings: &FitSettings,
) -> Result<(MapFile, crate::velocity_map::FitOutcome), String> {
    let rows = rows_from_frame(df).map_err(|e| format!("{}: {e}", file.display()))?;
    let outcome = fit_sweep(&rows, settings).map_err(|e| format!("{}: {e}", file.display()))?;
    let run_id = parquet::read_metadata(file)
        .ok()
        .and_then(|m| m.get(parquet::keys::RUN_ID).cloned());
    let provenance = Provenance::from_sweep_file(file, run_id).map_err(|e| e.to_string())?;
    Ok((MapFile::from_fit(&outcome, provenance), outcome))
}

fn fit_script(session: &SessionRef, source: &str, opts: Map) -> RhaiResult<MapHandle> {
    let settings = fit_settings(&opts, "fit_map")?;
    // A table of this run is saved first, so the map's provenance names a real file and hash.
    let path = {
        let mut s = session.borrow_mut();
        if s.table_ref(source).is_some() {
            s.save_table(source).map_err(lib_err("fit_map"))?;
        }
        match s.run().table_path(source) {
            Some(p) => p,
            None => s.resolve_path(source),
        }
    };
    if !path.is_file() {
        return fail(format!(
            "fit_map(): `{source}` is neither a table of this run nor a Parquet or CSV file ({} not found)",
            path.display()
        ));
    }
    let df = read_sweep_file(&path).map_err(|e| format!("fit_map(): {e}"))?;
    let (file, outcome) =
        fit_frame(&df, &path, &settings).map_err(|e| format!("fit_map(): {e}"))?;
    let residuals = residual_frame(&outcome.residual_rows()).map_err(lib_err("fit_map"))?;
    let coefficients =
        coefficient_frame(&outcome.coefficient_rows()).map_err(lib_err("fit_map"))?;
    let mut s = session.borrow_mut();
    for (def, df) in [
        (MAP_RESIDUALS_TABLE, residuals),
        (MAP_COEFFICIENTS_TABLE, coefficients),
    ] {
        s.append_frame(def.name, def.name, df)
            .map_err(lib_err("fit_map"))?;
    }
    Ok(MapHandle {
        maps: Arc::new(outcome.maps),
        file: Arc::new(file),
    })
}

fn sample_map(m: &MapHandle, axis: Axis, dir: Direction, a: f64, f: f64) -> Map {
    let s = m.maps.sample(axis, dir, a, f);
    let mut out = Map::new();
    out.insert("velocity_um_s".into(), s.velocity_um_s.into());
    out.insert("d_da_um_s_per_v".into(), s.d_da_um_s_per_v.into());
    out.insert("d_df_um_s_per_hz".into(), s.d_df_um_s_per_hz.into());
    out
}

fn map_summary(m: &MapHandle) -> Array {
    m.file
        .maps
        .iter()
        .map(|r| {
            let mut x = Map::new();
            x.insert("axis".into(), r.axis.as_str().into());
            x.insert("direction".into(), r.direction.as_str().into());
            x.insert("deg_a".into(), (r.deg_a as i64).into());
            x.insert("deg_f".into(), (r.deg_f as i64).into());
            if let Some(fit) = &r.fit {
                x.insert("rmse_um_s".into(), fit.rmse_um_s.into());
                x.insert("r2".into(), fit.r2.into());
                x.insert(
                    "max_abs_residual_um_s".into(),
                    fit.max_abs_residual_um_s.into(),
                );
                x.insert("n_points".into(), (fit.n_points as i64).into());
            }
            Dynamic::from_map(x)
        })
        .collect()
}

pub struct CharacterizeModule;

impl ScriptModule for CharacterizeModule {
    fn name(&self) -> &'static str {
        "characterize"
    }

    fn register(&self, engine: &mut Engine, session: &SessionRef) {
        engine.register_type_with_name::<MapHandle>("VelocityMaps");
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "sweep",
            ["plan: map", "options: map", "int"],
            move |plan: Map, opts: Map| -> RhaiResult<i64> {
                run_sweep_script(&s.upgrade().expect("session"), plan, opts)
            }
        );
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "fit_map",
            ["sweep: string", "options: map", "VelocityMaps"],
            move |source: &str, opts: Map| -> RhaiResult<MapHandle> {
                fit_script(&s.upgrade().expect("session"), source, opts)
            }
        );
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "load_map",
            ["path: string", "VelocityMaps"],
            move |path: &str| -> RhaiResult<MapHandle> {
                let sess = s.upgrade().expect("session");
                let p = sess.borrow().resolve_path(path);
                let file = MapFile::load(&p).map_err(lib_err("load_map"))?;
                let maps = file.map_set().map_err(lib_err("load_map"))?;
                Ok(MapHandle {
                    file: Arc::new(file),
                    maps: Arc::new(maps),
                })
            }
        );
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "save",
            ["maps: VelocityMaps", "path: string", "()"],
            move |m: &mut MapHandle, path: &str| -> RhaiResult<()> {
                let sess = s.upgrade().expect("session");
                let p = sess.borrow().resolve_path(path);
                m.file.save(&p).map_err(lib_err("save"))
            }
        );
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "save",
            ["maps: VelocityMaps", "()"],
            move |m: &mut MapHandle| -> RhaiResult<()> {
                let sess = s.upgrade().expect("session");
                let p = sess.borrow().run().dir().join("maps.json");
                m.file.save(&p).map_err(lib_err("save"))
            }
        );
        reg!(
            engine,
            "velocity",
            [
                "maps: VelocityMaps",
                "axis: string",
                "direction: string",
                "amplitude_v: number",
                "frequency_hz: number",
                "map"
            ],
            |m: &mut MapHandle,
             axis: Dynamic,
             dir: &str,
             a: Dynamic,
             f: Dynamic|
             -> RhaiResult<Map> {
                let axis = parse_axis(&axis, "velocity")?;
                let dir = parse_direction(dir, "velocity")?;
                let a = args::num_in(&a, "velocity", "amplitude_v", 0.0, 150.0, "V")?;
                let f = args::num_in(&f, "velocity", "frequency_hz", 0.0, 1e6, "Hz")?;
                m.maps.map(axis, dir).map_err(lib_err("velocity"))?;
                Ok(sample_map(m, axis, dir, a, f))
            }
        );
        reg!(
            engine,
            "amplitude_for_speed",
            [
                "maps: VelocityMaps",
                "axis: string",
                "direction: string",
                "speed_um_s: number",
                "frequency_hz: number",
                "float"
            ],
            |m: &mut MapHandle,
             axis: Dynamic,
             dir: &str,
             speed: Dynamic,
             f: Dynamic|
             -> RhaiResult<f64> {
                let axis = parse_axis(&axis, "amplitude_for_speed")?;
                let dir = parse_direction(dir, "amplitude_for_speed")?;
                let speed = args::num(&speed, "amplitude_for_speed", "speed_um_s")?;
                let f = args::num(&f, "amplitude_for_speed", "frequency_hz")?;
                let map = m
                    .maps
                    .map(axis, dir)
                    .map_err(lib_err("amplitude_for_speed"))?;
                let d = map.domain();
                map.amplitude_for_speed(speed, f, (d.amplitude_min_v, d.amplitude_max_v))
                    .map_err(lib_err("amplitude_for_speed"))
            }
        );
        reg!(
            engine,
            "frequency_for_speed",
            [
                "maps: VelocityMaps",
                "axis: string",
                "direction: string",
                "speed_um_s: number",
                "amplitude_v: number",
                "float"
            ],
            |m: &mut MapHandle,
             axis: Dynamic,
             dir: &str,
             speed: Dynamic,
             a: Dynamic|
             -> RhaiResult<f64> {
                let axis = parse_axis(&axis, "frequency_for_speed")?;
                let dir = parse_direction(dir, "frequency_for_speed")?;
                let speed = args::num(&speed, "frequency_for_speed", "speed_um_s")?;
                let a = args::num(&a, "frequency_for_speed", "amplitude_v")?;
                let map = m
                    .maps
                    .map(axis, dir)
                    .map_err(lib_err("frequency_for_speed"))?;
                let d = map.domain();
                map.frequency_for_speed(speed, a, (d.frequency_min_hz, d.frequency_max_hz))
                    .map_err(lib_err("frequency_for_speed"))
            }
        );
        reg!(
            engine,
            "summary",
            ["maps: VelocityMaps", "array"],
            |m: &mut MapHandle| -> Array { map_summary(m) }
        );
    }
}
