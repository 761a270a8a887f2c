//! Platform files (`characterization/platforms/*.toml` with a `[stage]` table): which devices a
//! run uses. `[stage]` names the driver — `"sim"` (today's physics stage or an ideal stage that
//! moves by a velocity map) or `"smaract-mcs"` (SmarAct MCS over TCP); `[microscope]` names the
//! frame source — `"sim"` (the simulated SEM), `"replay"` (recorded frames), `"folder"` or
//! `"capture"` (live sources).
//!
//! Invariants: without a platform file the embedded simulated platform is used (default physics
//! parameters, simulated SEM); only simulated stages are cloneable (per-unit copies, parallel
//! units) and only they have ground truth; a physical stage is opened once per run
//! ([`Devices`]) and stopped on every exit path (drop included).

use super::{DeviceError, Positioner, SimStage};
use crate::axis::VelocityModel;
use crate::plant::{self, IdealStage, PhysicsStage, PlantError, PlatformParams};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Errors reading a platform file or opening its devices.
#[derive(Debug, thiserror::Error)]
pub enum PlatformError {
    #[error("platform file {path}: {reason}")]
    File { path: String, reason: String },
    #[error("platform file {path}: [{section}] {key}: {reason}")]
    Setting {
        path: String,
        section: &'static str,
        key: String,
        reason: String,
    },
    #[error(transparent)]
    Device(#[from] DeviceError),
}

/// How to build a simulated stage: units build their own copies from this, seeded per unit.
#[derive(Clone)]
pub enum SimSpec {
    Physics(Arc<PlatformParams>),
    Ideal {
        model: Arc<dyn VelocityModel>,
        max_frequency_hz: f64,
    },
}

impl SimSpec {
    /// The embedded simulated platform's stage.
    pub fn default_physics() -> SimSpec {
        SimSpec::Physics(Arc::new(PlatformParams::default_platform()))
    }

    /// A new simulation model at the origin, time 0, with its own seed.
    pub fn build(&self, seed: u64) -> Result<Box<dyn plant::Stage + Send>, PlantError> {
        Ok(match self {
            SimSpec::Physics(p) => Box::new(PhysicsStage::new((**p).clone(), seed)?),
            SimSpec::Ideal {
                model,
                max_frequency_hz,
            } => Box::new(IdealStage::new(model.clone(), *max_frequency_hz)?),
        })
    }

    /// A new simulated stage as a device (positioner + truth handle), seeded by `seed`.
    pub fn device(&self, seed: u64) -> Result<SimStage, PlantError> {
        Ok(SimStage::new(self.build(seed)?))
    }
}

/// The `[stage]` table.
#[derive(Clone)]
pub enum StageConfig {
    /// A simulation (cloneable, with ground truth).
    Sim(SimSpec),
    /// SmarAct MCS over TCP; the table is the driver's configuration.
    SmaractMcs(toml::Table),
}

/// The `[microscope]` table.
#[derive(Debug, Clone, PartialEq)]
pub enum MicroscopeConfig {
    /// The simulated SEM drawing the probe at the true position (needs a simulated stage).
    Sim { scan_mode: u8 },
    /// Recorded (`replay`) or live (`folder`, `capture`) frames, built by the frame-source
    /// driver from the table.
    Live {
        source: String,
        table: toml::Table,
        base_dir: PathBuf,
    },
}

impl MicroscopeConfig {
    pub fn source(&self) -> &str {
        match self {
            MicroscopeConfig::Sim { .. } => "sim",
            MicroscopeConfig::Live { source, .. } => source,
        }
    }
}

/// A platform: the devices of a run.
#[derive(Clone)]
pub struct Platform {
    pub name: String,
    /// The file it was read from (`None`: the embedded simulated platform).
    pub path: Option<PathBuf>,
    pub stage: StageConfig,
    pub microscope: MicroscopeConfig,
    /// Pace simulations to the wall clock (`realtime = true` at the top level).
    pub realtime: bool,
    /// The files the platform file names, resolved against its folder, each with the setting
    /// that names it (`[stage] parameters`, `[stage] map`, `[microscope] template`, a capture's
    /// `[microscope] path` when it is a file): a run records them with their SHA-256.
    pub files: Vec<(String, PathBuf)>,
}

impl std::fmt::Debug for Platform {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Platform")
            .field("name", &self.name)
            .field("path", &self.path)
            .field("stage", &self.stage_driver())
            .field("microscope", &self.microscope)
            .field("realtime", &self.realtime)
            .finish()
    }
}

impl Platform {
    /// The embedded simulated platform (the default of every run).
    pub fn embedded() -> Platform {
        Platform {
            name: "embedded-sim".into(),
            path: None,
            stage: StageConfig::Sim(SimSpec::default_physics()),
            microscope: MicroscopeConfig::Sim { scan_mode: 1 },
            realtime: false,
            files: Vec::new(),
        }
    }

    /// Where the platform comes from, for messages.
    pub fn describe(&self) -> String {
        match &self.path {
            Some(p) => format!("platform `{}` ({})", self.name, p.display()),
            None => "the embedded simulated platform".into(),
        }
    }

    /// The stage's driver name (`sim`, `smaract-mcs`).
    pub fn stage_driver(&self) -> &'static str {
        match self.stage {
            StageConfig::Sim(_) => "sim",
            StageConfig::SmaractMcs(_) => "smaract-mcs",
        }
    }

    /// The simulated stage, if the platform's stage is a simulation (then it has ground truth and
    /// units run on per-unit copies).
    pub fn sim_stage(&self) -> Option<&SimSpec> {
        match &self.stage {
            StageConfig::Sim(s) => Some(s),
            StageConfig::SmaractMcs(_) => None,
        }
    }

    /// The scan mode of the platform's simulated SEM (`[microscope] source = "sim"`,
    /// `scan_mode`): the default of a unit's simulated SEM when the script gives none. `None`
    /// for a recorded or live microscope.
    pub fn sim_scan_mode(&self) -> Option<u8> {
        match self.microscope {
            MicroscopeConfig::Sim { scan_mode } => Some(scan_mode),
            MicroscopeConfig::Live { .. } => None,
        }
    }

    /// Checks that the platform's microscope can watch its simulated stage, for a unit that
    /// images that stage (`sensor: "sem"`, `source: "sem"`): a `replay`, `folder` or `capture`
    /// microscope shows other frames than the simulation's, so it is refused (naming the file,
    /// the key and the allowed value) instead of being silently replaced by the simulated SEM.
    pub fn check_sim_microscope(&self) -> Result<(), PlatformError> {
        match &self.microscope {
            MicroscopeConfig::Sim { .. } => Ok(()),
            MicroscopeConfig::Live { source, .. } => Err(PlatformError::Setting {
                path: match &self.path {
                    Some(p) => p.display().to_string(),
                    None => self.describe(),
                },
                section: "microscope",
                key: "source".into(),
                reason: format!(
                    "`{source}` cannot image the simulated stage ([stage] driver = \"sim\"): \
                     with a simulated stage the allowed value is \"sim\" (the simulated SEM); \
                     replay, folder and capture need a physical stage (driver = \"smaract-mcs\")"
                ),
            }),
        }
    }

    /// Reads a platform file.
    pub fn from_file(path: &Path) -> Result<Platform, PlatformError> {
        let text = std::fs::read_to_string(path).map_err(|e| PlatformError::File {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        Platform::from_toml_str(&text, path)
    }

    /// Parses a platform file's text; relative paths in it resolve against `path`'s folder.
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Platform, PlatformError> {
        let shown = path.display().to_string();
        let base = path.parent().unwrap_or(Path::new(".")).to_path_buf();
        let file_err = |reason: String| PlatformError::File {
            path: shown.clone(),
            reason,
        };
        let root: toml::Table = toml::from_str(text).map_err(|e| file_err(e.to_string()))?;
        for k in root.keys() {
            if !["name", "realtime", "stage", "microscope"].contains(&k.as_str()) {
                return Err(file_err(format!(
                    "unknown top-level key `{k}` (known: name, realtime, [stage], [microscope])"
                )));
            }
        }
        let name = match root.get("name") {
            Some(v) => v
                .as_str()
                .ok_or_else(|| file_err("`name` must be a string".into()))?
                .to_string(),
            None => path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default(),
        };
        let realtime = match root.get("realtime") {
            Some(v) => v
                .as_bool()
                .ok_or_else(|| file_err("`realtime` must be true or false".into()))?,
            None => false,
        };
        let Some(stage) = root.get("stage").and_then(|v| v.as_table()) else {
            return Err(file_err(
                "no [stage] table: a platform file names its stage driver (`[stage] driver = \
                 \"sim\"` or \"smaract-mcs\"); a file of physics parameters is used as \
                 `parameters = \"...\"` inside [stage]"
                    .into(),
            ));
        };
        let stage = parse_stage(stage, &shown, &base)?;
        let microscope = match root.get("microscope") {
            None => MicroscopeConfig::Sim { scan_mode: 1 },
            Some(v) => {
                let t = v
                    .as_table()
                    .ok_or_else(|| file_err("[microscope] must be a table".into()))?;
                parse_microscope(t, &shown, &base)?
            }
        };
        let files = named_files(&root, &base);
        Ok(Platform {
            name,
            path: Some(path.to_path_buf()),
            stage,
            microscope,
            realtime,
            files,
        })
    }

    /// Opens the platform's physical stage (once per run). A simulated stage is not opened here:
    /// units build their own copies from [`Platform::sim_stage`].
    pub fn open_stage(&self) -> Result<Box<dyn Positioner>, PlatformError> {
        match &self.stage {
            StageConfig::Sim(_) => Err(PlatformError::File {
                path: self.describe(),
                reason: "a simulated stage is built per unit, not opened".into(),
            }),
            StageConfig::SmaractMcs(table) => {
                let cfg =
                    crate::instrument::SmaractConfig::from_toml_table(table).map_err(|e| {
                        PlatformError::File {
                            path: self.describe(),
                            reason: e.to_string(),
                        }
                    })?;
                Ok(Box::new(crate::instrument::SmaractStage::connect(cfg)?))
            }
        }
    }
}

/// The files a (parsed, valid) platform file names, resolved against `base`: `[stage]
/// parameters` and `map`, `[microscope] template`, and `[microscope] path` when it is a file (a
/// capture's video; the frame folders of `replay` and `folder` are not files).
fn named_files(root: &toml::Table, base: &Path) -> Vec<(String, PathBuf)> {
    let mut out = Vec::new();
    for (section, keys) in [
        ("stage", &["parameters", "map"][..]),
        ("microscope", &["template", "path"][..]),
    ] {
        let Some(t) = root.get(section).and_then(|v| v.as_table()) else {
            continue;
        };
        for key in keys {
            if let Some(p) = t.get(*key).and_then(|v| v.as_str()) {
                let file = base.join(p);
                if file.is_file() {
                    out.push((format!("[{section}] {key}"), file));
                }
            }
        }
    }
    out
}

fn setting(path: &str, section: &'static str, key: &str, reason: String) -> PlatformError {
    PlatformError::Setting {
        path: path.to_string(),
        section,
        key: key.to_string(),
        reason,
    }
}

fn check_keys(
    t: &toml::Table,
    known: &[&str],
    path: &str,
    section: &'static str,
) -> Result<(), PlatformError> {
    match t.keys().find(|k| !known.contains(&k.as_str())) {
        Some(k) => Err(setting(
            path,
            section,
            k,
            format!("unknown key (known: {})", known.join(", ")),
        )),
        None => Ok(()),
    }
}

fn text<'a>(
    t: &'a toml::Table,
    key: &str,
    path: &str,
    section: &'static str,
) -> Result<Option<&'a str>, PlatformError> {
    match t.get(key) {
        None => Ok(None),
        Some(v) => v
            .as_str()
            .map(Some)
            .ok_or_else(|| setting(path, section, key, "must be a string".into())),
    }
}

fn number(
    t: &toml::Table,
    key: &str,
    path: &str,
    section: &'static str,
) -> Result<Option<f64>, PlatformError> {
    match t.get(key) {
        None => Ok(None),
        Some(toml::Value::Float(x)) => Ok(Some(*x)),
        Some(toml::Value::Integer(i)) => Ok(Some(*i as f64)),
        Some(_) => Err(setting(path, section, key, "must be a number".into())),
    }
}

fn parse_stage(t: &toml::Table, path: &str, base: &Path) -> Result<StageConfig, PlatformError> {
    const S: &str = "stage";
    let driver = text(t, "driver", path, S)?.ok_or_else(|| {
        setting(
            path,
            S,
            "driver",
            "required: \"sim\" or \"smaract-mcs\"".into(),
        )
    })?;
    match driver {
        "sim" => {
            check_keys(
                t,
                &["driver", "model", "parameters", "map", "max_frequency_hz"],
                path,
                S,
            )?;
            let spec = match text(t, "model", path, S)?.unwrap_or("physics") {
                "physics" => match text(t, "parameters", path, S)? {
                    Some(p) => SimSpec::Physics(Arc::new(
                        PlatformParams::from_file(&base.join(p))
                            .map_err(|e| setting(path, S, "parameters", e.to_string()))?,
                    )),
                    None => SimSpec::default_physics(),
                },
                "ideal" => {
                    let map = text(t, "map", path, S)?.ok_or_else(|| {
                        setting(
                            path,
                            S,
                            "map",
                            "an ideal stage needs a velocity map file".into(),
                        )
                    })?;
                    let maps = crate::velocity_map::MapSet::load(base.join(map))
                        .map_err(|e| setting(path, S, "map", e.to_string()))?;
                    let max_f = number(t, "max_frequency_hz", path, S)?.unwrap_or(1000.0);
                    if !(max_f > 0.0 && max_f <= 1e6) {
                        return Err(setting(
                            path,
                            S,
                            "max_frequency_hz",
                            format!("{max_f} is out of range: allowed above 0 up to 1e6 Hz"),
                        ));
                    }
                    SimSpec::Ideal {
                        model: Arc::new(maps),
                        max_frequency_hz: max_f,
                    }
                }
                other => {
                    return Err(setting(
                        path,
                        S,
                        "model",
                        format!("`{other}` is unknown (expected physics or ideal)"),
                    ))
                }
            };
            Ok(StageConfig::Sim(spec))
        }
        "smaract-mcs" => {
            // Checked now, so a bad table fails before the script runs, naming the key.
            crate::instrument::SmaractConfig::from_toml_table(t).map_err(|e| {
                PlatformError::File {
                    path: path.to_string(),
                    reason: e.to_string(),
                }
            })?;
            Ok(StageConfig::SmaractMcs(t.clone()))
        }
        other => Err(setting(
            path,
            S,
            "driver",
            format!("`{other}` is unknown (expected sim or smaract-mcs)"),
        )),
    }
}

fn parse_microscope(
    t: &toml::Table,
    path: &str,
    base: &Path,
) -> Result<MicroscopeConfig, PlatformError> {
    const S: &str = "microscope";
    let source = text(t, "source", path, S)?.unwrap_or("sim");
    match source {
        "sim" => {
            check_keys(t, &["source", "scan_mode"], path, S)?;
            let mode = number(t, "scan_mode", path, S)?.unwrap_or(1.0);
            if !(1.0..=9.0).contains(&mode) || mode.fract() != 0.0 {
                return Err(setting(
                    path,
                    S,
                    "scan_mode",
                    format!("{mode} is out of range: allowed an integer from 1 to 9"),
                ));
            }
            Ok(MicroscopeConfig::Sim {
                scan_mode: mode as u8,
            })
        }
        // The frame-source driver reads and checks the rest of the table when the run opens it
        // (`vision::frame_source_from_toml`: `path`, calibration, timing, template).
        "replay" | "folder" | "capture" => Ok(MicroscopeConfig::Live {
            source: source.to_string(),
            table: t.clone(),
            base_dir: base.to_path_buf(),
        }),
        other => Err(setting(
            path,
            S,
            "source",
            format!("`{other}` is unknown (expected sim, replay, folder or capture)"),
        )),
    }
}

/// The devices of a run: the platform, and its physical stage once opened (at most once per
/// run). Dropping it stops every axis of an opened stage.
#[derive(Default)]
pub struct Devices {
    platform: Option<Arc<Platform>>,
    stage: Option<Box<dyn Positioner>>,
}

impl Devices {
    /// The run's platform (the embedded simulation unless one was selected).
    pub fn platform(&self) -> Arc<Platform> {
        self.platform
            .clone()
            .unwrap_or_else(|| Arc::new(Platform::embedded()))
    }

    /// Whether a platform file was selected.
    pub fn has_platform_file(&self) -> bool {
        self.platform.is_some()
    }

    /// Selects the platform (stopping and closing a stage opened for the previous one).
    pub fn select(&mut self, platform: Platform) {
        self.close();
        self.platform = Some(Arc::new(platform));
    }

    /// The opened physical stage of the platform, opening it on first use.
    pub fn stage(&mut self) -> Result<&mut dyn Positioner, PlatformError> {
        if self.stage.is_none() {
            self.stage = Some(self.platform().open_stage()?);
        }
        Ok(self.stage.as_deref_mut().expect("opened above"))
    }

    /// Stops every axis and closes the stage.
    pub fn close(&mut self) {
        if let Some(mut s) = self.stage.take() {
            if let Err(e) = s.stop_all() {
                tracing::warn!("stopping the stage on close: {e}");
            }
        }
    }
}

impl Drop for Devices {
    fn drop(&mut self) {
        self.close();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Platform, PlatformError> {
        Platform::from_toml_str(text, Path::new("characterization/platforms/t.toml"))
    }

    #[test]
    fn the_files_a_platform_names_are_listed_resolved_against_its_folder() {
        let base = Path::new("characterization/platforms");
        let p = parse(
            "[stage]\ndriver = \"sim\"\nparameters = \"isir-robotex-sim.toml\"\n\
             [microscope]\nsource = \"replay\"\npath = \".\"\ntemplate = \"sim.toml\"\n",
        )
        .unwrap();
        // The replay folder is frames, not a file; the template is any file the key names.
        assert_eq!(
            p.files,
            vec![
                (
                    "[stage] parameters".to_string(),
                    base.join("isir-robotex-sim.toml")
                ),
                ("[microscope] template".to_string(), base.join("sim.toml")),
            ]
        );
        assert!(Platform::embedded().files.is_empty());
    }

    #[test]
    fn sim_platform_and_errors_name_file_section_and_key() {
        let p = parse("[stage]\ndriver = \"sim\"\n[microscope]\nsource = \"sim\"\nscan_mode = 2\n")
            .unwrap();
        assert_eq!(p.name, "t");
        assert!(p.sim_stage().is_some());
        assert_eq!(p.microscope, MicroscopeConfig::Sim { scan_mode: 2 });
        let p =
            parse("[stage]\ndriver = \"sim\"\nparameters = \"isir-robotex-sim.toml\"\n").unwrap();
        assert!(matches!(p.stage, StageConfig::Sim(SimSpec::Physics(_))));
        let e = parse("[stage]\ndriver = \"pi\"\n").unwrap_err().to_string();
        assert_eq!(
            e,
            "platform file characterization/platforms/t.toml: [stage] driver: `pi` is unknown \
             (expected sim or smaract-mcs)"
        );
        let e = parse("[stage]\ndriver = \"sim\"\n[microscope]\nscan_mode = 12\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("[microscope] scan_mode: 12 is out of range"),
            "{e}"
        );
        let e = parse("name = \"x\"\n").unwrap_err().to_string();
        assert!(e.contains("no [stage] table"), "{e}");
        let e = parse("[stage]\ndriver = \"sim\"\nspeed = 3\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("[stage] speed: unknown key"), "{e}");
    }

    #[test]
    fn physical_stage_is_opened_through_its_driver() {
        // The driver's table is checked when the file is read, naming the key.
        let e = parse("[stage]\ndriver = \"smaract-mcs\"\naddress = \"127.0.0.1\"\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("missing field `axes`"), "{e}");
        // Nothing listens on port 9 (discard): opening fails with the device's address.
        let p = parse(
            "[stage]\ndriver = \"smaract-mcs\"\naddress = \"127.0.0.1:9\"\ntimeout_ms = 200\n\
             reconnect_attempts = 0\n[stage.axes.x]\nchannel = 0\n",
        )
        .unwrap();
        assert!(p.sim_stage().is_none());
        assert_eq!(p.stage_driver(), "smaract-mcs");
        let mut d = Devices::default();
        d.select(p);
        let e = d.stage().err().expect("nothing listens").to_string();
        assert!(e.contains("127.0.0.1:9"), "{e}");
    }
}
