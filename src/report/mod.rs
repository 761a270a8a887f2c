//! Analysis of a run folder: the paper's metrics computed from the Parquet tables with polars
//! (per experiment and trial: tracking error, speed, min ρ, input-bound compliance, durations;
//! sweep and map-fit quality), its figures (Figs. 2, 5–10) drawn with plotters as PNG or SVG,
//! and `report.md` tying them together. Works on any run that has the tables: a missing table
//! or column skips the section that needs it with a note.
//!
//! Tables read (column names carry units; see `docs/analysis.md`): `sweep`, `steps`, `trace`
//! (optional, finer true trajectory), `trials`, `obstacles`, `paths`, `map_residuals`, the
//! campaign tables `scenarios`, `scenario_obstacles`, `clearance` (per-trial paths and obstacles:
//! Figs. 7 and 9 draw a campaign's worst trial), and a velocity-map file (`maps.json` or any
//! `*.json` of format `nanompc-velocity-map`). Every table name and column name it reads comes
//! from the tables' definitions (`velocity_map::tables`, `mpc::tables`, `geometry::tables`,
//! `campaign`), never from the script layer.

mod canvas;
mod error;
mod figures;
mod font;
mod markdown;
mod metrics;
pub mod robustness;
mod tables;

pub use canvas::{Corner, Disc, FigureSpec, HLine, ImageFormat, Line, Markers, Panel, Stroke};
pub use error::ReportError;
pub use figures::FigureId;
pub use markdown::PaperRow;
pub use metrics::{ExperimentMetrics, FitQuality, InputBounds, TrialMetrics, BOUND_TOL};
pub use tables::{LoadedMaps, RunData, DEFAULT_EXPERIMENT};

use crate::geometry::tables::{OBSTACLES_TABLE, PATHS_TABLE};
use crate::mpc::tables::{STEPS_TABLE, TRIALS_TABLE};
use crate::velocity_map::tables::{MAP_RESIDUALS_TABLE, SWEEP_TABLE};
use std::path::{Path, PathBuf};

/// Folder of the figures inside the run folder.
pub const FIGURES_DIR: &str = "figures";
/// File name of the report inside the run folder.
pub const REPORT_FILE: &str = "report.md";

/// Settings of [`build_report_with`].
#[derive(Debug, Clone, PartialEq)]
pub struct ReportOptions {
    /// Bounds checked for input compliance (default: the paper's (13), (15)).
    pub bounds: InputBounds,
    /// Also write every figure as SVG beside the PNG.
    pub svg: bool,
}

impl Default for ReportOptions {
    fn default() -> Self {
        ReportOptions {
            bounds: InputBounds::PAPER,
            svg: false,
        }
    }
}

/// A figure written by the report.
#[derive(Debug, Clone, PartialEq)]
pub struct FigureFile {
    pub id: FigureId,
    pub png: PathBuf,
    pub svg: Option<PathBuf>,
}

/// What [`build_report`] computed and wrote.
#[derive(Debug, Clone)]
pub struct Report {
    pub run_dir: PathBuf,
    pub run_id: String,
    pub trials: Vec<TrialMetrics>,
    pub experiments: Vec<ExperimentMetrics>,
    pub fits: Vec<FitQuality>,
    pub figures: Vec<FigureFile>,
    /// Skipped sections and other remarks, also listed in report.md.
    pub notes: Vec<String>,
    /// `<run>/report.md`.
    pub markdown: PathBuf,
}

impl Report {
    /// The per-experiment summary and fit-quality tables as aligned text (for the terminal).
    pub fn summary_table(&self) -> String {
        markdown::terminal_summary(self)
    }

    /// The paper's reported results beside this run's (experiments named like the paper
    /// scripts': `eight`, `obstacle_*`, `step`; the y-axis map extremes).
    pub fn paper_comparison(&self) -> Vec<PaperRow> {
        markdown::paper_rows(self)
    }
}

fn figure_path(run_dir: &Path, id: FigureId, format: ImageFormat) -> PathBuf {
    run_dir
        .join(FIGURES_DIR)
        .join(format!("{}.{}", id.file_stem(), format.extension()))
}

/// Computes every metric of the run at `run_dir`, draws every figure its tables allow (PNG under
/// `<run>/figures/`) and writes `<run>/report.md`. Defaults of [`ReportOptions`].
pub fn build_report(run_dir: impl AsRef<Path>) -> Result<Report, ReportError> {
    build_report_with(run_dir, &ReportOptions::default())
}

/// [`build_report`] with explicit options.
pub fn build_report_with(
    run_dir: impl AsRef<Path>,
    options: &ReportOptions,
) -> Result<Report, ReportError> {
    let run_dir = run_dir.as_ref();
    let run = RunData::load(run_dir)?;
    let mut notes = run.notes.clone();
    let campaign = run.scenario_obstacles.is_some();
    for (table, present, needed_for) in [
        (
            SWEEP_TABLE,
            run.sweep.is_some(),
            "Fig. 2 and the fit-quality table skipped",
        ),
        (
            STEPS_TABLE,
            run.steps.is_some(),
            "the trial metrics and Figs. 5–10 skipped",
        ),
        (TRIALS_TABLE, run.trials.is_some(), "trial outcomes skipped"),
        (
            OBSTACLES_TABLE,
            run.obstacles.is_some(),
            if campaign {
                "the clearance check of the summary skipped (the campaign's obstacles, per \
                 trial in `scenario_obstacles`, are in Figs. 7, 9 and the robustness section)"
            } else {
                "obstacle circles in Figs. 7–9 and the clearance check skipped"
            },
        ),
        (
            PATHS_TABLE,
            run.paths.is_some(),
            if campaign {
                "the reference paths in Figs. 5 and 8 skipped (a campaign's, from \
                 `scenarios.path_spec`, are drawn in Fig. 7)"
            } else {
                "the reference paths in Figs. 5, 7 and 8 skipped"
            },
        ),
    ] {
        if !present {
            notes.push(format!("no table `{}`: {needed_for}", table.name));
        }
    }
    let trials = metrics::trial_metrics(&run, &options.bounds)?;
    let experiments = metrics::experiment_metrics(&run, &trials)?;
    let fits = match metrics::fit_quality(&run) {
        Ok(f) => f,
        Err(e) => {
            notes.push(format!("fit quality skipped: {e}"));
            Vec::new()
        }
    };
    if run.sweep.is_some() && run.maps.is_none() && run.map_residuals.is_none() {
        notes.push(format!(
            "no velocity-map file (maps.json) and no `{}` table: fit residuals and map curves \
             skipped",
            MAP_RESIDUALS_TABLE.name
        ));
    }
    let mut figures = Vec::new();
    for id in FigureId::ALL {
        let spec = match figures::build(&run, id, &options.bounds) {
            Ok(s) => s,
            Err(ReportError::FigureUnavailable { figure, reason }) => {
                notes.push(format!("Fig. {figure} skipped: {reason}"));
                continue;
            }
            Err(e) => return Err(e),
        };
        let png = figure_path(run_dir, id, ImageFormat::Png);
        spec.render(&png, ImageFormat::Png)?;
        let svg = if options.svg {
            let p = figure_path(run_dir, id, ImageFormat::Svg);
            spec.render(&p, ImageFormat::Svg)?;
            Some(p)
        } else {
            None
        };
        figures.push(FigureFile { id, png, svg });
    }
    let mut report = Report {
        run_dir: run_dir.to_path_buf(),
        run_id: run.manifest.run_id.clone(),
        trials,
        experiments,
        fits,
        figures,
        notes,
        markdown: run_dir.join(REPORT_FILE),
    };
    let mut text = markdown::report_markdown(&report, &run);
    if let Some(section) = robustness::section(run_dir, &run, options.svg)? {
        text.push_str(&section);
    }
    crate::store::parquet::write_bytes_atomic(&report.markdown, text.as_bytes()).map_err(|e| {
        ReportError::Io {
            path: report.markdown.display().to_string(),
            message: e.to_string(),
        }
    })?;
    report.markdown = run_dir.join(REPORT_FILE);
    Ok(report)
}

/// Draws figure `figure` (paper number: 2, 5–10) of the run at `run_dir` into
/// `<run>/figures/<name>.<png|svg>` and returns the path. A figure whose tables are missing is
/// [`ReportError::FigureUnavailable`].
pub fn plot(
    run_dir: impl AsRef<Path>,
    figure: u32,
    format: ImageFormat,
) -> Result<PathBuf, ReportError> {
    let run_dir = run_dir.as_ref();
    let id = FigureId::from_number(figure)?;
    let run = RunData::load(run_dir)?;
    let spec = figures::build(&run, id, &InputBounds::PAPER)?;
    let path = figure_path(run_dir, id, format);
    spec.render(&path, format)?;
    Ok(path)
}

/// The description of one figure, without drawing it (for tests and custom rendering).
pub fn figure_spec(run_dir: impl AsRef<Path>, figure: u32) -> Result<FigureSpec, ReportError> {
    let id = FigureId::from_number(figure)?;
    let run = RunData::load(run_dir.as_ref())?;
    figures::build(&run, id, &InputBounds::PAPER)
}
