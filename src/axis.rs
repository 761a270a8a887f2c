//! Axis and motion-direction labels shared by the plant, the sweeps, the velocity maps and the
//! controller. They are plain data with stable text forms (`"x"`, `"forward"`) used in tables,
//! parameter files and scripts.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// One actuated axis of the Cartesian nanorobot. X and Y span the control plane; Z carries the
/// AFM probe.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Axis {
    X,
    Y,
    Z,
}

impl Axis {
    pub const ALL: [Axis; 3] = [Axis::X, Axis::Y, Axis::Z];
    /// The two axes of the control plane (paper §IV: holonomic motion in the XY plane).
    pub const PLANE: [Axis; 2] = [Axis::X, Axis::Y];

    pub fn index(self) -> usize {
        match self {
            Axis::X => 0,
            Axis::Y => 1,
            Axis::Z => 2,
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Axis::X => "x",
            Axis::Y => "y",
            Axis::Z => "z",
        }
    }
}

impl fmt::Display for Axis {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Error for an unknown axis or direction label.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown {kind} `{label}` (expected one of: {expected})")]
pub struct LabelError {
    pub kind: &'static str,
    pub label: String,
    pub expected: &'static str,
}

impl FromStr for Axis {
    type Err = LabelError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "x" => Ok(Axis::X),
            "y" => Ok(Axis::Y),
            "z" => Ok(Axis::Z),
            _ => Err(LabelError {
                kind: "axis",
                label: s.to_string(),
                expected: "x, y, z",
            }),
        }
    }
}

/// Direction of motion along an axis, set by the slope sign of the sawtooth: `Forward` moves
/// towards +axis (slow rising ramp, fast fall), `Backward` towards −axis. Sign convention used
/// everywhere: forward velocities are positive, backward velocities negative.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Direction {
    Forward,
    Backward,
}

impl Direction {
    pub const BOTH: [Direction; 2] = [Direction::Forward, Direction::Backward];

    /// +1 for forward, −1 for backward (the paper's d_h ∈ {+, −}).
    pub fn sign(self) -> f64 {
        match self {
            Direction::Forward => 1.0,
            Direction::Backward => -1.0,
        }
    }

    /// The direction whose sign matches `value` (zero counts as forward).
    pub fn from_sign(value: f64) -> Direction {
        if value < 0.0 {
            Direction::Backward
        } else {
            Direction::Forward
        }
    }

    pub fn reversed(self) -> Direction {
        match self {
            Direction::Forward => Direction::Backward,
            Direction::Backward => Direction::Forward,
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Direction::Forward => "forward",
            Direction::Backward => "backward",
        }
    }
}

impl fmt::Display for Direction {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Direction {
    type Err = LabelError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "forward" | "+" | "fwd" => Ok(Direction::Forward),
            "backward" | "-" | "bwd" => Ok(Direction::Backward),
            _ => Err(LabelError {
                kind: "direction",
                label: s.to_string(),
                expected: "forward, backward (or +, -)",
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn labels_round_trip() {
        for a in Axis::ALL {
            assert_eq!(a.as_str().parse::<Axis>().unwrap(), a);
        }
        for d in Direction::BOTH {
            assert_eq!(d.as_str().parse::<Direction>().unwrap(), d);
            assert_eq!(Direction::from_sign(d.sign()), d);
        }
        let err = "w".parse::<Axis>().unwrap_err().to_string();
        assert!(err.contains("unknown axis `w`"), "{err}");
    }
}

/// Value of a velocity model at one operating point with its partial derivatives, as used by the
/// LTV prediction model (paper eq. 4).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct VelocitySample {
    /// v = F(a, f) [µm/s], signed (forward positive).
    pub velocity_um_s: f64,
    /// ∂F/∂a [µm/s per V].
    pub d_da_um_s_per_v: f64,
    /// ∂F/∂f [µm/s per Hz].
    pub d_df_um_s_per_hz: f64,
}

/// Steady velocity of an axis under a sawtooth drive, F_h^{d}(a, f) (paper eq. 2). Implemented by
/// fitted polynomial maps; used by the ideal kinematic stage and by the MPC prediction model.
pub trait VelocityModel: Send + Sync {
    fn sample(
        &self,
        axis: Axis,
        direction: Direction,
        amplitude_v: f64,
        frequency_hz: f64,
    ) -> VelocitySample;

    fn velocity_um_s(
        &self,
        axis: Axis,
        direction: Direction,
        amplitude_v: f64,
        frequency_hz: f64,
    ) -> f64 {
        self.sample(axis, direction, amplitude_v, frequency_hz)
            .velocity_um_s
    }
}
