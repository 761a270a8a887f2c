//! The operator's plan as the workspace sends it (path points, restricted zones, V_d and the main
//! controller options) and its translation into an ordinary Rhai script (`plan.rhai`).
//!
//! Invariants: a plan is validated with the library's own constructors (path, obstacles,
//! controller settings) before any run folder exists, so an accepted plan always compiles; the
//! script holds every number the trial uses, rounded to 1 nm / 1 ms once in [`Plan::validate`],
//! so `nanompc run <run>/plan.rhai` reproduces the run's tables. The simulation speed is not part
//! of the script: pacing never changes a table.

use crate::geometry::{Obstacle, Path};
use crate::mpc::{AvoidanceSide, MpcConfig};
use serde::{Deserialize, Serialize};

/// Most path points a plan may have.
pub const MAX_POINTS: usize = 64;
/// Most restricted zones a plan may have.
pub const MAX_ZONES: usize = 16;
/// Largest |coordinate| of a point or zone centre [µm].
pub const MAX_COORD_UM: f64 = 10_000.0;

/// A restricted zone: the object's covering disc r_c and the safety radius r_s > r_c.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Zone {
    pub center_um: [f64; 2],
    pub r_c_um: f64,
    pub r_s_um: f64,
}

/// What `nanompc serve --platform FILE` names: a simulated stage's physics parameter file, or a
/// platform file with a `[stage]` table (docs/hardware.md) whose devices the plans run on.
#[derive(Debug, Clone, PartialEq)]
pub enum ServePlatform {
    Params(std::path::PathBuf),
    Devices(std::path::PathBuf),
}

impl ServePlatform {
    pub fn path(&self) -> &std::path::Path {
        match self {
            ServePlatform::Params(p) | ServePlatform::Devices(p) => p,
        }
    }
}

/// Position sensor of the trial.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SensorKind {
    /// The simulated SEM + template matching (live frames).
    #[default]
    Sem,
    /// Timestamped true positions with noise (no frames).
    Ideal,
}

impl SensorKind {
    /// The name in plans and scripts (`sem`, `ideal`).
    pub fn name(self) -> &'static str {
        match self {
            SensorKind::Sem => "sem",
            SensorKind::Ideal => "ideal",
        }
    }
}

/// Simulation speed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Speed {
    /// Real time.
    X1,
    /// Ten times real time.
    X10,
    /// As fast as the computer goes.
    #[default]
    Max,
}

impl Speed {
    /// Simulated seconds per wall-clock second (None: unpaced).
    pub fn pace(self) -> Option<f64> {
        match self {
            Speed::X1 => Some(1.0),
            Speed::X10 => Some(10.0),
            Speed::Max => None,
        }
    }
}

fn default_speed_um_s() -> f64 {
    MpcConfig::default().desired_speed_um_s
}

fn default_scan_mode() -> u8 {
    1
}

/// What the operator drew and chose.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Plan {
    /// Path points in the stage frame [µm] (2 to [`MAX_POINTS`]).
    pub points_um: Vec<[f64; 2]>,
    /// Smooth curve through the points instead of straight segments (`path_points`).
    #[serde(default)]
    pub smooth: bool,
    #[serde(default)]
    pub zones: Vec<Zone>,
    /// V_d [µm/s].
    #[serde(default = "default_speed_um_s")]
    pub desired_speed_um_s: f64,
    #[serde(default)]
    pub sensor: SensorKind,
    /// SEM scan mode 1–9 (sensor `sem`).
    #[serde(default = "default_scan_mode")]
    pub scan_mode: u8,
    pub horizon_steps: Option<usize>,
    pub th_min_s: Option<f64>,
    pub th_max_s: Option<f64>,
    pub avoidance_side: Option<AvoidanceSide>,
    pub bypass_axis_off: Option<bool>,
    pub max_duration_s: Option<f64>,
    #[serde(default)]
    pub speed: Speed,
}

/// Rounds to 1e-3 (1 nm for µm, 1 ms for s) so that the script's literals are exact.
fn round3(x: f64) -> f64 {
    (x * 1000.0).round() / 1000.0
}

fn finite(name: &str, x: f64, lo: f64, hi: f64, unit: &str) -> Result<f64, String> {
    if x.is_finite() && (lo..=hi).contains(&x) {
        Ok(round3(x))
    } else {
        Err(format!(
            "{name} = {x} is out of range (allowed {lo} to {hi}{unit})"
        ))
    }
}

/// A float literal Rhai parses back to the same f64 (values are rounded and bounded, so the
/// shortest round-trip form never needs an exponent).
fn lit(x: f64) -> String {
    let s = format!("{x:?}");
    if s.contains('.') || s.contains('e') {
        s
    } else {
        format!("{s}.0")
    }
}

impl Plan {
    /// Checks every field (naming it and its allowed range), rounds every number to 1e-3 and
    /// builds the path, the obstacles and the controller settings once with the library's
    /// constructors. Returns the normalized plan.
    pub fn validate(mut self) -> Result<Plan, String> {
        let n = self.points_um.len();
        if !(2..=MAX_POINTS).contains(&n) {
            return Err(format!(
                "points_um has {n} points (allowed 2 to {MAX_POINTS})"
            ));
        }
        if self.zones.len() > MAX_ZONES {
            return Err(format!(
                "zones has {} zones (allowed at most {MAX_ZONES})",
                self.zones.len()
            ));
        }
        let c = MAX_COORD_UM;
        for (i, p) in self.points_um.iter_mut().enumerate() {
            for (k, axis) in ["x", "y"].into_iter().enumerate() {
                p[k] = finite(&format!("points_um[{i}].{axis}"), p[k], -c, c, " µm")?;
            }
        }
        for (i, z) in self.zones.iter_mut().enumerate() {
            for (k, axis) in ["x", "y"].into_iter().enumerate() {
                z.center_um[k] = finite(
                    &format!("zones[{i}].center_um.{axis}"),
                    z.center_um[k],
                    -c,
                    c,
                    " µm",
                )?;
            }
            z.r_c_um = finite(&format!("zones[{i}].r_c_um"), z.r_c_um, 0.5, 1000.0, " µm")?;
            z.r_s_um = finite(&format!("zones[{i}].r_s_um"), z.r_s_um, 0.5, 1000.0, " µm")?;
            Obstacle::new(z.center_um, z.r_c_um, z.r_s_um)
                .map_err(|e| format!("zones[{i}]: {e}"))?;
        }
        self.desired_speed_um_s = finite(
            "desired_speed_um_s",
            self.desired_speed_um_s,
            0.1,
            50.0,
            " µm/s",
        )?;
        if !(1..=9).contains(&self.scan_mode) {
            return Err(format!(
                "scan_mode = {} is out of range (allowed 1 to 9)",
                self.scan_mode
            ));
        }
        if let Some(h) = self.horizon_steps {
            if !(1..=50).contains(&h) {
                return Err(format!(
                    "horizon_steps = {h} is out of range (allowed 1 to 50)"
                ));
            }
        }
        for (name, v) in [
            ("th_min_s", &mut self.th_min_s),
            ("th_max_s", &mut self.th_max_s),
        ] {
            if let Some(x) = v {
                *x = finite(name, *x, 0.01, 100.0, " s")?;
            }
        }
        if let Some(x) = &mut self.max_duration_s {
            *x = finite("max_duration_s", *x, 1.0, 1e5, " s")?;
        }
        let path = if self.smooth {
            Path::smooth(self.points_um.clone())
        } else {
            Path::polyline(self.points_um.clone())
        };
        path.map_err(|e| format!("points_um: {e}"))?;
        self.mpc_config()
            .validate()
            .map_err(|e| format!("controller: {e}"))?;
        Ok(self)
    }

    /// The controller settings the plan sets (defaults elsewhere).
    pub fn mpc_config(&self) -> MpcConfig {
        let mut m = MpcConfig {
            desired_speed_um_s: self.desired_speed_um_s,
            ..MpcConfig::default()
        };
        if let Some(h) = self.horizon_steps {
            m.horizon_steps = h;
        }
        if let Some(t) = self.th_min_s {
            m.th_min_s = t;
        }
        if let Some(t) = self.th_max_s {
            m.th_max_s = t;
        }
        if let Some(s) = self.avoidance_side {
            m.avoidance_side = s;
        }
        if let Some(b) = self.bypass_axis_off {
            m.bypass_axis_off = b;
        }
        m
    }

    /// The plan as a Rhai script: one `trial()` of experiment `plan`. `platform`: the
    /// server's `--platform` file (absolute path), else the embedded simulated platform.
    pub fn to_rhai(&self, platform: Option<&ServePlatform>) -> String {
        let pt = |p: &[f64; 2]| format!("[{}, {}]", lit(p[0]), lit(p[1]));
        let points: Vec<String> = self.points_um.iter().map(pt).collect();
        let zones: Vec<String> = self
            .zones
            .iter()
            .map(|z| {
                format!(
                    "obstacle({}, {}, {})",
                    pt(&z.center_um),
                    lit(z.r_c_um),
                    lit(z.r_s_um)
                )
            })
            .collect();
        let mut controller = vec![format!(
            "desired_speed_um_s: {}",
            lit(self.desired_speed_um_s)
        )];
        if let Some(h) = self.horizon_steps {
            controller.push(format!("horizon_steps: {h}"));
        }
        if let Some(t) = self.th_min_s {
            controller.push(format!("th_min_s: {}", lit(t)));
        }
        if let Some(t) = self.th_max_s {
            controller.push(format!("th_max_s: {}", lit(t)));
        }
        if let Some(s) = self.avoidance_side {
            let name = serde_json::to_value(s).expect("enum serializes");
            controller.push(format!("avoidance_side: {name}"));
        }
        if let Some(b) = self.bypass_axis_off {
            controller.push(format!("bypass_axis_off: {b}"));
        }
        let mut options = vec![
            "experiment: \"plan\"".to_string(),
            "path: route".into(),
            "obstacles: zones".into(),
        ];
        // {:?} quotes and escapes a path as a Rhai string literal.
        let mut select = String::new();
        match platform {
            Some(ServePlatform::Params(p)) => options.push(format!(
                "stage: stage(#{{ platform: {:?} }})",
                p.display().to_string()
            )),
            Some(ServePlatform::Devices(p)) => {
                select = format!(
                    "// The devices of the workspace's platform file (docs/hardware.md).\n\
                     platform({:?});\n",
                    p.display().to_string()
                );
            }
            None => {}
        }
        match self.sensor {
            SensorKind::Sem => {
                options.push("sensor: \"sem\"".into());
                options.push(format!("scan_mode: {}", self.scan_mode));
            }
            SensorKind::Ideal => options.push("sensor: \"ideal\"".into()),
        }
        if let Some(t) = self.max_duration_s {
            options.push(format!("max_duration_s: {}", lit(t)));
        }
        options.push(format!("controller: #{{ {} }}", controller.join(", ")));
        format!(
            "// Plan drawn in the nanompc workspace (`nanompc serve`).\n\
             // Re-run from the command line: nanompc run <this run folder>/plan.rhai\n\
             {select}let route = path_points([{}], {});\n\
             let zones = [{}];\n\
             let result = trial(#{{\n    {},\n}});\n\
             print(`plan: ${{result.outcome}}, mean error ${{result.mean_err_um}} µm, \
             min rho ${{result.min_rho_um}} µm, ${{result.duration_s}} s`);\n",
            points.join(", "),
            self.smooth,
            zones.join(", "),
            options.join(",\n    "),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan() -> Plan {
        serde_json::from_str(
            r#"{"points_um": [[0, 0], [50.0004, 0], [100, 10]],
                "zones": [{"center_um": [60, 2], "r_c_um": 10, "r_s_um": 12}]}"#,
        )
        .unwrap()
    }

    #[test]
    fn validate_rounds_and_checks_ranges() {
        let p = plan().validate().unwrap();
        assert_eq!(p.points_um[1], [50.0, 0.0]);
        assert_eq!(p.speed, Speed::Max);
        let mut bad = plan();
        bad.zones[0].r_s_um = 5.0;
        assert!(bad.validate().unwrap_err().contains("zones[0]"));
        let mut bad = plan();
        bad.points_um[2][0] = f64::NAN;
        assert!(bad.validate().unwrap_err().contains("points_um[2].x"));
        let mut bad = plan();
        bad.points_um.truncate(1);
        assert!(bad.validate().unwrap_err().contains("allowed 2 to 64"));
        let mut bad = plan();
        bad.scan_mode = 0;
        assert!(bad.validate().is_err());
        assert!(serde_json::from_str::<Plan>(r#"{"points_um": [], "typo": 1}"#).is_err());
    }

    #[test]
    fn script_literals_round_trip() {
        assert_eq!(lit(3.0), "3.0");
        assert_eq!(lit(0.001), "0.001");
        assert_eq!(lit(-12.345), "-12.345");
        let p = plan().validate().unwrap();
        let s = p.to_rhai(None);
        assert!(s.contains("path_points([[0.0, 0.0], [50.0, 0.0], [100.0, 10.0]], false)"));
        assert!(s.contains("obstacle([60.0, 2.0], 10.0, 12.0)"));
        assert!(s.contains("desired_speed_um_s: 3.0"));
        let engine = crate::script::bare_engine(&Default::default());
        engine.compile(&s).expect("plan script compiles");
    }

    #[test]
    fn a_device_platform_is_selected_by_the_script_and_a_params_file_by_the_stage() {
        let p = plan().validate().unwrap();
        let dev = ServePlatform::Devices("/lab/platforms/sem-1.toml".into());
        let s = p.to_rhai(Some(&dev));
        assert!(
            s.contains("platform(\"/lab/platforms/sem-1.toml\");"),
            "{s}"
        );
        assert!(!s.contains("stage:"), "{s}");
        let params = ServePlatform::Params("/lab/sim.toml".into());
        let s = p.to_rhai(Some(&params));
        assert!(
            s.contains("stage: stage(#{ platform: \"/lab/sim.toml\" })"),
            "{s}"
        );
        assert!(!s.contains("platform(\""), "{s}");
        let engine = crate::script::bare_engine(&Default::default());
        engine.compile(&s).expect("plan script compiles");
    }
}
