//! The Rhai experiment engine: builds an engine with limits, Ctrl-C handling, logging of
//! `print`/`debug`, `import` relative to the script's folder, and every native capability; runs
//! a script against an open [`Run`](crate::store::Run); checks scripts for syntax errors.
//!
//! Architecture invariant: this module is the only place that knows Rhai. Native capabilities
//! are [`ScriptModule`]s listed in [`modules`]; adding one never touches the engine core here.

/// Registers a native function with parameter names and types (the last entry is the return
/// type), so that error messages and docs show `table(name: string) -> Table`.
macro_rules! reg {
    ($engine:expr, $name:expr, [$($info:expr),* $(,)?], $f:expr $(,)?) => {
        rhai::FuncRegistration::new($name)
            .with_params_info([$($info),*])
            .register_into_engine($engine, $f)
    };
}

pub mod args;
pub mod calls;
pub mod campaign;
pub mod characterize;
mod core;
pub mod error;
mod modules;
pub mod platform;
pub mod progress;
mod resolver;
pub mod session;
pub mod stage;
pub mod trial;
pub mod units;
pub mod vision;

pub use self::core::{
    column_array, from_json_exact, stream_seed, to_json_exact, to_json_plain, TableHandle,
    TableSnapshot,
};
pub use error::{ScriptError, ScriptErrorKind};
pub use modules::modules;
pub use session::{Session, SessionRef};

use crate::interrupt::Interrupted;
use crate::store::{ErrorRecord, Run, RunSpec, RunStatus, StoreError};
use rhai::{Dynamic, Engine, Scope};
use std::cell::RefCell;
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};
use std::sync::Arc;

/// A family of native script functions (tables, stage, sem, sweep, fit, mpc, trial, ...).
pub trait ScriptModule {
    /// Short name, used in docs and diagnostics.
    fn name(&self) -> &'static str;
    /// Registers the module's types and functions; closures may keep a weak `session`.
    fn register(&self, engine: &mut Engine, session: &SessionRef);
}

/// Engine limits (guards against runaway scripts).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Maximum Rhai operations for the whole run (0 = unlimited).
    pub max_operations: u64,
    pub max_call_depth: usize,
    pub max_string_bytes: usize,
    pub max_array_len: usize,
    pub max_map_len: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            // ≈ 20–60 s of pure script work: far beyond any experiment script, whose heavy
            // lifting happens in native functions.
            max_operations: 2_000_000_000,
            max_call_depth: 64,
            max_string_bytes: 16 << 20,
            max_array_len: 10_000_000,
            max_map_len: 100_000,
        }
    }
}

/// How to run a script.
#[derive(Debug, Clone)]
pub struct RunOptions {
    pub limits: Limits,
    /// `print`/`debug` go to the log only.
    pub quiet: bool,
    /// Show an indicatif progress bar for units of work (on a terminal).
    pub progress: bool,
    /// Without a terminal: a progress line on stderr at most every few seconds. Progress lines
    /// go to the run log in every case.
    pub progress_lines: bool,
    /// Set by the signal handler (Ctrl-C, SIGTERM); the script stops at its next operation and
    /// native work at its next safe point.
    pub interrupt: Arc<AtomicBool>,
    /// The signal that raised `interrupt` (0: none or unknown), named in the run's error.
    pub interrupt_signal: Arc<AtomicI32>,
    /// Set to stop the running trial safely: axes stopped, outcome `aborted` (checked every
    /// control step).
    pub stop_request: Arc<AtomicBool>,
    /// Observer of every control step and SEM frame of the trials (`nanompc serve`).
    pub live: Option<Arc<dyn crate::live::LiveSink + Send + Sync>>,
    /// Simulated seconds per wall-clock second for simulated trials; None: as fast as possible.
    pub pace: Option<f64>,
    /// The platform selected with `--platform` (None: the embedded simulated platform).
    pub platform: Option<crate::device::Platform>,
}

impl Default for RunOptions {
    fn default() -> Self {
        RunOptions {
            limits: Limits::default(),
            quiet: true,
            progress: false,
            progress_lines: false,
            interrupt: Arc::new(AtomicBool::new(false)),
            interrupt_signal: Arc::new(AtomicI32::new(0)),
            stop_request: Arc::new(AtomicBool::new(false)),
            live: None,
            pace: None,
            platform: None,
        }
    }
}

/// The run's error message for an interrupt by `signal` (0: unknown).
pub fn interrupt_message(signal: i32) -> String {
    let by = match signal {
        0 => return error::INTERRUPTED_MESSAGE.to_string(),
        signal_hook::consts::SIGINT => "SIGINT (Ctrl-C)".to_string(),
        s => signal_hook::low_level::signal_name(s)
            .map(str::to_string)
            .unwrap_or_else(|| format!("signal {s}")),
    };
    let rest = error::INTERRUPTED_MESSAGE
        .strip_prefix("interrupted")
        .expect("the message starts with `interrupted`");
    format!("interrupted by {by}{rest}")
}

/// How a script run ended.
#[derive(Debug, Clone, PartialEq)]
pub enum Outcome {
    Completed,
    Failed(ScriptError),
    Interrupted(ScriptError),
}

impl Outcome {
    pub fn status(&self) -> RunStatus {
        match self {
            Outcome::Completed => RunStatus::Completed,
            Outcome::Failed(_) => RunStatus::Failed,
            Outcome::Interrupted(_) => RunStatus::Interrupted,
        }
    }
    pub fn error(&self) -> Option<&ScriptError> {
        match self {
            Outcome::Completed => None,
            Outcome::Failed(e) | Outcome::Interrupted(e) => Some(e),
        }
    }
}

/// What a finished script run reports.
#[derive(Debug)]
pub struct RunReport {
    pub outcome: Outcome,
    pub run_dir: PathBuf,
    pub run_id: String,
    pub tables: Vec<(String, usize)>,
    pub units_run: usize,
    pub units_reused: usize,
    /// Why the final status could not be written to the manifest (a full disk), if it could
    /// not: the outcome above is then known only to the caller.
    pub unrecorded: Option<String>,
}

fn apply_limits(engine: &mut Engine, limits: &Limits) {
    engine
        .set_max_operations(limits.max_operations)
        .set_max_call_levels(limits.max_call_depth)
        .set_max_string_size(limits.max_string_bytes)
        .set_max_array_size(limits.max_array_len)
        .set_max_map_size(limits.max_map_len)
        .set_max_expr_depths(256, 256);
}

/// An engine with limits only (no native functions): enough to compile scripts.
pub fn bare_engine(limits: &Limits) -> Engine {
    let mut engine = Engine::new();
    apply_limits(&mut engine, limits);
    engine
}

/// The full engine of a run: limits, interrupt, logging, imports and every script module.
pub fn build_engine(
    session: &SessionRef,
    options: &RunOptions,
    sources: Rc<RefCell<error::Sources>>,
) -> Engine {
    let mut engine = bare_engine(&options.limits);
    let flag = options.interrupt.clone();
    engine.on_progress(move |_| {
        flag.load(Ordering::Relaxed)
            .then(|| Dynamic::from(Interrupted))
    });
    let quiet = options.quiet;
    let s = Rc::downgrade(session);
    engine.on_print(move |text| {
        tracing::info!(target: "script", "{text}");
        if !quiet {
            match s.upgrade().as_ref().and_then(|s| s.try_borrow().ok()) {
                Some(sess) => sess.println(text),
                // A closed stdout (`| head`) must not end the run: the log has the line.
                None => {
                    use std::io::Write;
                    let _ = writeln!(std::io::stdout(), "{text}");
                }
            }
        }
    });
    engine.on_debug(move |text, source, pos| {
        let at = match (source, pos.line()) {
            (Some(src), Some(l)) => format!("{src}:{l}: "),
            (None, Some(l)) => format!("line {l}: "),
            _ => String::new(),
        };
        tracing::debug!(target: "script", "{at}{text}");
        if !quiet {
            use std::io::Write;
            let _ = writeln!(std::io::stderr(), "[debug] {at}{text}");
        }
    });
    let base = session.borrow().script_dir.clone();
    engine.set_module_resolver(resolver::ScriptDirResolver::new(base, sources));
    for m in modules() {
        m.register(&mut engine, session);
    }
    engine
}

/// Signatures of every registered native function (for error messages and docs checks).
pub fn signatures(engine: &Engine) -> Vec<String> {
    engine.gen_fn_signatures(false)
}

/// A located error without a source position (engine-level problems after the script ended).
fn plain_error(message: String, file: &str) -> ScriptError {
    ScriptError {
        message,
        file: file.to_string(),
        line: None,
        column: None,
        source_line: None,
        notes: vec![],
        kind: ScriptErrorKind::Runtime,
    }
}

/// The folder relative imports and paths of a script resolve against.
fn script_dir_of(script_path: &Path) -> PathBuf {
    script_path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("."))
}

/// Checks the calls of the compiled main script (and, through their aliases, of the modules it
/// imports) against `registry`; the first problem is the error, the others follow as notes.
fn check_calls_before_run(
    engine: &Engine,
    ast: &rhai::AST,
    file: &str,
    base: &Path,
    sources: &error::Sources,
    registry: &calls::Registry,
) -> Option<ScriptError> {
    let mut problems = calls::check_calls(ast, file, sources, registry, &mut |import: &str| {
        calls::compile_module(engine, base, import)
    })
    .into_iter();
    let mut first = problems.next()?;
    for p in problems {
        let at = match (p.line, p.column) {
            (Some(l), Some(c)) => format!("{}:{l}:{c}", p.file),
            _ => p.file.clone(),
        };
        first.notes.push(format!("also at {at}: {}", p.message));
    }
    Some(first)
}

/// Runs the script at `script_path` inside `run`. Params reach the script as the constant
/// `params` (and through `param()`); the seed as `seed` (and `seed()`). Before anything runs,
/// calls to unknown functions or with wrong argument counts fail the run (see [`calls`]).
/// Tables still in memory at the end — also after an error or an interrupt — are saved; rows
/// of an unfinished unit of work are dropped first. The run's manifest gets the final status:
/// a failure to save tables or record modules makes the run `failed`, with every error kept;
/// when even the manifest cannot be written, [`RunReport::unrecorded`] says why.
pub fn execute(
    script_path: &Path,
    script_text: &str,
    run: Run,
    params: rhai::Map,
    options: &RunOptions,
) -> Result<RunReport, StoreError> {
    let file = script_path.display().to_string();
    let script_dir = script_dir_of(script_path);
    let sources = Rc::new(RefCell::new(error::Sources::new()));
    sources
        .borrow_mut()
        .insert(file.clone(), script_text.to_string());
    let seed = run.seed();
    let session: SessionRef = Rc::new(RefCell::new(Session::new(
        run,
        params.clone(),
        script_dir.clone(),
        options.interrupt.clone(),
        options.progress,
    )));
    {
        let mut s = session.borrow_mut();
        s.set_progress_lines(options.progress_lines);
        s.live = crate::live::LiveHooks {
            sink: options.live.clone(),
            stop_request: Some(options.stop_request.clone()),
            pace: options.pace,
            interrupt: Some(options.interrupt.clone()),
        };
        if let Some(p) = &options.platform {
            s.devices.select(p.clone());
        }
    }
    // The files the `--platform` file names are recorded (checked on resume) like its own.
    if let Some(p) = &options.platform {
        session.borrow_mut().record_platform(p, false)?;
    }
    let engine = build_engine(&session, options, sources.clone());
    let registry = calls::Registry::from_engine(&engine);

    let outcome = match engine.compile(script_text) {
        Err(e) => Outcome::Failed(error::from_parse(&e, &file, &sources.borrow())),
        Ok(mut ast) => {
            ast.set_source(file.as_str());
            let precheck = check_calls_before_run(
                &engine,
                &ast,
                &file,
                &script_dir,
                &sources.borrow(),
                &registry,
            );
            match precheck {
                Some(err) => Outcome::Failed(err),
                None => {
                    let mut scope = Scope::new();
                    scope.push_constant("params", params);
                    scope.push_constant("seed", seed as i64);
                    match engine.run_ast_with_scope(&mut scope, &ast) {
                        Ok(()) => Outcome::Completed,
                        Err(e) => {
                            let mut sigs = registry.signatures();
                            sigs.extend(ast.iter_functions().map(|f| f.to_string()));
                            let err = error::from_eval(&e, &file, &sources.borrow(), &sigs);
                            if err.kind == ScriptErrorKind::Interrupted {
                                Outcome::Interrupted(err)
                            } else {
                                Outcome::Failed(err)
                            }
                        }
                    }
                }
            }
        }
    };
    drop(engine);
    let outcome = match outcome {
        Outcome::Interrupted(mut e) => {
            e.message = interrupt_message(options.interrupt_signal.load(Ordering::SeqCst));
            Outcome::Interrupted(e)
        }
        o => o,
    };

    let mut session = Rc::try_unwrap(session)
        .unwrap_or_else(|_| panic!("script session still shared after the engine was dropped"))
        .into_inner();
    // Every problem after the script ended is kept (a full disk fails several writes).
    let mut problems = Vec::new();
    if let Err(e) = session.rollback_unit() {
        problems.push(format!(
            "dropping the unfinished unit's rows failed: {}",
            error::chain(&e)
        ));
    }
    if let Err(e) = session.save_dirty() {
        problems.push(format!("saving tables failed: {}", error::chain(&e)));
    }
    let units_run = session.units_run;
    let units_reused = session.units_reused;
    let mut run = session.into_run();
    for (path, text) in sources.borrow().iter() {
        if *path != file {
            if let Err(e) = run.add_module(path, text) {
                problems.push(format!(
                    "recording module {path} failed: {}",
                    error::chain(&e)
                ));
            }
        }
    }
    let outcome = fold_problems(outcome, problems, &file);
    let error = outcome.error().map(|e| ErrorRecord {
        message: e.to_string(),
        file: Some(e.file.clone()),
        line: e.line,
        column: e.column,
    });
    let run_dir = run.dir().to_path_buf();
    let run_id = run.id().to_string();
    let tables = run
        .manifest()
        .tables
        .iter()
        .map(|(n, r)| (n.clone(), r.rows))
        .collect();
    let report = RunReport {
        outcome,
        run_dir,
        run_id,
        tables,
        units_run,
        units_reused,
        unrecorded: None,
    };
    let mut report = report;
    if let Err(e) = run.finish(report.outcome.status(), error) {
        report.unrecorded = Some(error::chain(&e));
    }
    Ok(report)
}

/// Folds the problems found after the script ended into its outcome: any of them makes the run
/// `failed` (an interrupted run whose tables could not be saved did not keep its work).
fn fold_problems(outcome: Outcome, problems: Vec<String>, file: &str) -> Outcome {
    let mut problems = problems.into_iter();
    let Some(first) = problems.next() else {
        return outcome;
    };
    let mut err = match outcome {
        Outcome::Completed => plain_error(first, file),
        Outcome::Failed(mut e) => {
            e.notes.push(format!("then {first}"));
            e
        }
        Outcome::Interrupted(e) => {
            let mut err = plain_error(first, file);
            err.notes
                .push(format!("the run had stopped: {}", e.message));
            err
        }
    };
    err.notes.extend(problems.map(|p| format!("then {p}")));
    Outcome::Failed(err)
}

/// The registry of every native function, for checking scripts without a run: the script
/// modules are registered against a scratch session whose run lives in a temporary folder,
/// removed again.
fn native_registry(limits: &Limits) -> Result<calls::Registry, StoreError> {
    let root = std::env::temp_dir().join(format!("nanompc-check-{}", std::process::id()));
    let run = Run::create(
        &root,
        RunSpec {
            script_path: root.join("check.rhai"),
            script_text: String::new(),
            arguments: vec![],
            params: Default::default(),
            seed: 0,
        },
    );
    let registry = run.map(|run| {
        let session: SessionRef = Rc::new(RefCell::new(Session::new(
            run,
            rhai::Map::new(),
            root.clone(),
            Arc::new(AtomicBool::new(false)),
            false,
        )));
        let options = RunOptions {
            limits: *limits,
            ..RunOptions::default()
        };
        calls::Registry::from_engine(&build_engine(&session, &options, Default::default()))
    });
    let _ = std::fs::remove_dir_all(&root);
    registry
}

/// Compiles a script and every module it imports (relative to its folder) without running
/// anything; returns every syntax error found and every call to an unknown function or with a
/// wrong number of arguments. After a syntax error the offending line is blanked and
/// compilation retried, so several independent errors are reported in one pass.
pub fn check(script_path: &Path, limits: &Limits) -> Result<Vec<ScriptError>, std::io::Error> {
    const MAX_ERRORS_PER_FILE: usize = 20;
    let engine = bare_engine(limits);
    let registry = native_registry(limits).map_err(std::io::Error::other)?;
    let base = script_dir_of(script_path);
    let mut errors = Vec::new();
    let mut queue = vec![(script_path.to_path_buf(), script_path.display().to_string())];
    let mut seen = std::collections::BTreeSet::new();
    let mut first = true;
    while let Some((path, name)) = queue.pop() {
        if !seen.insert(path.clone()) {
            continue;
        }
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if first => return Err(e),
            Err(e) => {
                errors.push(ScriptError {
                    message: format!("cannot read imported module: {e}"),
                    file: name.clone(),
                    line: None,
                    column: None,
                    source_line: None,
                    notes: vec![],
                    kind: ScriptErrorKind::Syntax,
                });
                continue;
            }
        };
        first = false;
        let sources = error::Sources::from([(name.clone(), text.clone())]);
        let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
        let mut last = None;
        for attempt in 0..MAX_ERRORS_PER_FILE {
            match engine.compile(lines.join("\n")) {
                Ok(ast) => {
                    // Calls are checked on the file as written (no line blanked).
                    if attempt == 0 {
                        errors.extend(calls::check_calls(
                            &ast,
                            &name,
                            &sources,
                            &registry,
                            &mut |import: &str| calls::compile_module(&engine, &base, import),
                        ));
                    }
                    break;
                }
                Err(e) => {
                    let err = error::from_parse(&e, &name, &sources);
                    let at = (err.line, err.column);
                    if last == Some(at) {
                        break;
                    }
                    last = Some(at);
                    let line = err.line;
                    errors.push(err);
                    match line {
                        Some(l) if l >= 1 && l <= lines.len() => lines[l - 1].clear(),
                        _ => break,
                    }
                }
            }
        }
        for import in resolver::imports_in(&text) {
            let p = resolver::module_file(&base, &import);
            queue.push((p.clone(), p.display().to_string()));
        }
    }
    Ok(errors)
}
