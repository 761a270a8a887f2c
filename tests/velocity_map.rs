//! Integration tests of sweeps and velocity maps: sweep on the crate's kinematic test stage → fit →
//! accuracy at held-out points; map files; property tests of derivatives and inverses.
mod common;

use nanompc::axis::{Axis, Direction, VelocityModel};
use nanompc::characterize::{run_sweep, SweepOrder, SweepPlan, TruthProbe};
use nanompc::device::testing::{AnalyticVelocityModel, KinematicStage};
use nanompc::plant::Stage;
use nanompc::velocity_map::{
    fit_sweep, sha256_file, Domain, FitSettings, MapFile, MapFileError, MapSet, OperatingRule,
    Provenance, SweepRow, VelocityMap,
};
use proptest::prelude::*;
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::ops::ControlFlow;

/// Counts allocations per thread, to check that map evaluation is allocation free.
struct CountingAlloc;

thread_local! {
    static ALLOCATIONS: Cell<usize> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.with(|c| c.set(c.get() + 1));
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: CountingAlloc = CountingAlloc;

/// Issue 5 acceptance: RMS error at held-out grid points ≤ 3 % of the velocity range with
/// true-position measurement.
const HELD_OUT_RMS_FRACTION: f64 = 0.03;

/// The truth of these tests' stages: the sweeps' analytic plant (v = sign·f·g_d·(a − 10 V)·
/// (1 − 0.01 f), curved in f so that the fitted degree matters; y maxima at (90 V, 20 Hz) as in
/// the paper, x +15 / −19 µm/s).
fn truth_um_s(axis: Axis, d: Direction, a: f64, f: f64) -> f64 {
    AnalyticVelocityModel::sweep_like().velocity_um_s(axis, d, a, f)
}

/// The sweeps' kinematic test stage (drive changes at period boundaries).
fn new_stage() -> KinematicStage<AnalyticVelocityModel> {
    KinematicStage::new(AnalyticVelocityModel::sweep_like(), [0.0, 0.0])
}

/// The same stage with a stick-slip "staircase": within a period the probe sticks and moves
/// by (|step| + 0.3 µm) with the ramp, then slips back by 0.3 µm at the flyback.
fn staircase_stage() -> KinematicStage<AnalyticVelocityModel> {
    new_stage().with_slip_back(0.3)
}

fn sweep_rows_on<S: Stage + Send + 'static>(stage: S, seed: u64) -> Vec<SweepRow> {
    let (mut stage, truth) = nanompc::device::testing::sim_device(stage);
    let plan = SweepPlan {
        order: SweepOrder::Randomized { seed },
        ..SweepPlan::default()
    };
    // 0.5 µm position noise at 10 Hz with 10 % lost samples.
    let mut probe = TruthProbe::new(truth, 10.0, 0.5, seed)
        .unwrap()
        .with_loss_probability(0.1)
        .unwrap();
    let out = run_sweep(&plan, &mut stage, &mut probe, &|_| false, &mut |_| {
        ControlFlow::Continue(())
    })
    .unwrap();
    assert_eq!(out.completed.len(), 220);
    out.rows()
}

fn sweep_rows(seed: u64) -> Vec<SweepRow> {
    sweep_rows_on(new_stage(), seed)
}

/// Fits the rows and checks every map against the truth at held-out points.
fn check_held_out(rows: &[SweepRow]) {
    let fit = fit_sweep(rows, &FitSettings::default()).unwrap();
    fit.maps.require(&Axis::PLANE).unwrap();
    assert_eq!(fit.reports.len(), 4);
    // Held out: midpoints between the paper grid values (never swept).
    let amplitudes = [37.5, 50.0, 70.0, 85.0];
    let frequencies = [2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 14.0, 16.0, 18.0];
    for axis in Axis::PLANE {
        for d in Direction::BOTH {
            let mut sse = 0.0;
            let mut n = 0.0;
            for &a in &amplitudes {
                for &f in &frequencies {
                    let e = fit.maps.velocity_um_s(axis, d, a, f) - truth_um_s(axis, d, a, f);
                    sse += e * e;
                    n += 1.0;
                }
            }
            let range = (truth_um_s(axis, d, 90.0, 20.0) - truth_um_s(axis, d, 35.0, 1.0)).abs();
            let rms = (sse / n).sqrt();
            let r = fit
                .reports
                .iter()
                .find(|r| r.axis == axis && r.direction == d)
                .unwrap();
            eprintln!(
                "{axis}/{d}: degree ({}, {}), fit RMSE {:.4} µm/s, held-out RMS {rms:.4} µm/s = {:.3} % of range",
                r.deg_a, r.deg_f, r.rmse_um_s, 100.0 * rms / range
            );
            assert!(
                rms <= HELD_OUT_RMS_FRACTION * range,
                "{axis}/{d}: RMS {rms} µm/s > {} of range {range}",
                HELD_OUT_RMS_FRACTION
            );
            assert_eq!(r.n_points, 55);
            assert!(r.r2 > 0.99, "{axis}/{d}: R² {}", r.r2);
        }
    }
}

#[test]
fn sweep_fit_matches_truth_at_held_out_points() {
    let rows = sweep_rows(11);
    check_held_out(&rows);
    // Same seed, same rows, bit for bit.
    assert_eq!(rows, sweep_rows(11));
}

#[test]
fn staircase_stage_with_period_boundaries_meets_accuracy() {
    let rows = sweep_rows_on(staircase_stage(), 12);
    check_held_out(&rows);
}

#[test]
fn map_file_round_trip_and_errors() {
    let dir = tempfile::tempdir().unwrap();
    let rows = sweep_rows(2);
    let sweep_path = dir.path().join("sweep.json");
    std::fs::write(&sweep_path, serde_json::to_string(&rows).unwrap()).unwrap();
    let fit = fit_sweep(&rows, &FitSettings::default()).unwrap();
    let prov = Provenance::from_sweep_file(&sweep_path, Some("run-42".into())).unwrap();
    assert_eq!(prov.sweep_sha256.as_deref().map(str::len), Some(64));
    let file = MapFile::from_fit(&fit, prov);
    assert_eq!(file.nanompc_version, env!("CARGO_PKG_VERSION"));
    assert!(file.created_utc.ends_with('Z'), "{}", file.created_utc);
    let path = dir.path().join("map.json");
    file.save(&path).unwrap();
    let loaded = MapFile::load(&path).unwrap();
    assert!(loaded.same_content_as(&file));
    assert_eq!(loaded.provenance.sweep_run_id.as_deref(), Some("run-42"));
    assert_eq!(
        loaded.provenance.sweep_sha256,
        Some(sha256_file(&sweep_path).unwrap())
    );
    let maps = loaded.map_set().unwrap();
    assert_eq!(MapSet::load(&path).unwrap(), maps);
    for axis in Axis::PLANE {
        for d in Direction::BOTH {
            for &(a, f) in &[(35.0, 1.0), (47.0, 6.5), (90.0, 20.0), (120.0, 30.0)] {
                let x = maps.sample(axis, d, a, f);
                let y = fit.maps.sample(axis, d, a, f);
                // JSON keeps shortest round-trip decimal forms: same doubles.
                assert!(
                    (x.velocity_um_s - y.velocity_um_s).abs()
                        <= 1e-12 * y.velocity_um_s.abs().max(1.0)
                );
            }
        }
    }
    let summary = loaded.maps[0].fit.as_ref().unwrap();
    assert_eq!(summary.cv.len(), 9);

    let e = MapFile::load(dir.path().join("missing.json")).unwrap_err();
    assert!(
        matches!(e, MapFileError::Io { .. }) && e.to_string().contains("missing.json"),
        "{e}"
    );
    std::fs::write(&path, "{ \"format\": 3 }").unwrap();
    let e = MapFile::load(&path).unwrap_err();
    assert!(
        matches!(e, MapFileError::Json { .. }) && e.to_string().contains("map.json"),
        "{e}"
    );
    let mut text = file.to_json();
    text = text.replacen("\"maps\"", "\"extra\": 1, \"maps\"", 1);
    let e = MapFile::from_json(&text, "x.json").unwrap_err().to_string();
    assert!(e.contains("unknown field `extra`"), "{e}");
    let bad = file.to_json().replacen("nanompc-velocity-map", "other", 1);
    let e = MapFile::from_json(&bad, "x.json").unwrap_err().to_string();
    assert!(e.contains("`format` is \"other\""), "{e}");
}

#[test]
fn map_evaluation_does_not_allocate() {
    let rows = sweep_rows(5);
    let maps = fit_sweep(&rows, &FitSettings::fixed(3, 3)).unwrap().maps;
    let before = ALLOCATIONS.with(Cell::get);
    let mut acc = 0.0;
    for k in 0..1000 {
        let a = 30.0 + 0.07 * k as f64;
        let f = 0.5 + 0.021 * k as f64;
        for axis in Axis::PLANE {
            for d in Direction::BOTH {
                let s = maps.sample(axis, d, a, f);
                acc += s.velocity_um_s + s.d_da_um_s_per_v + s.d_df_um_s_per_hz;
            }
        }
    }
    assert_eq!(ALLOCATIONS.with(Cell::get), before);
    assert!(acc.is_finite());
}

/// Exact data of the truth on the paper grid, fitted with the truth's own degree (1, 2).
fn exact_map(axis: Axis, d: Direction) -> VelocityMap {
    let mut rows = Vec::new();
    for &a in &[35.0, 40.0, 60.0, 80.0, 90.0] {
        for &f in &[1.0, 3.0, 5.0, 7.0, 9.0, 11.0, 13.0, 15.0, 17.0, 19.0, 20.0] {
            rows.push(SweepRow::new(
                axis,
                d,
                a,
                f,
                0,
                truth_um_s(axis, d, a, f),
                0.0,
                1.0,
                10,
                10.0,
                "truth",
            ));
        }
    }
    let fit = fit_sweep(&rows, &FitSettings::fixed(1, 2)).unwrap();
    fit.maps.map(axis, d).unwrap().clone()
}

fn random_map(c: &[f64], deg_a: usize, deg_f: usize) -> VelocityMap {
    let coeffs: Vec<Vec<f64>> = (0..=deg_a)
        .map(|i| (0..=deg_f).map(|j| c[i * 4 + j]).collect())
        .collect();
    VelocityMap::new(
        Axis::X,
        Direction::Forward,
        &coeffs,
        Domain::new(35.0, 90.0, 1.0, 20.0).unwrap(),
        35.0,
    )
    .unwrap()
}

/// Central differences with h = 1e-4 on a cubic: truncation ~h²·|F'''| plus rounding
/// ~ε|F|/h; both below 1e-6 relative to the derivative scale for coefficients of order 10.
const FD_STEP: f64 = 1e-4;
const FD_TOL: f64 = 1e-6;
/// Inverse of a monotone exact map: bisection to f64 resolution, so the input is recovered to
/// well below a microvolt / microhertz.
const INVERSE_INPUT_TOL: f64 = 1e-6;
/// Speed reproduced by map ∘ inverse [µm/s].
const INVERSE_SPEED_TOL_UM_S: f64 = 1e-9;

proptest! {
    #![proptest_config(common::proptest_config(256))]

    #[test]
    fn derivatives_match_finite_differences(
        c in prop::collection::vec(-10.0f64..10.0, 16),
        deg_a in 0usize..=3,
        deg_f in 0usize..=3,
        a in 35.01f64..89.99,
        f in 1.01f64..19.99,
    ) {
        let m = random_map(&c, deg_a, deg_f);
        let s = m.sample(a, f);
        let fd_a = (m.velocity_um_s(a + FD_STEP, f) - m.velocity_um_s(a - FD_STEP, f)) / (2.0 * FD_STEP);
        let fd_f = (m.velocity_um_s(a, f + FD_STEP) - m.velocity_um_s(a, f - FD_STEP)) / (2.0 * FD_STEP);
        let scale = c.iter().map(|x| x.abs()).sum::<f64>().max(1.0);
        prop_assert!((s.d_da_um_s_per_v - fd_a).abs() <= FD_TOL * scale, "{} vs {}", s.d_da_um_s_per_v, fd_a);
        prop_assert!((s.d_df_um_s_per_hz - fd_f).abs() <= FD_TOL * scale, "{} vs {}", s.d_df_um_s_per_hz, fd_f);
        // MapSet as VelocityModel gives the same sample.
        let mut set = MapSet::new();
        set.insert(m.clone());
        prop_assert_eq!(set.sample(Axis::X, Direction::Forward, a, f), s);
    }

    #[test]
    fn inverse_of_map_is_identity_in_domain(
        a in 35.0f64..=90.0,
        f in 1.0f64..=20.0,
        backward in any::<bool>(),
        y in any::<bool>(),
    ) {
        let d = if backward { Direction::Backward } else { Direction::Forward };
        let axis = if y { Axis::Y } else { Axis::X };
        let m = exact_map(axis, d);
        let speed = d.sign() * m.velocity_um_s(a, f);
        let a2 = m.amplitude_for_speed(speed, f, (35.0, 90.0)).unwrap();
        prop_assert!((a2 - a).abs() <= INVERSE_INPUT_TOL, "a {} → {}", a, a2);
        let f2 = m.frequency_for_speed(speed, a, (1.0, 20.0)).unwrap();
        prop_assert!((f2 - f).abs() <= INVERSE_INPUT_TOL, "f {} → {}", f, f2);
    }

    #[test]
    fn map_of_inverse_reproduces_speed_for_any_map(
        c in prop::collection::vec(-10.0f64..10.0, 16),
        a in 35.0f64..=90.0,
        f in 1.0f64..=20.0,
    ) {
        // The direction whose sign matches F(a, f), so that the speed sign·F is ≥ 0.
        let fwd = random_map(&c, 3, 3);
        let d = Direction::from_sign(fwd.velocity_um_s(a, f));
        let m = VelocityMap::new(Axis::X, d, &fwd.coefficients(), *fwd.domain(), 35.0).unwrap();
        let v = d.sign() * m.velocity_um_s(a, f);
        // The inverse splits the line at its stationary points, so the lowest root is found
        // even for non-monotone maps.
        let a2 = m.amplitude_for_speed(v, f, (35.0, 90.0)).unwrap();
        prop_assert!(a2 <= a + INVERSE_INPUT_TOL, "lowest amplitude rule: {} > {}", a2, a);
        prop_assert!((d.sign() * m.velocity_um_s(a2, f) - v).abs() <= INVERSE_SPEED_TOL_UM_S * v.max(1.0));
        let f2 = m.frequency_for_speed(v, a, (1.0, 20.0)).unwrap();
        prop_assert!(f2 <= f + INVERSE_INPUT_TOL, "lowest frequency rule: {} > {}", f2, f);
        prop_assert!((d.sign() * m.velocity_um_s(a, f2) - v).abs() <= INVERSE_SPEED_TOL_UM_S * v.max(1.0));
    }

    #[test]
    fn operating_point_is_within_bounds_and_reaches_speed(speed in 2.5f64..12.0, backward in any::<bool>()) {
        let d = if backward { Direction::Backward } else { Direction::Forward };
        let m = exact_map(Axis::Y, d);
        let bounds = Domain::new(30.0, 80.0, 5.0, 20.0).unwrap();
        let p = m.operating_point(speed, &bounds, OperatingRule::LowestFrequency).unwrap();
        prop_assert!(bounds.contains(p.amplitude_v, p.frequency_hz), "{:?}", p);
        prop_assert!(p.amplitude_v >= m.dead_zone_v());
        let v = d.sign() * m.velocity_um_s(p.amplitude_v, p.frequency_hz);
        prop_assert!((v - speed).abs() <= INVERSE_SPEED_TOL_UM_S * speed.max(1.0));
        // Speeds 2.5..12 µm/s are reachable: y backward spans 2.13 (35 V, 5 Hz) to 20.1 µm/s
        // (80 V, 20 Hz) in these bounds, forward 1.60 to 15.1 µm/s.
        // Lowest frequency: a slightly lower frequency cannot reach the speed at 80 V,
        // unless the lower frequency bound was reached.
        if p.frequency_hz > 5.0 + 1e-6 {
            prop_assert!(d.sign() * m.velocity_um_s(80.0, p.frequency_hz - 1e-3) < speed);
        }
    }
}
