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

/// Every native table's definition (name, typed columns in order).
fn definitions() -> Vec<nanompc::store::TableDef> {
    use nanompc::campaign::{CLEARANCE_TABLE, SCENARIOS_TABLE, SCENARIO_OBSTACLES_TABLE};
    use nanompc::geometry::tables::{OBSTACLES_TABLE, PATHS_TABLE};
    use nanompc::mpc::tables::{STEPS_TABLE, TRACE_TABLE, TRIALS_TABLE};
    use nanompc::plant::TRAJECTORY_TABLE;
    use nanompc::velocity_map::tables::{MAP_COEFFICIENTS_TABLE, MAP_RESIDUALS_TABLE, SWEEP_TABLE};
    use nanompc::vision::tables::{LOCALIZATION_TABLE, TRIAL_LOCALIZATION_TABLE};
    vec![
        STEPS_TABLE,
        TRACE_TABLE,
        TRIALS_TABLE,
        PATHS_TABLE,
        OBSTACLES_TABLE,
        SCENARIOS_TABLE,
        SCENARIO_OBSTACLES_TABLE,
        CLEARANCE_TABLE,
        SWEEP_TABLE,
        MAP_RESIDUALS_TABLE,
        MAP_COEFFICIENTS_TABLE,
        LOCALIZATION_TABLE,
        TRIAL_LOCALIZATION_TABLE,
        TRAJECTORY_TABLE,
    ]
}

/// docs/*.md: (file name, text).
fn doc_files() -> Vec<(String, String)> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("docs");
    let mut files: Vec<(String, String)> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "md"))
        .map(|p| {
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            (name, std::fs::read_to_string(&p).unwrap())
        })
        .collect();
    files.sort();
    files
}

/// The cells of a markdown table row.
fn cells(row: &str) -> Vec<&str> {
    row.trim()
        .trim_matches('|')
        .split('|')
        .map(str::trim)
        .collect()
}

/// The words quoted in backticks in `text`, in order.
fn quoted(text: &str) -> Vec<&str> {
    text.split('`').skip(1).step_by(2).collect()
}

/// The column lists of the native tables in docs/*.md are the tables' definitions (`mpc::tables`,
/// `geometry::tables`, `campaign`, `velocity_map::tables`, `vision::tables`, `plant`), name for
/// name and in order, wherever a doc lists them: a row of a table of tables (`| table | rows |
/// columns |`), "`name` (`a, b, …`)" / "`name` table (`a, b, …`)" in the text, or a
/// "Table `name`" section whose table lists the columns (and their types, when it has a `type`
/// column). Every table is documented at least once. The columns docs/analysis.md says the
/// report reads are columns of their tables.
#[test]
fn the_documented_table_columns_are_their_definitions() {
    use nanompc::store::Dtype;
    let files = doc_files();
    let mut documented = std::collections::HashMap::<&str, usize>::new();
    for def in definitions() {
        let want = def.column_names();
        let n = documented.entry(def.name).or_default();
        for (file, text) in &files {
            let at = |what: &str| format!("table `{}` in docs/{file} ({what})", def.name);
            // A row of a table of tables.
            let mut in_tables = false;
            for line in text.lines() {
                if line.starts_with("| table | rows | columns |") {
                    in_tables = true;
                } else if !line.starts_with('|') {
                    in_tables = false;
                } else if in_tables && line.starts_with(&format!("| `{}` | ", def.name)) {
                    let list = cells(line).last().unwrap().trim_matches('`').to_string();
                    let got: Vec<&str> = list.split(", ").collect();
                    assert_eq!(got, want, "{}", at("table of tables"));
                    *n += 1;
                }
            }
            // "`name` (`a, b`)", "`name` table (`a, b`)", "`name` (one row per trial: `a, b`".
            let flat = text
                .lines()
                .filter(|l| !l.starts_with('#'))
                .map(str::trim)
                .collect::<Vec<_>>()
                .join(" ");
            for lead in ["", "table ", "(one row per trial: "] {
                let start = if lead.starts_with('(') {
                    format!("`{}` {lead}`", def.name)
                } else {
                    format!("`{}` {lead}(`", def.name)
                };
                for (k, _) in flat.match_indices(&start) {
                    let from = k + start.len();
                    let list = &flat[from..from + flat[from..].find('`').unwrap()];
                    let got: Vec<&str> = list.split(", ").map(str::trim).collect();
                    assert_eq!(got, want, "{}", at("list in the text"));
                    *n += 1;
                }
            }
            // A "Table `name`" section: its first table's first column names the columns.
            let heading = format!("Table `{}`", def.name);
            let mut lines = text
                .lines()
                .skip_while(|l| !(l.starts_with('#') && l.contains(&heading)));
            if lines.next().is_some() {
                let rows: Vec<&str> = lines
                    .skip_while(|l| !l.starts_with('|'))
                    .take_while(|l| l.starts_with('|'))
                    .collect();
                let header = cells(rows[0]);
                let got: Vec<&str> = rows[2..].iter().flat_map(|r| quoted(cells(r)[0])).collect();
                assert_eq!(got, want, "{}", at("section"));
                if let Some(t) = header.iter().position(|h| *h == "type") {
                    let types: Vec<&str> = rows[2..].iter().map(|r| cells(r)[t]).collect();
                    let want_types: Vec<&str> = def
                        .columns
                        .iter()
                        .map(|c| match c.dtype {
                            Dtype::F64 => "f64",
                            Dtype::I64 => "i64",
                            Dtype::Bool => "bool",
                            Dtype::Str => "string",
                        })
                        .collect();
                    assert_eq!(types, want_types, "{}", at("section, types"));
                }
                *n += 1;
            }
        }
    }
    let undocumented: Vec<&str> = documented
        .iter()
        .filter(|(_, n)| **n == 0)
        .map(|(t, _)| *t)
        .collect();
    assert!(
        undocumented.is_empty(),
        "no column list in docs/*.md: {undocumented:?}"
    );

    // docs/analysis.md, "Tables read": the columns named for a table are its columns.
    let (_, analysis) = files.iter().find(|(f, _)| f == "analysis.md").unwrap();
    let mut checked = 0;
    for line in analysis
        .lines()
        .skip_while(|l| !l.starts_with("| table | columns used | for |"))
        .take_while(|l| l.starts_with('|'))
    {
        let row = cells(line);
        let Some(def) = definitions()
            .into_iter()
            .find(|d| row[0].starts_with(&format!("`{}`", d.name)))
        else {
            continue;
        };
        for word in row[1].split(|c: char| !(c.is_ascii_alphanumeric() || c == '_')) {
            if word.contains('_') || def.column(word).is_some() {
                assert!(
                    def.column(word).is_some(),
                    "docs/analysis.md: `{word}` is not a column of `{}`",
                    def.name
                );
                checked += 1;
            }
        }
    }
    assert!(
        checked > 40,
        "{checked} columns checked in docs/analysis.md"
    );
}
