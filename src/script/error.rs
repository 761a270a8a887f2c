//! Script errors as a user should see them: file, line and column, the source line with a caret,
//! and what was expected. Errors raised inside imported modules or script functions name the
//! file the failing line is in.

use rhai::{EvalAltResult, ParseError, Position};
use std::collections::BTreeMap;
use std::fmt;

/// A located script error, ready to print.
#[derive(Debug, Clone, PartialEq)]
pub struct ScriptError {
    pub message: String,
    /// File the error is in (the script, or an imported module's file).
    pub file: String,
    pub line: Option<usize>,
    pub column: Option<usize>,
    /// The offending source line, when known.
    pub source_line: Option<String>,
    /// Extra lines: call chain, expected signatures, hints.
    pub notes: Vec<String>,
    pub kind: ScriptErrorKind,
}

/// What ended a script, for status and exit codes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScriptErrorKind {
    Syntax,
    Runtime,
    /// Ctrl-C or an abort request.
    Interrupted,
    /// An engine limit (operations, call depth, sizes).
    Limit,
    /// A call to an unknown function, or with a number of arguments no overload takes (found
    /// before running, see [`calls`](super::calls)).
    Call,
}

impl fmt::Display for ScriptError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "error: {}", self.message)?;
        match (self.line, self.column) {
            (Some(l), Some(c)) => writeln!(f, "  --> {}:{l}:{c}", self.file)?,
            (Some(l), None) => writeln!(f, "  --> {}:{l}", self.file)?,
            _ => writeln!(f, "  --> {}", self.file)?,
        }
        if let (Some(src), Some(line)) = (&self.source_line, self.line) {
            let num = line.to_string();
            let pad = " ".repeat(num.len());
            writeln!(f, "{pad} |")?;
            writeln!(f, "{num} | {src}")?;
            if let Some(col) = self.column {
                // Keep tabs so the caret lines up under the same characters.
                let lead: String = src
                    .chars()
                    .take(col.saturating_sub(1))
                    .map(|c| if c == '\t' { '\t' } else { ' ' })
                    .collect();
                writeln!(f, "{pad} | {lead}^")?;
            }
        }
        for n in &self.notes {
            writeln!(f, "  = {n}")?;
        }
        Ok(())
    }
}

impl std::error::Error for ScriptError {}

/// An error and its source chain on one line, each cause once. A cause whose text the message
/// already contains (a thiserror `"{path}: {source}"` message that also marks `#[source]`) is
/// not repeated, so an OS error appears once, not as "No space left … : No space left …".
pub fn chain(err: &(dyn std::error::Error + 'static)) -> String {
    let mut out = err.to_string();
    let mut cause = err.source();
    while let Some(c) = cause {
        let text = c.to_string();
        if !out.contains(&text) {
            out.push_str(": ");
            out.push_str(&text);
        }
        cause = c.source();
    }
    out
}

/// The known name closest to `name` (a typo: few edits for its length), if any.
pub fn did_you_mean<'a>(name: &str, known: impl IntoIterator<Item = &'a str>) -> Option<&'a str> {
    let budget = (name.chars().count() / 3).clamp(1, 3);
    known
        .into_iter()
        .filter(|k| *k != name)
        .map(|k| (strsim::damerau_levenshtein(name, k), k))
        .filter(|(d, _)| *d <= budget)
        .min()
        .map(|(_, k)| k)
}

/// The function name of a signature such as `path(spec: map) -> Path` or of Rhai's
/// `pathh (map)`.
pub fn signature_name(sig: &str) -> &str {
    sig.split([' ', '(']).next().unwrap_or(sig)
}

/// What an interrupted script says before the engine names the signal.
pub const INTERRUPTED_MESSAGE: &str =
    "interrupted: the run stopped at the next safe point; completed tables are saved";

/// Source texts by file name, to quote the failing line.
pub type Sources = BTreeMap<String, String>;

fn line_of(sources: &Sources, file: &str, line: Option<usize>) -> Option<String> {
    let text = sources.get(file)?;
    let l = line?;
    text.lines().nth(l.checked_sub(1)?).map(|s| s.to_string())
}

fn located(
    message: String,
    file: &str,
    pos: Position,
    sources: &Sources,
    kind: ScriptErrorKind,
) -> ScriptError {
    let line = pos.line();
    ScriptError {
        message,
        file: file.to_string(),
        line,
        column: pos.position(),
        source_line: line_of(sources, file, line),
        notes: Vec::new(),
        kind,
    }
}

/// A compile (syntax) error of `file`.
pub fn from_parse(err: &ParseError, file: &str, sources: &Sources) -> ScriptError {
    let ParseError(ty, pos) = err;
    located(
        format!("syntax error: {ty}"),
        file,
        *pos,
        sources,
        ScriptErrorKind::Syntax,
    )
}

/// Turns a Rhai evaluation error into a located error. `file` is the main script; `signatures`
/// lists registered function signatures, used to say what a mistyped call expected.
pub fn from_eval(
    err: &EvalAltResult,
    file: &str,
    sources: &Sources,
    signatures: &[String],
) -> ScriptError {
    let mut notes = Vec::new();
    let mut file = file.to_string();
    let mut e = err;
    // Unwrap module and function-call layers down to the real error, remembering the chain.
    loop {
        match e {
            EvalAltResult::ErrorInModule(module, inner, pos) => {
                let resolved = sources
                    .keys()
                    .find(|k| module_matches(k, module))
                    .cloned()
                    .unwrap_or_else(|| module.clone());
                notes.push(format!(
                    "in module `{module}` imported at {file}:{}",
                    pos.line().unwrap_or(0)
                ));
                file = resolved;
                e = inner;
            }
            EvalAltResult::ErrorInFunctionCall(name, source, inner, pos) => {
                notes.push(format!(
                    "in call to `{name}` at {file}:{}",
                    pos.line().unwrap_or(0)
                ));
                if !source.is_empty() {
                    if let Some(k) = sources.keys().find(|k| module_matches(k, source)) {
                        file = k.clone();
                    }
                }
                e = inner;
            }
            _ => break,
        }
    }
    let pos = e.position();
    let mut hints = Vec::new();
    let (message, kind) = match e {
        EvalAltResult::ErrorParsing(ty, _) => {
            (format!("syntax error: {ty}"), ScriptErrorKind::Syntax)
        }
        EvalAltResult::ErrorTerminated(..) => (
            INTERRUPTED_MESSAGE.to_string(),
            ScriptErrorKind::Interrupted,
        ),
        EvalAltResult::ErrorTooManyOperations(_) => (
            "the script exceeded its operation limit (a runaway loop?); raise it with --max-ops"
                .to_string(),
            ScriptErrorKind::Limit,
        ),
        EvalAltResult::ErrorStackOverflow(_) => (
            "call depth limit exceeded (runaway recursion?); raise it with --max-call-depth"
                .to_string(),
            ScriptErrorKind::Limit,
        ),
        EvalAltResult::ErrorDataTooLarge(what, _) => (
            format!("{what} exceeds the engine's size limit"),
            ScriptErrorKind::Limit,
        ),
        EvalAltResult::ErrorFunctionNotFound(sig, _) => {
            let name = signature_name(sig).to_string();
            let candidates: Vec<&String> = signatures
                .iter()
                .filter(|s| {
                    s.strip_prefix(name.as_str())
                        .is_some_and(|rest| rest.starts_with('('))
                })
                .collect();
            if candidates.is_empty() {
                if let Some(m) = did_you_mean(&name, signatures.iter().map(|s| signature_name(s))) {
                    hints.push(format!("did you mean `{m}`?"));
                    for c in signatures.iter().filter(|s| signature_name(s) == m).take(4) {
                        hints.push(format!("expected: {c}"));
                    }
                }
                (
                    format!("unknown function `{sig}`"),
                    ScriptErrorKind::Runtime,
                )
            } else {
                for c in &candidates {
                    hints.push(format!("expected: {c}"));
                }
                (
                    format!("no `{name}` takes these argument types: `{sig}`"),
                    ScriptErrorKind::Runtime,
                )
            }
        }
        EvalAltResult::ErrorRuntime(v, _) => (
            v.clone()
                .into_immutable_string()
                .map(|s| s.to_string())
                .unwrap_or_else(|_| v.to_string()),
            ScriptErrorKind::Runtime,
        ),
        other => (strip_position(&other.to_string()), ScriptErrorKind::Runtime),
    };
    let mut out = located(message, &file, pos, sources, kind);
    notes.reverse();
    out.notes.extend(notes);
    out.notes.extend(hints);
    out
}

fn module_matches(file: &str, module: &str) -> bool {
    let m = module.trim_end_matches(".rhai");
    file == module || file.trim_end_matches(".rhai").ends_with(m)
}

/// Rhai's own messages end with " (line L, position C)"; we print positions ourselves.
fn strip_position(s: &str) -> String {
    match s.rfind(" (line ") {
        Some(i) if s.ends_with(')') => s[..i].to_string(),
        _ => s.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    #[error("{path}: {source}")]
    struct Io {
        path: String,
        #[source]
        source: std::io::Error,
    }

    #[derive(Debug, thiserror::Error)]
    #[error("saving tables failed")]
    struct Outer(#[source] Io);

    #[test]
    fn chain_names_each_cause_once_and_typos_get_a_suggestion() {
        let e = Outer(Io {
            path: "a.parquet".into(),
            source: std::io::Error::from_raw_os_error(28),
        });
        assert_eq!(
            chain(&e),
            "saving tables failed: a.parquet: No space left on device (os error 28)"
        );
        assert_eq!(did_you_mean("pathh", ["path", "trial"]), Some("path"));
        assert_eq!(did_you_mean("zzz", ["path"]), None);
        assert_eq!(signature_name("path(spec: map) -> Path"), "path");
        assert_eq!(signature_name("pathh (map)"), "pathh");
    }

    #[test]
    fn caret_under_column() {
        let e = ScriptError {
            message: "boom".into(),
            file: "a.rhai".into(),
            line: Some(2),
            column: Some(5),
            source_line: Some("let x = 1;".into()),
            notes: vec!["expected: f(x: f64)".into()],
            kind: ScriptErrorKind::Runtime,
        };
        let text = e.to_string();
        assert_eq!(
            text,
            "error: boom\n  --> a.rhai:2:5\n  |\n2 | let x = 1;\n  |     ^\n  = expected: f(x: f64)\n"
        );
    }
}
