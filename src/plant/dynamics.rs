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

/// An affine piezo input u(τ) = u0 + r τ [µm, µm/µs] and the lag c_p r / k_p [µm] of the
/// steady piezo motion behind it ([`Dynamics::affine`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Affine {
    pub u0_um: f64,
    pub r_um_us: f64,
    pub lag_um: f64,
}

/// Precomputed factors of the right-hand side, internal units.
#[derive(Debug, Clone)]
struct RhsFactors {
    /// σ0 [N/µm], k_p [N/µm].
    sigma0_n_per_um: f64,
    kp_n_per_um: f64,
    /// 1/m_p and 1/m_s as accelerations per force [µm/µs² per N].
    piezo_acc_per_n: f64,
    slider_acc_per_n: f64,
    /// 1/v_s [µs/µm].
    inv_stribeck: f64,
    /// z_ss per unit friction force, 1/σ0 [µm/N].
    zss_um_per_n: f64,
    /// z_ss at high speed (F_c/σ0) [µm], its inverse, and (π/2)/(z_ss − z_ba) [1/µm].
    zss_coulomb_um: f64,
    inv_zss_coulomb: f64,
    half_pi_over_width_coulomb: f64,
}

/// exp(−r²) < 1e-17 beyond r² = 40: the Stribeck term is skipped and z_ss = F_c/σ0 to rounding.
const STRIBECK_NEGLIGIBLE_R2: f64 = 40.0;

/// sin² w for w ∈ [0, π/2] without libm: its power series in t = w², Σ (−1)^{n+1} 2^{2n−1}
/// tⁿ / (2n)!, with 2 terms below w = 1e-3, 5 below 0.1, 11 below π/4 (truncation < 1e-17),
/// and 1 − sin²(π/2 − w) above; Estrin's scheme keeps the dependency chains short (it sits on
/// the critical path of every RK4 stage while sliding, where w is nearly always tiny).
#[inline(always)]
fn sin_squared(w: f64) -> f64 {
    if w < 1e-3 {
        let t = w * w;
        t * (SIN2[0] + SIN2[1] * t)
    } else if w < 0.1 {
        let t = w * w;
        let t2 = t * t;
        t * ((SIN2[0] + SIN2[1] * t) + t2 * ((SIN2[2] + SIN2[3] * t) + t2 * SIN2[4]))
    } else if w <= std::f64::consts::FRAC_PI_4 {
        sin_squared_series(w * w)
    } else {
        let u = std::f64::consts::FRAC_PI_2 - w;
        1.0 - sin_squared_series(u * u)
    }
}

/// Coefficients (−1)^{n+1} 2^{2n−1} / (2n)! of sin² w in powers of w², n = 1..11.
const SIN2: [f64; 11] = [
    1.0,
    -8.0 / 24.0,
    32.0 / 720.0,
    -128.0 / 40_320.0,
    512.0 / 3_628_800.0,
    -2048.0 / 479_001_600.0,
    8192.0 / 87_178_291_200.0,
    -32_768.0 / 20_922_789_888_000.0,
    131_072.0 / 6_402_373_705_728_000.0,
    -524_288.0 / 2_432_902_008_176_640_000.0,
    2_097_152.0 / 1_124_000_727_777_607_680_000.0,
];

/// The 11-term series for t = w² ≤ (π/4)² (next term < 1e-17).
#[inline(always)]
fn sin_squared_series(t: f64) -> f64 {
    let t2 = t * t;
    let t4 = t2 * t2;
    let t8 = t4 * t4;
    t * (((SIN2[0] + SIN2[1] * t) + t2 * (SIN2[2] + SIN2[3] * t))
        + t4 * ((SIN2[4] + SIN2[5] * t) + t2 * (SIN2[6] + SIN2[7] * t))
        + t8 * ((SIN2[8] + SIN2[9] * t) + t2 * SIN2[10]))
}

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
    /// Factors of [`Dynamics::rhs`] with the unit conversions folded in (no divisions per call).
    rhs_k: RhsFactors,
    /// Linear stick model of the deviation from the particular solution, ė = A e.
    pub a: Matrix4<f64>,
    /// Φ_k = exp(A h0 4^k), k = 0..LEVELS.
    pub phi: [Matrix4<f64>; LEVELS],
    /// Step of each level, h0 4^k [µs].
    pub level_us: [f64; LEVELS],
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
        let z_ba_um = dir.breakaway_ratio * dir.coulomb_force_n / s0 * 1e6;
        let zss_coulomb_um = dir.coulomb_force_n / s0 * 1e6;
        let rhs_k = RhsFactors {
            sigma0_n_per_um: s0 * 1e-6,
            kp_n_per_um: kp * 1e-6,
            piezo_acc_per_n: 1e-6 / mp,
            slider_acc_per_n: 1e-6 / ms,
            inv_stribeck: 1.0 / (dir.stribeck_velocity_mm_s * 1e-3),
            zss_um_per_n: 1e6 / s0,
            zss_coulomb_um,
            inv_zss_coulomb: 1.0 / zss_coulomb_um,
            half_pi_over_width_coulomb: std::f64::consts::FRAC_PI_2 / (zss_coulomb_um - z_ba_um),
        };
        let level_us: [f64; LEVELS] = std::array::from_fn(|k| h0_us * 4f64.powi(k as i32));
        let phi = std::array::from_fn(|k| (a * level_us[k]).exp());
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
            z_ba_um,
            gain_um_per_v: dir.gain_nm_per_v * 1e-3,
            rhs_k,
            a,
            phi,
            level_us,
            h0_us,
        }
    }

    /// (1/z_ss(v) [1/µm], 1 − α(z, v)) on the sliding side (z·v > 0, |z| > z_ba): Dupont's
    /// α = ½ + ½ sin(π (|z| − (z_ss + z_ba)/2) / (z_ss − z_ba)) between z_ba and z_ss, 1 beyond,
    /// with z_ss(v) = g(v)/σ0 and the Stribeck curve g(v) = F_c + (F_s − F_c) exp(−(v/v_s)²).
    ///
    /// Evaluated as 1 − α = sin² w with w = (π/2)(z_ss − |z|)/(z_ss − z_ba) ∈ (0, π/2) (the
    /// same function): while sliding |z| creeps up to z_ss, so w is small nearly always and
    /// sin² w is a short power series; the Coulomb case (|v| ≫ v_s) uses precomputed factors.
    #[inline(always)]
    fn alpha_parts(&self, az: f64, v: f64) -> (f64, f64) {
        let k = &self.rhs_k;
        let r = v * k.inv_stribeck;
        let r2 = r * r;
        let (zss, inv_zss, half_pi_over_width) = if r2 > STRIBECK_NEGLIGIBLE_R2 {
            (
                k.zss_coulomb_um,
                k.inv_zss_coulomb,
                k.half_pi_over_width_coulomb,
            )
        } else {
            let zss = (self.fc_n + (self.fs_n - self.fc_n) * (-r2).exp()) * k.zss_um_per_n;
            (
                zss,
                1.0 / zss,
                std::f64::consts::FRAC_PI_2 / (zss - self.z_ba_um),
            )
        };
        if az >= zss {
            return (inv_zss, 0.0);
        }
        (inv_zss, sin_squared(half_pi_over_width * (zss - az)))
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
    #[inline(always)]
    pub fn rhs(&self, x: &State, u_um: f64) -> State {
        let k = &self.rhs_k;
        let v = x[1] - x[3];
        let z = x[4];
        let az = z.abs();
        let zdot = if z * v <= 0.0 || az <= self.z_ba_um {
            // Elastic region: α = 0, no sliding (z_ss is not needed).
            v
        } else {
            // ż = v − α |v| z / z_ss, as (v − q) + (1 − α) q with q = |v| z / z_ss: q does
            // not wait for α.
            let (inv_zss, one_minus_alpha) = self.alpha_parts(az, v);
            let q = v.abs() * z * inv_zss;
            (v - q) + one_minus_alpha * q
        };
        let f_n = k.sigma0_n_per_um * z + self.sigma1_n_s_per_m * zdot + self.sigma2_n_s_per_m * v;
        let fp_n = k.kp_n_per_um * (u_um - x[0]) - self.cp_n_s_per_m * x[1] - f_n;
        [
            x[1],
            fp_n * k.piezo_acc_per_n,
            x[3],
            f_n * k.slider_acc_per_n,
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

    /// ż of [`Self::rhs`] (same function, to rounding) with w = (π/2)(z_ss − |z|)/(z_ss − z_ba)
    /// at the Coulomb z_ss formed by the caller ([`Self::stage_z`]); |v| z / z_ss is computed
    /// as v (|z|/z_ss) (z·v > 0 on the sliding side), so |z|/z_ss does not wait for v.
    #[inline(always)]
    fn zdot_fast(&self, z: f64, v: f64, w_coulomb: f64) -> f64 {
        let k = &self.rhs_k;
        let az = z.abs();
        if z * v <= 0.0 || az <= self.z_ba_um {
            return v;
        }
        let r = v * k.inv_stribeck;
        if r * r > STRIBECK_NEGLIGIBLE_R2 {
            let q = v * (az * k.inv_zss_coulomb);
            if az >= k.zss_coulomb_um {
                return v - q;
            }
            return (v - q) + sin_squared(w_coulomb) * q;
        }
        let (inv_zss, one_minus_alpha) = self.alpha_parts(az, v);
        let q = v * (az * inv_zss);
        (v - q) + one_minus_alpha * q
    }

    /// Stage deflection z = base + c·ż and its Coulomb-case w for [`Self::zdot_fast`].
    #[inline(always)]
    fn stage_z(&self, base: f64, c: f64, zdot: f64) -> (f64, f64) {
        let k = &self.rhs_k;
        let z = base + c * zdot;
        (
            z,
            k.half_pi_over_width_coulomb * (k.zss_coulomb_um - z.abs()),
        )
    }

    /// One RK4 stage at relative velocity v: (ż, F [N], P [N]) with F = σ0 z + σ1 ż + σ2 v and
    /// P = k_p (u − x_p) − c_p v_p the piezo's own spring and damper force, so
    /// v̇_p = (P − F)/m_p and v̇_s = F/m_s.
    #[inline(always)]
    fn stage(&self, xp: f64, vp: f64, (z, w): (f64, f64), v: f64, u: f64) -> (f64, f64, f64) {
        let k = &self.rhs_k;
        let zdot = self.zdot_fast(z, v, w);
        let f = (k.sigma0_n_per_um * z + self.sigma2_n_s_per_m * v) + self.sigma1_n_s_per_m * zdot;
        let p = k.kp_n_per_um * (u - xp) - self.cp_n_s_per_m * vp;
        (zdot, f, p)
    }

    /// `n` classical RK4 steps of length h [µs] from x for the affine input u(τ) = u0 + r τ
    /// (τ from the start of the first step): the scheme of [`Self::rk4_step`] on scalars,
    /// arranged for the sliding contact (issue 13). x_s does not enter the right-hand side, so
    /// its stage values are not formed; the next stage's v = v_p − v_s is formed from F in one
    /// step, v + c (P/m_p − F (1/m_p + 1/m_s)), and carried from step to step; the first three
    /// stages are summed while the fourth is evaluated. Equal to `rk4_step` to rounding (unit
    /// test `fast_rk4_equals_the_plain_rk4`).
    #[inline]
    pub fn rk4_steps(&self, x: &State, u0_um: f64, r_um_us: f64, h: f64, n: usize) -> State {
        let k = &self.rhs_k;
        let (pa, sa) = (k.piezo_acc_per_n, k.slider_acc_per_n);
        let half = 0.5 * h;
        let h6 = h / 6.0;
        let (pa_half, pa_full, pa_6) = (half * pa, h * pa, h6 * pa);
        let (kv_half, kv_full, kv_6) = (half * (pa + sa), h * (pa + sa), h6 * (pa + sa));
        let [mut xp, mut vp, mut xs, mut vs, z0] = *x;
        let mut v = vp - vs;
        let mut zw = self.stage_z(z0, 0.0, 0.0);
        for i in 0..n {
            let z = zw.0;
            let ua = u0_um + r_um_us * (i as f64 * h);
            let um = ua + r_um_us * half;
            let ub = ua + r_um_us * h;
            let (zd1, f1, p1) = self.stage(xp, vp, zw, v, ua);
            let (ap1, as1) = ((p1 - f1) * pa, f1 * sa);

            let (xp2, vp2, vs2) = (xp + half * vp, vp + half * ap1, vs + half * as1);
            let v2 = (v + pa_half * p1) - kv_half * f1;
            let (zd2, f2, p2) = self.stage(xp2, vp2, self.stage_z(z, half, zd1), v2, um);
            let (ap2, as2) = ((p2 - f2) * pa, f2 * sa);

            let (xp3, vp3, vs3) = (xp + half * vp2, vp + half * ap2, vs + half * as2);
            let v3 = (v + pa_half * p2) - kv_half * f2;
            let (zd3, f3, p3) = self.stage(xp3, vp3, self.stage_z(z, half, zd2), v3, um);
            let (ap3, as3) = ((p3 - f3) * pa, f3 * sa);

            let (xp4, vp4, vs4) = (xp + h * vp3, vp + h * ap3, vs + h * as3);
            let v4 = (v + pa_full * p3) - kv_full * f3;
            let (zd4, f4, p4) = self.stage(xp4, vp4, self.stage_z(z, h, zd3), v4, ub);
            let (ap4, as4) = ((p4 - f4) * pa, f4 * sa);

            let zacc = z + h6 * ((zd1 + 2.0 * zd2) + 2.0 * zd3);
            let dv123 = ((ap1 - as1) + 2.0 * (ap2 - as2)) + 2.0 * (ap3 - as3);
            let vacc = v + h6 * dv123;
            xp += h6 * (((vp + 2.0 * vp2) + 2.0 * vp3) + vp4);
            xs += h6 * (((vs + 2.0 * vs2) + 2.0 * vs3) + vs4);
            vp += h6 * (((ap1 + 2.0 * ap2) + 2.0 * ap3) + ap4);
            vs += h6 * (((as1 + 2.0 * as2) + 2.0 * as3) + as4);
            zw = self.stage_z(zacc, h6, zd4);
            v = (vacc + pa_6 * p4) - kv_6 * f4;
        }
        [xp, vp, xs, vs, zw.0]
    }

    /// The affine input u0 + r τ of one drive segment, with the lag of the steady piezo motion
    /// behind it (computed once per segment).
    #[inline]
    pub fn affine(&self, u0_um: f64, r_um_us: f64) -> Affine {
        Affine {
            u0_um,
            r_um_us,
            lag_um: self.cp_n_s_per_m * r_um_us / self.kp_n_per_m * 1e6,
        }
    }

    /// Particular (steady) solution of the stick model for the affine input u0 + r τ with the
    /// contact offset c = x_p − x_s − z: both bodies move with the ramp, F = 0, z = 0,
    /// x_p = u0 + r τ − c_p r / k_p, x_s = x_p − c.
    #[inline]
    pub fn particular(&self, input: &Affine, c_um: f64, tau_us: f64) -> State {
        let xp = input.u0_um + input.r_um_us * tau_us - input.lag_um;
        [xp, input.r_um_us, xp - c_um, input.r_um_us, 0.0]
    }

    /// Deviation e = (x − particular) of a sticking state; returns (e, c).
    #[inline]
    pub fn deviation(&self, x: &State, input: &Affine, tau_us: f64) -> (Vector4<f64>, f64) {
        let c = x[0] - x[2] - x[4];
        let p = self.particular(input, c, tau_us);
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
        input: &Affine,
        c_um: f64,
        tau_us: f64,
    ) -> State {
        let p = self.particular(input, c_um, tau_us);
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

    /// Upper bound [µm] for every future |z| of the stick motion, from the transient energy.
    #[inline]
    pub fn z_bound_um(&self, energy_j: f64) -> f64 {
        (2.0 * energy_j / self.sigma0_n_per_m).sqrt() * 1e6
    }

    /// Upper bound [µm] for every future |slider deviation| (piezo bound + `z_bound_um`).
    #[inline]
    pub fn slider_bound_um(&self, energy_j: f64, z_bound_um: f64) -> f64 {
        (2.0 * energy_j / self.kp_n_per_m).sqrt() * 1e6 + z_bound_um
    }

    /// Exact stick propagation e(τ) = exp(Aτ) e(0) for any τ ≥ 0 [µs]: greedy powers of the
    /// precomputed levels, then a Taylor series for the remainder below h0.
    pub fn propagate(&self, e: &Vector4<f64>, tau_us: f64) -> Vector4<f64> {
        let mut e = *e;
        let mut rest = tau_us;
        for k in (0..LEVELS).rev() {
            let h = self.level_us[k];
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
        let input = d.affine(u0, r);
        let (e0, c) = d.deviation(&x0, &input, 0.0);
        for tau in [0.37, 1.0, 5.3, 64.0, 700.25] {
            let exact = d.from_deviation(&d.propagate(&e0, tau), &input, c, tau);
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

    /// The rearranged α (sin² form, power series, precomputed factors) is Dupont's sine
    /// transition as written in docs/plant.md §2, to rounding, in the Coulomb and Stribeck ranges.
    #[test]
    fn alpha_matches_the_documented_sine_transition() {
        let d = dynamics();
        let mut worst = 0.0f64;
        for v in [1e-4, 8e-4, 2e-3, 6.3e-3, 0.05, 0.3, -0.3, -2e-3] {
            let g = d.fc_n + (d.fs_n - d.fc_n) * (-(v / d.vs_um_us) * (v / d.vs_um_us)).exp();
            let zss = g / d.sigma0_n_per_m * 1e6;
            for i in 1..=2000 {
                let az = d.z_ba_um + (1.2 * zss - d.z_ba_um) * i as f64 / 2000.0;
                let alpha = if az >= zss {
                    1.0
                } else {
                    let mid = 0.5 * (zss + d.z_ba_um);
                    0.5 * (std::f64::consts::PI * (az - mid) / (zss - d.z_ba_um)).sin() + 0.5
                };
                let (inv_zss, one_minus_alpha) = d.alpha_parts(az, v);
                assert!((inv_zss * zss - 1.0).abs() <= 1e-15);
                let got = 1.0 - one_minus_alpha;
                worst = worst.max((got - alpha).abs());
            }
        }
        assert!(worst <= 2e-15, "largest |Δα| = {worst:e}");
    }

    /// The latency-arranged RK4 kernel is the plain RK4 of the documented right-hand side, to
    /// rounding, over a 90 V flyback and its ringing (stick, stick → slip, Coulomb and Stribeck
    /// sliding, slip reversals) and over seeded random states of both signs.
    #[test]
    fn fast_rk4_equals_the_plain_rk4() {
        use rand::{RngExt, SeedableRng};
        let d = dynamics();
        let u_top = d.gain_um_per_v * 90.0;
        let (h, n) = (0.25, 4);
        let mut worst = 0.0f64;
        let mut check = |x: &State, u0: f64, r: f64| {
            let fast = d.rk4_steps(x, u0, r, h, n);
            let mut plain = *x;
            for i in 0..n {
                plain = d.rk4_step(&plain, u0 + r * i as f64 * h, r, h);
            }
            // Scale of each component: positions to the stroke, velocities and ż to 1 m/s.
            let scale = [u_top, 1.0, u_top, 1.0, d.z_ba_um];
            for i in 0..5 {
                let dx = (fast[i] - plain[i]).abs() - 1e-15 * plain[i].abs();
                worst = worst.max(dx / scale[i]);
            }
            plain
        };
        // Flyback (5 µs from u_top to 0) from the steady stuck state, then 60 µs of ringing.
        let mut x: State = [u_top, 0.0, u_top, 0.0, 0.0];
        let mut slid = 0;
        for us in 0..65 {
            let (u0, r) = if us < 5 {
                (u_top - u_top / 5.0 * us as f64, -u_top / 5.0)
            } else {
                (0.0, 0.0)
            };
            slid += (!d.is_elastic(&x)) as usize;
            x = check(&x, u0, r);
        }
        assert!(slid >= 8, "the flyback slides ({slid} sliding steps)");
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(13);
        for _ in 0..20_000 {
            let zss = d.fc_n / d.sigma0_n_per_m * 1e6;
            let x: State = [
                rng.random_range(-1.0..1.0),
                rng.random_range(-0.3..0.3) * [1.0, 0.01][rng.random_range(0..2)],
                rng.random_range(-1.0..1.0),
                rng.random_range(-0.05..0.05),
                rng.random_range(-1.1..1.1) * zss * 1.2,
            ];
            check(&x, rng.random_range(-1.0..1.0), rng.random_range(-0.2..0.2));
        }
        assert!(worst <= 1e-13, "largest scaled difference {worst:e}");
    }

    #[test]
    fn series_sine_squared_matches_libm() {
        let worst = (0..=20_000)
            .map(|i| {
                let w = std::f64::consts::FRAC_PI_2 * i as f64 / 20_000.0;
                (sin_squared(w) - w.sin().powi(2)).abs()
            })
            .fold(0.0f64, f64::max);
        assert!(worst <= 4e-16, "largest |Δ sin²| = {worst:e}");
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
