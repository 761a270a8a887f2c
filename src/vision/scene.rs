//! The world seen by the simulated SEM, in world (= stage) coordinates [µm]: a seeded procedural
//! substrate texture, static particles (the objects that become obstacles) and the AFM probe, a
//! cantilever silhouette whose tip point is the position being controlled.
//!
//! The substrate is multi-octave value noise on a world-anchored lattice (lattice values come
//! from a hash keyed by a ChaCha draw of the seed), so any tile of the world renders identically
//! whatever its extent. The probe is a convex pentagon (triangular tip + beam) shaded with the SEM
//! edge effect (edges brighter than the body).

use super::{check_positive, check_range, VisionError};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Procedural substrate texture.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SubstrateConfig {
    /// Mean grey level of the substrate (full scale 0..1).
    pub mean: f64,
    /// Peak deviation of the texture around the mean (full scale).
    pub amplitude: f64,
    /// Size of the coarsest texture features [µm]; finer octaves are 1/2, 1/4, 1/8 of it.
    pub feature_size_um: f64,
}

impl Default for SubstrateConfig {
    fn default() -> Self {
        SubstrateConfig {
            mean: 0.35,
            amplitude: 0.06,
            feature_size_um: 24.0,
        }
    }
}

/// The AFM probe seen from above: a beam of width `width_um` ending in a triangular tip of
/// length `tip_length_um`; the tip point (apex) is the tracked position.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ProbeConfig {
    /// Beam width [µm].
    pub width_um: f64,
    /// Length of the triangular end, apex to beam [µm].
    pub tip_length_um: f64,
    /// Length of the beam behind the triangle [µm] (long enough to leave the image).
    pub body_length_um: f64,
    /// Direction from the tip towards the beam, in image coordinates [deg] (0 = +x, 90 = +y,
    /// i.e. down the image). The default −60° points up and to the right.
    pub body_direction_deg: f64,
    /// Grey level of the beam body (full scale).
    pub body_intensity: f64,
    /// Grey level at the silhouette edge (SEM edge effect, full scale).
    pub edge_intensity: f64,
    /// Decay length of the edge brightening inside the silhouette [µm].
    pub edge_width_um: f64,
}

impl Default for ProbeConfig {
    fn default() -> Self {
        ProbeConfig {
            width_um: 30.0,
            tip_length_um: 24.0,
            body_length_um: 1200.0,
            body_direction_deg: -60.0,
            body_intensity: 0.6,
            edge_intensity: 0.92,
            edge_width_um: 2.5,
        }
    }
}

/// A static particle on the substrate (a disc), a candidate obstacle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Particle {
    /// Centre in world coordinates [µm].
    pub center_um: [f64; 2],
    /// Radius [µm].
    pub radius_um: f64,
    /// Grey level of the particle rim (full scale); the centre is 10 % darker.
    #[serde(default = "default_particle_intensity")]
    pub intensity: f64,
}

fn default_particle_intensity() -> f64 {
    0.85
}

impl Particle {
    pub fn new(center_um: [f64; 2], radius_um: f64) -> Particle {
        Particle {
            center_um,
            radius_um,
            intensity: default_particle_intensity(),
        }
    }

    /// `count` non-overlapping particles with radii uniform in `radius_um`, centres uniform in the
    /// rectangle `area_um = [x0, y0, x1, y1]`, at least `gap_um` apart edge to edge. Seeded.
    /// Fails when the particles do not fit after many attempts.
    pub fn random_set(
        seed: u64,
        count: usize,
        radius_um: [f64; 2],
        area_um: [f64; 4],
        gap_um: f64,
    ) -> Result<Vec<Particle>, VisionError> {
        check_positive("radius_um[0]", radius_um[0], 1.0e6, " µm")?;
        check_range("radius_um[1]", radius_um[1], radius_um[0], 1.0e6, " µm")?;
        check_range("gap_um", gap_um, 0.0, 1.0e6, " µm")?;
        if !(area_um[2] > area_um[0] && area_um[3] > area_um[1]) {
            return Err(VisionError::InvalidSetting {
                field: "area_um".into(),
                reason: format!(
                    "{area_um:?} is not a rectangle [x0, y0, x1, y1] with x1 > x0, y1 > y0"
                ),
            });
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut out: Vec<Particle> = Vec::with_capacity(count);
        let mut attempts = 0usize;
        while out.len() < count {
            attempts += 1;
            if attempts > 10_000 * count.max(1) {
                return Err(VisionError::InvalidSetting {
                    field: "count".into(),
                    reason: format!("{count} particles do not fit in {area_um:?}"),
                });
            }
            let r = if radius_um[1] > radius_um[0] {
                rng.random_range(radius_um[0]..radius_um[1])
            } else {
                radius_um[0]
            };
            let c = [
                rng.random_range(area_um[0]..area_um[2]),
                rng.random_range(area_um[1]..area_um[3]),
            ];
            let clear = out.iter().all(|p| {
                let d = ((p.center_um[0] - c[0]).powi(2) + (p.center_um[1] - c[1]).powi(2)).sqrt();
                d >= p.radius_um + r + gap_um
            });
            if clear {
                out.push(Particle::new(c, r));
            }
        }
        Ok(out)
    }
}

/// Everything the microscope sees.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SceneConfig {
    /// Seed of the substrate texture.
    pub seed: u64,
    pub substrate: SubstrateConfig,
    pub probe: ProbeConfig,
    pub particles: Vec<Particle>,
}

impl SceneConfig {
    /// Checks every setting, naming the field and its allowed range.
    pub fn validate(&self) -> Result<(), VisionError> {
        let s = &self.substrate;
        check_range("substrate.mean", s.mean, 0.0, 1.0, "")?;
        check_range("substrate.amplitude", s.amplitude, 0.0, 0.5, "")?;
        check_positive("substrate.feature_size_um", s.feature_size_um, 1.0e5, " µm")?;
        let p = &self.probe;
        check_positive("probe.width_um", p.width_um, 1.0e5, " µm")?;
        check_positive("probe.tip_length_um", p.tip_length_um, 1.0e5, " µm")?;
        check_positive("probe.body_length_um", p.body_length_um, 1.0e6, " µm")?;
        check_range(
            "probe.body_direction_deg",
            p.body_direction_deg,
            -360.0,
            360.0,
            " deg",
        )?;
        check_range("probe.body_intensity", p.body_intensity, 0.0, 1.0, "")?;
        check_range("probe.edge_intensity", p.edge_intensity, 0.0, 1.0, "")?;
        check_positive("probe.edge_width_um", p.edge_width_um, 1.0e4, " µm")?;
        for q in &self.particles {
            check_range(
                "particles.center_um[0]",
                q.center_um[0],
                -1.0e9,
                1.0e9,
                " µm",
            )?;
            check_range(
                "particles.center_um[1]",
                q.center_um[1],
                -1.0e9,
                1.0e9,
                " µm",
            )?;
            check_positive("particles.radius_um", q.radius_um, 1.0e6, " µm")?;
            check_range("particles.intensity", q.intensity, 0.0, 1.0, "")?;
        }
        Ok(())
    }
}

/// Substrate texture generator (value-noise fBm on a hashed world lattice).
#[derive(Debug, Clone)]
pub(crate) struct Substrate {
    key: u64,
    mean: f64,
    amplitude: f64,
    feature_size_um: f64,
}

const OCTAVES: usize = 4;

impl Substrate {
    pub(crate) fn new(seed: u64, cfg: &SubstrateConfig) -> Substrate {
        let key = rand::Rng::next_u64(&mut ChaCha8Rng::seed_from_u64(seed));
        Substrate {
            key,
            mean: cfg.mean,
            amplitude: cfg.amplitude,
            feature_size_um: cfg.feature_size_um,
        }
    }

    /// Lattice value in [−1, 1] at integer node (ix, iy) of octave `o` (splitmix64 finalizer).
    fn lattice(&self, o: usize, ix: i64, iy: i64) -> f64 {
        let mut z = self
            .key
            .wrapping_add((o as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15))
            .wrapping_add((ix as u64).wrapping_mul(0xBF58_476D_1CE4_E5B9))
            .wrapping_add((iy as u64).wrapping_mul(0x94D0_49BB_1331_11EB));
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 52) as f64 - 1.0
    }

    /// Texture tile: grey levels at world points `origin_um + (c, r) · scale_um` for
    /// c < width, r < height, row-major.
    pub(crate) fn tile(
        &self,
        origin_um: [f64; 2],
        scale_um: f64,
        width: usize,
        height: usize,
    ) -> Vec<f32> {
        let mut acc = vec![0.0f64; width * height];
        let mut norm = 0.0;
        let mut wx = vec![(0i64, 0.0f64); width];
        for o in 0..OCTAVES {
            let cell = self.feature_size_um / (1u64 << o) as f64;
            let amp = 0.5f64.powi(o as i32);
            norm += amp;
            for (c, w) in wx.iter_mut().enumerate() {
                let u = (origin_um[0] + c as f64 * scale_um) / cell;
                let f = u.floor();
                *w = (f as i64, smooth(u - f));
            }
            for r in 0..height {
                let v = (origin_um[1] + r as f64 * scale_um) / cell;
                let fv = v.floor();
                let iy = fv as i64;
                let sy = smooth(v - fv);
                let row = &mut acc[r * width..(r + 1) * width];
                let mut cached = (i64::MIN, [0.0; 4]);
                for (a, &(ix, sx)) in row.iter_mut().zip(&wx) {
                    if cached.0 != ix {
                        cached = (
                            ix,
                            [
                                self.lattice(o, ix, iy),
                                self.lattice(o, ix + 1, iy),
                                self.lattice(o, ix, iy + 1),
                                self.lattice(o, ix + 1, iy + 1),
                            ],
                        );
                    }
                    let [v00, v10, v01, v11] = cached.1;
                    let top = v00 + (v10 - v00) * sx;
                    let bot = v01 + (v11 - v01) * sx;
                    *a += amp * (top + (bot - top) * sy);
                }
            }
        }
        acc.iter()
            .map(|&a| (self.mean + self.amplitude * a / norm) as f32)
            .collect()
    }
}

/// Cubic smoothstep used for value-noise interpolation.
fn smooth(t: f64) -> f64 {
    t * t * (3.0 - 2.0 * t)
}

/// Draws particles into a tile (same sampling as [`Substrate::tile`]); edges are area-weighted
/// over one pixel, the beam blur is applied later by the microscope.
pub(crate) fn draw_particles(
    tile: &mut [f32],
    particles: &[Particle],
    origin_um: [f64; 2],
    scale_um: f64,
    width: usize,
    height: usize,
) {
    for p in particles {
        let r_px = p.radius_um / scale_um;
        let c_px = [
            (p.center_um[0] - origin_um[0]) / scale_um,
            (p.center_um[1] - origin_um[1]) / scale_um,
        ];
        let x0 = ((c_px[0] - r_px - 1.0).floor().max(0.0)) as usize;
        let y0 = ((c_px[1] - r_px - 1.0).floor().max(0.0)) as usize;
        let x1 = (c_px[0] + r_px + 2.0).ceil().min(width as f64).max(0.0) as usize;
        let y1 = (c_px[1] + r_px + 2.0).ceil().min(height as f64).max(0.0) as usize;
        for r in y0..y1 {
            for c in x0..x1 {
                let d = ((c as f64 - c_px[0]).powi(2) + (r as f64 - c_px[1]).powi(2)).sqrt();
                let cover = (r_px - d + 0.5).clamp(0.0, 1.0);
                if cover > 0.0 {
                    let rho = (d / r_px).min(1.0);
                    let level = p.intensity * (0.9 + 0.1 * rho * rho);
                    let t = &mut tile[r * width + c];
                    *t = (*t as f64 * (1.0 - cover) + level * cover) as f32;
                }
            }
        }
    }
}

/// The probe silhouette as half-planes `n·p ≤ c` (p relative to the tip, µm), with shading.
#[derive(Debug, Clone)]
pub(crate) struct ProbeShape {
    normals: [[f64; 2]; 5],
    offsets: [f64; 5],
    body: f64,
    edge: f64,
    edge_width_um: f64,
}

impl ProbeShape {
    pub(crate) fn new(cfg: &ProbeConfig) -> ProbeShape {
        let th = cfg.body_direction_deg.to_radians();
        let u = [th.cos(), th.sin()];
        let n = [-u[1], u[0]];
        let hw = 0.5 * cfg.width_um;
        let lt = cfg.tip_length_um;
        let lb = lt + cfg.body_length_um;
        let at = |l: f64, s: f64| [u[0] * l + n[0] * s, u[1] * l + n[1] * s];
        // Vertices in order: apex, side A, far A, far B, side B (convex pentagon).
        let v = [
            at(0.0, 0.0),
            at(lt, hw),
            at(lb, hw),
            at(lb, -hw),
            at(lt, -hw),
        ];
        // Orientation: make outward normals point away from the interior centroid.
        let cen = at(0.5 * lb, 0.0);
        let mut normals = [[0.0; 2]; 5];
        let mut offsets = [0.0; 5];
        for i in 0..5 {
            let a = v[i];
            let b = v[(i + 1) % 5];
            let e = [b[0] - a[0], b[1] - a[1]];
            let len = (e[0] * e[0] + e[1] * e[1]).sqrt();
            let mut nn = [e[1] / len, -e[0] / len];
            let mut c = nn[0] * a[0] + nn[1] * a[1];
            if nn[0] * cen[0] + nn[1] * cen[1] > c {
                nn = [-nn[0], -nn[1]];
                c = -c;
            }
            normals[i] = nn;
            offsets[i] = c;
        }
        ProbeShape {
            normals,
            offsets,
            body: cfg.body_intensity,
            edge: cfg.edge_intensity,
            edge_width_um: cfg.edge_width_um,
        }
    }

    /// Range of x (relative to the tip, µm) where the silhouette grown by `margin_um` meets the
    /// horizontal line at y (relative to the tip); `None` when it does not.
    pub(crate) fn line_span(&self, y_rel: f64, margin_um: f64) -> Option<(f64, f64)> {
        let mut lo = f64::NEG_INFINITY;
        let mut hi = f64::INFINITY;
        for (n, &c) in self.normals.iter().zip(&self.offsets) {
            let rhs = c + margin_um - n[1] * y_rel;
            if n[0].abs() < 1e-12 {
                if rhs < 0.0 {
                    return None;
                }
            } else if n[0] > 0.0 {
                hi = hi.min(rhs / n[0]);
            } else {
                lo = lo.max(rhs / n[0]);
            }
        }
        (lo <= hi).then_some((lo, hi))
    }

    /// Signed distance to the silhouette [µm] (negative inside; the largest half-plane distance,
    /// exact inside and along the edges).
    pub(crate) fn signed_distance(&self, p: [f64; 2]) -> f64 {
        self.normals
            .iter()
            .zip(&self.offsets)
            .map(|(n, &c)| n[0] * p[0] + n[1] * p[1] - c)
            .fold(f64::NEG_INFINITY, f64::max)
    }

    /// Coverage (0..1, blurred by a Gaussian of σ = `blur_um`) and grey level of the probe at
    /// point `p` relative to the tip.
    #[inline]
    pub(crate) fn shade(&self, p: [f64; 2], blur_um: f64) -> (f64, f64) {
        let mut cover = 1.0;
        let mut dmax = f64::NEG_INFINITY;
        for (n, &c) in self.normals.iter().zip(&self.offsets) {
            let d = n[0] * p[0] + n[1] * p[1] - c;
            dmax = dmax.max(d);
            // Blurred half-plane: Φ(−d/σ).
            cover *= norm_cdf(-d / blur_um);
        }
        let depth = (-dmax).max(0.0);
        let level = self.body + (self.edge - self.body) * (-depth / self.edge_width_um).exp();
        (cover, level)
    }
}

/// Standard normal CDF Φ(z) via erf (Abramowitz & Stegun 7.1.26, |error| ≤ 1.5e-7).
#[inline]
pub(crate) fn norm_cdf(z: f64) -> f64 {
    if z > 6.0 {
        return 1.0;
    }
    if z < -6.0 {
        return 0.0;
    }
    let x = z.abs() * std::f64::consts::FRAC_1_SQRT_2;
    let t = 1.0 / (1.0 + 0.327_591_1 * x);
    let poly = t
        * (0.254_829_592
            + t * (-0.284_496_736
                + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))));
    let erf = 1.0 - poly * (-x * x).exp();
    if z >= 0.0 {
        0.5 * (1.0 + erf)
    } else {
        0.5 * (1.0 - erf)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn norm_cdf_matches_known_values() {
        // Tolerance: the A&S approximation is accurate to 1.5e-7 in erf.
        for (z, want) in [
            (0.0, 0.5),
            (1.0, 0.841_344_746),
            (-1.96, 0.024_997_895),
            (3.0, 0.998_650_102),
        ] {
            assert!((norm_cdf(z) - want).abs() < 2e-7, "Φ({z})");
        }
    }

    #[test]
    fn substrate_is_world_anchored_and_seeded() {
        let s = Substrate::new(7, &SubstrateConfig::default());
        let a = s.tile([0.0, 0.0], 1.0, 40, 30);
        let b = s.tile([10.0, 5.0], 1.0, 20, 20);
        for r in 0..20 {
            for c in 0..20 {
                assert_eq!(a[(r + 5) * 40 + c + 10], b[r * 20 + c]);
            }
        }
        let other = Substrate::new(8, &SubstrateConfig::default()).tile([0.0, 0.0], 1.0, 40, 30);
        assert_ne!(a, other);
        let cfg = SubstrateConfig::default();
        assert!(a
            .iter()
            .all(|&v| (v as f64 - cfg.mean).abs() <= cfg.amplitude + 1e-6));
    }

    #[test]
    fn probe_apex_is_half_covered_and_body_inside() {
        let shape = ProbeShape::new(&ProbeConfig::default());
        let (c_apex, _) = shape.shade([0.0, 0.0], 0.5);
        // At the apex two edges pass through the point: coverage ≈ Φ(0)² (corner), well below 1.
        assert!(c_apex > 0.1 && c_apex < 0.5, "{c_apex}");
        let th = (-60.0f64).to_radians();
        let inside = [th.cos() * 60.0, th.sin() * 60.0];
        let (c_in, level) = shape.shade(inside, 0.5);
        assert!(c_in > 0.999, "{c_in}");
        assert!((level - 0.6).abs() < 0.01);
        let (c_out, _) = shape.shade([-20.0, 0.0], 0.5);
        assert!(c_out < 1e-6);
        let (lo, hi) = shape.line_span(inside[1], 0.0).unwrap();
        assert!(lo < inside[0] && inside[0] < hi);
        assert!(
            shape.line_span(10.0, 0.0).is_none(),
            "probe points up: nothing below the tip"
        );
    }

    #[test]
    fn random_particles_do_not_overlap_and_validate() {
        let ps = Particle::random_set(3, 6, [8.0, 20.0], [0.0, 0.0, 300.0, 200.0], 10.0).unwrap();
        assert_eq!(ps.len(), 6);
        for (i, a) in ps.iter().enumerate() {
            for b in &ps[i + 1..] {
                let d = ((a.center_um[0] - b.center_um[0]).powi(2)
                    + (a.center_um[1] - b.center_um[1]).powi(2))
                .sqrt();
                assert!(d >= a.radius_um + b.radius_um + 10.0);
            }
        }
        assert_eq!(
            ps,
            Particle::random_set(3, 6, [8.0, 20.0], [0.0, 0.0, 300.0, 200.0], 10.0).unwrap()
        );
        assert!(Particle::random_set(3, 100, [30.0, 40.0], [0.0, 0.0, 100.0, 100.0], 0.0).is_err());
        let mut cfg = SceneConfig::default();
        cfg.probe.width_um = -1.0;
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains("probe.width_um"), "{e}");
    }
}
