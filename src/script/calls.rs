//! Static check of a script's function calls against the functions the engine knows: every
//! native function registered by the script modules (with its signature, from Rhai's metadata),
//! Rhai's standard library, the functions the script defines and, through `alias::f(...)`, the
//! public functions of the modules it imports. A call to an unknown name or with a number of
//! arguments no overload takes is reported with file:line:col, the source line, a "did you mean"
//! for a likely typo and the expected signatures — by `nanompc check`, and before a run starts.
//!
//! Invariant: the check never rejects a call that could succeed. Argument *types* are not
//! checked (Rhai is dynamically typed); a name that is also a variable (a function pointer) or a
//! key of an object map (`obj.action()` calls the map's closure) is left to run time, and so is
//! any call through a namespace that is not a resolvable import alias.

use super::error::{did_you_mean, ScriptError, ScriptErrorKind, Sources};
use rhai::{ASTNode, Engine, Expr, FnAccess, FnCallExpr, Stmt, AST};
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// Rhai's keyword functions, handled by the engine itself (any number of arguments).
const KEYWORDS: &[&str] = &[
    "print",
    "debug",
    "type_of",
    "eval",
    "Fn",
    "call",
    "curry",
    "is_shared",
    "is_def_var",
    "is_def_fn",
    "this",
];

/// One overload of a callable function.
#[derive(Debug, Clone, PartialEq)]
struct Overload {
    arity: usize,
    signature: String,
    /// Defined in a script: called as a method, its object is `this`, not an argument.
    script: bool,
}

/// Callable functions by name, with every overload.
#[derive(Debug, Clone, Default)]
pub struct Registry {
    fns: BTreeMap<String, Vec<Overload>>,
}

fn is_identifier(name: &str) -> bool {
    name.starts_with(|c: char| c.is_alphabetic() || c == '_')
        && name.chars().all(|c| c.is_alphanumeric() || c == '_')
}

impl Registry {
    /// Every function registered in `engine`, the standard library included.
    pub fn from_engine(engine: &Engine) -> Registry {
        let mut r = Registry::default();
        let json = engine
            .gen_fn_metadata_to_json(true)
            .expect("function metadata serializes");
        let meta: serde_json::Value = serde_json::from_str(&json).expect("metadata is JSON");
        for f in meta["functions"].as_array().into_iter().flatten() {
            let (Some(name), Some(n)) = (f["name"].as_str(), f["numParams"].as_u64()) else {
                continue;
            };
            let sig = f["signature"].as_str().unwrap_or(name).to_string();
            r.add(name, n as usize, sig, false);
        }
        r
    }

    fn add(&mut self, name: &str, arity: usize, signature: String, script: bool) {
        if is_identifier(name) {
            let o = Overload {
                arity,
                signature,
                script,
            };
            let v = self.fns.entry(name.to_string()).or_default();
            if !v.contains(&o) {
                v.push(o);
            }
        }
    }

    /// Adds the functions defined in `ast` (only the public ones when `public_only`).
    fn add_script_functions(&mut self, ast: &AST, public_only: bool) {
        for f in ast.iter_functions() {
            if public_only && f.access == FnAccess::Private {
                continue;
            }
            self.add(f.name, f.params.len(), f.to_string(), true);
        }
    }

    fn overloads(&self, name: &str) -> &[Overload] {
        self.fns.get(name).map(Vec::as_slice).unwrap_or(&[])
    }

    /// Every known signature, for error messages of failed calls at run time.
    pub fn signatures(&self) -> Vec<String> {
        self.fns
            .values()
            .flatten()
            .map(|o| o.signature.clone())
            .collect()
    }
}

/// Names that may be called without being functions: variables (function pointers) and keys of
/// object maps (closures called as methods).
#[derive(Default)]
struct Values {
    variables: BTreeSet<String>,
    map_keys: BTreeSet<String>,
}

fn values_of(ast: &AST) -> Values {
    let mut v = Values::default();
    for f in ast.iter_functions() {
        v.variables.extend(f.params.iter().map(|p| p.to_string()));
    }
    ast.walk(&mut |path: &[ASTNode]| {
        match path.last() {
            Some(ASTNode::Stmt(Stmt::Var(x, ..))) => {
                v.variables.insert(x.0.name.to_string());
            }
            Some(ASTNode::Stmt(Stmt::For(x, _))) => {
                v.variables.insert(x.0.name.to_string());
                if let Some(counter) = &x.1 {
                    v.variables.insert(counter.name.to_string());
                }
            }
            Some(ASTNode::Stmt(Stmt::TryCatch(x, _))) => {
                if let Expr::Variable(var, ..) = &x.expr {
                    v.variables.insert(var.1.to_string());
                }
            }
            Some(ASTNode::Expr(Expr::Map(x, _))) => {
                v.map_keys
                    .extend(x.0.iter().map(|(k, _)| k.name.to_string()));
            }
            // A map of constants (closures included) is folded into one constant value.
            Some(ASTNode::Expr(Expr::DynamicConstant(d, _))) => {
                constant_map_keys(d, &mut v.map_keys)
            }
            _ => {}
        }
        true
    });
    v
}

/// The keys of a constant object map, nested ones included.
fn constant_map_keys(d: &rhai::Dynamic, keys: &mut BTreeSet<String>) {
    if let Some(map) = d.read_lock::<rhai::Map>() {
        for (k, v) in map.iter() {
            keys.insert(k.to_string());
            constant_map_keys(v, keys);
        }
    }
}

/// One call site found in the AST.
struct Call {
    name: String,
    /// `alias::name(...)`: the namespace path.
    namespace: Vec<String>,
    args: usize,
    operator: bool,
    method: bool,
    pos: rhai::Position,
}

impl Call {
    fn new(x: &FnCallExpr, method: bool, pos: rhai::Position) -> Call {
        Call {
            name: x.name.to_string(),
            namespace: x
                .namespace
                .path
                .iter()
                .map(|i| i.name.to_string())
                .collect(),
            args: x.args.len(),
            operator: x.op_token.is_some(),
            method,
            pos,
        }
    }
}

fn calls_of(ast: &AST) -> Vec<Call> {
    let mut out = Vec::new();
    ast.walk(&mut |path: &[ASTNode]| {
        match path.last() {
            Some(ASTNode::Stmt(Stmt::FnCall(x, pos)))
            | Some(ASTNode::Expr(Expr::FnCall(x, pos))) => out.push(Call::new(x, false, *pos)),
            Some(ASTNode::Expr(Expr::MethodCall(x, pos))) => out.push(Call::new(x, true, *pos)),
            _ => {}
        }
        true
    });
    out
}

/// `import "path" as alias` statements with a literal path.
fn imports_of(ast: &AST) -> Vec<(String, String)> {
    let mut out = Vec::new();
    ast.walk(&mut |path: &[ASTNode]| {
        if let Some(ASTNode::Stmt(Stmt::Import(x, _))) = path.last() {
            if let (Expr::StringConstant(p, _), alias) = (&x.0, &x.1) {
                if !alias.name.is_empty() {
                    out.push((alias.name.to_string(), p.to_string()));
                }
            }
        }
        true
    });
    out
}

fn plural(n: usize) -> &'static str {
    if n == 1 {
        ""
    } else {
        "s"
    }
}

/// Checks every call in `ast` (the text of `file`). `registry` holds the native functions;
/// `module` compiles an imported module (by its import path) for `alias::f(...)` calls.
pub fn check_calls(
    ast: &AST,
    file: &str,
    sources: &Sources,
    registry: &Registry,
    module: &mut dyn FnMut(&str) -> Option<AST>,
) -> Vec<ScriptError> {
    let mut known = registry.clone();
    known.add_script_functions(ast, false);
    let values = values_of(ast);
    let mut namespaces: BTreeMap<String, Registry> = BTreeMap::new();
    for (alias, import) in imports_of(ast) {
        if let Some(m) = module(&import) {
            let mut r = Registry::default();
            r.add_script_functions(&m, true);
            namespaces.insert(alias, r);
        }
    }
    let mut errors = Vec::new();
    for call in calls_of(ast) {
        let (name, method, pos) = (call.name.as_str(), call.method, call.pos);
        if call.operator || !is_identifier(name) || KEYWORDS.contains(&name) {
            continue;
        }
        let (table, shown) = match call.namespace.as_slice() {
            [] => (&known, name.to_string()),
            [alias] => match namespaces.get(alias) {
                Some(r) => (r, format!("{alias}::{name}")),
                None => continue,
            },
            _ => continue,
        };
        if call.namespace.is_empty()
            && (values.variables.contains(name) || (method && values.map_keys.contains(name)))
        {
            continue;
        }
        let given = call.args;
        let overloads = table.overloads(name);
        // A native method gets its object as the first argument; a script function called as a
        // method sees it as `this` instead.
        let fits = |o: &Overload| {
            if method {
                o.arity == given + 1 || (o.script && o.arity == given)
            } else {
                o.arity == given
            }
        };
        if overloads.iter().any(fits) {
            continue;
        }
        let mut notes = Vec::new();
        let message = if overloads.is_empty() {
            let candidates = table.fns.keys().map(String::as_str);
            if let Some(m) = did_you_mean(name, candidates) {
                notes.push(format!("did you mean `{m}`?"));
                for o in table.overloads(m).iter().take(4) {
                    notes.push(format!("expected: {}", o.signature));
                }
            }
            if method {
                format!("unknown method `{shown}` (called as `.{name}(…)`)")
            } else {
                format!("unknown function `{shown}`")
            }
        } else {
            for o in overloads.iter().take(6) {
                notes.push(format!("expected: {}", o.signature));
            }
            let how = if method { "as a method " } else { "" };
            format!(
                "`{shown}` called {how}with {given} argument{}, which no `{shown}` takes",
                plural(given)
            )
        };
        let line = pos.line();
        errors.push(ScriptError {
            message,
            file: file.to_string(),
            line,
            column: pos.position(),
            source_line: line.and_then(|l| {
                sources
                    .get(file)
                    .and_then(|t| t.lines().nth(l.checked_sub(1)?).map(str::to_string))
            }),
            notes,
            kind: ScriptErrorKind::Call,
        });
    }
    errors.sort_by_key(|e| (e.line, e.column));
    errors
}

/// Compiles the module an import names (relative to `base`), for namespace checks.
pub fn compile_module(engine: &Engine, base: &Path, import: &str) -> Option<AST> {
    let path = super::resolver::module_file(base, import);
    let text = std::fs::read_to_string(path).ok()?;
    engine.compile(text).ok()
}
