//! Column names quoted in the docs are the real ones: the paper reproduction runs once (one trial
//! per experiment, SEM feedback) plus every table the scripting reference's examples make, and
//! every column name the docs quote — in column lists, column tables and the Python snippets of
//! docs/analysis.md — must be a column of one of those tables (or an alias the snippet defines).

use nanompc::script::{self, RunOptions};
use nanompc::store::{self, Run, RunSpec};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Words quoted in the docs that look like column names but are not meant as columns here.
/// Each entry says why; keep it short.
const NOT_COLUMNS: &[&str] = &[
    "w",   // docs/velocity_map.md: an example of an invalid axis label
    "x",   // axis labels as values (`x`, `y`)
    "y",   //
    "z",   //
    "png", // file kinds
];

fn run_script(dir: &Path, script: &Path, params: rhai::Map) -> PathBuf {
    let text = std::fs::read_to_string(script).unwrap();
    let run = Run::create(
        dir,
        RunSpec {
            script_path: script.to_path_buf(),
            script_text: text.clone(),
            arguments: vec![],
            params: Default::default(),
            seed: 20240601,
        },
    )
    .unwrap();
    let report = script::execute(script, &text, run, params, &RunOptions::default()).unwrap();
    assert!(
        report.outcome.error().is_none(),
        "{}: {:?}",
        script.display(),
        report.outcome.error().map(|e| e.to_string())
    );
    report.run_dir
}

/// Every column of every table in a run folder (hive partition columns included).
fn columns_of_run(run_dir: &Path, out: &mut BTreeSet<String>) {
    let (manifest, _) = store::open_manifest(run_dir).unwrap();
    for t in manifest.tables.values() {
        for c in t.schema.iter() {
            out.insert(c.name.clone());
        }
        if let Some(p) = &t.partition_by {
            out.insert(p.clone());
        }
    }
}

fn rhai_blocks(text: &str) -> Vec<String> {
    fenced(text, "rhai")
}

fn fenced(text: &str, lang: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut cur: Option<String> = None;
    for line in text.lines() {
        let l = line.trim_start();
        match &mut cur {
            None if l.starts_with("```") && l[3..].trim() == lang => cur = Some(String::new()),
            Some(_) if l.starts_with("```") => out.push(cur.take().unwrap()),
            Some(b) => {
                b.push_str(line);
                b.push('\n');
            }
            None => {}
        }
    }
    out
}

fn is_name(t: &str) -> bool {
    let mut c = t.chars();
    c.next().is_some_and(|c| c.is_ascii_lowercase())
        && t.chars()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_')
}

/// Names in a backticked column list such as `trial, k, t_s, outcome (completed|timeout)`.
fn list_names(span: &str) -> Vec<String> {
    span.split(',')
        .map(|p| p.split('(').next().unwrap().trim())
        .filter(|p| is_name(p))
        .map(str::to_string)
        .collect()
}

/// String literals in `f(...)` calls of a Python block, for the call names given.
fn python_names(block: &str, out: &mut Vec<(String, String)>, aliases: &mut BTreeSet<String>) {
    for (i, _) in block.match_indices(".alias(\"") {
        let rest = &block[i + 8..];
        if let Some(end) = rest.find('"') {
            aliases.insert(rest[..end].to_string());
        }
    }
    let calls = [
        "col(",
        "select(",
        "group_by(",
        "groupby(",
        "sort(",
        "filter(",
    ];
    for call in calls {
        for (i, _) in block.match_indices(call) {
            let rest = &block[i + call.len()..];
            let end = rest.find(')').unwrap_or(rest.len());
            for lit in rest[..end].split('"').skip(1).step_by(2) {
                if is_name(lit) {
                    out.push((lit.to_string(), format!("{call}…)")));
                }
            }
        }
    }
    for (i, _) in block.match_indices("[\"") {
        let rest = &block[i + 2..];
        if let Some(end) = rest.find('"') {
            let lit = &rest[..end];
            let in_agg = block[..i].ends_with(".agg(");
            if is_name(lit) && !in_agg {
                out.push((lit.to_string(), "[\"…\"]".into()));
            }
        }
    }
}

/// Backtick spans of a text with their byte offsets.
fn spans(text: &str) -> Vec<(usize, &str)> {
    let mut out = Vec::new();
    let mut open: Option<usize> = None;
    for (i, c) in text.char_indices() {
        if c == '`' {
            match open.take() {
                None => open = Some(i + 1),
                Some(o) => out.push((o, &text[o..i])),
            }
        }
    }
    out
}

/// Column names quoted in one doc: (name, where).
fn quoted_columns(doc: &str, text: &str, aliases: &mut BTreeSet<String>) -> Vec<(String, String)> {
    let mut out = Vec::new();
    let mut in_code = false;
    let mut column_table: Option<usize> = None; // index of the column-name cell
                                                // Prose paragraphs (joined lines) with the line they start on.
    let mut paragraphs: Vec<(usize, String)> = Vec::new();
    let mut para: Option<(usize, String)> = None;
    for (i, line) in text.lines().enumerate() {
        let at = format!("{doc}:{}", i + 1);
        let is_fence = line.trim_start().starts_with("```");
        if is_fence || in_code || line.trim().is_empty() || line.starts_with('|') {
            paragraphs.extend(para.take());
        }
        if is_fence {
            in_code = !in_code;
            continue;
        }
        if in_code {
            continue;
        }
        // Tables whose header names a column cell: `| column | …` or `| table | columns used |`.
        if line.starts_with('|') {
            let cells: Vec<&str> = line.trim_matches('|').split('|').map(str::trim).collect();
            if let Some(k) = cells
                .iter()
                .position(|c| *c == "column" || *c == "columns used" || *c == "columns")
            {
                column_table = Some(k);
                continue;
            }
            if let Some(k) = column_table {
                if let Some(cell) = cells.get(k) {
                    for (_, span) in spans(cell) {
                        for n in list_names(span) {
                            out.push((n, at.clone()));
                        }
                    }
                }
            }
            continue;
        }
        column_table = None;
        if !line.trim().is_empty() {
            let p = para.get_or_insert((i + 1, String::new()));
            p.1.push(' ');
            p.1.push_str(line.trim());
        }
    }
    paragraphs.extend(para);
    // Prose: the first backticked comma-separated list right after the word "columns".
    for (line, text) in &paragraphs {
        let sp = spans(text);
        for (p, _) in text.match_indices("columns") {
            let inside = sp.iter().any(|&(o, s)| o <= p && p < o + s.len());
            if inside {
                continue;
            }
            if let Some((_, list)) = sp
                .iter()
                .find(|&&(o, s)| o > p && o < p + 40 && s.contains(','))
            {
                for n in list_names(list) {
                    out.push((n, format!("{doc}: paragraph at line {line}")));
                }
            }
        }
    }
    for block in fenced(text, "python") {
        let mut names = Vec::new();
        python_names(&block, &mut names, aliases);
        out.extend(
            names
                .into_iter()
                .map(|(n, w)| (n, format!("{doc}: python {w}"))),
        );
    }
    out
}

#[test]
fn column_names_quoted_in_the_docs_are_real() {
    let d = tempfile::tempdir().unwrap();
    let mut columns = BTreeSet::new();
    // The paper reproduction: sweep, maps, trials, steps, trace, paths, obstacles, localization.
    let mut params = rhai::Map::new();
    params.insert("trials".into(), rhai::Dynamic::from(1_i64));
    // A true-position sweep has the same columns as an SEM one, in a fraction of the time.
    params.insert("sweep_source".into(), rhai::Dynamic::from("truth"));
    let run = run_script(
        &d.path().join("paper"),
        &root().join("scripts/paper/all.rhai"),
        params,
    );
    columns_of_run(&run, &mut columns);
    // Every table the scripting reference's examples make.
    let scripting = std::fs::read_to_string(root().join("docs/scripting.md")).unwrap();
    for (k, code) in rhai_blocks(&scripting).into_iter().enumerate() {
        let dir = d.path().join(format!("ex{k}"));
        std::fs::create_dir_all(&dir).unwrap();
        let script = dir.join("example.rhai");
        std::fs::write(&script, code).unwrap();
        let run = run_script(&dir.join("runs"), &script, rhai::Map::new());
        columns_of_run(&run, &mut columns);
    }
    assert!(columns.contains("t_s") && columns.contains("velocity_um_s"));

    let mut docs: Vec<PathBuf> = std::fs::read_dir(root().join("docs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "md"))
        .collect();
    docs.push(root().join("README.md"));
    docs.push(root().join("data/README.md"));
    docs.sort();
    let mut aliases = BTreeSet::new();
    let mut quoted = Vec::new();
    for p in &docs {
        let text = std::fs::read_to_string(p).unwrap();
        let name = p.strip_prefix(root()).unwrap().display().to_string();
        quoted.extend(quoted_columns(&name, &text, &mut aliases));
    }
    assert!(
        quoted.len() > 50,
        "found only {} quoted columns",
        quoted.len()
    );
    let unknown: Vec<String> = quoted
        .iter()
        .filter(|(n, _)| {
            !columns.contains(n) && !aliases.contains(n) && !NOT_COLUMNS.contains(&n.as_str())
        })
        .map(|(n, w)| format!("{w}: `{n}`"))
        .collect();
    assert!(
        unknown.is_empty(),
        "column names quoted in the docs that no table has:\n{}\n(real columns: {columns:?})",
        unknown.join("\n")
    );
}
