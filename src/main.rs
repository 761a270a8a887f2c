//! `nanompc`: the command-line experiment runner. Parses arguments, sets up logging and signals,
//! opens a run in the store and hands the script to the engine; lists and shows past runs.
//!
//! Signals: SIGINT (Ctrl-C) and SIGTERM (`timeout`, `docker stop`, a Slurm time limit) raise the
//! run's interrupt flag — the run stops at its next safe point, saves its completed tables and
//! ends `interrupted` with exit 128 + signal (130, 143); a second one leaves at once. SIGXFSZ
//! (file size limit) is caught so the write fails with EFBIG and the run ends `failed` instead
//! of dying. SIGPIPE: a run ignores it (a closed stdout never ends a run; the log keeps its
//! output); every other command dies of it quietly, like `ls | head`.

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use nanompc::report;
use nanompc::script::{self, Limits, Outcome, RunOptions};
use nanompc::store::{self, Run, RunSpec, RunStatus};
use signal_hook::consts::{SIGINT, SIGPIPE, SIGTERM, SIGXFSZ};
use std::fs::{File, OpenOptions};
use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};
use std::sync::{Arc, Mutex};
use tracing_subscriber::filter::{LevelFilter, Targets};
use tracing_subscriber::prelude::*;

const EXIT_OK: u8 = 0;
const EXIT_SCRIPT: u8 = 1;
const EXIT_USAGE: u8 = 2;
/// Exit status of a run stopped by `signal`: 128 + signal (SIGINT → 130, SIGTERM → 143).
fn exit_interrupted(signal: i32) -> u8 {
    let signal = if signal == 0 { SIGINT } else { signal };
    (128 + signal).clamp(0, 255) as u8
}

/// Writes a line to stderr; a closed stderr is ignored (the run log has what matters).
macro_rules! say {
    ($($arg:tt)*) => {{
        let _ = writeln!(std::io::stderr(), $($arg)*);
    }};
}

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
    /// Compile a script and its imports and report every syntax error and every call to an
    /// unknown function or with a wrong number of arguments, without running it.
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
    /// Fit velocity maps F(a, f) per axis and direction to a `sweep` table (Parquet or CSV).
    #[command(
        after_help = "Examples:\n  nanompc fit data/runs/RUN/sweep.parquet --out maps.json\n  \
        nanompc fit sweep.parquet --degree 2,1 --dead-zone-v 35 --out maps.json\n  \
        nanompc fit lab-sweep.csv --out maps.json"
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
    /// Merge the finished shards of a sharded run (`run --shard I/N`) into the run folder
    /// RUN_DIR: gathers their units and replays the script over them, so the tables equal an
    /// unsharded run's row for row.
    #[command(
        after_help = "Example:\n  nanompc merge data/runs/merged data/runs/shard0/* data/runs/shard1/*"
    )]
    Merge {
        /// The merged run folder to create (must not exist).
        run_dir: PathBuf,
        /// The shard run folders, one per shard index.
        #[arg(required = true)]
        shards: Vec<PathBuf>,
        /// Only errors on the terminal.
        #[arg(long, short)]
        quiet: bool,
    },
    /// Run a script as a Slurm job array of N shards plus a merge job that depends on it.
    #[command(
        after_help = "Example:\n  nanompc slurm scripts/robustness/obstacles.rhai --shards 8 \
        --partition short --time 01:00:00 --set n=1000"
    )]
    Slurm(SlurmArgs),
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
    /// Serve the operator workspace (live SEM view, drawing, run, stop, review) on a local web
    /// page; docs/workspace.md.
    #[command(after_help = "Example:\n  nanompc serve --listen 127.0.0.1:8080 --data data/runs")]
    Serve {
        /// Platform file with a `[stage]` table (the devices plans run on, docs/hardware.md), or a
        /// simulated stage's physics parameter file (default: the embedded simulated platform).
        #[arg(long, value_name = "FILE")]
        platform: Option<PathBuf>,
        /// Address to listen on; anything but loopback requires the printed token.
        #[arg(long, default_value = "127.0.0.1:8080")]
        listen: std::net::SocketAddr,
        /// Folder of the run folders.
        #[arg(long, default_value = store::DEFAULT_RUNS_DIR)]
        data: PathBuf,
    },
    /// Serve an instrument emulator until Ctrl-C (exit 130); prints `listening on ADDR`.
    #[command(subcommand)]
    Emulate(nanompc::instrument::emulator::EmulateCommand),
}

fn cmd_serve(platform: Option<PathBuf>, listen: std::net::SocketAddr, data: PathBuf) -> Result<u8> {
    init_logging(false, false);
    let token = (!listen.ip().is_loopback()).then(nanompc::serve::random_token);
    let server = nanompc::serve::Server::start(nanompc::serve::Config {
        listen,
        data_dir: data,
        platform,
        token,
        ..nanompc::serve::Config::local(0, "")
    })?;
    println!("nanompc workspace: {}", server.url());
    if listen.ip().is_unspecified() {
        // 0.0.0.0 / [::] listens on every interface but is no address to open from elsewhere.
        println!(
            "  listening on every interface: from another machine, open this URL with this \
             machine's host name or address in place of {}",
            listen.ip()
        );
    }
    let (tx, rx) = std::sync::mpsc::channel();
    ctrlc::set_handler(move || {
        let _ = tx.send(());
    })
    .context("installing the Ctrl-C handler")?;
    let _ = rx.recv();
    eprintln!("stopping: a run in progress is stopped safely and its tables saved");
    server.shutdown();
    Ok(exit_interrupted(SIGINT))
}

#[derive(Args)]
struct FitArgs {
    /// The sweep table, Parquet or CSV with a header row (columns axis, direction, amplitude_v,
    /// frequency_hz, repeat, velocity_um_s, velocity_se_um_s, r2, n_samples, window_s, source).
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
struct SlurmArgs {
    /// The Rhai script to run.
    script: PathBuf,
    /// Number of shards (array tasks).
    #[arg(long)]
    shards: u32,
    /// Slurm partition (sbatch --partition).
    #[arg(long)]
    partition: Option<String>,
    /// Time limit per task (sbatch --time, e.g. 01:00:00).
    #[arg(long)]
    time: Option<String>,
    /// Write the job scripts but do not submit them.
    #[arg(long)]
    dry_run: bool,
    /// Folder under which the job folder is created.
    #[arg(long, default_value = store::DEFAULT_RUNS_DIR)]
    out: PathBuf,
    /// Seed of every shard (recorded in each shard's manifest).
    #[arg(long)]
    seed: Option<u64>,
    /// Script parameters passed to every shard.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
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
    /// Run only the units of work of shard I of N (by a stable hash of their keys); merge the
    /// shards with `nanompc merge`.
    #[arg(long, value_name = "I/N")]
    shard: Option<String>,
    /// Platform file naming the run's stage and microscope
    /// (characterization/platforms/*.toml), recorded in the manifest; default: the embedded
    /// simulated platform. `--resume` and `merge` continue on the recorded file.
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
                        .with_target("progress", LevelFilter::OFF)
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
    let mut platform_file = args.platform.clone();
    let run = match &args.resume {
        Some(dir) => {
            if args.seed.is_some() || !args.set.is_empty() || args.shard.is_some() {
                eprintln!(
                    "error: --seed, --set and --shard cannot be combined with --resume: a \
                     resumed run keeps its own seed, params and shard"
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
            // A resume (and a merge) continues on the platform the run was started with.
            match run.platform_for_resume(args.platform.as_deref()) {
                Ok(p) => platform_file = p,
                Err(e) => {
                    eprintln!("error: cannot resume: {e}");
                    return Ok(EXIT_USAGE);
                }
            }
            run
        }
        None => {
            let shard = match args
                .shard
                .as_deref()
                .map(str::parse::<store::shard::ShardSpec>)
            {
                Some(Err(e)) => {
                    eprintln!("error: {e}");
                    return Ok(EXIT_USAGE);
                }
                Some(Ok(s)) => Some(s),
                None => None,
            };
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
            let mut run = Run::create(
                &args.out,
                RunSpec {
                    script_path: args.script.clone(),
                    script_text: script_text.clone(),
                    arguments,
                    params,
                    seed: args.seed.unwrap_or(DEFAULT_SEED),
                },
            )
            .with_context(|| format!("creating a run folder under {}", args.out.display()))?;
            if let Some(s) = shard {
                run.set_shard(s)?;
            }
            if let Some(p) = &args.platform {
                let text = std::fs::read_to_string(p)
                    .with_context(|| format!("reading the platform file {}", p.display()))?;
                run.set_platform(p, &text)?;
            }
            run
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
    let signal = Arc::new(AtomicI32::new(0));
    install_run_signals(&interrupt, &signal).context("installing the signal handlers")?;
    let platform = match &platform_file {
        Some(p) => Some(nanompc::device::Platform::from_file(p)?),
        None => None,
    };
    // The bar needs a terminal on both streams (script output is printed above it); otherwise
    // progress lines go to stderr every few seconds.
    let terminal = std::io::stdout().is_terminal() && std::io::stderr().is_terminal();
    let options = RunOptions {
        limits: Limits {
            max_operations: args.max_ops,
            max_call_depth: args.max_call_depth,
            ..Limits::default()
        },
        quiet: args.quiet,
        progress: !args.quiet && terminal,
        progress_lines: !args.quiet && !terminal,
        interrupt,
        interrupt_signal: signal.clone(),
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
        let _ = write!(std::io::stderr(), "{e}");
    }
    if let Some(why) = &report.unrecorded {
        tracing::error!("the run's end could not be recorded in its manifest: {why}");
        say!(
            "error: the run's end ({}) could not be recorded in its manifest: {why}",
            report.outcome.status().as_str()
        );
    }
    if !args.quiet || report.outcome != Outcome::Completed {
        say!(
            "run {} {} → {}",
            report.run_id,
            report.outcome.status().as_str(),
            report.run_dir.display()
        );
        for (name, rows) in &report.tables {
            say!("  {name}: {rows} rows");
        }
    }
    Ok(match report.outcome {
        _ if report.unrecorded.is_some() => EXIT_SCRIPT,
        Outcome::Completed => EXIT_OK,
        Outcome::Failed(_) => EXIT_SCRIPT,
        Outcome::Interrupted(_) => exit_interrupted(signal.load(Ordering::SeqCst)),
    })
}

/// SIGINT and SIGTERM raise `interrupt` (recording which in `signal`); a second one leaves at
/// once (saved tables are complete files already). SIGXFSZ is caught, so exceeding a file
/// size limit fails the write with EFBIG, an ordinary error.
fn install_run_signals(interrupt: &Arc<AtomicBool>, signal: &Arc<AtomicI32>) -> Result<()> {
    let mut signals = signal_hook::iterator::Signals::new([SIGINT, SIGTERM])?;
    let (flag, which) = (interrupt.clone(), signal.clone());
    std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            for sig in signals.forever() {
                if which
                    .compare_exchange(0, sig, Ordering::SeqCst, Ordering::SeqCst)
                    .is_err()
                {
                    std::process::exit(exit_interrupted(sig) as i32);
                }
                flag.store(true, Ordering::SeqCst);
                let name = signal_hook::low_level::signal_name(sig).unwrap_or("signal");
                tracing::warn!(
                    "{name}: stopping at the next safe point and saving the completed tables \
                     (send it again to leave now)"
                );
            }
        })?;
    signal_hook::flag::register(SIGXFSZ, Arc::new(AtomicBool::new(false)))?;
    Ok(())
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
    let df = match script::characterize::read_sweep_file(&args.sweep) {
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
    let calls = errors
        .iter()
        .filter(|e| e.kind == script::ScriptErrorKind::Call)
        .count();
    let syntax = errors.len() - calls;
    match (syntax, calls) {
        (0, 0) => {
            println!(
                "{}: no syntax errors, every call names a known function",
                path.display()
            );
            Ok(EXIT_OK)
        }
        (s, 0) => {
            eprintln!("{}: {s} syntax error(s)", path.display());
            Ok(EXIT_SCRIPT)
        }
        (s, c) => {
            eprintln!(
                "{}: {s} syntax error(s), {c} call(s) to unknown functions or with wrong \
                 argument counts",
                path.display()
            );
            Ok(EXIT_SCRIPT)
        }
    }
}

fn fmt_duration(s: Option<f64>) -> String {
    match s {
        None => "-".into(),
        Some(s) if s < 60.0 => format!("{s:.1} s"),
        Some(s) => format!("{}m{:02.0}s", (s / 60.0) as u64, s % 60.0),
    }
}

fn cmd_merge(run_dir: PathBuf, shards: &[PathBuf], quiet: bool) -> Result<u8> {
    let plan = match store::shard::prepare_merge(&run_dir, shards) {
        Ok(p) => p,
        Err(e) => {
            eprintln!("error: {e}");
            return Ok(EXIT_USAGE);
        }
    };
    if !quiet {
        eprintln!(
            "merging {} units of {} shards into {}",
            plan.units,
            plan.shards,
            run_dir.display()
        );
    }
    cmd_run(RunArgs {
        script: plan.script_path,
        out: store::DEFAULT_RUNS_DIR.into(),
        seed: None,
        set: Vec::new(),
        resume: Some(run_dir),
        shard: None,
        // The resume runs on the shards' recorded platform file (checked unchanged).
        platform: None,
        quiet,
        verbose: false,
        max_ops: Limits::default().max_operations,
        max_call_depth: Limits::default().max_call_depth,
    })
}

fn cmd_slurm(args: SlurmArgs) -> Result<u8> {
    for item in &args.set {
        if let Err(e) = parse_set(item) {
            eprintln!("error: {e}");
            return Ok(EXIT_USAGE);
        }
    }
    let spec = nanompc::slurm::SlurmSpec {
        script: std::path::absolute(&args.script)?,
        shards: args.shards,
        partition: args.partition,
        time: args.time,
        out: args.out,
        seed: args.seed.unwrap_or(DEFAULT_SEED),
        sets: args.set,
        exe: std::env::current_exe()?,
        workdir: std::env::current_dir()?,
    };
    let mut job = match nanompc::slurm::write_job(&spec) {
        Ok(j) => j,
        Err(e) => {
            eprintln!("error: {e}");
            return Ok(EXIT_USAGE);
        }
    };
    println!("job folder {}", job.dir.display());
    if args.dry_run {
        println!("array job  {} (not submitted)", job.array_script.display());
        println!("merge job  {} (not submitted)", job.merge_script.display());
        return Ok(EXIT_OK);
    }
    nanompc::slurm::submit(&mut job)?;
    println!("array job  {}", job.array_job_id.as_deref().unwrap_or("-"));
    println!("merge job  {}", job.merge_job_id.as_deref().unwrap_or("-"));
    println!("merged run {}", job.dir.join("merged").display());
    Ok(EXIT_OK)
}

/// Progress lines of the Slurm job folders under `dir` (sharded runs).
fn print_sharded_runs(dir: &Path) {
    for p in nanompc::slurm::list_jobs(dir) {
        let done = p
            .shards
            .iter()
            .filter(|s| s.0 == Some(RunStatus::Completed))
            .count();
        let units: usize = p.shards.iter().map(|s| s.1).sum();
        let states: Vec<String> = p
            .shards
            .iter()
            .enumerate()
            .map(|(i, s)| format!("{i}:{}({})", s.0.map_or("pending", |s| s.as_str()), s.1))
            .collect();
        println!(
            "sharded {} — {done}/{} shards completed, {units} units — merge {} — jobs {}/{} — {}",
            p.job.dir.display(),
            p.job.shards,
            p.merged.map_or("pending", |s| s.as_str()),
            p.job.array_job_id.as_deref().unwrap_or("-"),
            p.job.merge_job_id.as_deref().unwrap_or("-"),
            states.join(" ")
        );
    }
}

/// Lists the runs under `dir`. A folder that does not exist is a usage error (2); a run whose
/// manifest or a table file cannot be read is listed (`unreadable`, `name(damaged)`), named on
/// stderr, and makes the exit status 1.
fn cmd_runs(dir: &Path) -> Result<u8> {
    if dir.is_dir() {
        print_sharded_runs(dir);
    }
    let runs = match store::list_runs(dir) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: cannot list runs: {e}");
            return Ok(EXIT_USAGE);
        }
    };
    if runs.is_empty() {
        println!("no runs under {}", dir.display());
        return Ok(EXIT_OK);
    }
    println!(
        "{:<44} {:<28} {:<20} {:>9} {:<11} tables",
        "run", "script", "start (UTC)", "duration", "status"
    );
    let mut problems = Vec::new();
    for r in &runs {
        let tables = match &r.problem {
            Some(p) => p.clone(),
            None => r
                .tables
                .iter()
                .map(|t| match t.damage {
                    None => format!("{}({})", t.name, t.rows),
                    Some(_) => format!("{}(damaged)", t.name),
                })
                .collect::<Vec<_>>()
                .join(" "),
        };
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
        if let Some(p) = &r.problem {
            problems.push(format!("{}: unreadable: {p}", r.dir.display()));
        }
        for t in &r.tables {
            if let Some(d) = &t.damage {
                problems.push(format!(
                    "{}: table `{}` is damaged: {d}",
                    r.dir.display(),
                    t.name
                ));
            }
        }
    }
    for p in &problems {
        eprintln!("error: {p}");
    }
    Ok(if problems.is_empty() {
        EXIT_OK
    } else {
        EXIT_SCRIPT
    })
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
    // Until a run completes, its committed units live on disk (and count for --resume).
    let on_disk = store::committed_units(dir);
    if status == RunStatus::Completed || on_disk == 0 {
        println!("units      {} completed", m.units_completed);
    } else {
        println!("units      {on_disk} committed on disk (reused by --resume)");
    }
    if status == RunStatus::Running {
        if let Some(h) = store::read_holder(dir) {
            println!("lock       held by {h}");
        }
    }
    if let Some(e) = &m.error {
        println!(
            "error      {}",
            e.message.trim_end().replace('\n', "\n           ")
        );
    }
    let mut damaged = Vec::new();
    for (name, rec) in &m.tables {
        let layout = match &rec.partition_by {
            Some(by) => format!("{} files, partitioned by {by}", rec.files.len()),
            None => rec.files.first().cloned().unwrap_or_default(),
        };
        let rows = match store::check_table(dir, rec) {
            (rows, None) => format!("{rows} rows"),
            (_, Some(d)) => {
                damaged.push(format!("table `{name}` is damaged: {d}"));
                format!("DAMAGED ({d})")
            }
        };
        println!("\ntable {name} ({}) — {rows} — {layout}", rec.kind);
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
    for d in &damaged {
        eprintln!("error: {}: {d}", dir.display());
    }
    Ok(if damaged.is_empty() {
        EXIT_OK
    } else {
        EXIT_SCRIPT
    })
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

fn cmd_emulate(cmd: &nanompc::instrument::emulator::EmulateCommand) -> Result<u8> {
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    ctrlc::set_handler(move || flag.store(true, Ordering::SeqCst))
        .context("installing the Ctrl-C handler")?;
    nanompc::instrument::emulator::serve(cmd, &stop, |addr| {
        println!("listening on {addr}");
        let _ = std::io::stdout().flush();
    })?;
    Ok(exit_interrupted(SIGINT))
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if !matches!(cli.command, Command::Run(_)) {
        // `nanompc runs | head -1`: end quietly on a closed pipe, as `ls` does. (Rust ignores
        // SIGPIPE, so the write would fail and `println!` panic.)
        let _ = signal_hook::flag::register_conditional_default(
            SIGPIPE,
            Arc::new(AtomicBool::new(true)),
        );
    }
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
        Command::Serve {
            platform,
            listen,
            data,
        } => cmd_serve(platform, listen, data),
        Command::Emulate(cmd) => cmd_emulate(&cmd),
        Command::Merge {
            run_dir,
            shards,
            quiet,
        } => cmd_merge(run_dir, &shards, quiet),
        Command::Slurm(args) => cmd_slurm(args),
    };
    match result {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            // Each cause once: thiserror messages often embed their `#[source]` already.
            say!("error: {}", script::error::chain(e.as_ref()));
            ExitCode::from(EXIT_SCRIPT)
        }
    }
}
