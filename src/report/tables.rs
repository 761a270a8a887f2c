//! Loading a run for analysis: the manifest, the tables the report uses (each optional), the
//! fitted velocity maps, and column access helpers that tolerate missing columns and any numeric
//! type. A missing table becomes a note; a table the run has but whose file is missing or
//! damaged is an error naming the file (a report never silently leaves data out).

use super::ReportError;
// The tables' definitions: campaign (`scenarios`, `scenario_obstacles`, `clearance`), geometry
// (`paths`, `obstacles`), trials (`steps`, `trace`, `trials`) and fit (`sweep`, `map_residuals`).
use crate::campaign::{self as ct, col as cc};
use crate::geometry::tables::{self as gt, col as gc};
use crate::mpc::tables::{self as mt, col as tc};
use crate::store::{self, parquet, Manifest, EXPERIMENT, TRIAL};
use crate::velocity_map::tables as vt;
use crate::velocity_map::{MapFile, MapSet};
use polars::prelude::*;
use std::path::{Path, PathBuf};

/// Label of the `experiment` column filled in when a table has none.
pub const DEFAULT_EXPERIMENT: &str = "all";

/// The fitted maps found in a run folder.
#[derive(Debug, Clone)]
pub struct LoadedMaps {
    /// File name relative to the run folder.
    pub file: String,
    pub maps: MapSet,
}

/// Everything the report reads from one run folder.
#[derive(Debug)]
pub struct RunData {
    pub dir: PathBuf,
    pub manifest: Manifest,
    pub sweep: Option<DataFrame>,
    /// Sorted by experiment, trial, k (or t_s); `experiment` String and `trial` Int64 guaranteed.
    pub steps: Option<DataFrame>,
    /// Optional fine true trajectory (`trial, t_s, x_true_um, y_true_um, err_um, rho_true_um`),
    /// normalized like `steps`.
    pub trace: Option<DataFrame>,
    /// Normalized like `steps` (experiment, trial).
    pub trials: Option<DataFrame>,
    pub obstacles: Option<DataFrame>,
    pub paths: Option<DataFrame>,
    /// Campaign tables (`campaign()`): one row per trial with its `path_spec`, the obstacles of
    /// each trial, and the exact clearance per trial.
    pub scenarios: Option<DataFrame>,
    pub scenario_obstacles: Option<DataFrame>,
    pub clearance: Option<DataFrame>,
    pub map_residuals: Option<DataFrame>,
    pub maps: Option<LoadedMaps>,
    /// What was missing or unusable, in the order found.
    pub notes: Vec<String>,
}

/// Whether `df` has a column `name`.
pub fn has(df: &DataFrame, name: &str) -> bool {
    df.schema().contains(name)
}

/// Column `name` as f64 (any numeric or boolean type; nulls become NaN), or None when the column
/// is missing or not numeric.
pub fn f64s(df: &DataFrame, name: &str) -> Option<Vec<f64>> {
    let c = df.column(name).ok()?;
    if c.dtype() == &DataType::String {
        return None;
    }
    let c = c.cast(&DataType::Float64).ok()?;
    Some(
        c.f64()
            .ok()?
            .iter()
            .map(|v| v.unwrap_or(f64::NAN))
            .collect(),
    )
}

/// Column `name` as text (any type is rendered), or None when missing.
pub fn strs(df: &DataFrame, name: &str) -> Option<Vec<String>> {
    let c = df.column(name).ok()?;
    let c = c.cast(&DataType::String).ok()?;
    Some(
        c.str()
            .ok()?
            .iter()
            .map(|v| v.unwrap_or("").to_string())
            .collect(),
    )
}

/// The first of `names` present in `df`.
pub fn first_present<'a>(df: &DataFrame, names: &[&'a str]) -> Option<&'a str> {
    names.iter().copied().find(|n| has(df, n))
}

fn table_path(dir: &Path, m: &Manifest, name: &str) -> Option<PathBuf> {
    if let Some(rec) = m.tables.get(name) {
        return Some(if rec.partition_by.is_some() {
            dir.join(name)
        } else {
            dir.join(&rec.files[0])
        });
    }
    // Tables written by hand (or by an older version) without a manifest record.
    let file = dir.join(format!("{name}.parquet"));
    if file.is_file() {
        return Some(file);
    }
    let folder = dir.join(name);
    (folder.is_dir()
        && parquet::table_files(&folder)
            .map(|f| !f.is_empty())
            .unwrap_or(false))
    .then_some(folder)
}

/// Reads table `name` if the run has it. A table the run has but that cannot be read (a missing
/// or damaged file) is an error naming the file: a report never silently drops data.
fn load_table(dir: &Path, m: &Manifest, name: &str) -> Result<Option<DataFrame>, ReportError> {
    let damaged = |reason: String| ReportError::Table {
        table: name.into(),
        reason: format!("damaged: {reason}"),
    };
    if let Some(rec) = m.tables.get(name) {
        if let (_, Some(d)) = store::check_table(dir, rec) {
            return Err(damaged(d));
        }
    }
    let Some(path) = table_path(dir, m, name) else {
        return Ok(None);
    };
    parquet::read_table(&path)
        .map(Some)
        .map_err(|e| damaged(e.to_string()))
}

fn normalize(
    df: DataFrame,
    name: &str,
    order: &[&str],
    steps: Option<&DataFrame>,
    notes: &mut Vec<String>,
) -> Result<Option<DataFrame>, ReportError> {
    let table_err = |e: PolarsError| ReportError::Table {
        table: name.into(),
        reason: e.to_string(),
    };
    let mut lf = df.clone().lazy();
    if has(&df, EXPERIMENT.name) {
        lf = lf.with_column(col(EXPERIMENT.name).cast(DataType::String));
    } else if let Some(lookup) = steps
        .filter(|_| has(&df, TRIAL.name))
        .map(experiment_of_trial)
        .transpose()
        .map_err(table_err)?
        .flatten()
    {
        // Trial numbers are unique across experiments in `steps`: take the experiment from there.
        lf = lf
            .with_column(col(TRIAL.name).cast(DataType::Int64))
            .left_join(lookup.lazy(), col(TRIAL.name), col(TRIAL.name))
            .with_column(col(EXPERIMENT.name).fill_null(lit(DEFAULT_EXPERIMENT)));
    } else if steps.is_some() {
        // Rows that cannot be matched to the experiments of `steps` would mix experiments.
        notes.push(format!(
            "table `{name}` has no `experiment` column and its trials cannot be matched to the \
             experiments of `steps` (trial numbers repeat across experiments): it is ignored"
        ));
        return Ok(None);
    } else {
        notes.push(format!(
            "table `{name}` has no `experiment` column: its rows are grouped as experiment \
             `{DEFAULT_EXPERIMENT}`"
        ));
        lf = lf.with_column(lit(DEFAULT_EXPERIMENT).alias(EXPERIMENT.name));
    }
    if has(&df, TRIAL.name) {
        lf = lf.with_column(col(TRIAL.name).cast(DataType::Int64));
    } else {
        notes.push(format!(
            "table `{name}` has no `trial` column: its rows are one trial (0)"
        ));
        lf = lf.with_column(lit(0i64).alias(TRIAL.name));
    }
    let mut by = vec![col(EXPERIMENT.name), col(TRIAL.name)];
    if let Some(o) = first_present(&df, order) {
        by.push(col(o));
    }
    let df = lf
        .sort_by_exprs(by, SortMultipleOptions::default().with_maintain_order(true))
        .collect()
        .map_err(table_err)?;
    Ok(Some(df))
}

/// `trial → experiment` from the normalized `steps` when every trial number belongs to one
/// experiment (None when trial numbers repeat across experiments).
fn experiment_of_trial(steps: &DataFrame) -> PolarsResult<Option<DataFrame>> {
    let map = steps
        .clone()
        .lazy()
        .group_by([col(TRIAL.name)])
        .agg([
            col(EXPERIMENT.name).first(),
            col(EXPERIMENT.name).n_unique().alias("__n"),
        ])
        .collect()?;
    let counts = map.column("__n")?.cast(&DataType::UInt64)?;
    let unique = counts.u64()?.iter().all(|n| n.unwrap_or(0) <= 1);
    unique.then(|| map.drop("__n")).transpose()
}

fn find_maps(dir: &Path, notes: &mut Vec<String>) -> Option<LoadedMaps> {
    let mut candidates = vec![dir.join("maps.json")];
    if let Ok(rd) = std::fs::read_dir(dir) {
        let mut other: Vec<PathBuf> = rd
            .flatten()
            .map(|e| e.path())
            .filter(|p| {
                p.extension().is_some_and(|x| x == "json")
                    && p.file_name()
                        .is_some_and(|n| n != "manifest.json" && n != "maps.json")
            })
            .collect();
        other.sort();
        candidates.extend(other);
    }
    for path in candidates.into_iter().filter(|p| p.is_file()) {
        let is_map = std::fs::read_to_string(&path)
            .map(|t| t.contains(crate::velocity_map::MAP_FORMAT))
            .unwrap_or(false);
        if !is_map {
            continue;
        }
        let file = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        match MapFile::load(&path).and_then(|f| f.map_set()) {
            Ok(maps) => return Some(LoadedMaps { file, maps }),
            Err(e) => notes.push(format!("map file `{file}` could not be loaded: {e}")),
        }
    }
    None
}

impl RunData {
    /// Opens `dir`: its manifest must be readable; every table is optional.
    pub fn load(dir: &Path) -> Result<RunData, ReportError> {
        if !dir.is_dir() {
            return Err(ReportError::NotARun {
                path: dir.display().to_string(),
                reason: "no such folder".into(),
            });
        }
        let (manifest, _status) = store::open_manifest(dir).map_err(|e| match e {
            store::StoreError::NotARun { path, reason } => ReportError::NotARun {
                path,
                reason: format!("no readable manifest.json ({reason})"),
            },
            other => ReportError::Store(other),
        })?;
        let mut notes = Vec::new();
        let load = |def: store::TableDef| load_table(dir, &manifest, def.name);
        let sweep = load(vt::SWEEP_TABLE)?;
        let mut steps = load(mt::STEPS_TABLE)?;
        let mut trace = load(mt::TRACE_TABLE)?;
        let mut trials = load(mt::TRIALS_TABLE)?;
        let obstacles = load(gt::OBSTACLES_TABLE)?;
        let paths = load(gt::PATHS_TABLE)?;
        let map_residuals = load(vt::MAP_RESIDUALS_TABLE)?;
        let scenarios = load(ct::SCENARIOS_TABLE)?;
        let scenario_obstacles = load(ct::SCENARIO_OBSTACLES_TABLE)?;
        let clearance = load(ct::CLEARANCE_TABLE)?;
        if let Some(df) = steps.take() {
            let order = [tc::K.name, tc::T_S.name];
            steps = normalize(df, mt::STEPS_TABLE.name, &order, None, &mut notes)?;
        }
        if let Some(df) = trace.take() {
            let (name, order) = (mt::TRACE_TABLE.name, [tc::T_S.name]);
            trace = normalize(df, name, &order, steps.as_ref(), &mut notes)?;
        }
        if let Some(df) = trials.take() {
            trials = normalize(df, mt::TRIALS_TABLE.name, &[], steps.as_ref(), &mut notes)?;
        }
        let maps = find_maps(dir, &mut notes);
        Ok(RunData {
            dir: dir.to_path_buf(),
            manifest,
            sweep,
            steps,
            trace,
            trials,
            obstacles,
            paths,
            scenarios,
            scenario_obstacles,
            clearance,
            map_residuals,
            maps,
            notes,
        })
    }

    /// Experiments in `steps` (sorted), or in `trials` when there are no steps.
    pub fn experiments(&self) -> Vec<String> {
        let df = self.steps.as_ref().or(self.trials.as_ref());
        let mut out: Vec<String> = df
            .and_then(|d| strs(d, EXPERIMENT.name))
            .unwrap_or_default();
        out.sort();
        out.dedup();
        out
    }

    /// Obstacles of an experiment: (cx, cy, r_c, r_s) [µm].
    pub fn obstacles_of(&self, experiment: &str) -> Vec<[f64; 4]> {
        let Some(df) = &self.obstacles else {
            return Vec::new();
        };
        let cols: Vec<Option<Vec<f64>>> = [gc::CX_UM, gc::CY_UM, gc::R_C_UM, gc::R_S_UM]
            .iter()
            .map(|c| f64s(df, c.name))
            .collect();
        let (Some(cx), Some(cy), Some(rc), Some(rs)) = (&cols[0], &cols[1], &cols[2], &cols[3])
        else {
            return Vec::new();
        };
        let exp = strs(df, EXPERIMENT.name);
        (0..df.height())
            .filter(|&i| exp.as_ref().is_none_or(|e| e[i] == experiment))
            .map(|i| [cx[i], cy[i], rc[i], rs[i]])
            .collect()
    }

    /// Sampled reference path of an experiment (x, y) [µm], in arclength order.
    pub fn path_of(&self, experiment: &str) -> Option<Vec<(f64, f64)>> {
        let df = self.paths.as_ref()?;
        let x = f64s(df, gc::X_UM.name)?;
        let y = f64s(df, gc::Y_UM.name)?;
        let s = f64s(df, gc::S_UM.name);
        let exp = strs(df, EXPERIMENT.name);
        let mut pts: Vec<(f64, f64, f64)> = (0..df.height())
            .filter(|&i| exp.as_ref().is_none_or(|e| e[i] == experiment))
            .map(|i| (s.as_ref().map_or(i as f64, |s| s[i]), x[i], y[i]))
            .collect();
        if pts.is_empty() {
            return None;
        }
        pts.sort_by(|a, b| a.0.total_cmp(&b.0));
        Some(pts.into_iter().map(|p| (p.1, p.2)).collect())
    }

    /// Path kind of an experiment from the `trials` table (`path` column), if any.
    pub fn path_kind_of(&self, experiment: &str) -> Option<String> {
        let df = self.trials.as_ref()?;
        let exp = strs(df, EXPERIMENT.name)?;
        let kind = strs(df, tc::PATH.name)?;
        exp.iter()
            .zip(kind)
            .find(|(e, _)| e.as_str() == experiment)
            .map(|(_, k)| k)
    }

    /// Experiments tracking an eight-shape (name contains "eight" or path kind `eight`).
    pub fn eight_experiments(&self) -> Vec<String> {
        self.experiments()
            .into_iter()
            .filter(|e| {
                e.to_ascii_lowercase().contains("eight")
                    || self.path_kind_of(e).is_some_and(|k| k == "eight")
            })
            .collect()
    }

    /// Experiments with obstacles shared by their trials (rows in `obstacles`, or "obstacle" in
    /// the name), campaigns excluded.
    pub fn obstacle_experiments(&self) -> Vec<String> {
        let campaigns = self.campaign_experiments();
        self.experiments()
            .into_iter()
            .filter(|e| {
                !campaigns.contains(e)
                    && (!self.obstacles_of(e).is_empty()
                        || e.to_ascii_lowercase().contains("obstacle"))
            })
            .collect()
    }

    /// Campaign experiments: rows in `scenario_obstacles` or `scenarios` (each trial has its
    /// own path and obstacles).
    pub fn campaign_experiments(&self) -> Vec<String> {
        let named = |df: &Option<DataFrame>| {
            df.as_ref()
                .and_then(|d| strs(d, EXPERIMENT.name))
                .unwrap_or_default()
        };
        let mut own = named(&self.scenario_obstacles);
        own.extend(named(&self.scenarios));
        self.experiments()
            .into_iter()
            .filter(|e| own.contains(e))
            .collect()
    }

    /// Number of trials of `experiment` (in `steps`, else `trials`).
    pub fn trials_of(&self, experiment: &str) -> usize {
        let Some(df) = self.steps.as_ref().or(self.trials.as_ref()) else {
            return 0;
        };
        let (Some(exp), Some(t)) = (strs(df, EXPERIMENT.name), f64s(df, TRIAL.name)) else {
            return 0;
        };
        let mut trials: Vec<i64> = (0..df.height())
            .filter(|&i| exp[i] == experiment)
            .map(|i| t[i] as i64)
            .collect();
        trials.sort_unstable();
        trials.dedup();
        trials.len()
    }

    /// Obstacles of trial `trial` of campaign `experiment` (`scenario_obstacles`):
    /// (cx, cy, r_c, r_s) [µm].
    pub fn scenario_obstacles_of(&self, experiment: &str, trial: i64) -> Vec<[f64; 4]> {
        let Some(df) = &self.scenario_obstacles else {
            return Vec::new();
        };
        let cols: Vec<Option<Vec<f64>>> = [cc::TRIAL, cc::CX_UM, cc::CY_UM, cc::R_C_UM, cc::R_S_UM]
            .iter()
            .map(|c| f64s(df, c.name))
            .collect();
        let (Some(t), Some(cx), Some(cy), Some(rc), Some(rs), Some(exp)) = (
            &cols[0],
            &cols[1],
            &cols[2],
            &cols[3],
            &cols[4],
            strs(df, EXPERIMENT.name),
        ) else {
            return Vec::new();
        };
        (0..df.height())
            .filter(|&i| exp[i] == experiment && t[i] as i64 == trial)
            .map(|i| [cx[i], cy[i], rc[i], rs[i]])
            .collect()
    }

    /// The trial of campaign `experiment` with the smallest exact min ρ − r_s (`clearance`),
    /// with that margin [µm]; without `clearance`, the first trial that has obstacles (margin
    /// NaN).
    pub fn worst_campaign_trial(&self, experiment: &str) -> Option<(i64, f64)> {
        let rows = |df: &DataFrame, value: &str| -> Vec<(i64, f64)> {
            let (Some(exp), Some(t)) = (strs(df, EXPERIMENT.name), f64s(df, TRIAL.name)) else {
                return Vec::new();
            };
            let v = f64s(df, value).unwrap_or_else(|| vec![f64::NAN; df.height()]);
            (0..df.height())
                .filter(|&i| exp[i] == experiment)
                .map(|i| (t[i] as i64, v[i]))
                .collect()
        };
        if let Some(c) = &self.clearance {
            let worst = rows(c, cc::MIN_MARGIN_UM.name)
                .into_iter()
                .filter(|r| r.1.is_finite())
                .min_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
            if worst.is_some() {
                return worst;
            }
        }
        let obstacles = self.scenario_obstacles.as_ref()?;
        let mut trials = rows(obstacles, cc::TRIAL.name);
        trials.sort_by_key(|r| r.0);
        trials.first().map(|r| (r.0, f64::NAN))
    }

    /// Reference path of trial `trial` of campaign `experiment`, rebuilt from its
    /// `scenarios.path_spec` (x, y) [µm].
    pub fn scenario_path_of(&self, experiment: &str, trial: i64) -> Option<Vec<(f64, f64)>> {
        let df = self.scenarios.as_ref()?;
        let (exp, t, spec) = (
            strs(df, EXPERIMENT.name)?,
            f64s(df, TRIAL.name)?,
            strs(df, cc::PATH_SPEC.name)?,
        );
        let i = (0..df.height()).find(|&i| exp[i] == experiment && t[i] as i64 == trial)?;
        let spec: crate::geometry::PathSpec = serde_json::from_str(&spec[i]).ok()?;
        let path = crate::geometry::Path::from_spec(spec).ok()?;
        Some(path.samples_um().iter().map(|p| (p[0], p[1])).collect())
    }

    /// Step-response experiments (name contains "step", no obstacle).
    pub fn step_experiments(&self) -> Vec<String> {
        let obstacle = self.obstacle_experiments();
        self.experiments()
            .into_iter()
            .filter(|e| e.to_ascii_lowercase().contains("step") && !obstacle.contains(e))
            .collect()
    }
}

/// Rows of `df` whose `experiment` equals `experiment`, split per trial (ascending).
pub fn per_trial(df: &DataFrame, experiment: &str) -> Result<Vec<(i64, DataFrame)>, ReportError> {
    let sub = df
        .clone()
        .lazy()
        .filter(col(EXPERIMENT.name).eq(lit(experiment)))
        .collect()?;
    if sub.height() == 0 {
        return Ok(Vec::new());
    }
    let mut parts = Vec::new();
    for part in sub.partition_by_stable([TRIAL.name], true)? {
        let trial = part
            .column(TRIAL.name)?
            .cast(&DataType::Int64)?
            .i64()?
            .get(0)
            .unwrap_or(0);
        parts.push((trial, part));
    }
    parts.sort_by_key(|p| p.0);
    Ok(parts)
}
