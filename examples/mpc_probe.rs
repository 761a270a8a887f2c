use nanompc::geometry::{Obstacle, Path};
use nanompc::mpc::testing::{AnalyticVelocityModel, KinematicStage};
use nanompc::mpc::*;
use std::sync::Arc;
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let which = args.get(1).map(|s| s.as_str()).unwrap_or("step");
    let seed: u64 = args.get(2).map(|s| s.parse().unwrap()).unwrap_or(0);
    let var: f64 = args.get(3).map(|s| s.parse().unwrap()).unwrap_or(0.0);
    let (path, obs) = match which {
        "step" => (Path::line([0.0, 0.0], [100.0, 0.0]).unwrap(), vec![]),
        "eight" => (Path::eight([0.0, 0.0], 300.0, 150.0).unwrap(), vec![]),
        "line" => (
            Path::line([0.0, 0.0], [300.0, 0.0]).unwrap(),
            vec![Obstacle::new([150.0, 0.0], 18.0, 20.0).unwrap()],
        ),
        "sin" => (
            Path::sinusoid([0.0, 0.0], 400.0, 30.0, 200.0).unwrap(),
            vec![Obstacle::new([250.0, 30.0], 18.0, 20.0).unwrap()],
        ),
        "two" => (
            Path::line([0.0, 0.0], [400.0, 0.0]).unwrap(),
            vec![
                Obstacle::new([180.0, 0.0], 18.0, 20.0).unwrap(),
                Obstacle::new([210.0, 8.0], 18.0, 20.0).unwrap(),
            ],
        ),
        _ => panic!(),
    };
    let mut cfg = MpcConfig::default();
    if args.iter().any(|a| a == "paper") {
        cfg.avoidance_side = AvoidanceSide::PaperTowardPath;
    }
    if let Some(t) = args.iter().find_map(|a| a.strip_prefix("tol=")) {
        cfg.solver_tol = t.parse().unwrap();
    }
    if let Some(t) = args.iter().find_map(|a| a.strip_prefix("n=")) {
        cfg.horizon_steps = t.parse().unwrap();
    }
    if args.iter().any(|a| a == "a30") {
        cfg.optimizer_amplitude_min_v = [34.0, 30.0];
    }
    let model = AnalyticVelocityModel::paper_like();
    let mut stage = KinematicStage::new(model.clone(), [0.0, 0.0]).with_step_variation(var, seed);
    let mut sensor = IdealSensor::new(1.3, 0.1, seed).unwrap();
    let mut ctl = Controller::new(cfg, Arc::new(path), &obs, Arc::new(model)).unwrap();
    let t = std::time::Instant::now();
    let r = run_closed_loop(
        &mut stage,
        &mut sensor,
        &mut ctl,
        &ClosedLoopConfig {
            seed,
            ..Default::default()
        },
    )
    .unwrap();
    let wall = t.elapsed();
    if args.iter().any(|a| a == "v") {
        for s in &r.steps {
            println!("k{:3} t{:6.1} p({:7.2},{:7.2}) true({:7.2},{:7.2}) s{:6.1} err{:5.2} v({:5.2},{:5.2}) ax{:5.1}/{:4.1} ay{:5.1}/{:4.1} th{:4.1} c{} rho{:6.2} {} {} {:.0}us it{}",
                s.k, s.t_s, s.x_um, s.y_um, s.x_true_um, s.y_true_um, s.s_um, s.err_um, s.vx_um_s, s.vy_um_s, s.amplitude_x_v, s.frequency_x_hz, s.amplitude_y_v, s.frequency_y_hz, s.th_s, s.case, s.rho_true_um, s.qp_status.as_str(), s.qp_detail, s.solve_us, s.qp_iters);
        }
    }
    println!("{:?}\nwall {:?}", r.summary, wall);
}
