//! `import "lib/name"` resolution relative to the main script's folder. Every imported file's
//! text is recorded (for error messages and for the run manifest), and modules are cached per
//! run so that a module imported twice is evaluated once.

use super::error::Sources;
use rhai::{Engine, EvalAltResult, Module, Position, Scope, Shared};
use std::cell::RefCell;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::rc::Rc;

pub struct ScriptDirResolver {
    base: PathBuf,
    sources: Rc<RefCell<Sources>>,
    cache: RefCell<HashMap<PathBuf, Shared<Module>>>,
}

impl ScriptDirResolver {
    pub fn new(base: PathBuf, sources: Rc<RefCell<Sources>>) -> Self {
        ScriptDirResolver {
            base,
            sources,
            cache: RefCell::new(HashMap::new()),
        }
    }
}

/// The file an import path names: relative to `base`, `.rhai` added when there is no extension.
pub fn module_file(base: &Path, import: &str) -> PathBuf {
    let mut p = if Path::new(import).is_absolute() {
        PathBuf::from(import)
    } else {
        base.join(import)
    };
    if p.extension().is_none() {
        p.set_extension("rhai");
    }
    p
}

/// The string-literal paths of `import "..."` statements in a source text (for `check`).
pub fn imports_in(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    for line in text.lines() {
        let code = line.split("//").next().unwrap_or("");
        let mut rest = code;
        while let Some(i) = rest.find("import") {
            let before_ok = i == 0
                || !rest[..i]
                    .chars()
                    .next_back()
                    .is_some_and(|c| c.is_alphanumeric() || c == '_');
            let after = rest[i + 6..].trim_start();
            if before_ok && after.starts_with('"') {
                if let Some(end) = after[1..].find('"') {
                    out.push(after[1..1 + end].to_string());
                }
            }
            rest = &rest[i + 6..];
        }
    }
    out
}

impl rhai::ModuleResolver for ScriptDirResolver {
    fn resolve(
        &self,
        engine: &Engine,
        _source: Option<&str>,
        path: &str,
        pos: Position,
    ) -> Result<Shared<Module>, Box<EvalAltResult>> {
        let file = module_file(&self.base, path);
        if let Some(m) = self.cache.borrow().get(&file) {
            return Ok(m.clone());
        }
        let name = file.display().to_string();
        let text = std::fs::read_to_string(&file).map_err(|e| {
            Box::new(EvalAltResult::ErrorModuleNotFound(
                format!("{path} ({name}: {e})"),
                pos,
            ))
        })?;
        self.sources.borrow_mut().insert(name.clone(), text.clone());
        let mut ast = engine.compile(&text).map_err(|e| {
            Box::new(EvalAltResult::ErrorInModule(
                name.clone(),
                Box::new(EvalAltResult::ErrorParsing(*e.0, e.1)),
                pos,
            ))
        })?;
        ast.set_source(name.as_str());
        let module = Module::eval_ast_as_new(Scope::new(), &ast, engine)
            .map_err(|e| Box::new(EvalAltResult::ErrorInModule(name.clone(), e, pos)))?;
        let module: Shared<Module> = module.into();
        self.cache.borrow_mut().insert(file, module.clone());
        Ok(module)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_imports() {
        let t = "import \"lib/a\" as a;\n// import \"no\"\nlet x = 1; import \"b.rhai\" as b;";
        assert_eq!(imports_in(t), vec!["lib/a", "b.rhai"]);
        assert_eq!(
            module_file(Path::new("s"), "lib/a"),
            PathBuf::from("s/lib/a.rhai")
        );
    }
}
