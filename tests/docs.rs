//! docs/scripting.md is executable: every ```rhai block runs through the engine, and every native
//! function the engine registers must be documented there.

use nanompc::script::{self, RunOptions, Session};
use nanompc::store::{Run, RunSpec};
use std::cell::RefCell;
use std::path::{Path, PathBuf};
use std::rc::Rc;

fn doc() -> String {
    std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/scripting.md"))
        .unwrap()
}

fn rhai_blocks(text: &str) -> Vec<(usize, String)> {
    let mut out = Vec::new();
    let mut current: Option<(usize, String)> = None;
    for (i, line) in text.lines().enumerate() {
        match (&mut current, line.trim_start()) {
            (None, l) if l.starts_with("```rhai") => current = Some((i + 1, String::new())),
            (Some(_), l) if l.starts_with("```") => out.push(current.take().unwrap()),
            (Some((_, body)), _) => {
                body.push_str(line);
                body.push('\n');
            }
            _ => {}
        }
    }
    out
}

fn new_run(dir: &Path, text: &str) -> Run {
    Run::create(
        dir,
        RunSpec {
            script_path: PathBuf::from("docs/scripting.md"),
            script_text: text.to_string(),
            arguments: vec![],
            params: Default::default(),
            seed: 1,
        },
    )
    .unwrap()
}

#[test]
fn every_example_in_the_scripting_reference_runs() {
    let text = doc();
    let blocks = rhai_blocks(&text);
    assert!(blocks.len() >= 10, "found only {} examples", blocks.len());
    for (line, code) in blocks {
        let d = tempfile::tempdir().unwrap();
        let script = d.path().join("example.rhai");
        std::fs::write(&script, &code).unwrap();
        let run = new_run(&d.path().join("runs"), &code);
        let report = script::execute(
            &script,
            &code,
            run,
            rhai::Map::new(),
            &RunOptions::default(),
        )
        .unwrap();
        assert!(
            report.outcome == script::Outcome::Completed,
            "docs/scripting.md example at line {line} failed:\n{}\n{code}",
            report.outcome.error().unwrap()
        );
    }
}

#[test]
fn every_registered_function_is_documented() {
    let text = doc();
    let d = tempfile::tempdir().unwrap();
    let run = new_run(d.path(), "");
    let session = Rc::new(RefCell::new(Session::new(
        run,
        rhai::Map::new(),
        d.path().to_path_buf(),
        Default::default(),
        false,
    )));
    let engine = script::build_engine(&session, &RunOptions::default(), Default::default());
    let mut missing = Vec::new();
    for sig in script::signatures(&engine) {
        let name = sig.split('(').next().unwrap();
        let (name, pattern) = match name.strip_prefix("get$") {
            Some(prop) => (prop, format!(".{prop}`")),
            None => (name, format!("{name}(")),
        };
        if ["to_string", "to_debug"].contains(&name) {
            continue; // Rhai's print hooks: documented as print(frame).
        }
        if !text.contains(&pattern) {
            missing.push(sig.clone());
        }
    }
    assert!(
        missing.is_empty(),
        "undocumented in docs/scripting.md: {missing:#?}"
    );
}

/// The column lists of the native tables in the scripting reference are the tables'
/// definitions (`mpc::tables`, `geometry::tables`, `script::campaign`), name for name and in
/// order: a row of the trials' table of tables, or "`name` (`a, b, …`)" in the campaign text.
#[test]
fn the_documented_table_columns_are_their_definitions() {
    use nanompc::geometry::tables::{OBSTACLES_TABLE, PATHS_TABLE};
    use nanompc::mpc::tables::{STEPS_TABLE, TRACE_TABLE, TRIALS_TABLE};
    use nanompc::script::campaign::{CLEARANCE_TABLE, SCENARIO_OBSTACLES_TABLE};
    let text = doc();
    for def in [
        STEPS_TABLE,
        TRACE_TABLE,
        TRIALS_TABLE,
        PATHS_TABLE,
        OBSTACLES_TABLE,
    ] {
        let prefix = format!("| `{}` | ", def.name);
        let row = text
            .lines()
            .skip_while(|l| !l.starts_with("| table | rows | columns |"))
            .take_while(|l| l.starts_with('|'))
            .find(|l| l.starts_with(&prefix))
            .unwrap_or_else(|| panic!("no row for `{}` in docs/scripting.md", def.name));
        let cell = row.trim_end_matches('|').rsplit('|').next().unwrap().trim();
        let documented: Vec<&str> = cell.trim_matches('`').split(", ").collect();
        assert_eq!(documented, def.column_names(), "table `{}`", def.name);
    }
    let flat = text.replace('\n', " ");
    for def in [SCENARIO_OBSTACLES_TABLE, CLEARANCE_TABLE] {
        let start = format!("`{}` (`", def.name);
        let at = flat
            .find(&start)
            .unwrap_or_else(|| panic!("no column list of `{}` in docs/scripting.md", def.name))
            + start.len();
        let list = &flat[at..at + flat[at..].find('`').unwrap()];
        let documented: Vec<&str> = list.split(", ").map(str::trim).collect();
        assert_eq!(documented, def.column_names(), "table `{}`", def.name);
    }
}
