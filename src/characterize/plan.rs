//! Sweep plans: which operating points (axis, direction, amplitude, frequency, repeat) are
//! measured, in which order, with what settling time and window, and the field-of-view check
//! that refuses a plan whose single points cannot stay inside the microscope's field.

use crate::axis::{Axis, Direction};
use crate::plant::MAX_AMPLITUDE_V;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Frequencies of the paper's characterization grid [Hz] (§III).
pub const PAPER_FREQUENCIES_HZ: [f64; 11] =
    [1.0, 3.0, 5.0, 7.0, 9.0, 11.0, 13.0, 15.0, 17.0, 19.0, 20.0];
/// Amplitudes of the paper's characterization grid [V] (§III).
pub const PAPER_AMPLITUDES_V: [f64; 5] = [35.0, 40.0, 60.0, 80.0, 90.0];

/// Order of the units within each axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum SweepOrder {
    /// Amplitude-major, then frequency, then repeat (then direction when paired).
    Grid,
    /// The grid order shuffled by a seeded generator (against drift bias); direction pairs stay
    /// together when `pair_directions` is set.
    Randomized { seed: u64 },
}

/// The microscope's field of view. Motion along x spans the width, along y (and z) the height.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FieldOfView {
    pub width_px: u32,
    pub height_px: u32,
    pub um_per_px: f64,
    /// Distance kept from each edge [µm] (room for the localizer's template).
    pub margin_um: f64,
}

impl Default for FieldOfView {
    /// ZEISS EVO frames of 610 × 460 px at 1 µm/px, 20 µm margin.
    fn default() -> Self {
        FieldOfView {
            width_px: 610,
            height_px: 460,
            um_per_px: 1.0,
            margin_um: 20.0,
        }
    }
}

impl FieldOfView {
    /// Extent of the field along an axis [µm].
    pub fn extent_um(&self, axis: Axis) -> f64 {
        let px = match axis {
            Axis::X => self.width_px,
            Axis::Y | Axis::Z => self.height_px,
        };
        px as f64 * self.um_per_px
    }

    /// Usable travel along an axis [µm]: extent minus both margins.
    pub fn usable_um(&self, axis: Axis) -> f64 {
        self.extent_um(axis) - 2.0 * self.margin_um
    }
}

/// Drive used to bring the probe back into the field between points.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RecentreSettings {
    pub amplitude_v: f64,
    pub frequency_hz: f64,
    /// Moves allowed (each followed by a position measurement) before giving up.
    pub max_moves: u32,
}

impl Default for RecentreSettings {
    fn default() -> Self {
        RecentreSettings {
            amplitude_v: 90.0,
            frequency_hz: 20.0,
            max_moves: 8,
        }
    }
}

/// A velocity characterization sweep.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SweepPlan {
    pub axes: Vec<Axis>,
    pub directions: Vec<Direction>,
    pub frequencies_hz: Vec<f64>,
    pub amplitudes_v: Vec<f64>,
    /// Time between applying a drive and starting the measurement [s].
    pub settle_s: f64,
    /// Measurement window [s].
    pub window_s: f64,
    /// Repeats per operating point (≥ 1).
    pub repeats: u32,
    pub order: SweepOrder,
    /// Measure forward then backward at the same (a, f, repeat), so the probe returns near its
    /// start and re-centring is rarely needed.
    pub pair_directions: bool,
    pub field_of_view: FieldOfView,
    /// Upper bound of |velocity| over the plan [µm/s], for the field-of-view check.
    pub max_speed_um_s: f64,
    pub recentre: RecentreSettings,
}

impl Default for SweepPlan {
    /// The paper grid on x and y, both directions, 2 s settling, 10 s window, one repeat.
    fn default() -> Self {
        SweepPlan {
            axes: Axis::PLANE.to_vec(),
            directions: Direction::BOTH.to_vec(),
            frequencies_hz: PAPER_FREQUENCIES_HZ.to_vec(),
            amplitudes_v: PAPER_AMPLITUDES_V.to_vec(),
            settle_s: 2.0,
            window_s: 10.0,
            repeats: 1,
            order: SweepOrder::Grid,
            pair_directions: true,
            field_of_view: FieldOfView::default(),
            max_speed_um_s: 25.0,
            recentre: RecentreSettings::default(),
        }
    }
}

/// One operating point and repeat: the unit of work of a sweep.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SweepUnit {
    pub axis: Axis,
    pub direction: Direction,
    pub amplitude_v: f64,
    pub frequency_hz: f64,
    pub repeat: u32,
    /// Stable key, e.g. `sweep/y/forward/a=90/f=20/r=0` (see [`unit_key`]).
    pub key: String,
}

/// The stable key of a unit: `sweep/<axis>/<direction>/a=<V>/f=<Hz>/r=<repeat>`, numbers in
/// Rust's shortest round-trip form (`90`, `37.5`).
pub fn unit_key(
    axis: Axis,
    direction: Direction,
    amplitude_v: f64,
    frequency_hz: f64,
    repeat: u32,
) -> String {
    format!("sweep/{axis}/{direction}/a={amplitude_v}/f={frequency_hz}/r={repeat}")
}

/// Invalid plans.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    #[error("invalid sweep plan `{field}`: {reason}")]
    Invalid { field: &'static str, reason: String },
    #[error(
        "unit {key} does not fit in the field of view: at max_speed_um_s = {max_speed_um_s} it \
         may travel {travel_um:.1} µm over settling + window + one drive period \
         ({duration_s:.3} s), but the field leaves {usable_um:.1} µm along {axis} ({extent_um} \
         µm minus 2 × {margin_um} µm margin); shorten settle_s or window_s, or lower \
         max_speed_um_s if the stage is slower"
    )]
    DoesNotFit {
        key: String,
        axis: Axis,
        max_speed_um_s: f64,
        duration_s: f64,
        travel_um: f64,
        usable_um: f64,
        extent_um: f64,
        margin_um: f64,
    },
}

fn invalid(field: &'static str, reason: impl Into<String>) -> PlanError {
    PlanError::Invalid {
        field,
        reason: reason.into(),
    }
}

fn check_list(
    field: &'static str,
    values: &[f64],
    ok: impl Fn(f64) -> bool,
    allowed: &str,
) -> Result<(), PlanError> {
    if values.is_empty() {
        return Err(invalid(field, "empty list"));
    }
    for (k, &v) in values.iter().enumerate() {
        if !v.is_finite() || !ok(v) {
            return Err(invalid(
                field,
                format!("element {k} = {v}; allowed {allowed}"),
            ));
        }
        if values[..k].contains(&v) {
            return Err(invalid(field, format!("element {k} = {v} is a duplicate")));
        }
    }
    Ok(())
}

fn check_labels<T: PartialEq + std::fmt::Display>(
    field: &'static str,
    values: &[T],
) -> Result<(), PlanError> {
    if values.is_empty() {
        return Err(invalid(field, "empty list"));
    }
    for (k, v) in values.iter().enumerate() {
        if values[..k].contains(v) {
            return Err(invalid(field, format!("`{v}` appears twice")));
        }
    }
    Ok(())
}

impl SweepPlan {
    /// Longest time a unit drives the axis before stopping: settling + window + one period for
    /// the stop to take effect [s].
    pub fn unit_duration_s(&self, frequency_hz: f64) -> f64 {
        self.settle_s + self.window_s + 1.0 / frequency_hz
    }

    /// Worst-case travel of a unit at `max_speed_um_s` [µm].
    pub fn unit_travel_um(&self, frequency_hz: f64) -> f64 {
        self.max_speed_um_s * self.unit_duration_s(frequency_hz)
    }

    /// Checks every field and the field-of-view constraint of every unit.
    pub fn validate(&self) -> Result<(), PlanError> {
        check_labels("axes", &self.axes)?;
        check_labels("directions", &self.directions)?;
        check_list(
            "frequencies_hz",
            &self.frequencies_hz,
            |f| f > 0.0,
            "frequencies > 0 Hz",
        )?;
        check_list(
            "amplitudes_v",
            &self.amplitudes_v,
            |a| (0.0..=MAX_AMPLITUDE_V).contains(&a),
            &format!("amplitudes in [0, {MAX_AMPLITUDE_V}] V"),
        )?;
        if !self.settle_s.is_finite() || self.settle_s < 0.0 {
            return Err(invalid(
                "settle_s",
                format!("{} s; allowed ≥ 0 s", self.settle_s),
            ));
        }
        if !self.window_s.is_finite() || self.window_s <= 0.0 {
            return Err(invalid(
                "window_s",
                format!("{} s; allowed > 0 s", self.window_s),
            ));
        }
        if self.repeats == 0 {
            return Err(invalid("repeats", "0; at least 1 needed"));
        }
        if !self.max_speed_um_s.is_finite() || self.max_speed_um_s <= 0.0 {
            return Err(invalid(
                "max_speed_um_s",
                format!("{} µm/s; allowed > 0", self.max_speed_um_s),
            ));
        }
        let fov = &self.field_of_view;
        if !fov.um_per_px.is_finite() || fov.um_per_px <= 0.0 {
            return Err(invalid(
                "field_of_view.um_per_px",
                format!("{}; allowed > 0 µm/px", fov.um_per_px),
            ));
        }
        if fov.width_px == 0 || fov.height_px == 0 {
            return Err(invalid(
                "field_of_view",
                "width_px and height_px must be > 0",
            ));
        }
        if !fov.margin_um.is_finite() || fov.margin_um < 0.0 {
            return Err(invalid(
                "field_of_view.margin_um",
                format!("{} µm; allowed ≥ 0", fov.margin_um),
            ));
        }
        let rc = &self.recentre;
        if !(rc.amplitude_v.is_finite()
            && rc.amplitude_v > 0.0
            && rc.amplitude_v <= MAX_AMPLITUDE_V)
        {
            return Err(invalid(
                "recentre.amplitude_v",
                format!("{} V; allowed (0, {MAX_AMPLITUDE_V}] V", rc.amplitude_v),
            ));
        }
        if !rc.frequency_hz.is_finite() || rc.frequency_hz <= 0.0 {
            return Err(invalid(
                "recentre.frequency_hz",
                format!("{} Hz; allowed > 0 Hz", rc.frequency_hz),
            ));
        }
        if rc.max_moves == 0 {
            return Err(invalid("recentre.max_moves", "0; at least 1 needed"));
        }
        for &axis in &self.axes {
            let usable = fov.usable_um(axis);
            for &f in &self.frequencies_hz {
                let travel = self.unit_travel_um(f);
                if travel > usable {
                    let a = self.amplitudes_v[0];
                    return Err(PlanError::DoesNotFit {
                        key: unit_key(axis, self.directions[0], a, f, 0),
                        axis,
                        max_speed_um_s: self.max_speed_um_s,
                        duration_s: self.unit_duration_s(f),
                        travel_um: travel,
                        usable_um: usable,
                        extent_um: fov.extent_um(axis),
                        margin_um: fov.margin_um,
                    });
                }
            }
        }
        Ok(())
    }

    /// Stage time of the units without re-centring and probe overheads [s]: Σ (settle + window +
    /// one period), for progress estimates.
    pub fn estimated_duration_s(&self) -> f64 {
        let per_f: f64 = self
            .frequencies_hz
            .iter()
            .map(|&f| self.unit_duration_s(f))
            .sum();
        per_f
            * (self.axes.len() * self.directions.len() * self.amplitudes_v.len()) as f64
            * self.repeats as f64
    }

    /// Number of units (operating points × repeats).
    pub fn unit_count(&self) -> usize {
        self.axes.len()
            * self.directions.len()
            * self.amplitudes_v.len()
            * self.frequencies_hz.len()
            * self.repeats as usize
    }

    /// All units in execution order, after validation. Axes are run one after the other in the
    /// order given.
    pub fn units(&self) -> Result<Vec<SweepUnit>, PlanError> {
        self.validate()?;
        let mut rng = match self.order {
            SweepOrder::Grid => None,
            SweepOrder::Randomized { seed } => Some(ChaCha8Rng::seed_from_u64(seed)),
        };
        let unit = |axis, direction, a, f, r| SweepUnit {
            axis,
            direction,
            amplitude_v: a,
            frequency_hz: f,
            repeat: r,
            key: unit_key(axis, direction, a, f, r),
        };
        let mut out = Vec::with_capacity(self.unit_count());
        for &axis in &self.axes {
            // Blocks are shuffled as a whole: a direction pair, or a single unit.
            let mut blocks: Vec<Vec<SweepUnit>> = Vec::new();
            let points = || {
                self.amplitudes_v.iter().flat_map(move |&a| {
                    self.frequencies_hz
                        .iter()
                        .flat_map(move |&f| (0..self.repeats).map(move |r| (a, f, r)))
                })
            };
            if self.pair_directions {
                for (a, f, r) in points() {
                    blocks.push(
                        self.directions
                            .iter()
                            .map(|&d| unit(axis, d, a, f, r))
                            .collect(),
                    );
                }
            } else {
                for &d in &self.directions {
                    for (a, f, r) in points() {
                        blocks.push(vec![unit(axis, d, a, f, r)]);
                    }
                }
            }
            if let Some(rng) = rng.as_mut() {
                blocks.shuffle(rng);
            }
            out.extend(blocks.into_iter().flatten());
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_plan_is_the_paper_grid() {
        let p = SweepPlan::default();
        let u = p.units().unwrap();
        assert_eq!(u.len(), 220);
        // 20 × 11 × 12 s + 20 × Σ 1/f.
        let inv: f64 = PAPER_FREQUENCIES_HZ.iter().map(|f| 1.0 / f).sum();
        assert!((p.estimated_duration_s() - (20.0 * 11.0 * 12.0 + 20.0 * inv)).abs() < 1e-9);
        assert_eq!(u[0].key, "sweep/x/forward/a=35/f=1/r=0");
        assert_eq!(u[1].key, "sweep/x/backward/a=35/f=1/r=0");
        assert_eq!(u[219].key, "sweep/y/backward/a=90/f=20/r=0");
        let mut keys: Vec<&str> = u.iter().map(|u| u.key.as_str()).collect();
        keys.sort();
        keys.dedup();
        assert_eq!(keys.len(), 220);
    }

    #[test]
    fn randomized_order_is_seeded_and_keeps_pairs() {
        let p = SweepPlan {
            order: SweepOrder::Randomized { seed: 7 },
            ..SweepPlan::default()
        };
        let a = p.units().unwrap();
        assert_eq!(a, p.units().unwrap());
        let grid = SweepPlan::default().units().unwrap();
        assert_ne!(a, grid);
        let mut ak: Vec<_> = a.iter().map(|u| u.key.clone()).collect();
        let mut gk: Vec<_> = grid.iter().map(|u| u.key.clone()).collect();
        ak.sort();
        gk.sort();
        assert_eq!(ak, gk);
        for pair in a.chunks(2) {
            assert_eq!(pair[0].direction, Direction::Forward);
            assert_eq!(pair[1].direction, Direction::Backward);
            assert_eq!(
                (pair[0].amplitude_v, pair[0].frequency_hz),
                (pair[1].amplitude_v, pair[1].frequency_hz)
            );
        }
        // Axes stay in blocks.
        assert!(a[..110].iter().all(|u| u.axis == Axis::X));
        let other = SweepPlan {
            order: SweepOrder::Randomized { seed: 8 },
            ..SweepPlan::default()
        };
        assert_ne!(a, other.units().unwrap());
    }

    #[test]
    fn plans_that_cannot_fit_are_refused() {
        let p = SweepPlan {
            window_s: 20.0,
            ..SweepPlan::default()
        };
        // 25 µm/s × (2 + 20 + 1) s = 575 µm > 610 − 40 = 570 µm along x.
        let e = p.validate().unwrap_err();
        let s = e.to_string();
        assert!(matches!(e, PlanError::DoesNotFit { .. }), "{s}");
        assert!(
            s.contains("sweep/x/forward/a=35/f=1/r=0")
                && s.contains("575.0 µm")
                && s.contains("570.0 µm"),
            "{s}"
        );
        // The y extent (460 µm) is shorter than x.
        let p = SweepPlan {
            axes: vec![Axis::Y],
            window_s: 16.0,
            ..SweepPlan::default()
        };
        assert!(p.validate().unwrap_err().to_string().contains("along y"));
        let p = SweepPlan {
            axes: vec![Axis::Y],
            window_s: 16.0,
            max_speed_um_s: 20.0,
            ..SweepPlan::default()
        };
        p.validate().unwrap();
    }

    #[test]
    fn invalid_fields_are_named() {
        let cases: Vec<(SweepPlan, &str)> = vec![
            (
                SweepPlan {
                    frequencies_hz: vec![],
                    ..Default::default()
                },
                "`frequencies_hz`: empty list",
            ),
            (
                SweepPlan {
                    frequencies_hz: vec![1.0, 1.0],
                    ..Default::default()
                },
                "element 1 = 1 is a duplicate",
            ),
            (
                SweepPlan {
                    amplitudes_v: vec![200.0],
                    ..Default::default()
                },
                "`amplitudes_v`: element 0 = 200",
            ),
            (
                SweepPlan {
                    window_s: 0.0,
                    ..Default::default()
                },
                "`window_s`",
            ),
            (
                SweepPlan {
                    repeats: 0,
                    ..Default::default()
                },
                "`repeats`",
            ),
            (
                SweepPlan {
                    axes: vec![Axis::X, Axis::X],
                    ..Default::default()
                },
                "`x` appears twice",
            ),
            (
                SweepPlan {
                    max_speed_um_s: -1.0,
                    ..Default::default()
                },
                "`max_speed_um_s`",
            ),
        ];
        for (p, needle) in cases {
            let e = p.validate().unwrap_err().to_string();
            assert!(e.contains(needle), "{e} lacks {needle}");
        }
    }

    #[test]
    fn plan_parses_from_partial_toml_with_defaults() {
        let p: SweepPlan = toml::from_str(
            "axes = [\"y\"]\nrepeats = 2\norder = { kind = \"randomized\", seed = 3 }\n",
        )
        .unwrap();
        assert_eq!(p.axes, vec![Axis::Y]);
        assert_eq!(p.unit_count(), 2 * 55 * 2);
        assert_eq!(p.order, SweepOrder::Randomized { seed: 3 });
        assert_eq!(p.frequencies_hz, PAPER_FREQUENCIES_HZ.to_vec());
        assert!(toml::from_str::<SweepPlan>("windw_s = 3.0").is_err());
    }
}
