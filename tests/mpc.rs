//! Closed-loop acceptance of the MPC controller on the ideal kinematic stage with an ideal
//! sensor (SEM scan mode 1: a position every 1.3 s, mid-frame timestamp, 0.1 µm noise), with
//! the analytic bilinear velocity model as both plant and prediction model (DESIGN §8).

use std::sync::Arc;

use nanompc::device::testing::{
    sim_device, AnalyticVelocityModel, FaultySensor, KinematicStage, SensorFault,
};
use nanompc::geometry::{Obstacle, Path};
use nanompc::mpc::{
    run_closed_loop, AvoidanceDirection, AvoidanceSide, ClosedLoopConfig, Controller, IdealSensor,
    MpcConfig, SensorReading, StepStatus, TrialOutcome, TrialRun,
};

/// SEM scan mode 1 frame interval [s].
const FRAME_INTERVAL_S: f64 = 1.3;
/// Localization noise σ [µm] used by the feasibility study.
const NOISE_UM: f64 = 0.1;

fn run(
    path: Path,
    obstacles: &[Obstacle],
    cfg: MpcConfig,
    seed: u64,
    start: [f64; 2],
    step_variation: f64,
    loss: f64,
) -> TrialRun {
    run_with_model(
        AnalyticVelocityModel::paper_like(),
        path,
        obstacles,
        cfg,
        seed,
        start,
        step_variation,
        loss,
    )
}

#[allow(clippy::too_many_arguments)]
fn run_with_model(
    model: AnalyticVelocityModel,
    path: Path,
    obstacles: &[Obstacle],
    cfg: MpcConfig,
    seed: u64,
    start: [f64; 2],
    step_variation: f64,
    loss: f64,
) -> TrialRun {
    let (mut stage, truth) = sim_device(
        KinematicStage::new(model.clone(), start)
            .with_step_variation(step_variation, seed ^ 0x5eed),
    );
    let mut sensor = IdealSensor::new(truth.clone(), FRAME_INTERVAL_S, NOISE_UM, seed)
        .unwrap()
        .with_loss_probability(loss)
        .unwrap();
    let mut ctl = Controller::new(cfg, Arc::new(path), obstacles, Arc::new(model)).unwrap();
    let lc = ClosedLoopConfig {
        trial: seed,
        seed,
        ..ClosedLoopConfig::default()
    };
    run_closed_loop(&mut stage, Some(truth.as_ref()), &mut sensor, &mut ctl, &lc).unwrap()
}

/// (15) on every driven axis. A stopped axis (safe stop, path end, or switched off by the
/// upper layer: direction "0") is below the dead zone and not driven, so it is not checked,
/// exactly as the whole step is not checked during a safe stop.
fn assert_inputs_in_limits(run: &TrialRun) {
    assert_eq!(run.summary.constraint_violations, 0, "{:?}", run.summary);
    for s in &run.steps {
        if !s.stopped_x {
            assert!(
                (34.0..=80.0).contains(&s.amplitude_x_v),
                "k {}: a_x {}",
                s.k,
                s.amplitude_x_v
            );
            assert!((5.0..=20.0).contains(&s.frequency_x_hz));
        }
        if !s.stopped_y {
            assert!(
                (30.0..=80.0).contains(&s.amplitude_y_v),
                "k {}: a_y {}",
                s.k,
                s.amplitude_y_v
            );
            assert!((5.0..=20.0).contains(&s.frequency_y_hz));
        }
        if s.stopped_x || s.stopped_y {
            assert_eq!(s.stopped, s.stopped_x && s.stopped_y);
        }
    }
}

#[test]
fn eight_shape_tracking_meets_paper_accuracy() {
    let path = Path::eight([0.0, 0.0], 300.0, 150.0).unwrap();
    for seed in 0..3 {
        let r = run(
            path.clone(),
            &[],
            MpcConfig::default(),
            seed,
            [0.0, 0.0],
            0.0,
            0.0,
        );
        let s = &r.summary;
        assert_eq!(s.outcome, TrialOutcome::Completed, "{s:?}");
        // Paper §VII-A: mean error 2.5 px, worst < 10 px, velocity around 3 µm/s.
        assert!(s.mean_error_um <= 2.5, "{s:?}");
        assert!(s.max_error_um < 10.0, "{s:?}");
        assert!((s.mean_speed_um_s - 3.0).abs() <= 0.3, "{s:?}");
        assert!(s.progress_speed_um_s < s.mean_speed_um_s);
        assert_inputs_in_limits(&r);
        // Latency compensation: the estimate at control instants stays close to the truth.
        let est_err: f64 = r
            .steps
            .iter()
            .map(|x| (x.x_um - x.x_true_um).hypot(x.y_um - x.y_true_um))
            .sum::<f64>()
            / r.steps.len() as f64;
        assert!(est_err < 0.5, "mean estimate error {est_err}");
    }
}

#[test]
fn line_with_one_obstacle_keeps_clearance_and_completes() {
    let path = Path::line([0.0, 0.0], [300.0, 0.0]).unwrap();
    let obs = [Obstacle::new([150.0, 0.0], 18.0, 20.0).unwrap()];
    for seed in 0..4 {
        let r = run(
            path.clone(),
            &obs,
            MpcConfig::default(),
            seed,
            [0.0, 0.0],
            0.0,
            0.0,
        );
        let s = &r.summary;
        assert_eq!(s.outcome, TrialOutcome::Completed, "{s:?}");
        assert!(s.min_rho_um >= 20.0, "{s:?}");
        assert_eq!(s.clearance_violations, 0);
        assert!(
            r.steps.iter().any(|x| x.case == 3),
            "avoidance never reached case 3"
        );
        assert_inputs_in_limits(&r);
    }
}

#[test]
fn line_with_obstacle_tolerates_model_error() {
    // 10 % per-period step-size variation (feasibility study: the unprotected controller came
    // to 18.5 µm in 2 of 10 trials).
    let path = Path::line([0.0, 0.0], [300.0, 0.0]).unwrap();
    let obs = [Obstacle::new([150.0, 0.0], 18.0, 20.0).unwrap()];
    for seed in 10..14 {
        let r = run(
            path.clone(),
            &obs,
            MpcConfig::default(),
            seed,
            [0.0, 0.0],
            0.1,
            0.0,
        );
        let s = &r.summary;
        assert_eq!(s.outcome, TrialOutcome::Completed, "{s:?}");
        assert!(s.min_rho_um >= 20.0, "{s:?}");
    }
}

#[test]
fn sinusoid_with_one_obstacle_keeps_clearance_and_completes() {
    let path = Path::sinusoid([0.0, 0.0], 400.0, 30.0, 200.0).unwrap();
    // On the path at a crest: x = 250 µm, y = 30 sin(2.5π) = 30 µm.
    let obs = [Obstacle::new([250.0, 30.0], 18.0, 20.0).unwrap()];
    for seed in 0..4 {
        let r = run(
            path.clone(),
            &obs,
            MpcConfig::default(),
            seed,
            [0.0, 0.0],
            0.0,
            0.0,
        );
        let s = &r.summary;
        assert_eq!(s.outcome, TrialOutcome::Completed, "{s:?}");
        assert!(s.min_rho_um >= 20.0, "{s:?}");
        assert_inputs_in_limits(&r);
    }
}

#[test]
fn step_of_100_um_takes_about_33_s() {
    let path = Path::line([0.0, 0.0], [100.0, 0.0]).unwrap();
    let r = run(path, &[], MpcConfig::default(), 7, [0.0, 0.0], 0.0, 0.0);
    let s = &r.summary;
    assert_eq!(s.outcome, TrialOutcome::Completed, "{s:?}");
    // Paper §VII-B: 100 µm at 3 µm/s → 33 s; ±5 s.
    assert!((s.duration_s - 33.0).abs() <= 5.0, "{s:?}");
}

#[test]
fn two_overlapping_obstacles_no_collision_no_deadlock() {
    let path = Path::line([0.0, 0.0], [400.0, 0.0]).unwrap();
    let a = Obstacle::new([180.0, 0.0], 18.0, 20.0).unwrap();
    let b = Obstacle::new([210.0, 8.0], 18.0, 20.0).unwrap();
    assert!(a.safety_overlaps(&b));
    for seed in 0..3 {
        let r = run(
            path.clone(),
            &[a, b],
            MpcConfig::default(),
            seed,
            [0.0, 0.0],
            0.0,
            0.0,
        );
        let s = &r.summary;
        assert_eq!(s.outcome, TrialOutcome::Completed, "{s:?}");
        assert!(s.min_rho_um >= 20.0, "{s:?}");
    }
}

#[test]
fn paper_literal_side_rule_never_collides() {
    // δ = sign(PP_s·j_c) points back into an on-path obstacle; the clearance constraint is never
    // relaxed, so the controller may stop but must not collide, and every stop has a reason.
    let path = Path::line([0.0, 0.0], [300.0, 0.0]).unwrap();
    let obs = [Obstacle::new([150.0, 0.0], 18.0, 20.0).unwrap()];
    let cfg = MpcConfig {
        avoidance_side: AvoidanceSide::PaperTowardPath,
        ..MpcConfig::default()
    };
    let r = run(path, &obs, cfg, 3, [0.0, 0.0], 0.0, 0.0);
    assert_ne!(
        r.summary.outcome,
        TrialOutcome::Collision,
        "{:?}",
        r.summary
    );
    assert!(r.summary.min_rho_um >= 20.0, "{:?}", r.summary);
    for s in &r.steps {
        if s.qp_status == StepStatus::SafeStop {
            assert!(!s.qp_detail.is_empty());
            assert!(s.stopped);
        }
        if s.qp_status != StepStatus::Solved && s.qp_status != StepStatus::AlmostSolved {
            assert!(!s.qp_detail.is_empty(), "k {}: {:?}", s.k, s.qp_status);
        }
    }
}

#[test]
fn lost_frames_hold_the_prediction() {
    let path = Path::eight([0.0, 0.0], 300.0, 150.0).unwrap();
    let r = run(path, &[], MpcConfig::default(), 5, [0.0, 0.0], 0.0, 0.3);
    let s = &r.summary;
    assert_eq!(s.outcome, TrialOutcome::Completed, "{s:?}");
    // With the analytic model as plant the prediction is exact, so losing 30 % of the frames
    // must not degrade tracking beyond the paper's bound.
    assert!(s.mean_error_um <= 2.5, "{s:?}");
    assert!(r
        .steps
        .iter()
        .any(|x| x.measurement_age_s > 2.0 * FRAME_INTERVAL_S));
}

#[test]
fn same_seed_same_records() {
    let path = Path::line([0.0, 0.0], [200.0, 0.0]).unwrap();
    let obs = [Obstacle::new([100.0, 2.0], 18.0, 20.0).unwrap()];
    let a = run(
        path.clone(),
        &obs,
        MpcConfig::default(),
        11,
        [0.0, 1.0],
        0.05,
        0.1,
    );
    let b = run(path, &obs, MpcConfig::default(), 11, [0.0, 1.0], 0.05, 0.1);
    assert_eq!(a.trace, b.trace);
    assert_eq!(a.steps.len(), b.steps.len());
    for (x, y) in a.steps.iter().zip(&b.steps) {
        assert_eq!(
            (x.x_um, x.y_um, x.amplitude_x_v, x.frequency_y_hz, x.case),
            (y.x_um, y.y_um, y.amplitude_x_v, y.frequency_y_hz, y.case)
        );
    }
}

#[test]
fn qp_of_a_step_exports_as_clarabel_json() {
    use nanompc::mpc::qp::{clarabel::solve_exported, QpStatus};
    let dir = tempfile::tempdir().unwrap();
    let path = Path::line([0.0, 0.0], [60.0, 0.0]).unwrap();
    let obs = [Obstacle::new([40.0, 3.0], 5.0, 6.0).unwrap()];
    let model = AnalyticVelocityModel::paper_like();
    let (mut stage, truth) = sim_device(KinematicStage::new(model.clone(), [0.0, 0.0]));
    let mut sensor = IdealSensor::new(truth.clone(), FRAME_INTERVAL_S, NOISE_UM, 1).unwrap();
    let mut ctl =
        Controller::new(MpcConfig::default(), Arc::new(path), &obs, Arc::new(model)).unwrap();
    let lc = ClosedLoopConfig {
        export_qp_steps: vec![3],
        export_dir: Some(dir.path().to_path_buf()),
        ..ClosedLoopConfig::default()
    };
    run_closed_loop(&mut stage, Some(truth.as_ref()), &mut sensor, &mut ctl, &lc).unwrap();
    let f = dir.path().join("qp_trial0_k3.json");
    // Clarabel's own JSON reader loads it and solves it.
    let (status, x) = solve_exported(&f).unwrap();
    assert_eq!(status, QpStatus::Solved);
    // Sparse form: 12 variables per predicted interval, N = 10.
    assert_eq!(x.len(), 120);
}

#[test]
fn clicked_curves_are_followed() {
    // A smooth curve through user clicks and the polyline through the same clicks (with sharp
    // corners, which the controller cuts).
    let clicks = vec![[0.0, 0.0], [80.0, 40.0], [160.0, 0.0], [240.0, 60.0]];
    let smooth = run(
        Path::smooth(clicks.clone()).unwrap(),
        &[],
        MpcConfig::default(),
        2,
        [0.0, 0.0],
        0.0,
        0.0,
    );
    assert_eq!(
        smooth.summary.outcome,
        TrialOutcome::Completed,
        "{:?}",
        smooth.summary
    );
    assert!(smooth.summary.mean_error_um <= 2.5, "{:?}", smooth.summary);
    assert!(smooth.summary.max_error_um < 10.0, "{:?}", smooth.summary);
    let poly = run(
        Path::polyline(clicks).unwrap(),
        &[],
        MpcConfig::default(),
        2,
        [0.0, 0.0],
        0.0,
        0.0,
    );
    assert_eq!(
        poly.summary.outcome,
        TrialOutcome::Completed,
        "{:?}",
        poly.summary
    );
    assert!(poly.summary.max_error_um < 10.0, "{:?}", poly.summary);
}

#[test]
fn timeout_is_reported() {
    let model = AnalyticVelocityModel::paper_like();
    let (mut stage, truth) = sim_device(KinematicStage::new(model.clone(), [0.0, 0.0]));
    let mut sensor = IdealSensor::new(truth.clone(), FRAME_INTERVAL_S, NOISE_UM, 1).unwrap();
    let path = Arc::new(Path::line([0.0, 0.0], [300.0, 0.0]).unwrap());
    let mut ctl = Controller::new(MpcConfig::default(), path, &[], Arc::new(model)).unwrap();
    let lc = ClosedLoopConfig {
        max_duration_s: Some(20.0),
        ..ClosedLoopConfig::default()
    };
    let r = run_closed_loop(&mut stage, Some(truth.as_ref()), &mut sensor, &mut ctl, &lc).unwrap();
    assert_eq!(r.summary.outcome, TrialOutcome::Timeout);
    assert!(
        r.summary.duration_s >= 20.0 && r.summary.duration_s < 25.0,
        "{:?}",
        r.summary
    );
    // The trace samples the true trajectory every 0.1 s.
    let dt = r.trace[1].t_s - r.trace[0].t_s;
    assert!((dt - 0.1).abs() < 1e-9, "{dt}");
}

#[test]
fn obstacle_clearance_survives_a_biased_map() {
    // The plant differs systematically from the controller's map (x 15 % faster, y 20 %
    // slower), as a fitted map may differ from the physics stage: clearance must still hold.
    let mut plant = AnalyticVelocityModel::paper_like();
    for g in plant.gain_um_per_v[0].iter_mut() {
        *g *= 1.15;
    }
    for g in plant.gain_um_per_v[1].iter_mut() {
        *g *= 0.8;
    }
    let path = Arc::new(Path::line([0.0, 0.0], [300.0, 0.0]).unwrap());
    let obs = [Obstacle::new([150.0, 0.0], 18.0, 20.0).unwrap()];
    for seed in 20..23 {
        let (mut stage, truth) = sim_device(
            KinematicStage::new(plant.clone(), [0.0, 0.0]).with_step_variation(0.1, seed),
        );
        let mut sensor = IdealSensor::new(truth.clone(), FRAME_INTERVAL_S, NOISE_UM, seed).unwrap();
        let model = Arc::new(AnalyticVelocityModel::paper_like());
        let mut ctl = Controller::new(MpcConfig::default(), path.clone(), &obs, model).unwrap();
        let r = run_closed_loop(
            &mut stage,
            Some(truth.as_ref()),
            &mut sensor,
            &mut ctl,
            &ClosedLoopConfig::default(),
        )
        .unwrap();
        assert_eq!(
            r.summary.outcome,
            TrialOutcome::Completed,
            "{:?}",
            r.summary
        );
        assert!(r.summary.min_rho_um >= 20.0, "{:?}", r.summary);
    }
}

/// Bilinear model whose slowest driven speeds at the optimizer floor (35 V, 5 Hz) are those of
/// the shipped fitted maps of the physics stage: x +2.25/−1.9 µm/s, y +2.0/−2.7 µm/s (the
/// paper-like model has 1.35–1.8 µm/s there).
fn high_floor_model() -> AnalyticVelocityModel {
    // v(35 V, 5 Hz) = g·5·(35 − 10) = 125·g.
    let g = |v_floor: f64| v_floor / 125.0;
    AnalyticVelocityModel {
        gain_um_per_v: [[g(2.25), g(1.9)], [g(2.0), g(2.7)], [g(2.0), g(2.0)]],
        dead_zone_v: 10.0,
        curvature_per_hz: 0.0,
    }
}

/// Accepted deviation of the mean ‖v‖ from V_d with the minor-axis switch-off [µm/s]: the
/// issue's aim band 2.85–3.15 µm/s.
const SPEED_AIM_TOL_UM_S: f64 = 0.15;

#[test]
fn minor_axis_switch_off_keeps_speed_at_vd_when_the_speed_floor_is_high() {
    // Regression for the physics-stage finding: with both axes always driven, an axis that
    // should barely move still moves at ≥ v_min ≈ 2 µm/s, so ‖v‖ ≥ √(v_major² + v_min²)
    // sits above V_d. The switch-off (direction "0") brings ‖v‖ back to V_d; the paper's
    // rule, kept as `axis_switch_off: false`, shows the effect.
    let path = Path::eight([0.0, 0.0], 300.0, 150.0).unwrap();
    for seed in 0..2 {
        let r = run_with_model(
            high_floor_model(),
            path.clone(),
            &[],
            MpcConfig::default(),
            seed,
            [0.0, 0.0],
            0.0,
            0.0,
        );
        let s = &r.summary;
        assert_eq!(s.outcome, TrialOutcome::Completed, "{s:?}");
        assert!(s.mean_error_um <= 2.5, "{s:?}");
        assert!(s.max_error_um < 10.0, "{s:?}");
        assert!(
            (s.mean_speed_um_s - 3.0).abs() <= SPEED_AIM_TOL_UM_S,
            "{s:?}"
        );
        assert_inputs_in_limits(&r);
        assert!(r.steps.iter().any(|x| x.stopped_x != x.stopped_y));
        let paper = run_with_model(
            high_floor_model(),
            path.clone(),
            &[],
            MpcConfig {
                axis_switch_off: false,
                ..MpcConfig::default()
            },
            seed,
            [0.0, 0.0],
            0.0,
            0.0,
        );
        let p = &paper.summary;
        assert!(
            p.mean_speed_um_s > 3.0 + SPEED_AIM_TOL_UM_S,
            "paper rule {p:?}"
        );
        assert!(paper.steps.iter().all(|x| x.stopped_x == x.stopped_y));
    }
}

/// Widest allowed swing off the straight path during the bypass [µm]: planning radius at
/// T_h^max (r_s + 0.5 + 0.1·3·8 = 22.9 µm) plus one T_h^min of motion at V_d and the 0.5 µm
/// switch-off margin. The paper's literal held direction swings ≈ 50 µm on this line.
const MAX_BYPASS_DEVIATION_UM: f64 = 30.0;
/// Upper end of the closest approach [µm]: planning radius at T_h^max (22.9 µm) + the 0.5 µm
/// switch-off margin + one T_h^min (2 s) of the avoiding axis at ≈ its minimum speed
/// (≈ 1.8 µm/s on this model) before it can be stopped = 27 µm, rounded up by 0.5 µm for the
/// step variation. The literal rule passes at ≈ 28 µm or more.
const MAX_CLOSEST_APPROACH_UM: f64 = 27.5;

#[test]
fn obstacle_bypass_hugs_the_safety_circle() {
    let path = Path::line([0.0, 0.0], [300.0, 0.0]).unwrap();
    let obs = [Obstacle::new([150.0, 0.0], 18.0, 20.0).unwrap()];
    for seed in 0..3 {
        let r = run(
            path.clone(),
            &obs,
            MpcConfig::default(),
            seed,
            [0.0, 0.0],
            0.05,
            0.0,
        );
        let s = &r.summary;
        assert_eq!(s.outcome, TrialOutcome::Completed, "{s:?}");
        assert!(s.min_rho_um >= 20.0, "{s:?}");
        assert!(s.min_rho_um <= MAX_CLOSEST_APPROACH_UM, "{s:?}");
        assert!(s.max_error_um <= MAX_BYPASS_DEVIATION_UM, "{s:?}");
        assert_inputs_in_limits(&r);
    }
    // The paper's literal rule (held v_c + δ j_c, both axes driven) stays available and is the
    // wide detour this test guards against.
    let paper = MpcConfig {
        avoidance_direction: AvoidanceDirection::PaperHeld,
        bypass_axis_off: false,
        ..MpcConfig::default()
    };
    let r = run(path, &obs, paper, 0, [0.0, 0.0], 0.05, 0.0);
    let s = &r.summary;
    assert_eq!(s.outcome, TrialOutcome::Completed, "{s:?}");
    assert!(s.min_rho_um >= 20.0, "{s:?}");
    assert!(
        s.max_error_um > MAX_BYPASS_DEVIATION_UM || s.min_rho_um > MAX_CLOSEST_APPROACH_UM,
        "{s:?}"
    );
}

/// Issue 10 item 2: a measurement a few 0.01 µm off the path must not flip the direction of
/// an axis that moves along the path. Starts on a line heading 30° (δ = −1 of the paper's
/// sign rule turns y backward), a polyline heading 60° (δ = +1 turns x backward) and the
/// eight (its start heads 45°, where v_s ± j_s has a zero component), each with a normal
/// offset of ±0.04 µm: the first step's model velocity has a positive tangent component, and
/// every driven axis with |v_s,h| ≥ 0.2 moves the way the tangent does.
#[test]
fn first_step_moves_along_the_tangent() {
    let deg = std::f64::consts::PI / 180.0;
    let (c30, s30) = ((30.0 * deg).cos(), (30.0 * deg).sin());
    let (c60, s60) = ((60.0 * deg).cos(), (60.0 * deg).sin());
    let paths = [
        (
            "line 30°",
            Path::line([0.0, 0.0], [200.0 * c30, 200.0 * s30]).unwrap(),
        ),
        (
            "polyline 60°",
            Path::polyline(vec![[0.0, 0.0], [100.0 * c60, 100.0 * s60], [150.0, 0.0]]).unwrap(),
        ),
        ("eight", Path::eight([0.0, 0.0], 300.0, 150.0).unwrap()),
    ];
    for (name, path) in paths {
        let f = path.frame_at(0.0);
        for offset_um in [-0.04, 0.04] {
            for switch_off in [true, false] {
                let cfg = MpcConfig {
                    axis_switch_off: switch_off,
                    ..MpcConfig::default()
                };
                let model = AnalyticVelocityModel::paper_like();
                let mut ctl =
                    Controller::new(cfg, Arc::new(path.clone()), &[], Arc::new(model)).unwrap();
                let p = [
                    f.origin_um[0] + offset_um * f.normal[0],
                    f.origin_um[1] + offset_um * f.normal[1],
                ];
                ctl.observe(SensorReading::Measured {
                    position_um: p,
                    timestamp_s: 0.0,
                });
                let out = ctl.step(0.0);
                let v = out.velocity_um_s;
                let along = v[0] * f.tangent[0] + v[1] * f.tangent[1];
                assert!(
                    along > 0.5 * (v[0].hypot(v[1])),
                    "{name}, offset {offset_um} µm: v = {v:?}, tangent {:?}",
                    f.tangent
                );
                for h in 0..2 {
                    if !out.command[h].stopped && f.tangent[h].abs() >= 0.2 {
                        assert!(
                            v[h] * f.tangent[h] > 0.0,
                            "{name}, offset {offset_um} µm: axis {h} moves against the tangent: \
                             v = {v:?}, tangent {:?}",
                            f.tangent
                        );
                    }
                }
            }
        }
    }
}

/// Issue 10 item 1: `completed` needs the TRUE tip within `end_radius_um` of the end point.
/// The controller follows a measurement 8 µm off the truth, so it reaches the end of the path
/// by its own account while the true tip is 8 µm away: that is not completed, and the reason
/// and the end distance say so. Without the bias the same trial completes with the tip within
/// the radius.
#[test]
fn completed_requires_the_true_tip_at_the_end_point() {
    let model = AnalyticVelocityModel::paper_like();
    for (bias, expect) in [
        ([0.0, 8.0], TrialOutcome::Stalled),
        ([0.0, 0.0], TrialOutcome::Completed),
    ] {
        let (mut stage, truth) = sim_device(KinematicStage::new(model.clone(), [0.0, 0.0]));
        // The measurement shifted by a constant offset (a calibration error).
        let mut sensor = FaultySensor {
            inner: IdealSensor::new(truth.clone(), FRAME_INTERVAL_S, NOISE_UM, 4).unwrap(),
            after_s: 0.0,
            fault: SensorFault::Offset(bias),
        };
        let path = Arc::new(Path::line([0.0, 0.0], [60.0, 0.0]).unwrap());
        let mut ctl =
            Controller::new(MpcConfig::default(), path, &[], Arc::new(model.clone())).unwrap();
        let lc = ClosedLoopConfig::default();
        let r =
            run_closed_loop(&mut stage, Some(truth.as_ref()), &mut sensor, &mut ctl, &lc).unwrap();
        let s = &r.summary;
        assert_eq!(s.outcome, expect, "{s:?}");
        if expect == TrialOutcome::Completed {
            assert!(s.end_distance_um <= lc.end_radius_um, "{s:?}");
            assert!(s.reason.is_empty(), "{s:?}");
        } else {
            assert!((s.end_distance_um - 8.0).abs() < 1.5, "{s:?}");
            assert!(s.reason.contains("from the end point"), "{s:?}");
        }
    }
}

/// Issue 10 item 1: a bypass that ends near the path's end. The obstacle sits on the line 30 µm
/// before its end, so the tip is still ≈ 20 µm off the path when its projection reaches the
/// end; the controller must bring it to the end point (within `end_radius_um`) instead of
/// reporting the trial completed beside it.
#[test]
fn a_bypass_near_the_end_still_reaches_the_end_point() {
    let path = Path::line([0.0, 0.0], [180.0, 0.0]).unwrap();
    let obs = [Obstacle::new([150.0, 0.0], 18.0, 20.0).unwrap()];
    for seed in 0..3 {
        let r = run(
            path.clone(),
            &obs,
            MpcConfig::default(),
            seed,
            [0.0, 0.0],
            0.05,
            0.0,
        );
        let s = &r.summary;
        assert_eq!(s.outcome, TrialOutcome::Completed, "{s:?}");
        assert!(s.end_distance_um <= 5.0, "{s:?}");
        assert!(s.min_rho_um >= 20.0, "{s:?}");
        let last = r.steps.last().unwrap();
        let d_end = (last.x_true_um - 180.0).hypot(last.y_true_um);
        assert!(d_end <= 5.0, "last step {d_end} µm from the end");
    }
}

/// Outcome names (the `outcome` column) and the new `aborted`.
#[test]
fn outcome_names() {
    let all = [
        TrialOutcome::Completed,
        TrialOutcome::Timeout,
        TrialOutcome::Collision,
        TrialOutcome::Stalled,
        TrialOutcome::Aborted,
    ];
    let names: Vec<&str> = all.iter().map(|o| o.as_str()).collect();
    assert_eq!(
        names,
        ["completed", "timeout", "collision", "stalled", "aborted"]
    );
}

/// Issue 10 item 20: the closed loop polls the run's interrupt flag at every event, not between
/// trials — it ends the trial with `Interrupted` at its next event after the flag (in stage
/// time: within one trace sample, 0.1 s) with both axes stopped.
#[test]
fn an_interrupt_ends_the_trial_at_its_next_event_with_the_axes_stopped() {
    use nanompc::axis::Axis;
    use nanompc::device::{Actuator, Clock};
    let model = AnalyticVelocityModel::paper_like();
    let flag = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let raise_at_s = 7.0;
    let (mut stage, truth) = sim_device(KinematicStage::new(model.clone(), [0.0, 0.0]));
    let mut sensor = FaultySensor {
        inner: IdealSensor::new(truth.clone(), FRAME_INTERVAL_S, NOISE_UM, 1).unwrap(),
        after_s: raise_at_s,
        fault: SensorFault::Raise(flag.clone()),
    };
    let path = Path::line([0.0, 0.0], [200.0, 0.0]).unwrap();
    let mut ctl =
        Controller::new(MpcConfig::default(), Arc::new(path), &[], Arc::new(model)).unwrap();
    let mut lc = ClosedLoopConfig::default();
    lc.live.interrupt = Some(flag);
    let err =
        run_closed_loop(&mut stage, Some(truth.as_ref()), &mut sensor, &mut ctl, &lc).unwrap_err();
    assert!(
        nanompc::interrupt::is_interrupt(&err),
        "expected an interrupt, got {err}"
    );
    let t = stage.now_s();
    assert!(
        (raise_at_s..=raise_at_s + lc.eval_dt_s + 1e-9).contains(&t),
        "stopped at {t} s, flag raised at {raise_at_s} s"
    );
    for axis in [Axis::X, Axis::Y] {
        assert!(stage.status(axis).unwrap().requested.is_none());
    }
}

/// The zig-zag of issue 10 item 1 on the kinematic stage: one obstacle below the first corner
/// (the path runs inside its safety disc on both sides of the corner, past the paper's
/// l_border) and one on the last segment just before the end.
fn zigzag() -> (Path, [Obstacle; 2]) {
    let path = Path::polyline(vec![[0.0, 0.0], [60.0, 60.0], [120.0, 0.0], [180.0, 60.0]]).unwrap();
    let obs = [
        Obstacle::new([60.0, 40.0], 18.0, 20.0).unwrap(),
        Obstacle::new([170.0, 40.0], 18.0, 20.0).unwrap(),
    ];
    (path, obs)
}

/// Issue 10 item 1 (rejoin after a bypass) and issue 13 (no parked tip): round the corner the
/// controller stays in avoidance until the path leaves the safety disc, follows the circle on
/// the path's side of "forward", and rejoins the path in order; every trial completes with
/// ρ ≥ r_s and without a safe stop. Without the robustness additions (the controller before
/// them) the same trials stall or cut across.
#[test]
fn a_corner_bypass_rejoins_the_path_in_order() {
    let (path, obs) = zigzag();
    let mut before_completed = 0;
    for seed in 0..3 {
        let r = run(
            path.clone(),
            &obs,
            MpcConfig::default(),
            seed,
            [0.0, 0.0],
            0.05,
            0.0,
        );
        let s = &r.summary;
        assert_eq!(s.outcome, TrialOutcome::Completed, "seed {seed}: {s:?}");
        assert!(s.min_rho_um >= 20.0, "seed {seed}: {s:?}");
        assert_eq!(s.safe_stops, 0, "seed {seed}: {s:?}");
        assert!(s.end_distance_um <= 5.0, "seed {seed}: {s:?}");
        let old = run(
            path.clone(),
            &obs,
            MpcConfig::default().without_robustness(),
            seed,
            [0.0, 0.0],
            0.05,
            0.0,
        );
        if old.summary.outcome == TrialOutcome::Completed {
            before_completed += 1;
        }
    }
    assert!(
        before_completed < 3,
        "the test must fail without the additions"
    );
}

/// Issue 13: an infeasible QP is re-planned with other directions instead of a safe stop that
/// leaves the tip parked. The tip sits past the first corner's l_border, 23.4 µm from an
/// obstacle whose safety disc the path runs through; case 1 (rejoin rule off) steers d into
/// the disc and the QP with the clearance rows is infeasible. With `infeasible_recovery` the
/// step turns an axis away from the obstacle (`replanned`) and drives; without it, a safe stop.
#[test]
fn an_infeasible_qp_is_replanned_instead_of_parking_the_tip() {
    let (path, obs) = zigzag();
    let path = Arc::new(path);
    let step_at = |recovery: bool| {
        // The second-pass additions off too: with the frame from the path this approach is
        // no longer infeasible, and the test is about the re-plan.
        let cfg = MpcConfig {
            rejoin_outside_safety_disc: false,
            infeasible_recovery: recovery,
            avoidance_frame_from_path: false,
            clearance_margin_plan_speed: false,
            bypass_axis_off_max_angle_deg: 90.0,
            return_toward_path_offset_um: 0.0,
            ..MpcConfig::default()
        };
        let model = Arc::new(AnalyticVelocityModel::paper_like());
        let mut c = Controller::new(cfg, path.clone(), &obs, model).unwrap();
        // Walk the projection up to the corner first (it continues from the previous one).
        let mut t = 0.0;
        for p in [
            [10.0, 10.0],
            [30.0, 30.0],
            [50.0, 62.0],
            [64.0, 72.0],
            [73.0, 59.5],
        ] {
            c.observe(SensorReading::Measured {
                position_um: p,
                timestamp_s: t,
            });
            let out = c.step(t);
            t += 2.0;
            if p == [73.0, 59.5] {
                return out;
            }
        }
        unreachable!()
    };
    let parked = step_at(false);
    assert_eq!(parked.status, StepStatus::SafeStop, "{:?}", parked.detail);
    let out = step_at(true);
    assert_eq!(out.status, StepStatus::Replanned, "{}", out.detail);
    assert!(out.detail.contains("re-planned"), "{}", out.detail);
    assert!(out.command.iter().any(|c| !c.stopped), "{:?}", out.command);
    // The re-planned motion over the period keeps the tip outside r_s of the centre (60, 40).
    let v = out.velocity_um_s;
    let th = out.decision.th_s;
    let q = [73.0 + v[0] * th - 60.0, 59.5 + v[1] * th - 40.0];
    assert!(q[0].hypot(q[1]) >= 20.0, "{v:?} over {th} s");
}

/// The paper's literal controller stays available: `MpcConfig::paper_literal()` switches every
/// addition off, `without_robustness()` only those of issue 13.
#[test]
fn the_paper_literal_controller_stays_available() {
    let p = MpcConfig::paper_literal();
    p.validate().unwrap();
    assert_eq!(p.avoidance_side, AvoidanceSide::PaperTowardPath);
    assert_eq!(p.avoidance_direction, AvoidanceDirection::PaperHeld);
    assert!(!p.axis_switch_off && !p.bypass_axis_off && p.direction_blend_um == 0.0);
    assert_eq!(p.map_gain_adaptation, 0.0);
    let w = MpcConfig::default().without_robustness();
    assert_eq!(w.obstacle_speed_um_s, 0.0);
    assert_eq!(w.clearance_innovation_sigmas, 0.0);
    assert!(!w.rejoin_outside_safety_disc && !w.infeasible_recovery && !w.avoidance_arclength_gate);
    assert!(!w.projection_window_from_motion);
    assert!(!w.end_approach_past_clear_obstacles && !p.end_approach_past_clear_obstacles);
    assert!(!w.cluster_side_from_path_at_start && !p.cluster_side_from_path_at_start);
    assert!(!w.bypass_axis_off_side_check && !p.bypass_axis_off_side_check);
    assert!(w.return_aim_time_s == 0.0 && p.return_aim_time_s == 0.0);
    assert_eq!(w.deadlock_window_s, 0.0);
    assert_eq!(w.goal_radius_um, 5.0);
    assert!(!w.avoidance_frame_from_path && !w.clearance_margin_plan_speed);
    assert_eq!(w.bypass_axis_off_max_angle_deg, 90.0);
    assert_eq!(w.return_toward_path_offset_um, 0.0);
    let p = MpcConfig::paper_literal();
    assert!(!p.avoidance_frame_from_path && !p.clearance_margin_plan_speed);
    assert_eq!(p.return_toward_path_offset_um, 0.0);
    // On the line with an on-path obstacle the literal controller never collides.
    let path = Path::line([0.0, 0.0], [300.0, 0.0]).unwrap();
    let obs = [Obstacle::new([150.0, 0.0], 18.0, 20.0).unwrap()];
    let r = run(path, &obs, p, 3, [0.0, 0.0], 0.0, 0.0);
    assert_ne!(
        r.summary.outcome,
        TrialOutcome::Collision,
        "{:?}",
        r.summary
    );
}
