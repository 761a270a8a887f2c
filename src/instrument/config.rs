//! The `[stage]` table of a platform file for `driver = "smaract-mcs"`: where the controller is,
//! which channel drives which axis and in which sense, how volts map to amplitude codes, the
//! frequency limits, timeouts and the reconnect policy.
//!
//! Invariant: a [`SmaractConfig`] that exists has passed [`SmaractConfig::validate`]; every
//! rejection names the field (as written in the file, e.g. `stage.axes.x.channel`) and its
//! allowed range.

use super::mcs;
use crate::axis::Axis;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// The `driver` value this table is for.
pub const DRIVER: &str = "smaract-mcs";

/// Errors of the `[stage]` table.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SmaractConfigError {
    #[error("{field} = {value} is out of range: allowed {allowed}")]
    OutOfRange {
        field: String,
        value: String,
        allowed: String,
    },
    #[error("[stage] table: {0}")]
    Table(String),
}

/// One axis: its controller channel and the sign that turns a forward drive into steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AxisChannel {
    /// Zero-based channel index on the controller.
    pub channel: u32,
    /// +1: a forward drive is positive steps; −1: the positioner is mounted the other way round.
    #[serde(default = "plus_one")]
    pub direction_sign: i32,
}

fn plus_one() -> i32 {
    1
}

/// Settings of the SmarAct MCS driver (`[stage]` with `driver = "smaract-mcs"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SmaractConfig {
    /// Must be `"smaract-mcs"`.
    pub driver: String,
    /// `host:port` of the controller's Ethernet interface (port 5000 when omitted).
    pub address: String,
    /// Channel and direction per axis (`[stage.axes.x]` …); at least one axis.
    pub axes: BTreeMap<Axis, AxisChannel>,
    /// Reply timeout of every command [ms].
    #[serde(default = "default_timeout_ms")]
    pub timeout_ms: u64,
    /// Connection attempts after a lost link before a call fails with `Disconnected`.
    #[serde(default = "default_reconnect_attempts")]
    pub reconnect_attempts: u32,
    /// Wait before the first reconnect attempt [ms]; doubles with every further attempt.
    #[serde(default = "default_reconnect_backoff_ms")]
    pub reconnect_backoff_ms: u64,
    /// Length of the step bursts that keep a held drive going [s]: a drive set through
    /// `plant::Stage` is sent as bursts of round(f·burst_s) steps, renewed while the host waits,
    /// so the positioner stops by itself at most one burst after the host vanished.
    #[serde(default = "default_burst_s")]
    pub burst_s: f64,
    /// Amplitude code per volt of sawtooth amplitude (4095 / 100 V for the controller output).
    #[serde(default = "default_amplitude_units_per_v")]
    pub amplitude_units_per_v: f64,
    /// Lowest drive frequency accepted [Hz].
    #[serde(default = "default_min_frequency_hz")]
    pub min_frequency_hz: f64,
    /// Highest drive frequency accepted [Hz].
    #[serde(default = "default_max_frequency_hz")]
    pub max_frequency_hz: f64,
}

fn default_timeout_ms() -> u64 {
    1000
}
fn default_reconnect_attempts() -> u32 {
    3
}
fn default_reconnect_backoff_ms() -> u64 {
    100
}
fn default_burst_s() -> f64 {
    0.5
}
fn default_amplitude_units_per_v() -> f64 {
    mcs::MAX_AMPLITUDE_CODE as f64 / mcs::FULL_SCALE_V
}
fn default_min_frequency_hz() -> f64 {
    mcs::MIN_FREQUENCY_HZ as f64
}
fn default_max_frequency_hz() -> f64 {
    mcs::MAX_FREQUENCY_HZ as f64
}

impl SmaractConfig {
    /// A configuration with the defaults: channels 0, 1, 2 for x, y, z, all with sign +1.
    pub fn new(address: impl Into<String>) -> SmaractConfig {
        SmaractConfig {
            driver: DRIVER.into(),
            address: address.into(),
            axes: Axis::ALL
                .iter()
                .map(|&a| {
                    (
                        a,
                        AxisChannel {
                            channel: a.index() as u32,
                            direction_sign: 1,
                        },
                    )
                })
                .collect(),
            timeout_ms: default_timeout_ms(),
            reconnect_attempts: default_reconnect_attempts(),
            reconnect_backoff_ms: default_reconnect_backoff_ms(),
            burst_s: default_burst_s(),
            amplitude_units_per_v: default_amplitude_units_per_v(),
            min_frequency_hz: default_min_frequency_hz(),
            max_frequency_hz: default_max_frequency_hz(),
        }
    }

    /// Parses and validates the `[stage]` table of a platform file.
    pub fn from_toml_table(table: &toml::Table) -> Result<SmaractConfig, SmaractConfigError> {
        let cfg: SmaractConfig =
            toml::Value::Table(table.clone())
                .try_into()
                .map_err(|e: toml::de::Error| {
                    SmaractConfigError::Table(e.message().trim().to_string())
                })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Parses a TOML text holding the table's keys (tests, examples).
    pub fn from_toml_str(text: &str) -> Result<SmaractConfig, SmaractConfigError> {
        let table: toml::Table = text
            .parse()
            .map_err(|e: toml::de::Error| SmaractConfigError::Table(e.to_string()))?;
        SmaractConfig::from_toml_table(&table)
    }

    /// Checks every field, naming it and its allowed range.
    pub fn validate(&self) -> Result<(), SmaractConfigError> {
        let bad = |field: &str, value: String, allowed: String| SmaractConfigError::OutOfRange {
            field: format!("stage.{field}"),
            value,
            allowed,
        };
        if self.driver != DRIVER {
            return Err(bad(
                "driver",
                format!("{:?}", self.driver),
                format!("\"{DRIVER}\""),
            ));
        }
        self.socket_address()?;
        if self.axes.is_empty() {
            return Err(bad(
                "axes",
                "{}".into(),
                "at least one of x, y, z with a channel".into(),
            ));
        }
        let mut seen = BTreeMap::new();
        for (axis, ch) in &self.axes {
            if ch.channel > 255 {
                return Err(bad(
                    &format!("axes.{axis}.channel"),
                    ch.channel.to_string(),
                    "0 to 255".into(),
                ));
            }
            if ch.direction_sign != 1 && ch.direction_sign != -1 {
                return Err(bad(
                    &format!("axes.{axis}.direction_sign"),
                    ch.direction_sign.to_string(),
                    "1 or -1".into(),
                ));
            }
            if let Some(other) = seen.insert(ch.channel, *axis) {
                return Err(bad(
                    &format!("axes.{axis}.channel"),
                    ch.channel.to_string(),
                    format!("a channel not used by axis {other}"),
                ));
            }
        }
        if !(1..=60_000).contains(&self.timeout_ms) {
            return Err(bad(
                "timeout_ms",
                self.timeout_ms.to_string(),
                "1 to 60000 ms".into(),
            ));
        }
        if self.reconnect_attempts > 100 {
            return Err(bad(
                "reconnect_attempts",
                self.reconnect_attempts.to_string(),
                "0 to 100".into(),
            ));
        }
        if self.reconnect_backoff_ms > 60_000 {
            return Err(bad(
                "reconnect_backoff_ms",
                self.reconnect_backoff_ms.to_string(),
                "0 to 60000 ms".into(),
            ));
        }
        let range = |field: &str, v: f64, lo: f64, hi: f64, unit: &str| {
            if v.is_finite() && v >= lo && v <= hi {
                Ok(())
            } else {
                Err(bad(field, v.to_string(), format!("{lo} to {hi}{unit}")))
            }
        };
        range("burst_s", self.burst_s, 0.01, 60.0, " s")?;
        if !(self.amplitude_units_per_v.is_finite()
            && self.amplitude_units_per_v > 0.0
            && self.amplitude_units_per_v <= mcs::MAX_AMPLITUDE_CODE as f64)
        {
            return Err(bad(
                "amplitude_units_per_v",
                self.amplitude_units_per_v.to_string(),
                format!(
                    "greater than 0 and at most {} codes per V",
                    mcs::MAX_AMPLITUDE_CODE
                ),
            ));
        }
        let (lo, hi) = (mcs::MIN_FREQUENCY_HZ as f64, mcs::MAX_FREQUENCY_HZ as f64);
        range("min_frequency_hz", self.min_frequency_hz, lo, hi, " Hz")?;
        range(
            "max_frequency_hz",
            self.max_frequency_hz,
            self.min_frequency_hz,
            hi,
            " Hz (and at least min_frequency_hz)",
        )?;
        Ok(())
    }

    /// `host:port` with the default port filled in.
    pub fn socket_address(&self) -> Result<String, SmaractConfigError> {
        let bad = |why: &str| SmaractConfigError::OutOfRange {
            field: "stage.address".into(),
            value: format!("{:?}", self.address),
            allowed: format!("host or host:port ({why})"),
        };
        let a = self.address.trim();
        if a.is_empty() || a.contains(char::is_whitespace) {
            return Err(bad("not empty, no spaces"));
        }
        match a.rsplit_once(':') {
            // An IPv6 literal without a port is bracketed: `[::1]`.
            Some((host, port)) if !host.is_empty() && !a.ends_with(']') => {
                let p: u16 = port.parse().map_err(|_| bad("port 1 to 65535"))?;
                if p == 0 {
                    return Err(bad("port 1 to 65535"));
                }
                Ok(a.to_string())
            }
            Some(_) if !a.ends_with(']') => Err(bad("a host before the port")),
            _ => Ok(format!("{a}:{}", mcs::DEFAULT_PORT)),
        }
    }

    /// Largest drive amplitude the controller can output with this scale [V].
    pub fn max_amplitude_v(&self) -> f64 {
        mcs::MAX_AMPLITUDE_CODE as f64 / self.amplitude_units_per_v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FULL: &str = r#"
driver = "smaract-mcs"
address = "192.168.1.200"
timeout_ms = 250
burst_s = 0.25
[axes.x]
channel = 2
direction_sign = -1
[axes.y]
channel = 0
"#;

    #[test]
    fn parses_a_full_table_with_defaults() {
        let c = SmaractConfig::from_toml_str(FULL).unwrap();
        assert_eq!(c.socket_address().unwrap(), "192.168.1.200:5000");
        assert_eq!(c.axes[&Axis::X].channel, 2);
        assert_eq!(c.axes[&Axis::X].direction_sign, -1);
        assert_eq!(c.axes[&Axis::Y].direction_sign, 1);
        assert!(!c.axes.contains_key(&Axis::Z));
        assert_eq!(c.timeout_ms, 250);
        assert_eq!(c.reconnect_attempts, 3);
        assert!((c.amplitude_units_per_v - 40.95).abs() < 1e-12);
        assert!((c.max_amplitude_v() - 100.0).abs() < 1e-9);
        assert_eq!(c.max_frequency_hz, 18500.0);
    }

    #[test]
    fn rejections_name_the_field_and_range() {
        let cases = [
            ("driver = \"sim\"", "stage.driver = \"sim\""),
            (
                "timeout_ms = 0",
                "stage.timeout_ms = 0 is out of range: allowed 1 to 60000 ms",
            ),
            ("burst_s = 100.0", "stage.burst_s = 100"),
            (
                "amplitude_units_per_v = 5000.0",
                "stage.amplitude_units_per_v = 5000",
            ),
            ("min_frequency_hz = 0.5", "stage.min_frequency_hz = 0.5"),
            (
                "max_frequency_hz = 20000.0",
                "stage.max_frequency_hz = 20000",
            ),
            ("address = \"host:99999\"", "stage.address"),
            ("address = \":5000\"", "stage.address"),
            ("bogus = 1", "unknown field `bogus`"),
        ];
        for (line, want) in cases {
            let text = FULL.replacen("[axes.x]", &format!("{line}\n[axes.x]"), 1);
            // A repeated key is a TOML error; replace the original for keys in FULL.
            let text = if line.starts_with("driver") {
                text.replace("driver = \"smaract-mcs\"\n", "")
            } else if line.starts_with("timeout_ms") {
                text.replace("timeout_ms = 250\n", "")
            } else if line.starts_with("burst_s") {
                text.replace("burst_s = 0.25\n", "")
            } else if line.starts_with("address") {
                text.replace("address = \"192.168.1.200\"\n", "")
            } else {
                text
            };
            let e = SmaractConfig::from_toml_str(&text).unwrap_err().to_string();
            assert!(e.contains(want), "{line}: {e}");
        }
        let dup = FULL.replace("channel = 0", "channel = 2");
        let e = SmaractConfig::from_toml_str(&dup).unwrap_err().to_string();
        assert!(e.contains("stage.axes.y.channel = 2"), "{e}");
        assert!(e.contains("not used by axis x"), "{e}");
        let sign = FULL.replace("direction_sign = -1", "direction_sign = 2");
        let e = SmaractConfig::from_toml_str(&sign).unwrap_err().to_string();
        assert!(e.contains("stage.axes.x.direction_sign = 2"), "{e}");
        let axis = FULL.replace("[axes.y]", "[axes.w]");
        let e = SmaractConfig::from_toml_str(&axis).unwrap_err().to_string();
        assert!(e.contains("w"), "{e}");
    }

    #[test]
    fn addresses() {
        let mut c = SmaractConfig::new("127.0.0.1:4000");
        assert_eq!(c.socket_address().unwrap(), "127.0.0.1:4000");
        c.address = "[::1]".into();
        assert_eq!(c.socket_address().unwrap(), "[::1]:5000");
        c.address = "[::1]:7".into();
        assert_eq!(c.socket_address().unwrap(), "[::1]:7");
        c.address = "".into();
        assert!(c.validate().is_err());
        assert!(SmaractConfig::new("localhost").validate().is_ok());
    }
}
