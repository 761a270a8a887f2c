//! Integration tests of the stick-slip stage simulator (issue 3): drive semantics, dead zone,
//! calibration targets, agreement of the default integrator with the RK4 reference,
//! determinism, error reporting, the ideal kinematic stage and trajectory logging.
mod common;

use nanompc::axis::{Axis, Direction, VelocityModel, VelocitySample};
use nanompc::plant::calibrate::*;
use nanompc::plant::*;
use proptest::prelude::*;
use std::sync::Arc;

/// Calibration tolerance of the issue on the Y axis maxima [µm/s].
const CALIBRATION_TOL_UM_S: f64 = 0.5;
/// "No net motion" threshold of the issue [µm per period].
const DEAD_ZONE_STEP_UM: f64 = 1e-3;
/// Reference agreement on per-period steps: 1 % or 2 nm, whichever is larger (issue 3).
const STEP_AGREEMENT_REL: f64 = 0.01;
const STEP_AGREEMENT_ABS_UM: f64 = 2e-3;
/// Reference agreement of the intra-period trajectory [µm] (issue 3).
const TRAJECTORY_AGREEMENT_UM: f64 = 5e-3;
/// Documented X-axis calibration (docs/plant.md) at 90 V / 20 Hz [µm/s].
const X_FORWARD_90V_20HZ_UM_S: f64 = 19.0;
const X_BACKWARD_90V_20HZ_UM_S: f64 = -16.6;
/// "Roughly proportional to frequency": v/f may vary by this fraction over 1–20 Hz.
const PROPORTIONALITY_TOL_REL: f64 = 0.03;

fn quiet_platform() -> PlatformParams {
    let mut p = PlatformParams::default_platform();
    p.realism = RealismParams::NONE;
    p
}

fn drive(a: f64, f: f64, d: Direction) -> Drive {
    Drive::new(a, f, d, 1000.0).unwrap()
}

fn velocity(p: &PlatformParams, axis: Axis, d: Direction, a: f64, f: f64) -> f64 {
    steady_velocity_um_s(p, axis, d, a, f, 4, Integrator::EventDriven).unwrap()
}

#[test]
fn no_drive_no_motion() {
    let mut st = PhysicsStage::new(quiet_platform(), 1).unwrap();
    st.advance(2.0).unwrap();
    assert_eq!(st.true_position_um().unwrap(), [0.0; 3]);
    // With the default realism only the slow drift moves the axes (σ = 0.5 nm/s, 20 nm wander).
    let mut st = PhysicsStage::default_platform(1);
    st.advance(2.0).unwrap();
    for x in st.true_position_um().unwrap() {
        assert!(x.abs() < 0.01, "drift over 2 s too large: {x} µm");
    }
}

#[test]
fn reversing_direction_reverses_motion() {
    for axis in [Axis::X, Axis::Y, Axis::Z] {
        let mut st = PhysicsStage::new(quiet_platform(), 2).unwrap();
        st.set_drive(axis, drive(60.0, 20.0, Direction::Forward))
            .unwrap();
        st.advance(0.5).unwrap();
        let x1 = st.true_position_um().unwrap()[axis.index()];
        st.set_drive(axis, drive(60.0, 20.0, Direction::Backward))
            .unwrap();
        st.advance(0.5).unwrap();
        let x2 = st.true_position_um().unwrap()[axis.index()];
        assert!(x1 > 3.0, "{axis}: forward moved {x1} µm");
        assert!(x2 < x1 - 3.0, "{axis}: backward moved {} µm", x2 - x1);
    }
}

#[test]
fn dead_zone_below_10_volts() {
    let p = quiet_platform();
    for axis in [Axis::X, Axis::Y] {
        for d in Direction::BOTH {
            for a in [2.0, 5.0, 8.0] {
                let steps =
                    period_steps_um(&p, axis, drive(a, 20.0, d), 3, Integrator::EventDriven, 0)
                        .unwrap();
                for s in steps {
                    assert!(s.abs() < DEAD_ZONE_STEP_UM, "{axis} {d} {a} V: step {s} µm");
                }
            }
            // Motion from about 10 V: clearly moving at 11 V, in the drive direction.
            let s = period_steps_um(
                &p,
                axis,
                drive(11.0, 20.0, d),
                3,
                Integrator::EventDriven,
                0,
            )
            .unwrap()[2];
            assert!(s * d.sign() > 2e-3, "{axis} {d} 11 V: step {s} µm");
        }
    }
}

#[test]
fn velocity_proportional_to_frequency() {
    let p = quiet_platform();
    for (axis, d) in [
        (Axis::Y, Direction::Forward),
        (Axis::X, Direction::Backward),
    ] {
        let per_hz_20 = velocity(&p, axis, d, 60.0, 20.0) / 20.0;
        for f in [1.0, 5.0, 11.0] {
            let per_hz = velocity(&p, axis, d, 60.0, f) / f;
            let rel = (per_hz / per_hz_20 - 1.0).abs();
            assert!(
                rel < PROPORTIONALITY_TOL_REL,
                "{axis} {d} {f} Hz: v/f {per_hz} vs {per_hz_20}"
            );
        }
    }
}

#[test]
fn calibration_targets() {
    // Default platform including the period-to-period variation; 40 periods average it out.
    let p = PlatformParams::default_platform();
    let v = |axis, d| {
        let steps = period_steps_um(
            &p,
            axis,
            drive(90.0, 20.0, d),
            41,
            Integrator::EventDriven,
            5,
        )
        .unwrap();
        steps[1..].iter().sum::<f64>() / 40.0 * 20.0
    };
    let cases = [
        (Axis::Y, Direction::Forward, 17.2),
        (Axis::Y, Direction::Backward, -23.0),
        (Axis::X, Direction::Forward, X_FORWARD_90V_20HZ_UM_S),
        (Axis::X, Direction::Backward, X_BACKWARD_90V_20HZ_UM_S),
    ];
    for (axis, d, target) in cases {
        let got = v(axis, d);
        assert!(
            (got - target).abs() < CALIBRATION_TOL_UM_S,
            "{axis} {d}: {got} µm/s vs {target}"
        );
    }
}

#[test]
fn paper_grid_is_low_range_and_monotone_in_amplitude() {
    let p = quiet_platform();
    for axis in [Axis::X, Axis::Y] {
        for d in Direction::BOTH {
            let mut prev = 0.0;
            for a in PAPER_AMPLITUDES_V {
                let v = velocity(&p, axis, d, a, 20.0);
                assert!(
                    v.abs() < 25.0,
                    "{axis} {d} {a} V: {v} µm/s outside the low range"
                );
                assert!(v * d.sign() > prev, "{axis} {d}: not increasing at {a} V");
                prev = v * d.sign();
            }
        }
    }
}

fn assert_agreement(axis: Axis, d: Direction, a: f64, f: f64, periods: usize) -> AgreementReport {
    let r = compare_with_reference(&quiet_platform(), axis, drive(a, f, d), periods, 50).unwrap();
    let allowed = (STEP_AGREEMENT_REL * r.reference_step_um.abs()).max(STEP_AGREEMENT_ABS_UM);
    assert!(
        r.max_step_error_um <= allowed,
        "{axis} {d} {a} V {f} Hz: step error {} µm > {allowed} ({r:?})",
        r.max_step_error_um
    );
    assert!(
        r.max_trajectory_error_um <= TRAJECTORY_AGREEMENT_UM,
        "{axis} {d} {a} V {f} Hz: trajectory error {} µm ({r:?})",
        r.max_trajectory_error_um
    );
    r
}

/// Representative subset of the paper grid (the full grid: `full_grid_reference_agreement`),
/// plus the amplifier limit and high frequencies where the transient overlaps the next flyback.
#[test]
fn reference_agreement_subset() {
    for d in Direction::BOTH {
        for (a, f) in [
            (35.0, 20.0),
            (90.0, 20.0),
            (60.0, 13.0),
            (9.0, 20.0),
            (150.0, 20.0),
            (90.0, 1000.0),
            (40.0, 300.0),
        ] {
            let r = assert_agreement(Axis::Y, d, a, f, 3);
            println!("y {d} {a} V {f} Hz: {r:?}");
        }
    }
    assert_agreement(Axis::X, Direction::Forward, 80.0, 19.0, 3);
}

/// Full paper grid, both directions, X and Y: about a minute in release.
/// `cargo test --release --test plant full_grid_reference_agreement -- --ignored`
#[test]
#[ignore]
fn full_grid_reference_agreement() {
    let (mut worst_abs, mut worst_rel, mut worst_traj) = (0.0f64, 0.0f64, 0.0f64);
    for axis in [Axis::X, Axis::Y] {
        for d in Direction::BOTH {
            for f in PAPER_FREQUENCIES_HZ {
                for a in PAPER_AMPLITUDES_V {
                    let r = assert_agreement(axis, d, a, f, 3);
                    worst_abs = worst_abs.max(r.max_step_error_um);
                    worst_rel = worst_rel.max(r.max_step_error_rel);
                    worst_traj = worst_traj.max(r.max_trajectory_error_um);
                }
            }
        }
    }
    println!(
        "full grid: worst step error {worst_abs:.3e} µm ({:.3e} %), worst trajectory error {worst_traj:.3e} µm",
        worst_rel * 100.0
    );
}

fn log_positions(seed: u64, log_period_s: f64) -> Vec<TrajectorySample> {
    let mut st = PhysicsStage::default_platform(seed);
    let mut out = drive_for(
        &mut st,
        Axis::Y,
        drive(70.0, 17.0, Direction::Forward),
        0.4,
        log_period_s,
    )
    .unwrap();
    out.extend(
        drive_for(
            &mut st,
            Axis::Y,
            drive(50.0, 9.0, Direction::Backward),
            0.4,
            log_period_s,
        )
        .unwrap(),
    );
    out
}

#[test]
fn determinism_by_seed() {
    let a = log_positions(11, 1e-3);
    let b = log_positions(11, 1e-3);
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.x_um.to_bits(), y.x_um.to_bits(), "t = {}", x.t_s);
    }
    let c = log_positions(12, 1e-3);
    assert!(
        a.iter().zip(&c).any(|(x, y)| x.x_um != y.x_um),
        "seed has no effect"
    );
}

#[test]
fn logging_rate_does_not_change_the_trajectory() {
    let fine = log_positions(3, 1e-3);
    let coarse = log_positions(3, 1e-2);
    let mut matched = 0;
    for c in &coarse {
        if let Some(f) = fine.iter().find(|f| (f.t_s - c.t_s).abs() < 1e-12) {
            assert!(
                (f.x_um - c.x_um).abs() < 1e-9,
                "t = {}: {} vs {}",
                c.t_s,
                f.x_um,
                c.x_um
            );
            matched += 1;
        }
    }
    assert!(matched > 50, "only {matched} common instants");
}

#[test]
fn drive_change_waits_for_period_boundary() {
    let mut st = PhysicsStage::new(quiet_platform(), 4).unwrap();
    let d1 = drive(60.0, 10.0, Direction::Forward);
    let d2 = drive(80.0, 20.0, Direction::Backward);
    st.set_drive(Axis::X, d1).unwrap();
    assert_eq!(
        st.active_drive(Axis::X),
        Some(d1),
        "idle axis starts at once"
    );
    st.advance(0.05).unwrap();
    st.set_drive(Axis::X, d2).unwrap();
    assert_eq!(st.drive(Axis::X), Some(d2));
    assert_eq!(st.active_drive(Axis::X), Some(d1));
    st.advance(0.049).unwrap();
    assert_eq!(st.active_drive(Axis::X), Some(d1));
    st.advance(0.002).unwrap();
    assert_eq!(st.active_drive(Axis::X), Some(d2));
    st.stop(Axis::X).unwrap();
    assert_eq!(st.drive(Axis::X), None);
    assert_eq!(
        st.active_drive(Axis::X),
        Some(d2),
        "stop completes the period"
    );
    st.advance(0.05).unwrap();
    assert_eq!(st.active_drive(Axis::X), None);
    st.advance(0.05).unwrap();
    let rest = st.true_position_um().unwrap()[0];
    st.advance(1.0).unwrap();
    assert!((st.true_position_um().unwrap()[0] - rest).abs() < 1e-6);
}

#[test]
fn presliding_vibration_inside_each_period() {
    // After each flyback the slider is thrown back and forth before it sticks again.
    let mut st = PhysicsStage::new(quiet_platform(), 0).unwrap();
    st.set_drive(Axis::Y, drive(35.0, 20.0, Direction::Forward))
        .unwrap();
    st.advance(0.05).unwrap();
    let start = st.true_position_um().unwrap()[1];
    let mut xs = vec![start];
    for _ in 0..400 {
        st.advance(2.5e-6).unwrap();
        xs.push(st.true_position_um().unwrap()[1]);
    }
    let min = xs.iter().cloned().fold(f64::INFINITY, f64::min);
    let max = xs.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let reversals = xs
        .windows(3)
        .filter(|w| (w[1] - w[0]) * (w[2] - w[1]) < 0.0)
        .count();
    assert!(max - min > 0.01, "no vibration: range {} µm", max - min);
    assert!(
        reversals >= 2,
        "slider motion is monotone ({reversals} reversals)"
    );
}

#[test]
fn bad_parameter_files_name_the_field() {
    let base = nanompc::plant::params::DEFAULT_PLATFORM_TOML;
    let cases = [
        (
            base.replace("gain_nm_per_v = 14.0556", "gain_nm_per_v = -1.0"),
            "axis.y.backward.gain_nm_per_v",
        ),
        (
            base.replace("gain_nm_per_v = 14.0556\n", ""),
            "axis.y.backward.gain_nm_per_v",
        ),
        (
            base.replacen("breakaway_ratio = 0.75", "breakaway_ratio = 1.5", 1),
            "axis.x.forward.breakaway_ratio",
        ),
        (
            base.replacen("static_force_n = 1.3", "static_force_n = 0.5", 1),
            "axis.x.forward.static_force_n",
        ),
        (
            base.replacen("flyback_time_us = 5.0", "flyback_time_us = 0.0", 1),
            "axis.x.flyback_time_us",
        ),
        (
            base.replacen("slider_mass_g = 20.0", "slider_mas_g = 20.0", 1),
            "slider_mas_g",
        ),
        (
            base.replace("step_variation_rel = 0.01", "step_variation_rel = 0.5"),
            "realism.step_variation_rel",
        ),
        (
            base.replacen("piezo_mass_g = 1.0", "piezo_mass_g = \"heavy\"", 1),
            "piezo_mass_g",
        ),
    ];
    for (text, field) in cases {
        let e = PlatformParams::from_toml_str(&text)
            .unwrap_err()
            .to_string();
        assert!(e.contains(field), "error does not name {field}: {e}");
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("missing.toml");
    let e = PhysicsStage::from_file(&path, 0).unwrap_err().to_string();
    assert!(e.contains("missing.toml"), "{e}");
    let good = dir.path().join("good.toml");
    std::fs::write(&good, base).unwrap();
    assert!(PhysicsStage::from_file(&good, 0).is_ok());
}

#[test]
fn bad_drive_values_name_the_field() {
    assert!(Drive::new(-1.0, 10.0, Direction::Forward, 1000.0)
        .unwrap_err()
        .to_string()
        .contains("amplitude_v"));
    assert!(Drive::new(10.0, f64::INFINITY, Direction::Forward, 1000.0)
        .unwrap_err()
        .to_string()
        .contains("frequency_hz"));
    let mut st = PhysicsStage::default_platform(0);
    let too_fast = Drive::new(10.0, 5000.0, Direction::Forward, 1e4).unwrap();
    let e = st.set_drive(Axis::X, too_fast).unwrap_err().to_string();
    assert!(e.contains("frequency_hz = 5000"), "{e}");
    let e = st.advance(f64::NAN).unwrap_err().to_string();
    assert!(e.contains("dt_s"), "{e}");
    let e = drive_for(
        &mut st,
        Axis::X,
        drive(10.0, 10.0, Direction::Forward),
        1.0,
        0.0,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("log_period_s"), "{e}");
}

/// v = f · 0.01 · (a − 10 V) forward, 1.3 × that backward, zero below 10 V.
struct Bilinear;
impl VelocityModel for Bilinear {
    fn sample(&self, _axis: Axis, d: Direction, a: f64, f: f64) -> VelocitySample {
        let g = if d == Direction::Forward { 0.01 } else { 0.013 };
        VelocitySample {
            velocity_um_s: d.sign() * g * f * (a - 10.0).max(0.0),
            d_da_um_s_per_v: d.sign() * g * f,
            d_df_um_s_per_hz: d.sign() * g * (a - 10.0).max(0.0),
        }
    }
}

#[test]
fn ideal_stage_moves_by_the_model() {
    let mut st = IdealStage::new(Arc::new(Bilinear), 100.0).unwrap();
    st.set_drive(Axis::Y, drive(60.0, 10.0, Direction::Forward))
        .unwrap();
    st.advance(0.25).unwrap();
    let y = st.true_position_um().unwrap()[1];
    assert!((y - 0.25 * 5.0).abs() < 1e-12, "{y}");
    // New drive at the next boundary (t = 0.3 s).
    st.set_drive(Axis::Y, drive(60.0, 10.0, Direction::Backward))
        .unwrap();
    st.advance(0.05).unwrap();
    let y1 = st.true_position_um().unwrap()[1];
    assert!((y1 - 1.5).abs() < 1e-12, "{y1}");
    st.advance(0.1).unwrap();
    let y2 = st.true_position_um().unwrap()[1];
    assert!((y2 - (1.5 - 0.1 * 6.5)).abs() < 1e-12, "{y2}");
    st.stop(Axis::Y).unwrap();
    st.advance(1.0).unwrap();
    let y3 = st.true_position_um().unwrap()[1];
    // Stopped exactly at the 0.4 s boundary: the period that began there is completed.
    assert!((y3 - (1.5 - 0.2 * 6.5)).abs() < 1e-12, "{y3}");
    assert_eq!(st.true_position_um().unwrap()[0], 0.0);
}

#[test]
fn trajectory_rows_follow_the_drive() {
    let mut st = PhysicsStage::new(quiet_platform(), 0).unwrap();
    let d = drive(80.0, 20.0, Direction::Backward);
    let rows = drive_for(&mut st, Axis::X, d, 0.5, 0.05).unwrap();
    assert_eq!(rows.len(), 11);
    assert_eq!(rows[0].t_s, 0.0);
    assert!((rows[10].t_s - 0.5).abs() < 1e-12);
    assert!(rows
        .iter()
        .all(|r| r.axis == Axis::X && r.amplitude_v == 80.0 && r.frequency_hz == 20.0));
    assert!(rows.iter().all(|r| r.direction == Direction::Backward));
    assert!(rows[10].x_um < rows[0].x_um - 3.0);
    st.stop(Axis::X).unwrap();
    let rest = record(&mut st, Axis::X, 0.2, 0.1).unwrap();
    assert_eq!(rest.last().unwrap().amplitude_v, 0.0);
    let both = record_axes(&mut st, &[Axis::X, Axis::Y], 0.1, 0.05).unwrap();
    assert_eq!(both.len(), 6);
    assert_eq!((both[0].axis, both[1].axis), (Axis::X, Axis::Y));
    assert_eq!(both[4].t_s, both[5].t_s);
}

proptest! {
    #![proptest_config(common::proptest_config(24))]

    /// Below 8 V no drive moves any axis, whatever the frequency and direction.
    #[test]
    fn no_net_motion_in_the_dead_zone(a in 0.0f64..8.0, f in 1.0f64..20.0, fwd in any::<bool>(), ax in 0usize..3) {
        let d = if fwd { Direction::Forward } else { Direction::Backward };
        let steps = period_steps_um(&quiet_platform(), Axis::ALL[ax], drive(a, f, d), 2, Integrator::EventDriven, 0).unwrap();
        prop_assert!(steps.iter().all(|s| s.abs() < DEAD_ZONE_STEP_UM), "{:?}", steps);
    }

    /// Advancing in arbitrary chunks (as an SEM sampling lines would) gives the trajectory of a
    /// single long advance: queries never change the integration grid.
    #[test]
    fn chunked_advance_matches_single_advance(chunks_us in proptest::collection::vec(1u32..20_000, 5..60), a in 20.0f64..90.0) {
        let d = drive(a, 20.0, Direction::Backward);
        let mut chunked = PhysicsStage::new(quiet_platform(), 0).unwrap();
        chunked.set_drive(Axis::Y, d).unwrap();
        for c in &chunks_us {
            chunked.advance(*c as f64 * 1e-6).unwrap();
            prop_assert!(chunked.true_position_um().unwrap()[1].is_finite());
        }
        let mut single = PhysicsStage::new(quiet_platform(), 0).unwrap();
        single.set_drive(Axis::Y, d).unwrap();
        single.advance(chunked.time_s()).unwrap();
        let (yc, ys) = (chunked.true_position_um().unwrap()[1], single.true_position_um().unwrap()[1]);
        // Only the rounding of the summed clock differs (≤ 1e-15 s · 0.2 m/s).
        prop_assert!((yc - ys).abs() < 1e-9, "{} vs {}", yc, ys);
    }

    /// Above the dead zone every period steps in the drive direction.
    #[test]
    fn steps_follow_the_direction(a in 15.0f64..150.0, f in 1.0f64..20.0, fwd in any::<bool>()) {
        let d = if fwd { Direction::Forward } else { Direction::Backward };
        let steps = period_steps_um(&PlatformParams::default_platform(), Axis::Y, drive(a, f, d), 3, Integrator::EventDriven, 9).unwrap();
        prop_assert!(steps.iter().all(|s| s * d.sign() > 0.0), "{:?}", steps);
    }
}

/// The velocity table of docs/plant.md §5 (realism off) [µm/s]; keep both in sync.
const DOCUMENTED_VELOCITIES_UM_S: [(Axis, Direction, [f64; 6]); 4] = [
    (
        Axis::X,
        Direction::Forward,
        [2.225, 8.899, 7.075, 0.950, 9.501, 19.002],
    ),
    (
        Axis::X,
        Direction::Backward,
        [-1.947, -7.790, -6.149, -0.830, -8.300, -16.602],
    ),
    (
        Axis::Y,
        Direction::Forward,
        [2.026, 8.103, 6.335, 0.861, 8.615, 17.232],
    ),
    (
        Axis::Y,
        Direction::Backward,
        [-2.702, -10.809, -8.412, -1.148, -11.482, -22.965],
    ),
];
const DOCUMENTED_POINTS: [(f64, f64); 6] = [
    (35.0, 5.0),
    (35.0, 20.0),
    (60.0, 10.0),
    (90.0, 1.0),
    (90.0, 10.0),
    (90.0, 20.0),
];
/// The table is printed with 3 decimals.
const TABLE_ROUNDING_UM_S: f64 = 6e-4;

/// Checks (and with `--nocapture` prints) the documented calibration table.
#[test]
fn documented_calibration_table() {
    let p = quiet_platform();
    for (axis, dir, expected) in DOCUMENTED_VELOCITIES_UM_S {
        let mut line = format!("{axis} {dir} v [µm/s]:");
        for ((a, f), want) in DOCUMENTED_POINTS.into_iter().zip(expected) {
            let v = velocity(&p, axis, dir, a, f);
            line += &format!(" ({a} V, {f} Hz): {v:.3}");
            assert!(
                (v - want).abs() < TABLE_ROUNDING_UM_S,
                "{axis} {dir} {a} V {f} Hz: {v} vs documented {want}"
            );
        }
        println!("{line}");
    }
}

/// Cost guard of the default integrator (step counts, not wall time): a 20 Hz period stays
/// around 50 committed steps, against 200 000 for the reference (docs/plant.md §6).
const MAX_STEPS_PER_PERIOD: f64 = 100.0;
const MAX_SLIDE_STEPS_PER_PERIOD: f64 = 40.0;

#[test]
fn default_integrator_step_budget() {
    let p = quiet_platform();
    for a in [10.0, 35.0, 90.0, 150.0] {
        let mut sim = AxisSimulator::new(&p, Axis::Y, 0, Integrator::EventDriven);
        sim.set_drive(drive(a, 20.0, Direction::Forward), 0.0)
            .unwrap();
        sim.advance_to(1.0);
        let steps = sim.step_count() as f64 / 20.0;
        let slide = sim.slide_step_count() as f64 / 20.0;
        println!("{a} V: {steps} steps, {slide} sliding, per period");
        assert!(
            steps < MAX_STEPS_PER_PERIOD,
            "{a} V: {steps} steps per period"
        );
        assert!(
            slide < MAX_SLIDE_STEPS_PER_PERIOD,
            "{a} V: {slide} sliding steps per period"
        );
    }
}

/// The transient after a flyback dies out within this time [µs] (closed-form ramp afterwards).
const MAX_SETTLE_US: usize = 10_000;
/// Sliding ends within this time after the flyback start [µs] (docs/plant.md §2).
const MAX_SLIDING_US: usize = 100;

#[test]
fn transient_settles_and_sliding_ends_quickly() {
    let p = quiet_platform();
    for f in [1.0, 20.0] {
        let mut sim = AxisSimulator::new(&p, Axis::Y, 0, Integrator::EventDriven);
        sim.set_drive(drive(90.0, f, Direction::Forward), 0.0)
            .unwrap();
        let t_fly_end = 3.0 / f;
        let settle = (0..MAX_SETTLE_US).find(|&k| {
            sim.advance_to(t_fly_end + k as f64 * 1e-6);
            sim.is_settled()
        });
        println!("{f} Hz: settled {settle:?} µs after the flyback");
        assert!(
            settle.is_some(),
            "{f} Hz: not settled after {MAX_SETTLE_US} µs"
        );
    }
    for a in [10.0, 35.0, 90.0] {
        let mut sim = AxisSimulator::new(&p, Axis::Y, 0, Integrator::EventDriven);
        sim.set_drive(drive(a, 20.0, Direction::Forward), 0.0)
            .unwrap();
        let fly_start = 0.1 - 5e-6;
        sim.advance_to(fly_start);
        let mut last = sim.slide_step_count();
        let mut last_us = 0;
        for k in 0..3000 {
            sim.advance_to(fly_start + k as f64 * 1e-6);
            if sim.slide_step_count() != last {
                last = sim.slide_step_count();
                last_us = k;
            }
        }
        println!("{a} V: last sliding step {last_us} µs after the flyback start");
        assert!(
            last_us > 0 && last_us < MAX_SLIDING_US,
            "{a} V: sliding until {last_us} µs"
        );
    }
}

/// Dead-zone end per axis and direction, by bisection on the amplitude (docs/plant.md §5): the
/// smallest amplitude whose steady step per period (3rd period, 20 Hz, realism off) exceeds
/// 1 pm and 1 nm. The documented values are asserted to 0.01 V.
#[test]
fn dead_zone_end_by_bisection() {
    /// (axis, direction, first step > 1 pm [V], first step > 1 nm [V]) as in docs/plant.md.
    const DOCUMENTED: [(Axis, Direction, f64, f64); 4] = [
        (Axis::X, Direction::Forward, 8.77, 9.71),
        (Axis::X, Direction::Backward, 8.69, 9.68),
        (Axis::Y, Direction::Forward, 8.59, 9.56),
        (Axis::Y, Direction::Backward, 8.54, 9.41),
    ];
    let p = quiet_platform();
    let step = |axis: Axis, d: Direction, a: f64| -> f64 {
        period_steps_um(&p, axis, drive(a, 20.0, d), 3, Integrator::EventDriven, 0).unwrap()[2]
            * d.sign()
    };
    let bisect = |axis: Axis, d: Direction, threshold_um: f64| -> f64 {
        let (mut lo, mut hi) = (5.0, 12.0);
        assert!(step(axis, d, lo) <= threshold_um && step(axis, d, hi) > threshold_um);
        while hi - lo > 1e-3 {
            let mid = 0.5 * (lo + hi);
            if step(axis, d, mid) > threshold_um {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        hi
    };
    let mut table = String::new();
    let mut off = Vec::new();
    for (axis, d, pm_v, nm_v) in DOCUMENTED {
        let (a_pm, a_nm) = (bisect(axis, d, 1e-6), bisect(axis, d, 1e-3));
        table.push_str(&format!("| {axis}.{d} | {a_pm:.2} V | {a_nm:.2} V |\n"));
        if (a_pm - pm_v).abs() > 0.01 || (a_nm - nm_v).abs() > 0.01 {
            off.push(format!(
                "{axis}.{d}: measured {a_pm:.3} / {a_nm:.3} V, documented {pm_v} / {nm_v} V"
            ));
        }
    }
    println!("{table}");
    assert!(
        off.is_empty(),
        "dead-zone ends differ from docs/plant.md:\n{}",
        off.join("\n")
    );
}

/// Step of the independent fine reference below [s] (issue 13: ≤ 20 ns, 12.5× finer than the
/// plant's 0.25 µs sliding sub-step).
const FINE_STEP_S: f64 = 20e-9;
/// Agreement of the plant's per-period steps with the fine reference (relative; measured
/// 0.7e-6..7e-6 at 90 V / 20 Hz, issue 13 asked for ≈ 1e-4).
const FINE_AGREEMENT_REL: f64 = 1e-5;

/// An independent integrator of the same physics, written from the documented equations
/// (docs/plant.md) in SI units: classical RK4 at ≤ 20 ns over every ramp and flyback, with none
/// of the plant's machinery (no stick model, matrix exponentials, energy bounds or closed-form
/// ramps). Returns the slider position [µm] at the end of ramps 0 ..= periods.
fn fine_reference_ramp_ends_um(
    p: &PlatformParams,
    axis: Axis,
    d: Direction,
    amplitude_v: f64,
    frequency_hz: f64,
    periods: usize,
) -> Vec<f64> {
    let ap = p.axis(axis);
    let dp = ap.direction(d);
    let mp = ap.piezo_mass_g * 1e-3;
    let kp = mp * (2.0 * std::f64::consts::PI * ap.piezo_resonance_khz * 1e3).powi(2);
    let cp = 2.0 * ap.piezo_damping_ratio * (kp * mp).sqrt();
    let ms = ap.slider_mass_g * 1e-3;
    let (fc, fs, vs) = (
        dp.coulomb_force_n,
        dp.static_force_n,
        dp.stribeck_velocity_mm_s * 1e-3,
    );
    let (s0, s1, s2) = (
        dp.bristle_stiffness_n_per_m,
        dp.bristle_damping_n_s_per_m,
        dp.viscous_damping_n_s_per_m,
    );
    let z_ba = dp.breakaway_ratio * fc / s0;
    // Dupont et al. elasto-plastic contact: ż = v − α(z, v) |v| z / z_ss(v),
    // z_ss(v) = (F_c + (F_s − F_c) e^{−(v/v_s)²}) / σ0, F = σ0 z + σ1 ż + σ2 v.
    let rhs = |x: &[f64; 5], u: f64| -> [f64; 5] {
        let v = x[1] - x[3];
        let z = x[4];
        let z_ss = (fc + (fs - fc) * (-(v / vs) * (v / vs)).exp()) / s0;
        let alpha = if z * v <= 0.0 || z.abs() <= z_ba {
            0.0
        } else if z.abs() >= z_ss {
            1.0
        } else {
            let mid = 0.5 * (z_ss + z_ba);
            0.5 * (std::f64::consts::PI * (z.abs() - mid) / (z_ss - z_ba)).sin() + 0.5
        };
        let zdot = v - alpha * v.abs() * z / z_ss;
        let f = s0 * z + s1 * zdot + s2 * v;
        // m_p ẍ_p = k_p (u − x_p) − c_p ẋ_p − F,  m_s ẍ_s = F.
        [
            x[1],
            (kp * (u - x[0]) - cp * x[1] - f) / mp,
            x[3],
            f / ms,
            zdot,
        ]
    };
    let u_top = d.sign() * dp.gain_nm_per_v * 1e-9 * amplitude_v;
    let flyback = ap.flyback_time_us * 1e-6;
    let ramp = 1.0 / frequency_hz - flyback;
    // RK4 over one segment of affine input u(τ) = u0 + (u1 − u0) τ / len.
    let segment = |x: &mut [f64; 5], len: f64, u0: f64, u1: f64| {
        let n = (len / FINE_STEP_S).ceil() as usize;
        let h = len / n as f64;
        let u = |tau: f64| u0 + (u1 - u0) * tau / len;
        for i in 0..n {
            let t = i as f64 * h;
            let k1 = rhs(x, u(t));
            let k2 = rhs(
                &std::array::from_fn(|j| x[j] + 0.5 * h * k1[j]),
                u(t + 0.5 * h),
            );
            let k3 = rhs(
                &std::array::from_fn(|j| x[j] + 0.5 * h * k2[j]),
                u(t + 0.5 * h),
            );
            let k4 = rhs(&std::array::from_fn(|j| x[j] + h * k3[j]), u(t + h));
            for j in 0..5 {
                x[j] += h / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j]);
            }
        }
    };
    let mut x = [0.0f64; 5];
    let mut ends = Vec::with_capacity(periods + 1);
    for k in 0..=periods {
        if k > 0 {
            segment(&mut x, flyback, u_top, 0.0);
        }
        segment(&mut x, ramp, 0.0, u_top);
        ends.push(x[2] * 1e6);
    }
    ends
}

/// The default (event-driven) plant against the independent 20 ns reference at 90 V / 20 Hz:
/// per-period steps agree to ≤ 1e-5 relative (measured 0.7e-6 (Y forward) to 7e-6 (Y
/// backward)); RK4 at the plant's 0.25 µs step is as far off, so the difference is that step.
#[test]
fn plant_agrees_with_an_independent_20_ns_reference() {
    let p = quiet_platform();
    for (axis, d) in [
        (Axis::Y, Direction::Forward),
        (Axis::Y, Direction::Backward),
        (Axis::X, Direction::Forward),
    ] {
        let (a, f, periods) = (90.0, 20.0, 2);
        let ends = fine_reference_ramp_ends_um(&p, axis, d, a, f, periods);
        let fine: Vec<f64> = ends.windows(2).map(|w| w[1] - w[0]).collect();
        let plant = period_steps_um(
            &p,
            axis,
            drive(a, f, d),
            periods,
            Integrator::EventDriven,
            0,
        )
        .unwrap();
        let rk4 = period_steps_um(
            &p,
            axis,
            drive(a, f, d),
            periods,
            Integrator::ReferenceRk4,
            0,
        )
        .unwrap();
        for k in 0..periods {
            let rel = (plant[k] - fine[k]).abs() / fine[k].abs();
            let rel_rk4 = (rk4[k] - fine[k]).abs() / fine[k].abs();
            println!(
                "{axis} {d} {a} V {f} Hz period {k}: fine {:.6} µm, plant {:.6} µm (rel {rel:.2e}), \
                 RK4 0.25 µs {:.6} µm (rel {rel_rk4:.2e})",
                fine[k], plant[k], rk4[k]
            );
            assert!(fine[k] * d.sign() > 0.1, "the reference moves: {fine:?}");
            assert!(
                rel <= FINE_AGREEMENT_REL,
                "{axis} {d} period {k}: {rel:.2e}"
            );
        }
    }
}
