//! Script access to the run's platform: `platform(path)` selects a platform file (its
//! `[stage]` and `[microscope]`) for the rest of the script, `platform()` describes the current
//! one. Without either, and without `--platform`, the embedded simulated platform is used.
//!
//! Invariant: selecting a platform stops and closes a physical stage opened for the previous
//! one; `stage()`, `sweep()` and `trial()` read the platform at the call.

use super::args::{lib_err, RhaiResult};
use super::session::SessionRef;
use super::ScriptModule;
use crate::device::Platform;
use rhai::{Engine, Map};
use std::rc::Rc;

fn describe(p: &Platform) -> Map {
    let mut m = Map::new();
    m.insert("name".into(), p.name.clone().into());
    m.insert(
        "path".into(),
        p.path
            .as_ref()
            .map(|p| p.display().to_string())
            .unwrap_or_default()
            .into(),
    );
    m.insert("stage".into(), p.stage_driver().into());
    m.insert("microscope".into(), p.microscope.source().into());
    m.insert("realtime".into(), p.realtime.into());
    m
}

pub struct PlatformModule;

impl ScriptModule for PlatformModule {
    fn name(&self) -> &'static str {
        "platform"
    }

    fn register(&self, engine: &mut Engine, session: &SessionRef) {
        let s = Rc::downgrade(session);
        reg!(
            engine,
            "platform",
            ["path: string", "map"],
            move |path: &str| -> RhaiResult<Map> {
                let sess = s.upgrade().expect("session");
                // Relative to the script's folder, else to the current directory.
                let mut file = sess.borrow().resolve_path(path);
                if !file.exists() && std::path::Path::new(path).exists() {
                    file = path.into();
                }
                let p = Platform::from_file(&file).map_err(lib_err("platform"))?;
                sess.borrow_mut()
                    .record_platform(&p, true)
                    .map_err(lib_err("platform"))?;
                let out = describe(&p);
                tracing::info!(platform = %p.name, file = %file.display(), "platform selected");
                sess.borrow_mut().devices.select(p);
                Ok(out)
            }
        );
        let s = Rc::downgrade(session);
        reg!(engine, "platform", ["map"], move || -> Map {
            let sess = s.upgrade().expect("session");
            let p = sess.borrow().devices.platform();
            describe(&p)
        });
    }
}
