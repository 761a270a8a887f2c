//! Disc obstacles and the elements the paper derives from them relative to a path (§IV, §VI):
//! covering radius r_c, safety radius r_s > r_c, the switching radii r_h1 = 3 r_c and
//! r_h2 = 2 r_c, the projection P_c of the centre C on Γ with its Frenet frame {P_c, v_c, j_c},
//! the border line l_border (tangent to the r_s circle, parallel to j_c, at positive abscissa
//! along v_c), its intersection P_b with Γ, and γ, the vector from the tip P to its orthogonal
//! projection on l_border.

use super::path::{add, dot, norm, scale, sub, FrenetFrame, Path, Vec2};
use super::GeometryError;
use serde::{Deserialize, Serialize};

/// A static obstacle: covering disc (centre, r_c) and the safety radius r_s the controller
/// promises to keep (ρ ≥ r_s).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Obstacle {
    center_um: Vec2,
    r_c_um: f64,
    r_s_um: f64,
}

impl Obstacle {
    /// Validates r_c > 0 and r_s > r_c.
    pub fn new(center_um: Vec2, r_c_um: f64, r_s_um: f64) -> Result<Obstacle, GeometryError> {
        if !center_um[0].is_finite() || !center_um[1].is_finite() {
            return Err(GeometryError::OutOfRange {
                field: "center_um",
                value: if center_um[0].is_finite() {
                    center_um[1]
                } else {
                    center_um[0]
                },
                allowed: "finite coordinates".into(),
            });
        }
        if !r_c_um.is_finite() || r_c_um <= 0.0 {
            return Err(GeometryError::OutOfRange {
                field: "r_c_um",
                value: r_c_um,
                allowed: "greater than 0 µm".into(),
            });
        }
        if !r_s_um.is_finite() || r_s_um <= r_c_um {
            return Err(GeometryError::OutOfRange {
                field: "r_s_um",
                value: r_s_um,
                allowed: format!("greater than r_c_um = {r_c_um} µm"),
            });
        }
        Ok(Obstacle {
            center_um,
            r_c_um,
            r_s_um,
        })
    }

    pub fn center_um(&self) -> Vec2 {
        self.center_um
    }
    pub fn r_c_um(&self) -> f64 {
        self.r_c_um
    }
    pub fn r_s_um(&self) -> f64 {
        self.r_s_um
    }
    /// r_h1 = 3 r_c (§VI).
    pub fn r_h1_um(&self) -> f64 {
        3.0 * self.r_c_um
    }
    /// r_h2 = 2 r_c (§VI).
    pub fn r_h2_um(&self) -> f64 {
        2.0 * self.r_c_um
    }
    /// ρ = ‖P − C‖ [µm].
    pub fn rho_um(&self, p_um: Vec2) -> f64 {
        norm(sub(p_um, self.center_um))
    }
    /// True if the safety discs of two obstacles intersect (the case the paper excludes).
    pub fn safety_overlaps(&self, other: &Obstacle) -> bool {
        norm(sub(self.center_um, other.center_um)) < self.r_s_um + other.r_s_um
    }

    /// The derived elements relative to `path`.
    pub fn relative_to(&self, path: &Path) -> ObstacleFrame {
        let pr = path.project(self.center_um);
        let frame_c = path.frame_at(pr.s_um);
        // l_border: {q : (q − P_c)·v_c = r_s}, because (C − P_c) ⟂ v_c at an interior projection.
        // Use the exact offset (C − P_c)·v_c as well, which is nonzero only when C projects on
        // an end point of the path.
        let border_offset_um =
            self.r_s_um + dot(sub(self.center_um, frame_c.origin_um), frame_c.tangent);
        // P_b: first crossing of l_border by Γ after P_c.
        let crossing = |s: f64| {
            dot(sub(path.point_at(s), frame_c.origin_um), frame_c.tangent) - border_offset_um
        };
        let step = path.step_um();
        let mut s_b = None;
        let mut s = pr.s_um;
        let mut prev = crossing(s);
        while s < path.length_um() {
            let s_next = (s + step).min(path.length_um());
            let cur = crossing(s_next);
            if prev < 0.0 && cur >= 0.0 {
                let u = prev / (prev - cur);
                s_b = Some(s + u * (s_next - s));
                break;
            }
            prev = cur;
            s = s_next;
        }
        ObstacleFrame {
            obstacle: *self,
            frame_c,
            border_offset_um,
            s_b_um: s_b,
            p_b_um: s_b.map(|s| path.point_at(s)),
            r_h1_um: self.r_h1_um(),
            r_h2_um: self.r_h2_um(),
        }
    }
}

/// An obstacle with its path-relative elements (P_c, v_c, j_c, l_border, P_b).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObstacleFrame {
    pub obstacle: Obstacle,
    /// Frenet frame {P_c, v_c, j_c} at the projection of C on Γ.
    pub frame_c: FrenetFrame,
    /// Abscissa of l_border along v_c measured from P_c [µm] (= r_s for an interior P_c).
    pub border_offset_um: f64,
    /// Arclength of P_b (None when Γ ends before crossing l_border).
    pub s_b_um: Option<f64>,
    /// P_b = l_border ∩ Γ.
    pub p_b_um: Option<Vec2>,
    /// Switching radii in effect [µm]: [`Obstacle::relative_to`] sets the paper's r_h1 = 3 r_c
    /// and r_h2 = 2 r_c; the controller may widen them per step
    /// (`MpcConfig::avoidance_lead_periods`).
    pub r_h1_um: f64,
    pub r_h2_um: f64,
}

impl ObstacleFrame {
    /// v_b: the tangent of the frame at P_b, whose j_b is parallel to j_c, hence v_b = v_c.
    pub fn v_b(&self) -> Vec2 {
        self.frame_c.tangent
    }

    /// γ: vector from P to its orthogonal projection on l_border [µm].
    pub fn gamma_um(&self, p_um: Vec2) -> Vec2 {
        let v = self.frame_c.tangent;
        let abscissa = dot(sub(p_um, self.frame_c.origin_um), v);
        scale(v, self.border_offset_um - abscissa)
    }

    /// γ·v_b [µm]: positive while P has not yet crossed l_border (obstacle still ahead or
    /// alongside), ≤ 0 once the avoidance is complete.
    pub fn gamma_dot_vb_um(&self, p_um: Vec2) -> f64 {
        dot(self.gamma_um(p_um), self.v_b())
    }

    /// The orthogonal projection of P on l_border.
    pub fn border_projection_um(&self, p_um: Vec2) -> Vec2 {
        add(p_um, self.gamma_um(p_um))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validation_names_fields() {
        let e = Obstacle::new([0.0, 0.0], 18.0, 17.0)
            .unwrap_err()
            .to_string();
        assert!(e.contains("r_s_um") && e.contains("r_c_um = 18"), "{e}");
        assert!(Obstacle::new([0.0, 0.0], 0.0, 1.0).is_err());
        assert!(Obstacle::new([f64::NAN, 0.0], 1.0, 2.0).is_err());
    }

    #[test]
    fn derived_elements_on_a_line() {
        let path = Path::line([0.0, 0.0], [300.0, 0.0]).unwrap();
        let o = Obstacle::new([150.0, 5.0], 18.0, 20.0).unwrap();
        assert_eq!(o.r_h1_um(), 54.0);
        assert_eq!(o.r_h2_um(), 36.0);
        let f = o.relative_to(&path);
        assert!((f.frame_c.origin_um[0] - 150.0).abs() < 1e-9);
        assert!((f.frame_c.tangent[0] - 1.0).abs() < 1e-12);
        assert!((f.border_offset_um - 20.0).abs() < 1e-9);
        let pb = f.p_b_um.unwrap();
        assert!((pb[0] - 170.0).abs() < 1e-6 && pb[1].abs() < 1e-9);
        // Before the border γ·v_b > 0, after it ≤ 0.
        assert!((f.gamma_dot_vb_um([100.0, 3.0]) - 70.0).abs() < 1e-9);
        assert!(f.gamma_dot_vb_um([171.0, -3.0]) < 0.0);
        let q = f.border_projection_um([100.0, 3.0]);
        assert!((q[0] - 170.0).abs() < 1e-9 && (q[1] - 3.0).abs() < 1e-12);
    }

    proptest::proptest! {
        #![proptest_config(crate::device::testing::proptest_config(48))]
        #[test]
        fn border_elements_are_consistent_on_a_sinusoid(
            cx in 60.0f64..300.0, cy in -40.0f64..40.0, px in 0.0f64..400.0, py in -60.0f64..60.0
        ) {
            let path = Path::sinusoid([0.0, 0.0], 400.0, 30.0, 200.0).unwrap();
            let o = Obstacle::new([cx, cy], 10.0, 12.0).unwrap();
            let f = o.relative_to(&path);
            let (v, j) = (f.frame_c.tangent, f.frame_c.normal);
            // P_c is the closest point of Γ to C.
            proptest::prop_assert!((norm(sub(o.center_um(), f.frame_c.origin_um))
                - path.distance_um(o.center_um())).abs() < 1e-9);
            // γ is parallel to v_c and P + γ lies on l_border, which is tangent to the r_s circle.
            let p = [px, py];
            let g = f.gamma_um(p);
            proptest::prop_assert!(dot(g, j).abs() < 1e-9);
            let q = f.border_projection_um(p);
            proptest::prop_assert!((dot(sub(q, f.frame_c.origin_um), v) - f.border_offset_um).abs() < 1e-9);
            proptest::prop_assert!((dot(sub(q, o.center_um()), v) - o.r_s_um()).abs() < 1e-6);
            // P_b, when it exists, is on Γ and on l_border.
            if let (Some(sb), Some(pb)) = (f.s_b_um, f.p_b_um) {
                proptest::prop_assert!(sb >= f.frame_c.s_um);
                proptest::prop_assert!(path.distance_um(pb) < 1e-6);
                proptest::prop_assert!((dot(sub(pb, f.frame_c.origin_um), v) - f.border_offset_um).abs() < 1e-3);
            }
        }
    }

    #[test]
    fn overlap_detection() {
        let a = Obstacle::new([0.0, 0.0], 18.0, 20.0).unwrap();
        let b = Obstacle::new([30.0, 0.0], 18.0, 20.0).unwrap();
        let c = Obstacle::new([41.0, 0.0], 18.0, 20.0).unwrap();
        assert!(a.safety_overlaps(&b));
        assert!(!a.safety_overlaps(&c));
    }
}
