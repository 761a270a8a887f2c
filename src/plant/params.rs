//! Platform parameter files: the TOML description of a simulated stick-slip platform (per axis:
//! piezo element, slider, flyback time; per axis *and* drive direction: piezo gain and the
//! elasto-plastic friction contact), loaded and validated with errors that name the offending
//! field by its dotted path (e.g. `axis.y.forward.gain_nm_per_v`). The default platform
//! (`characterization/platforms/isir-robotex-sim.toml`) is embedded in the binary.

use super::PlantError;
use crate::axis::{Axis, Direction};
use serde::Deserialize;
use std::path::Path;

/// Text of the embedded default platform file.
pub const DEFAULT_PLATFORM_TOML: &str =
    include_str!("../../characterization/platforms/isir-robotex-sim.toml");

/// Per-direction parameters: piezo gain (static stroke per volt) and the elasto-plastic
/// (Dupont et al. 2002) friction contact between piezo tip and slider.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DirectionParams {
    /// Static piezo stroke per drive volt d [nm/V].
    pub gain_nm_per_v: f64,
    /// Coulomb (kinetic) friction force F_c [N].
    pub coulomb_force_n: f64,
    /// Static (stiction) friction force F_s ≥ F_c [N].
    pub static_force_n: f64,
    /// Stribeck velocity v_s [mm/s].
    pub stribeck_velocity_mm_s: f64,
    /// Bristle stiffness σ0 [N/m].
    pub bristle_stiffness_n_per_m: f64,
    /// Bristle damping σ1 [N·s/m].
    pub bristle_damping_n_s_per_m: f64,
    /// Viscous friction σ2 [N·s/m].
    pub viscous_damping_n_s_per_m: f64,
    /// Breakaway deflection as a fraction of the Coulomb steady-state deflection,
    /// z_ba = ratio · F_c/σ0 (dimensionless, in (0, 1)).
    pub breakaway_ratio: f64,
}

/// Per-axis parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisParams {
    /// Duration of the fast flyback edge of the sawtooth [µs].
    pub flyback_time_us: f64,
    /// Effective moving mass of the piezo element m_p [g].
    pub piezo_mass_g: f64,
    /// First resonance of the free piezo element f_r [kHz] (sets k_p = m_p (2π f_r)²).
    pub piezo_resonance_khz: f64,
    /// Damping ratio of the free piezo element ζ (dimensionless).
    pub piezo_damping_ratio: f64,
    /// Slider (carriage + load) mass m_s [g].
    pub slider_mass_g: f64,
    /// Parameters used while the axis is driven forward (index 0) and backward (index 1).
    pub directions: [DirectionParams; 2],
}

impl AxisParams {
    pub fn direction(&self, direction: Direction) -> &DirectionParams {
        &self.directions[dir_index(direction)]
    }
}

pub(crate) fn dir_index(direction: Direction) -> usize {
    match direction {
        Direction::Forward => 0,
        Direction::Backward => 1,
    }
}

/// Seeded imperfections that make the simulated platform realistic.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RealismParams {
    /// Standard deviation of the per-period multiplicative variation of the piezo gain
    /// (dimensionless; draws are clipped to ±3σ).
    pub step_variation_rel: f64,
    /// Standard deviation of each axis' constant drift rate [nm/s].
    pub drift_rate_sigma_nm_s: f64,
    /// Amplitude of the slow sinusoidal drift wander [nm].
    pub drift_wander_amplitude_nm: f64,
    /// Period of the slow drift wander [s].
    pub drift_wander_period_s: f64,
}

impl RealismParams {
    /// No variation and no drift: the deterministic physics only.
    pub const NONE: RealismParams = RealismParams {
        step_variation_rel: 0.0,
        drift_rate_sigma_nm_s: 0.0,
        drift_wander_amplitude_nm: 0.0,
        drift_wander_period_s: 1.0,
    };
}

/// A complete, validated platform description.
#[derive(Debug, Clone, PartialEq)]
pub struct PlatformParams {
    pub name: String,
    /// Largest drive frequency accepted by the stage [Hz].
    pub max_frequency_hz: f64,
    pub realism: RealismParams,
    /// Axes X, Y, Z in this order.
    pub axes: [AxisParams; 3],
}

impl PlatformParams {
    /// The embedded default platform (`isir-robotex-sim.toml`).
    pub fn default_platform() -> PlatformParams {
        PlatformParams::from_toml_str(DEFAULT_PLATFORM_TOML)
            .expect("embedded default platform file is valid (checked by tests)")
    }

    /// Reads and validates a platform file.
    pub fn from_file(path: &Path) -> Result<PlatformParams, PlantError> {
        let text = std::fs::read_to_string(path).map_err(|e| PlantError::ParameterFile {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        PlatformParams::from_toml_str(&text).map_err(|e| match e {
            PlantError::ParameterFile { reason, .. } => PlantError::ParameterFile {
                path: path.display().to_string(),
                reason,
            },
            other => other,
        })
    }

    /// Parses and validates platform TOML text.
    pub fn from_toml_str(text: &str) -> Result<PlatformParams, PlantError> {
        let raw: RawPlatform = toml::from_str(text).map_err(|e| PlantError::ParameterFile {
            path: "<text>".to_string(),
            reason: e.to_string(),
        })?;
        raw.validate()
    }

    pub fn axis(&self, axis: Axis) -> &AxisParams {
        &self.axes[axis.index()]
    }

    /// Checks every field against its allowed range (used after programmatic edits too).
    pub fn validate(&self) -> Result<(), PlantError> {
        check(
            "max_frequency_hz",
            self.max_frequency_hz,
            0.0,
            false,
            2.0e4,
            "Hz",
        )?;
        let r = &self.realism;
        check(
            "realism.step_variation_rel",
            r.step_variation_rel,
            0.0,
            true,
            0.2,
            "",
        )?;
        check(
            "realism.drift_rate_sigma_nm_s",
            r.drift_rate_sigma_nm_s,
            0.0,
            true,
            1.0e3,
            "nm/s",
        )?;
        check(
            "realism.drift_wander_amplitude_nm",
            r.drift_wander_amplitude_nm,
            0.0,
            true,
            1.0e4,
            "nm",
        )?;
        check(
            "realism.drift_wander_period_s",
            r.drift_wander_period_s,
            0.0,
            false,
            1.0e9,
            "s",
        )?;
        for axis in Axis::ALL {
            let a = self.axis(axis);
            let p = |f: &str| format!("axis.{axis}.{f}");
            check_s(
                p("flyback_time_us"),
                a.flyback_time_us,
                0.5,
                true,
                1000.0,
                "µs",
            )?;
            check_s(p("piezo_mass_g"), a.piezo_mass_g, 0.0, false, 1000.0, "g")?;
            check_s(
                p("piezo_resonance_khz"),
                a.piezo_resonance_khz,
                1.0,
                true,
                1000.0,
                "kHz",
            )?;
            check_s(
                p("piezo_damping_ratio"),
                a.piezo_damping_ratio,
                0.0,
                false,
                2.0,
                "",
            )?;
            check_s(p("slider_mass_g"), a.slider_mass_g, 0.0, false, 1.0e4, "g")?;
            // The ramp must stay long against the flyback for a sawtooth to exist.
            let max_f = 1.0e6 / (20.0 * a.flyback_time_us);
            if self.max_frequency_hz > max_f {
                return Err(PlantError::InvalidParameter {
                    field: "max_frequency_hz".to_string(),
                    reason: format!(
                        "{} Hz exceeds 1/(20 · axis.{axis}.flyback_time_us) = {max_f} Hz",
                        self.max_frequency_hz
                    ),
                });
            }
            for d in Direction::BOTH {
                let q = |f: &str| format!("axis.{axis}.{d}.{f}");
                let dp = a.direction(d);
                check_s(
                    q("gain_nm_per_v"),
                    dp.gain_nm_per_v,
                    0.0,
                    false,
                    100.0,
                    "nm/V",
                )?;
                check_s(
                    q("coulomb_force_n"),
                    dp.coulomb_force_n,
                    0.0,
                    false,
                    100.0,
                    "N",
                )?;
                check_s(
                    q("static_force_n"),
                    dp.static_force_n,
                    dp.coulomb_force_n,
                    true,
                    100.0,
                    "N (at least coulomb_force_n)",
                )?;
                check_s(
                    q("stribeck_velocity_mm_s"),
                    dp.stribeck_velocity_mm_s,
                    0.0,
                    false,
                    1.0e4,
                    "mm/s",
                )?;
                check_s(
                    q("bristle_stiffness_n_per_m"),
                    dp.bristle_stiffness_n_per_m,
                    1.0e3,
                    true,
                    1.0e10,
                    "N/m",
                )?;
                check_s(
                    q("bristle_damping_n_s_per_m"),
                    dp.bristle_damping_n_s_per_m,
                    0.0,
                    true,
                    1.0e5,
                    "N·s/m",
                )?;
                check_s(
                    q("viscous_damping_n_s_per_m"),
                    dp.viscous_damping_n_s_per_m,
                    0.0,
                    true,
                    1.0e4,
                    "N·s/m",
                )?;
                check_s(
                    q("breakaway_ratio"),
                    dp.breakaway_ratio,
                    0.0,
                    false,
                    0.999,
                    "",
                )?;
            }
        }
        Ok(())
    }
}

fn check(
    field: &'static str,
    value: f64,
    lo: f64,
    lo_inclusive: bool,
    hi: f64,
    unit: &str,
) -> Result<(), PlantError> {
    check_s(field.to_string(), value, lo, lo_inclusive, hi, unit)
}

fn check_s(
    field: String,
    value: f64,
    lo: f64,
    lo_inclusive: bool,
    hi: f64,
    unit: &str,
) -> Result<(), PlantError> {
    let lo_ok = if lo_inclusive {
        value >= lo
    } else {
        value > lo
    };
    if value.is_finite() && lo_ok && value <= hi {
        return Ok(());
    }
    let open = if lo_inclusive { "[" } else { "(" };
    Err(PlantError::InvalidParameter {
        field,
        reason: format!("{value} is out of range: allowed {open}{lo}, {hi}] {unit}")
            .trim_end()
            .to_string(),
    })
}

// ---- raw file layout (every value optional so that a missing field is reported by path) ----

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPlatform {
    name: Option<String>,
    max_frequency_hz: Option<f64>,
    realism: Option<RawRealism>,
    axis: Option<RawAxes>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRealism {
    step_variation_rel: Option<f64>,
    drift_rate_sigma_nm_s: Option<f64>,
    drift_wander_amplitude_nm: Option<f64>,
    drift_wander_period_s: Option<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawAxes {
    x: Option<RawAxis>,
    y: Option<RawAxis>,
    z: Option<RawAxis>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawAxis {
    flyback_time_us: Option<f64>,
    piezo_mass_g: Option<f64>,
    piezo_resonance_khz: Option<f64>,
    piezo_damping_ratio: Option<f64>,
    slider_mass_g: Option<f64>,
    forward: Option<RawDirection>,
    backward: Option<RawDirection>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawDirection {
    gain_nm_per_v: Option<f64>,
    coulomb_force_n: Option<f64>,
    static_force_n: Option<f64>,
    stribeck_velocity_mm_s: Option<f64>,
    bristle_stiffness_n_per_m: Option<f64>,
    bristle_damping_n_s_per_m: Option<f64>,
    viscous_damping_n_s_per_m: Option<f64>,
    breakaway_ratio: Option<f64>,
}

fn req<T>(value: Option<T>, field: impl Into<String>) -> Result<T, PlantError> {
    value.ok_or_else(|| PlantError::InvalidParameter {
        field: field.into(),
        reason: "missing".to_string(),
    })
}

impl RawPlatform {
    fn validate(self) -> Result<PlatformParams, PlantError> {
        let name = self.name.unwrap_or_else(|| "unnamed".to_string());
        let max_frequency_hz = req(self.max_frequency_hz, "max_frequency_hz")?;
        let realism = match self.realism {
            None => RealismParams::NONE,
            Some(r) => RealismParams {
                step_variation_rel: req(r.step_variation_rel, "realism.step_variation_rel")?,
                drift_rate_sigma_nm_s: req(
                    r.drift_rate_sigma_nm_s,
                    "realism.drift_rate_sigma_nm_s",
                )?,
                drift_wander_amplitude_nm: req(
                    r.drift_wander_amplitude_nm,
                    "realism.drift_wander_amplitude_nm",
                )?,
                drift_wander_period_s: req(
                    r.drift_wander_period_s,
                    "realism.drift_wander_period_s",
                )?,
            },
        };
        let axes = req(self.axis, "axis")?;
        let x = axis_params(req(axes.x, "axis.x")?, Axis::X)?;
        let y = axis_params(req(axes.y, "axis.y")?, Axis::Y)?;
        let z = axis_params(req(axes.z, "axis.z")?, Axis::Z)?;
        let p = PlatformParams {
            name,
            max_frequency_hz,
            realism,
            axes: [x, y, z],
        };
        p.validate()?;
        Ok(p)
    }
}

fn axis_params(raw: RawAxis, axis: Axis) -> Result<AxisParams, PlantError> {
    let p = |f: &str| format!("axis.{axis}.{f}");
    let fwd = direction_params(req(raw.forward, p("forward"))?, axis, Direction::Forward)?;
    let bwd = direction_params(req(raw.backward, p("backward"))?, axis, Direction::Backward)?;
    Ok(AxisParams {
        flyback_time_us: req(raw.flyback_time_us, p("flyback_time_us"))?,
        piezo_mass_g: req(raw.piezo_mass_g, p("piezo_mass_g"))?,
        piezo_resonance_khz: req(raw.piezo_resonance_khz, p("piezo_resonance_khz"))?,
        piezo_damping_ratio: req(raw.piezo_damping_ratio, p("piezo_damping_ratio"))?,
        slider_mass_g: req(raw.slider_mass_g, p("slider_mass_g"))?,
        directions: [fwd, bwd],
    })
}

fn direction_params(
    raw: RawDirection,
    axis: Axis,
    dir: Direction,
) -> Result<DirectionParams, PlantError> {
    let q = |f: &str| format!("axis.{axis}.{dir}.{f}");
    Ok(DirectionParams {
        gain_nm_per_v: req(raw.gain_nm_per_v, q("gain_nm_per_v"))?,
        coulomb_force_n: req(raw.coulomb_force_n, q("coulomb_force_n"))?,
        static_force_n: req(raw.static_force_n, q("static_force_n"))?,
        stribeck_velocity_mm_s: req(raw.stribeck_velocity_mm_s, q("stribeck_velocity_mm_s"))?,
        bristle_stiffness_n_per_m: req(
            raw.bristle_stiffness_n_per_m,
            q("bristle_stiffness_n_per_m"),
        )?,
        bristle_damping_n_s_per_m: req(
            raw.bristle_damping_n_s_per_m,
            q("bristle_damping_n_s_per_m"),
        )?,
        viscous_damping_n_s_per_m: req(
            raw.viscous_damping_n_s_per_m,
            q("viscous_damping_n_s_per_m"),
        )?,
        breakaway_ratio: req(raw.breakaway_ratio, q("breakaway_ratio"))?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_default_is_valid() {
        let p = PlatformParams::from_toml_str(DEFAULT_PLATFORM_TOML).unwrap();
        assert_eq!(p.name, "isir-robotex-sim");
        assert!(p.axis(Axis::Y).direction(Direction::Backward).gain_nm_per_v > 0.0);
    }

    #[test]
    fn out_of_range_names_the_field() {
        let text = DEFAULT_PLATFORM_TOML.replacen("gain_nm_per_v", "gain_nm_per_v = -3.0\n#", 1);
        let e = PlatformParams::from_toml_str(&text)
            .unwrap_err()
            .to_string();
        assert!(e.contains("axis.x.forward.gain_nm_per_v"), "{e}");
        assert!(e.contains("-3"), "{e}");
    }
}
