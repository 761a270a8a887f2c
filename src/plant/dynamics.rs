//! Equations of motion of one stick-slip axis: piezo element (mass-spring-damper driven by
//! gain × voltage) carrying a slider through an elasto-plastic (Dupont) friction contact, plus
//! the linear "stick" model used by the event-driven integrator (exact matrix-exponential
//! propagation, particular solution for affine inputs, energy bound of the transient).
//!
//! Internal units: positions in µm, time in µs, velocities in µm/µs (= m/s), forces in N.
//! State vector `[x_p, v_p, x_s, v_s, z]`: piezo tip position and velocity, slider position and
//! velocity, bristle deflection of the friction contact.

use super::params::{AxisParams, DirectionParams};
use nalgebra::{Matrix4, Vector4};

/// Full state `[x_p µm, v_p µm/µs, x_s µm, v_s µm/µs, z µm]`.
pub type State = [f64; 5];

/// Number of precomputed matrix-exponential levels h0·4^k.
pub const LEVELS: usize = 7;

/// Deflection bounds are compared against the breakaway deflection with this safety factor so
/// that a stick step cannot skip over the start of sliding between two checks.
pub const STICK_MARGIN: f64 = 0.97;

/// Coefficients of one axis under one direction's parameter set, in internal units.
#[derive(Debug, Clone)]
pub struct Dynamics {
    /// Piezo mass m_p [kg].
    pub mp_kg: f64,
    /// Piezo stiffness k_p = m_p (2π f_r)² [N/m].
    pub kp_n_per_m: f64,
    /// Piezo damping c_p = 2 ζ √(k_p m_p) [N·s/m].
    pub cp_n_s_per_m: f64,
    /// Slider mass m_s [kg].
    pub ms_kg: f64,
    /// Coulomb and static friction [N].
    pub fc_n: f64,
    pub fs_n: f64,
    /// Stribeck velocity [m/s = µm/µs].
    pub vs_um_us: f64,
    pub sigma0_n_per_m: f64,
    pub sigma1_n_s_per_m: f64,
    pub sigma2_n_s_per_m: f64,
    /// Breakaway deflection z_ba = ratio · F_c/σ0 [µm] (below it the contact is purely elastic).
    pub z_ba_um: f64,
    /// Piezo gain [µm/V].
    pub gain_um_per_v: f64,
    /// Linear stick model of the deviation from the particular solution, ė = A e.
    pub a: Matrix4<f64>,
    /// Φ_k = exp(A h0 4^k), k = 0..LEVELS.
    pub phi: [Matrix4<f64>; LEVELS],
    /// Base step h0 [µs].
    pub h0_us: f64,
}

impl Dynamics {
    pub fn new(axis: &AxisParams, dir: &DirectionParams, h0_us: f64) -> Dynamics {
        let mp = axis.piezo_mass_g * 1e-3;
        let wr = 2.0 * std::f64::consts::PI * axis.piezo_resonance_khz * 1e3;
        let kp = mp * wr * wr;
        let cp = 2.0 * axis.piezo_damping_ratio * (kp * mp).sqrt();
        let ms = axis.slider_mass_g * 1e-3;
        let s0 = dir.bristle_stiffness_n_per_m;
        let s12 = dir.bristle_damping_n_s_per_m + dir.viscous_damping_n_s_per_m;
        // Stick (α = 0, ż = v): F = σ0 z + (σ1+σ2) v; deviation e = (x_p, v_p, x_s, v_s).
        // Accelerations in µm/µs² = 1e-6 m/s²; positions in µm = 1e-6 m.
        let a = Matrix4::new(
            0.0,
            1.0,
            0.0,
            0.0,
            -(kp + s0) / mp * 1e-12,
            -(cp + s12) / mp * 1e-6,
            s0 / mp * 1e-12,
            s12 / mp * 1e-6,
            0.0,
            0.0,
            0.0,
            1.0,
            s0 / ms * 1e-12,
            s12 / ms * 1e-6,
            -s0 / ms * 1e-12,
            -s12 / ms * 1e-6,
        );
        let phi = std::array::from_fn(|k| (a * (h0_us * 4f64.powi(k as i32))).exp());
        Dynamics {
            mp_kg: mp,
            kp_n_per_m: kp,
            cp_n_s_per_m: cp,
            ms_kg: ms,
            fc_n: dir.coulomb_force_n,
            fs_n: dir.static_force_n,
            vs_um_us: dir.stribeck_velocity_mm_s * 1e-3,
            sigma0_n_per_m: s0,
            sigma1_n_s_per_m: dir.bristle_damping_n_s_per_m,
            sigma2_n_s_per_m: dir.viscous_damping_n_s_per_m,
            z_ba_um: dir.breakaway_ratio * dir.coulomb_force_n / s0 * 1e6,
            gain_um_per_v: dir.gain_nm_per_v * 1e-3,
            a,
            phi,
            h0_us,
        }
    }

    /// Steady-state bristle deflection |z_ss(v)| = g(v)/σ0 with the Stribeck curve
    /// g(v) = F_c + (F_s − F_c) exp(−(v/v_s)²) [µm].
    #[inline]
    fn z_ss_um(&self, v: f64) -> f64 {
        let r = v / self.vs_um_us;
        // exp(−r²) < 1e-17 beyond r² = 40: skip the call, the result is F_c to rounding.
        let g = if r * r > 40.0 {
            self.fc_n
        } else {
            self.fc_n + (self.fs_n - self.fc_n) * (-r * r).exp()
        };
        g / self.sigma0_n_per_m * 1e6
    }

    /// Dupont's α(z, v): 0 in the elastic region (|z| ≤ z_ba, or z and v of opposite sign),
    /// 1 beyond z_ss, a smooth sine transition between.
    #[inline]
    fn alpha(&self, z: f64, v: f64, zss: f64) -> f64 {
        if z * v <= 0.0 {
            return 0.0;
        }
        let az = z.abs();
        if az <= self.z_ba_um {
            0.0
        } else if az >= zss {
            1.0
        } else {
            let mid = 0.5 * (zss + self.z_ba_um);
            0.5 * (std::f64::consts::PI * (az - mid) / (zss - self.z_ba_um)).sin() + 0.5
        }
    }

    /// True when the contact is in its elastic (linear, sticking) region at this state.
    #[inline]
    pub fn is_elastic(&self, x: &State) -> bool {
        let v = x[1] - x[3];
        x[4] * v <= 0.0 || x[4].abs() <= self.z_ba_um
    }

    /// Stricter elastic test used after an exact stick step (see [`STICK_MARGIN`]).
    #[inline]
    pub fn is_safely_elastic(&self, x: &State) -> bool {
        let v = x[1] - x[3];
        x[4] * v < 0.0 || x[4].abs() <= STICK_MARGIN * self.z_ba_um
    }

    /// Right-hand side of the full nonlinear model for piezo input u = gain·V [µm]:
    /// m_p v̇_p = k_p (u − x_p) − c_p v_p − F,  m_s v̇_s = F,
    /// ż = v (1 − α z / z_ss(v)),  F = σ0 z + σ1 ż + σ2 v,  v = v_p − v_s.
    #[inline]
    pub fn rhs(&self, x: &State, u_um: f64) -> State {
        let v = x[1] - x[3];
        let z = x[4];
        let zdot = if z * v <= 0.0 || z.abs() <= self.z_ba_um {
            // Elastic region: α = 0, no sliding (z_ss is not needed).
            v
        } else {
            let zss = self.z_ss_um(v);
            v - self.alpha(z, v, zss) * v.abs() * z / zss
        };
        let f_n = self.sigma0_n_per_m * z * 1e-6
            + self.sigma1_n_s_per_m * zdot
            + self.sigma2_n_s_per_m * v;
        let fp_n = self.kp_n_per_m * (u_um - x[0]) * 1e-6 - self.cp_n_s_per_m * x[1] - f_n;
        [
            x[1],
            fp_n / self.mp_kg * 1e-6,
            x[3],
            f_n / self.ms_kg * 1e-6,
            zdot,
        ]
    }

    /// One classical RK4 step of length h [µs] for the affine input u(τ) = u0 + r τ.
    #[inline]
    pub fn rk4_step(&self, x: &State, u0_um: f64, r_um_us: f64, h: f64) -> State {
        let k1 = self.rhs(x, u0_um);
        let x2 = axpy(x, &k1, 0.5 * h);
        let k2 = self.rhs(&x2, u0_um + r_um_us * 0.5 * h);
        let x3 = axpy(x, &k2, 0.5 * h);
        let k3 = self.rhs(&x3, u0_um + r_um_us * 0.5 * h);
        let x4 = axpy(x, &k3, h);
        let k4 = self.rhs(&x4, u0_um + r_um_us * h);
        let mut out = *x;
        for i in 0..5 {
            out[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        }
        out
    }

    /// Particular (steady) solution of the stick model for the affine input u0 + r τ with the
    /// contact offset c = x_p − x_s − z: both bodies move with the ramp, F = 0, z = 0,
    /// x_p = u0 + r τ − c_p r / k_p, x_s = x_p − c.
    #[inline]
    pub fn particular(&self, u0_um: f64, r_um_us: f64, c_um: f64, tau_us: f64) -> State {
        let xp = u0_um + r_um_us * tau_us - self.cp_n_s_per_m * r_um_us / self.kp_n_per_m * 1e6;
        [xp, r_um_us, xp - c_um, r_um_us, 0.0]
    }

    /// Deviation e = (x − particular) of a sticking state; returns (e, c).
    #[inline]
    pub fn deviation(
        &self,
        x: &State,
        u0_um: f64,
        r_um_us: f64,
        tau_us: f64,
    ) -> (Vector4<f64>, f64) {
        let c = x[0] - x[2] - x[4];
        let p = self.particular(u0_um, r_um_us, c, tau_us);
        (
            Vector4::new(x[0] - p[0], x[1] - p[1], x[2] - p[2], x[3] - p[3]),
            c,
        )
    }

    /// Rebuilds the full state from a deviation (stick: z = x_p − x_s − c).
    #[inline]
    pub fn from_deviation(
        &self,
        e: &Vector4<f64>,
        u0_um: f64,
        r_um_us: f64,
        c_um: f64,
        tau_us: f64,
    ) -> State {
        let p = self.particular(u0_um, r_um_us, c_um, tau_us);
        let xp = p[0] + e[0];
        let xs = p[2] + e[2];
        [xp, p[1] + e[1], xs, p[3] + e[3], xp - xs - c_um]
    }

    /// Energy of the stick transient (springs + masses) [J]; it never increases (the dampers are
    /// passive), so it bounds every future deviation of the linear stick motion.
    #[inline]
    pub fn transient_energy_j(&self, e: &Vector4<f64>) -> f64 {
        let xp = e[0] * 1e-6;
        let z = (e[0] - e[2]) * 1e-6;
        0.5 * (self.mp_kg * e[1] * e[1]
            + self.kp_n_per_m * xp * xp
            + self.ms_kg * e[3] * e[3]
            + self.sigma0_n_per_m * z * z)
    }

    /// Upper bounds [µm] for all future |z| and |slider deviation| from the transient energy.
    #[inline]
    pub fn bounds_um(&self, energy_j: f64) -> (f64, f64) {
        let zb = (2.0 * energy_j / self.sigma0_n_per_m).sqrt() * 1e6;
        let xpb = (2.0 * energy_j / self.kp_n_per_m).sqrt() * 1e6;
        (zb, xpb + zb)
    }

    /// Exact stick propagation e(τ) = exp(Aτ) e(0) for any τ ≥ 0 [µs]: greedy powers of the
    /// precomputed levels, then a Taylor series for the remainder below h0.
    pub fn propagate(&self, e: &Vector4<f64>, tau_us: f64) -> Vector4<f64> {
        let mut e = *e;
        let mut rest = tau_us;
        for k in (0..LEVELS).rev() {
            let h = self.h0_us * 4f64.powi(k as i32);
            while rest >= h * (1.0 - 1e-12) {
                e = self.phi[k] * e;
                rest -= h;
            }
        }
        if rest > 0.0 {
            // Taylor series of exp(A ρ) e with ρ < h0 (‖A ρ‖ ≲ 0.5): converges in < 25 terms.
            let mut term = e;
            let mut sum = e;
            for n in 1..30 {
                term = self.a * term * (rest / n as f64);
                sum += term;
                if term.amax() <= 1e-18 * sum.amax().max(1e-30) {
                    break;
                }
            }
            e = sum;
        }
        e
    }
}

#[inline]
fn axpy(x: &State, k: &State, h: f64) -> State {
    [
        x[0] + h * k[0],
        x[1] + h * k[1],
        x[2] + h * k[2],
        x[3] + h * k[3],
        x[4] + h * k[4],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::axis::{Axis, Direction};
    use crate::plant::params::PlatformParams;

    fn dynamics() -> Dynamics {
        let p = PlatformParams::default_platform();
        let a = p.axis(Axis::Y);
        Dynamics::new(a, a.direction(Direction::Forward), 1.0)
    }

    /// Exact stick propagation equals a fine RK4 of the full model while the contact sticks.
    #[test]
    fn propagation_matches_rk4_in_stick() {
        let d = dynamics();
        // A small transient around a ramp (u = 0.3 µm + 2e-5 µm/µs · τ), well inside z_ba.
        let (u0, r) = (0.3, 2e-5);
        let x0: State = [0.3 + 0.01, 0.002, 0.29, -0.001, 0.005];
        let (e0, c) = d.deviation(&x0, u0, r, 0.0);
        for tau in [0.37, 1.0, 5.3, 64.0, 700.25] {
            let exact = d.from_deviation(&d.propagate(&e0, tau), u0, r, c, tau);
            let n = (tau / 0.01).ceil() as usize;
            let h = tau / n as f64;
            let mut x = x0;
            for i in 0..n {
                x = d.rk4_step(&x, u0 + r * i as f64 * h, r, h);
            }
            for i in 0..5 {
                assert!(
                    (exact[i] - x[i]).abs() < 1e-9,
                    "tau {tau}, component {i}: {} vs {}",
                    exact[i],
                    x[i]
                );
            }
        }
    }

    #[test]
    fn transient_energy_never_increases() {
        let d = dynamics();
        let mut e = Vector4::new(0.02, 0.01, -0.01, 0.0);
        let mut last = d.transient_energy_j(&e);
        for _ in 0..200 {
            e = d.phi[0] * e;
            let en = d.transient_energy_j(&e);
            assert!(en <= last * (1.0 + 1e-12), "{en} > {last}");
            last = en;
        }
        assert!(last < d.transient_energy_j(&Vector4::new(0.02, 0.01, -0.01, 0.0)));
    }

    #[test]
    fn elastic_region_has_no_sliding() {
        let d = dynamics();
        // Inside the breakaway deflection ż = v exactly.
        let x: State = [0.0, 0.1, 0.0, 0.0, 0.5 * d.z_ba_um];
        let k = d.rhs(&x, 0.0);
        assert_eq!(k[4], 0.1);
        // Beyond z_ss with matching sign, the deflection saturates: ż ≈ 0.
        let x: State = [0.0, 0.1, 0.0, 0.0, 2.0 * d.z_ba_um];
        assert!(d.rhs(&x, 0.0)[4] < 0.0);
    }
}
