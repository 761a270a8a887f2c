//! `nanompc`: the command-line experiment runner. Parses arguments, sets up logging and Ctrl-C,
//! opens a run in the store and hands the script to the engine; lists and shows past runs.

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use nanompc::report;
use nanompc::script::{self, Limits, Outcome, RunOptions};
use nanompc::store::{self, Run, RunSpec, RunStatus};
use std::fs::{File, OpenOptions};
use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use tracing_subscriber::filter::{LevelFilter, Targets};
use tracing_subscriber::prelude::*;

const EXIT_OK: u8 = 0;
const EXIT_SCRIPT: u8 = 1;
const EXIT_USAGE: u8 = 2;
const EXIT_INTERRUPTED: u8 = 130;

/// Default seed of `nanompc run` when `--seed` is not given (recorded in the manifest).
const DEFAULT_SEED: u64 = 20_240_601;

#[derive(Parser)]
#[command(
    name = "nanompc",
    version,
    about = "MPC with obstacle avoidance for stick-slip AFM probes in a SEM: experiment runner",
    after_help = "Example:\n  nanompc run scripts/example.rhai --seed 7 --set trials=3\n  nanompc runs"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run an experiment script; its tables land in a new run folder.
    #[command(after_help = "Examples:\n  nanompc run scripts/example.rhai\n  \
        nanompc run scripts/example.rhai --seed 7 --set trials=3 --set speed_um_s=2.5\n  \
        nanompc run scripts/example.rhai --resume data/runs/20261213T080000Z-example-1a2b3c")]
    Run(RunArgs),
    /// Compile a script and its imports and report every syntax error, without running it.
    #[command(after_help = "Example:\n  nanompc check scripts/example.rhai")]
    Check {
        /// The Rhai script.
        script: PathBuf,
    },
    /// List runs: id, script, start, duration, status, tables with row counts.
    #[command(after_help = "Example:\n  nanompc runs data/runs")]
    Runs {
        /// Folder holding run folders.
        #[arg(default_value = store::DEFAULT_RUNS_DIR)]
        dir: PathBuf,
    },
    /// Fit velocity maps F(a, f) per axis and direction to a `sweep` table (Parquet).
    #[command(
        after_help = "Examples:\n  nanompc fit data/runs/RUN/sweep.parquet --out maps.json\n  \
        nanompc fit sweep.parquet --degree 2,1 --dead-zone-v 35 --out maps.json"
    )]
    Fit(FitArgs),
    /// Show a run's manifest and, per table, its schema (with units) and row count.
    #[command(after_help = "Example:\n  nanompc show data/runs/20261213T080000Z-example-1a2b3c")]
    Show {
        /// The run folder.
        run_dir: PathBuf,
    },
    /// Compute a run's metrics from its tables, print a summary, draw its figures and write
    /// report.md (figures under <run>/figures/).
    #[command(after_help = "Example:\n  nanompc report data/runs/20261213T080000Z-all-1a2b3c")]
    Report {
        /// The run folder.
        run_dir: PathBuf,
        /// Also write every figure as SVG.
        #[arg(long)]
        svg: bool,
    },
    /// Draw one figure of a run (paper numbering: 2, 5, 6, 7, 8, 9, 10).
    #[command(
        after_help = "Example:\n  nanompc plot data/runs/20261213T080000Z-all-1a2b3c --figure 9 --format svg"
    )]
    Plot {
        /// The run folder.
        run_dir: PathBuf,
        /// Figure number (2, 5–10).
        #[arg(long)]
        figure: u32,
        /// png or svg.
        #[arg(long, default_value = "png")]
        format: String,
    },
}

#[derive(Args)]
struct FitArgs {
    /// The sweep table (columns axis, direction, amplitude_v, frequency_hz, repeat,
    /// velocity_um_s, velocity_se_um_s, r2, n_samples, window_s, source).
    sweep: PathBuf,
    /// Fixed polynomial degrees in amplitude and frequency, e.g. `2,1` (each 0–3). Without it
    /// the degree is chosen by 5-fold cross-validation up to 3,3.
    #[arg(long, value_name = "A,F")]
    degree: Option<String>,
    /// Amplitude below which the map is zero [V].
    #[arg(long, default_value_t = 35.0)]
    dead_zone_v: f64,
    /// Where to write the map file (JSON).
    #[arg(long, default_value = "maps.json")]
    out: PathBuf,
}

#[derive(Args)]
struct RunArgs {
    /// The Rhai script to run.
    script: PathBuf,
    /// Folder under which the run folder is created.
    #[arg(long, default_value = store::DEFAULT_RUNS_DIR)]
    out: PathBuf,
    /// Seed of every random draw (recorded in the manifest).
    #[arg(long)]
    seed: Option<u64>,
    /// A script parameter, typed: int, float, bool (true/false) or string ("quoted" forces
    /// a string). Reaches the script in the `params` map and through `param(name, default)`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Resume an unfinished run: same seed and params, completed units of work are reused.
    #[arg(long, value_name = "RUN_DIR")]
    resume: Option<PathBuf>,
    /// Platform file naming the run's stage and microscope
    /// (characterization/platforms/*.toml); default: the embedded simulated platform.
    #[arg(long, value_name = "FILE")]
    platform: Option<PathBuf>,
    /// Only errors on the terminal (the run log keeps everything).
    #[arg(long, short)]
    quiet: bool,
    /// Debug logging.
    #[arg(long, short)]
    verbose: bool,
    /// Maximum script operations (0 = unlimited).
    #[arg(long, default_value_t = Limits::default().max_operations)]
    max_ops: u64,
    /// Maximum script call depth.
    #[arg(long, default_value_t = Limits::default().max_call_depth)]
    max_call_depth: usize,
}

/// Log destination inside the run folder, opened once the folder exists.
#[derive(Clone, Default)]
struct LogSink(Arc<Mutex<Option<File>>>);

impl Write for LogSink {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        match self.0.lock().unwrap().as_mut() {
            Some(f) => f.write(buf),
            None => Ok(buf.len()),
        }
    }
    fn flush(&mut self) -> std::io::Result<()> {
        match self.0.lock().unwrap().as_mut() {
            Some(f) => f.flush(),
            None => Ok(()),
        }
    }
}

fn init_logging(quiet: bool, verbose: bool) -> LogSink {
    let sink = LogSink::default();
    let level = if verbose {
        LevelFilter::DEBUG
    } else {
        LevelFilter::INFO
    };
    let terminal = if quiet { LevelFilter::WARN } else { level };
    let s = sink.clone();
    tracing_subscriber::registry()
        .with(
            tracing_subscriber::fmt::layer()
                .with_writer(std::io::stderr)
                .with_target(false)
                .without_time()
                .with_filter(
                    Targets::new()
                        .with_target("script", LevelFilter::OFF)
                        .with_default(terminal),
                ),
        )
        .with(
            tracing_subscriber::fmt::layer()
                .with_writer(move || s.clone())
                .with_ansi(false)
                .with_filter(Targets::new().with_default(level)),
        )
        .init();
    sink
}

/// Parses `--set KEY=VALUE` into a typed value.
fn parse_set(item: &str) -> Result<(String, serde_json::Value)> {
    let Some((key, value)) = item.split_once('=') else {
        bail!("--set `{item}`: expected KEY=VALUE");
    };
    let key = key.trim();
    if key.is_empty()
        || !key.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
        || key.starts_with(|c: char| c.is_ascii_digit())
    {
        bail!("--set `{item}`: the key must be an identifier (letters, digits, _)");
    }
    let v = value.trim();
    let typed = if let Some(s) = v
        .strip_prefix('"')
        .and_then(|s| s.strip_suffix('"'))
        .or_else(|| v.strip_prefix('\'').and_then(|s| s.strip_suffix('\'')))
    {
        serde_json::Value::String(s.to_string())
    } else if v == "true" || v == "false" {
        serde_json::Value::Bool(v == "true")
    } else if let Ok(i) = v.parse::<i64>() {
        serde_json::Value::from(i)
    } else if let Some(f) = v.parse::<f64>().ok().filter(|f| f.is_finite()) {
        serde_json::Value::from(f)
    } else {
        serde_json::Value::String(v.to_string())
    };
    Ok((key.to_string(), typed))
}

fn params_to_rhai(params: &serde_json::Map<String, serde_json::Value>) -> Result<rhai::Map> {
    let dynamic = rhai::serde::to_dynamic(params).map_err(|e| anyhow::anyhow!("{e}"))?;
    dynamic
        .try_cast::<rhai::Map>()
        .context("params must be a map")
}

fn cmd_run(args: RunArgs) -> Result<u8> {
    let sink = init_logging(args.quiet, args.verbose);
    let script_text = match std::fs::read_to_string(&args.script) {
        Ok(t) => t,
        Err(e) => {
            eprintln!("error: cannot read script {}: {e}", args.script.display());
            return Ok(EXIT_USAGE);
        }
    };
    let mut arguments: Vec<String> = std::env::args().skip(1).collect();
    arguments.retain(|a| !a.is_empty());
    let run = match &args.resume {
        Some(dir) => {
            if args.seed.is_some() || !args.set.is_empty() {
                eprintln!(
                    "error: --seed and --set cannot be combined with --resume: a resumed run \
                     keeps its own seed and params"
                );
                return Ok(EXIT_USAGE);
            }
            let run = match Run::resume(dir, &script_text) {
                Ok(r) => r,
                Err(e) => {
                    eprintln!("error: cannot resume: {e}");
                    return Ok(EXIT_USAGE);
                }
            };
            if run.manifest().script.sha256 != store::sha256_hex(script_text.as_bytes()) {
                tracing::warn!(
                    "the script changed since the run started; completed units are reused by key"
                );
            }
            run
        }
        None => {
            let mut params = serde_json::Map::new();
            for item in &args.set {
                match parse_set(item) {
                    Ok((k, v)) => {
                        params.insert(k, v);
                    }
                    Err(e) => {
                        eprintln!("error: {e}");
                        return Ok(EXIT_USAGE);
                    }
                }
            }
            Run::create(
                &args.out,
                RunSpec {
                    script_path: args.script.clone(),
                    script_text: script_text.clone(),
                    arguments,
                    params,
                    seed: args.seed.unwrap_or(DEFAULT_SEED),
                },
            )
            .with_context(|| format!("creating a run folder under {}", args.out.display()))?
        }
    };
    let log_path = run.dir().join("run.log");
    *sink.0.lock().unwrap() = Some(
        OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log_path)
            .with_context(|| format!("opening {}", log_path.display()))?,
    );
    tracing::info!(run = run.id(), dir = %run.dir().display(), "run started");
    let params = params_to_rhai(&run.manifest().params)?;

    let interrupt = Arc::new(AtomicBool::new(false));
    let presses = Arc::new(AtomicUsize::new(0));
    {
        let flag = interrupt.clone();
        let presses = presses.clone();
        ctrlc::set_handler(move || {
            flag.store(true, Ordering::SeqCst);
            if presses.fetch_add(1, Ordering::SeqCst) >= 1 {
                // Second Ctrl-C: leave now. Saved tables are complete files already.
                std::process::exit(EXIT_INTERRUPTED as i32);
            }
        })
        .context("installing the Ctrl-C handler")?;
    }
    let platform = match &args.platform {
        Some(p) => Some(nanompc::device::Platform::from_file(p)?),
        None => None,
    };
    let options = RunOptions {
        limits: Limits {
            max_operations: args.max_ops,
            max_call_depth: args.max_call_depth,
            ..Limits::default()
        },
        quiet: args.quiet,
        progress: !args.quiet && std::io::stdout().is_terminal(),
        interrupt,
        platform,
        ..RunOptions::default()
    };
    let report = script::execute(&args.script, &script_text, run, params, &options)?;
    tracing::info!(
        status = report.outcome.status().as_str(),
        units_run = report.units_run,
        units_reused = report.units_reused,
        "run ended"
    );
    if let Some(e) = report.outcome.error() {
        eprint!("{e}");
    }
    if !args.quiet || report.outcome != Outcome::Completed {
        eprintln!(
            "run {} {} → {}",
            report.run_id,
            report.outcome.status().as_str(),
            report.run_dir.display()
        );
        for (name, rows) in &report.tables {
            eprintln!("  {name}: {rows} rows");
        }
    }
    Ok(match report.outcome {
        Outcome::Completed => EXIT_OK,
        Outcome::Failed(_) => EXIT_SCRIPT,
        Outcome::Interrupted(_) => EXIT_INTERRUPTED,
    })
}

fn cmd_fit(args: FitArgs) -> Result<u8> {
    use nanompc::velocity_map::FitSettings;
    let mut settings = FitSettings::default();
    if let Some(d) = &args.degree {
        let parts: Vec<Option<usize>> = d.split(',').map(|p| p.trim().parse().ok()).collect();
        match parts.as_slice() {
            [Some(a), Some(f)] => settings = FitSettings::fixed(*a, *f),
            _ => {
                eprintln!("error: --degree `{d}`: expected two integers A,F (each 0 to 3)");
                return Ok(EXIT_USAGE);
            }
        }
    }
    settings.dead_zone_v = args.dead_zone_v;
    if let Err(e) = settings.validate() {
        eprintln!("error: {e}");
        return Ok(EXIT_USAGE);
    }
    let df = match store::parquet::read_file(&args.sweep) {
        Ok(df) => df,
        Err(e) => {
            eprintln!("error: cannot read the sweep table: {e}");
            return Ok(EXIT_USAGE);
        }
    };
    let (file, outcome) = match script::characterize::fit_frame(&df, &args.sweep, &settings) {
        Ok(x) => x,
        Err(e) => {
            eprintln!("error: {e}");
            return Ok(EXIT_SCRIPT);
        }
    };
    file.save(&args.out)
        .with_context(|| format!("writing {}", args.out.display()))?;
    println!(
        "{:<4} {:<9} {:>6} {:>10} {:>8} {:>13} {:>7}",
        "axis", "direction", "degree", "rmse um/s", "r2", "max|res| um/s", "points"
    );
    for r in &outcome.reports {
        println!(
            "{:<4} {:<9} {:>6} {:>10.4} {:>8.5} {:>13.4} {:>7}",
            r.axis.as_str(),
            r.direction.as_str(),
            format!("{},{}", r.deg_a, r.deg_f),
            r.rmse_um_s,
            r.r2,
            r.max_abs_residual_um_s,
            r.n_points
        );
    }
    println!("maps written to {}", args.out.display());
    Ok(EXIT_OK)
}

fn cmd_check(path: &Path) -> Result<u8> {
    let errors = match script::check(path, &Limits::default()) {
        Ok(e) => e,
        Err(e) => {
            eprintln!("error: cannot read script {}: {e}", path.display());
            return Ok(EXIT_USAGE);
        }
    };
    for e in &errors {
        eprint!("{e}");
    }
    if errors.is_empty() {
        println!("{}: no syntax errors", path.display());
        Ok(EXIT_OK)
    } else {
        eprintln!("{}: {} syntax error(s)", path.display(), errors.len());
        Ok(EXIT_SCRIPT)
    }
}

fn fmt_duration(s: Option<f64>) -> String {
    match s {
        None => "-".into(),
        Some(s) if s < 60.0 => format!("{s:.1} s"),
        Some(s) => format!("{}m{:02.0}s", (s / 60.0) as u64, s % 60.0),
    }
}

fn cmd_runs(dir: &Path) -> Result<u8> {
    let runs = store::list_runs(dir)?;
    if runs.is_empty() {
        println!("no runs under {}", dir.display());
        return Ok(EXIT_OK);
    }
    println!(
        "{:<44} {:<28} {:<20} {:>9} {:<11} tables",
        "run", "script", "start (UTC)", "duration", "status"
    );
    for r in runs {
        let tables = r
            .tables
            .iter()
            .map(|(n, rows)| format!("{n}({rows})"))
            .collect::<Vec<_>>()
            .join(" ");
        let start: String = r.started_at.chars().take(19).collect();
        println!(
            "{:<44} {:<28} {:<20} {:>9} {:<11} {}",
            r.run_id,
            r.script,
            start.replace('T', " "),
            fmt_duration(r.duration_s),
            r.status.as_str(),
            tables
        );
    }
    Ok(EXIT_OK)
}

fn cmd_show(dir: &Path) -> Result<u8> {
    let (m, status) = match store::open_manifest(dir) {
        Ok(x) => x,
        Err(e) => {
            eprintln!("error: {e}");
            return Ok(EXIT_USAGE);
        }
    };
    println!("run        {}", m.run_id);
    println!("status     {}", status.as_str());
    println!(
        "script     {} (sha256 {})",
        m.script.path,
        &m.script.sha256[..16]
    );
    for module in &m.modules {
        println!(
            "  module   {} (sha256 {})",
            module.path,
            &module.sha256[..16]
        );
    }
    println!("seed       {}", m.seed);
    println!("params     {}", serde_json::Value::Object(m.params.clone()));
    println!("arguments  {}", m.arguments.join(" "));
    println!(
        "version    nanompc {} ({}), {}",
        m.nanompc_version,
        m.git_revision.as_deref().unwrap_or("git revision unknown"),
        m.rustc_version
    );
    println!("host       {}", m.host);
    println!("started    {}", m.started_at);
    println!("ended      {}", m.ended_at.as_deref().unwrap_or("-"));
    if !m.resumes.is_empty() {
        println!("resumed    {} time(s)", m.resumes.len());
    }
    println!("units      {} completed", m.units_completed);
    if let Some(e) = &m.error {
        println!(
            "error      {}",
            e.message.trim_end().replace('\n', "\n           ")
        );
    }
    for (name, rec) in &m.tables {
        let rows: usize = rec
            .files
            .iter()
            .map(|f| store::parquet::count_rows(&dir.join(f)).unwrap_or(0))
            .sum();
        let layout = match &rec.partition_by {
            Some(by) => format!("{} files, partitioned by {by}", rec.files.len()),
            None => rec.files[0].clone(),
        };
        println!("\ntable {name} ({}) — {rows} rows — {layout}", rec.kind);
        for c in &rec.schema {
            let unit = if c.unit.is_empty() {
                String::new()
            } else {
                format!("[{}]", c.unit)
            };
            println!("  {:<24} {:<10} {unit}", c.name, c.dtype);
        }
    }
    if status == RunStatus::Crashed {
        println!(
            "\nthe process of this run died; `nanompc run SCRIPT --resume {}` continues it",
            dir.display()
        );
    }
    Ok(EXIT_OK)
}

fn cmd_report(dir: &Path, svg: bool) -> Result<u8> {
    let options = report::ReportOptions {
        svg,
        ..Default::default()
    };
    match report::build_report_with(dir, &options) {
        Ok(r) => {
            print!("{}", r.summary_table());
            Ok(EXIT_OK)
        }
        Err(e @ report::ReportError::NotARun { .. }) => {
            eprintln!("error: {e}");
            Ok(EXIT_USAGE)
        }
        Err(e) => Err(e.into()),
    }
}

fn cmd_plot(dir: &Path, figure: u32, format: &str) -> Result<u8> {
    let format: report::ImageFormat = match format.parse() {
        Ok(f) => f,
        Err(e) => {
            eprintln!("error: {e}");
            return Ok(EXIT_USAGE);
        }
    };
    match report::plot(dir, figure, format) {
        Ok(path) => {
            println!("{}", path.display());
            Ok(EXIT_OK)
        }
        Err(
            e @ (report::ReportError::NotARun { .. }
            | report::ReportError::UnknownFigure(_)
            | report::ReportError::FigureUnavailable { .. }),
        ) => {
            eprintln!("error: {e}");
            Ok(EXIT_USAGE)
        }
        Err(e) => Err(e.into()),
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Run(args) => cmd_run(args),
        Command::Check { script } => cmd_check(&script),
        Command::Runs { dir } => cmd_runs(&dir),
        Command::Show { run_dir } => cmd_show(&run_dir),
        Command::Fit(args) => cmd_fit(args),
        Command::Report { run_dir, svg } => cmd_report(&run_dir, svg),
        Command::Plot {
            run_dir,
            figure,
            format,
        } => cmd_plot(&run_dir, figure, &format),
    };
    match result {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(EXIT_SCRIPT)
        }
    }
}
