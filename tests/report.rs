//! Integration tests of `nanompc::report`: synthetic run folders written through the store, with
//! metrics checked against values computed here by plain loops, figure files checked as valid
//! PNG/SVG, missing tables turning into notes, and a bad run folder into a clear error.
//!
//! Set `NANOMPC_KEEP_SYNTHETIC_RUN=<dir>` to keep the full synthetic run under `<dir>` (used to
//! run the Python snippets of docs/analysis.md and to look at the figures).

use nanompc::axis::{Axis, Direction, VelocityModel};
use nanompc::report::{self, FigureId, ImageFormat, ReportError};
use nanompc::store::{Run, RunSpec, RunStatus};
use nanompc::velocity_map::{fit_sweep, FitSettings, MapFile, MapSet, Provenance, SweepRow};
use polars::prelude::*;
use std::f64::consts::PI;
use std::path::{Path, PathBuf};

/// Metrics are sums and means of a few hundred f64 values: they agree with the loops here to
/// rounding, far below this.
const TOL: f64 = 1e-9;
/// Smallest plausible figure file: a drawn multi-panel figure compresses to tens of kB.
const MIN_FIGURE_BYTES: u64 = 8_000;

const DT_S: f64 = 2.0;
const N_STEPS: usize = 30;
const TRIALS: u64 = 3;

fn spec(name: &str) -> RunSpec {
    RunSpec {
        script_path: PathBuf::from(format!("scripts/{name}.rhai")),
        script_text: "// synthetic".into(),
        arguments: vec![],
        params: Default::default(),
        seed: 1,
    }
}

/// Gerono eight of width 300 µm and height 150 µm centred at (150, 100), sampled densely.
fn eight_point(u: f64) -> (f64, f64) {
    let t = 2.0 * PI * u;
    (150.0 + 150.0 * t.sin(), 100.0 + 150.0 * t.sin() * t.cos())
}

#[derive(Default)]
struct Steps {
    experiment: Vec<String>,
    trial: Vec<u64>,
    k: Vec<u64>,
    t_s: Vec<f64>,
    x_true_um: Vec<f64>,
    y_true_um: Vec<f64>,
    s_um: Vec<f64>,
    err_um: Vec<f64>,
    speed_um_s: Vec<f64>,
    ax: Vec<f64>,
    fx: Vec<f64>,
    ay: Vec<f64>,
    fy: Vec<f64>,
    rho_true_um: Vec<f64>,
    stopped: Vec<bool>,
}

impl Steps {
    #[allow(clippy::too_many_arguments)]
    fn push(
        &mut self,
        exp: &str,
        trial: u64,
        k: usize,
        p: (f64, f64),
        s: f64,
        err: f64,
        speed: f64,
        inputs: [f64; 4],
        rho: f64,
        stopped: bool,
    ) {
        self.experiment.push(exp.into());
        self.trial.push(trial);
        self.k.push(k as u64);
        self.t_s.push(10.0 + k as f64 * DT_S);
        self.x_true_um.push(p.0);
        self.y_true_um.push(p.1);
        self.s_um.push(s);
        self.err_um.push(err);
        self.speed_um_s.push(speed);
        self.ax.push(inputs[0]);
        self.fx.push(inputs[1]);
        self.ay.push(inputs[2]);
        self.fy.push(inputs[3]);
        self.rho_true_um.push(rho);
        self.stopped.push(stopped);
    }

    fn frame(&self) -> DataFrame {
        df!(
            "experiment" => &self.experiment,
            "trial" => &self.trial,
            "k" => &self.k,
            "t_s" => &self.t_s,
            "x_true_um" => &self.x_true_um,
            "y_true_um" => &self.y_true_um,
            "s_um" => &self.s_um,
            "err_um" => &self.err_um,
            "speed_um_s" => &self.speed_um_s,
            "amplitude_x_v" => &self.ax,
            "frequency_x_hz" => &self.fx,
            "amplitude_y_v" => &self.ay,
            "frequency_y_hz" => &self.fy,
            "rho_true_um" => &self.rho_true_um,
            "stopped" => &self.stopped,
            "qp_status" => vec!["solved"; self.k.len()],
        )
        .unwrap()
    }
}

/// Inputs inside (15) changing by less than 0.5 V per step.
fn smooth_inputs(k: usize) -> [f64; 4] {
    let kf = k as f64;
    [50.0 + 0.5 * kf.sin(), 10.0, 45.0 + 0.5 * kf.cos(), 12.0]
}

fn eight_err(trial: u64, k: usize) -> f64 {
    trial as f64 + (k % 3) as f64
}

fn eight_speed(k: usize) -> f64 {
    3.0 + 0.1 * (k % 2) as f64
}

/// Obstacle at (100, 0); the bypass is the circle of radius 22 + 0.5·trial around it.
fn bypass_radius(trial: u64) -> f64 {
    22.0 + 0.5 * trial as f64
}

fn line_point(trial: u64, k: usize) -> (f64, f64) {
    let x = 100.0 + (k as f64 - 15.0) * 3.0;
    let r = bypass_radius(trial);
    let dx = x - 100.0;
    let y = if dx.abs() < r {
        (r * r - dx * dx).sqrt()
    } else {
        0.0
    };
    (x, y)
}

fn sweep_rows() -> Vec<SweepRow> {
    let mut rows = Vec::new();
    let mut i = 0usize;
    for axis in [Axis::X, Axis::Y] {
        for dir in Direction::BOTH {
            let gain = if dir == Direction::Forward {
                0.0095
            } else {
                0.0127
            };
            for a in [35.0, 40.0, 60.0, 80.0, 90.0] {
                for f in [1.0, 3.0, 5.0, 7.0, 9.0, 11.0, 13.0, 15.0, 17.0, 19.0, 20.0] {
                    // Bilinear v = sign·g·f·(a − 10 V) plus a small deterministic ripple.
                    let v = dir.sign() * gain * f * (a - 10.0) + 0.05 * (i as f64).sin();
                    rows.push(SweepRow::new(
                        axis, dir, a, f, 0, v, 0.01, 0.999, 40, 10.0, "truth",
                    ));
                    i += 1;
                }
            }
        }
    }
    rows
}

fn sweep_frame(rows: &[SweepRow]) -> DataFrame {
    df!(
        "axis" => rows.iter().map(|r| r.axis.clone()).collect::<Vec<_>>(),
        "direction" => rows.iter().map(|r| r.direction.clone()).collect::<Vec<_>>(),
        "amplitude_v" => rows.iter().map(|r| r.amplitude_v).collect::<Vec<_>>(),
        "frequency_hz" => rows.iter().map(|r| r.frequency_hz).collect::<Vec<_>>(),
        "repeat" => rows.iter().map(|r| r.repeat).collect::<Vec<_>>(),
        "velocity_um_s" => rows.iter().map(|r| r.velocity_um_s).collect::<Vec<_>>(),
        "velocity_se_um_s" => rows.iter().map(|r| r.velocity_se_um_s).collect::<Vec<_>>(),
        "r2" => rows.iter().map(|r| r.r2).collect::<Vec<_>>(),
        "n_samples" => rows.iter().map(|r| r.n_samples).collect::<Vec<_>>(),
        "window_s" => rows.iter().map(|r| r.window_s).collect::<Vec<_>>(),
        "source" => rows.iter().map(|r| r.source.clone()).collect::<Vec<_>>(),
    )
    .unwrap()
}

/// Writes the full synthetic run under `root` and returns its folder.
fn full_run(root: &Path) -> PathBuf {
    let mut run = Run::create(root, spec("all")).unwrap();
    let mut steps = Steps::default();
    // Eight: positions on the curve, known errors and speeds.
    for trial in 0..TRIALS {
        for k in 0..N_STEPS {
            let u = k as f64 / (N_STEPS - 1) as f64;
            let p = eight_point(u + 0.002 * trial as f64);
            steps.push(
                "eight",
                trial,
                k,
                p,
                u * 915.0,
                eight_err(trial, k),
                eight_speed(k),
                smooth_inputs(k),
                f64::NAN,
                false,
            );
        }
    }
    // Straight line with one obstacle; trial 1 applies one input outside (15) at k = 10, and
    // every trial stops at its last step.
    for trial in 0..TRIALS {
        for k in 0..N_STEPS {
            let p = line_point(trial, k);
            let mut inputs = smooth_inputs(k);
            if trial == 1 && k == 10 {
                inputs[0] = 85.0;
            }
            let last = k == N_STEPS - 1;
            if last {
                inputs = [0.0, 0.0, 0.0, 0.0];
            }
            let rho = ((p.0 - 100.0).powi(2) + p.1.powi(2)).sqrt();
            steps.push(
                "obstacle_line",
                trial,
                k,
                p,
                p.0 - 55.0,
                p.1,
                3.0,
                inputs,
                rho,
                last,
            );
        }
    }
    // A 100 µm step at about 3 µm/s: 12 steps of 3 s ... the duration is (N − 1)·DT_S here.
    for k in 0..N_STEPS {
        let x = 100.0 * k as f64 / (N_STEPS - 1) as f64;
        steps.push(
            "step",
            0,
            k,
            (x, 0.0),
            x,
            0.1,
            3.0,
            smooth_inputs(k),
            f64::NAN,
            false,
        );
    }
    let mut sdf = steps.frame();
    run.write_partitioned("steps", "steps", &mut sdf, "trial")
        .unwrap();
    // Trials: outcomes only matter here.
    let mut exps = Vec::new();
    let mut trials = Vec::new();
    let mut outcome = Vec::new();
    for (e, n) in [("eight", TRIALS), ("obstacle_line", TRIALS), ("step", 1)] {
        for t in 0..n {
            exps.push(e.to_string());
            trials.push(t);
            outcome.push(if e == "eight" && t == 2 {
                "timeout"
            } else {
                "completed"
            });
        }
    }
    let mut tdf = df!(
        "experiment" => exps,
        "trial" => trials,
        "seed" => vec![7u64; outcome.len()],
        "path" => vec!["x"; outcome.len()],
        "outcome" => outcome,
    )
    .unwrap();
    run.write_table("trials", "trials", &mut tdf).unwrap();
    let mut odf = df!(
        "experiment" => ["obstacle_line"],
        "cx_um" => [100.0],
        "cy_um" => [0.0],
        "r_c_um" => [18.0],
        "r_s_um" => [20.0],
    )
    .unwrap();
    run.write_table("obstacles", "obstacles", &mut odf).unwrap();
    let mut pe = Vec::new();
    let (mut ps, mut px, mut py) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..=400 {
        let u = i as f64 / 400.0;
        let (x, y) = eight_point(u);
        pe.push("eight".to_string());
        ps.push(u * 915.0);
        px.push(x);
        py.push(y);
        pe.push("obstacle_line".to_string());
        ps.push(u * 90.0);
        px.push(55.0 + u * 90.0);
        py.push(0.0);
    }
    let mut pdf = df!("experiment" => pe, "s_um" => ps, "x_um" => px, "y_um" => py).unwrap();
    run.write_table("paths", "paths", &mut pdf).unwrap();
    let rows = sweep_rows();
    run.write_table("sweep", "sweep", &mut sweep_frame(&rows))
        .unwrap();
    let outcome = fit_sweep(&rows, &FitSettings::fixed(1, 1)).unwrap();
    MapFile::from_fit(&outcome, Provenance::default())
        .save(run.dir().join("maps.json"))
        .unwrap();
    let dir = run.dir().to_path_buf();
    run.finish(RunStatus::Completed, None).unwrap();
    dir
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= TOL * (1.0 + b.abs())
}

fn assert_png(path: &Path) {
    let bytes = std::fs::read(path).unwrap();
    assert!(
        bytes.len() as u64 > MIN_FIGURE_BYTES,
        "{}: {} bytes",
        path.display(),
        bytes.len()
    );
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{}", path.display());
    let img = image::load_from_memory(&bytes).unwrap().to_rgb8();
    assert!(img.width() >= 800 && img.height() >= 400);
    // Drawn content: a fair share of the pixels is not white.
    let ink = img.pixels().filter(|p| p.0 != [255, 255, 255]).count();
    let share = ink as f64 / (img.width() * img.height()) as f64;
    assert!(
        share > 0.02,
        "{}: only {share:.4} non-white",
        path.display()
    );
}

#[test]
fn full_run_metrics_match_hand_computed_values() {
    let tmp = tempfile::tempdir().unwrap();
    let keep = std::env::var_os("NANOMPC_KEEP_SYNTHETIC_RUN").map(PathBuf::from);
    let root = keep.clone().unwrap_or_else(|| tmp.path().to_path_buf());
    let dir = full_run(&root);
    let r = report::build_report(&dir).unwrap();

    // Eight: mean/max error and speeds per trial, by loops.
    for trial in 0..TRIALS {
        let m = r
            .trials
            .iter()
            .find(|m| m.experiment == "eight" && m.trial == trial as i64)
            .unwrap();
        let errs: Vec<f64> = (0..N_STEPS).map(|k| eight_err(trial, k)).collect();
        let mean = errs.iter().sum::<f64>() / N_STEPS as f64;
        assert!(close(m.mean_error_um.unwrap(), mean));
        assert!(close(m.max_error_um.unwrap(), trial as f64 + 2.0));
        // Time mean of the held speed: the last step holds no interval.
        let held: f64 = (0..N_STEPS - 1).map(|k| eight_speed(k) * DT_S).sum();
        let model = held / ((N_STEPS - 1) as f64 * DT_S);
        assert!(close(m.mean_model_speed_um_s.unwrap(), model));
        let pts: Vec<(f64, f64)> = (0..N_STEPS)
            .map(|k| eight_point(k as f64 / (N_STEPS - 1) as f64 + 0.002 * trial as f64))
            .collect();
        let length: f64 = pts
            .windows(2)
            .map(|w| ((w[1].0 - w[0].0).powi(2) + (w[1].1 - w[0].1).powi(2)).sqrt())
            .sum();
        let duration = (N_STEPS - 1) as f64 * DT_S;
        assert!(close(m.duration_s.unwrap(), duration));
        assert!(close(m.mean_speed_um_s.unwrap(), length / duration));
        assert!(close(m.progress_speed_um_s.unwrap(), 915.0 / duration));
        assert_eq!(m.min_rho_um, None, "no obstacle, no ρ");
        assert_eq!(m.steps, N_STEPS as u64);
        assert_eq!(m.applied_steps, Some(N_STEPS as u64));
        assert_eq!(m.bound_violations, Some(0));
        assert_eq!(m.increment_violations, Some(0));
        assert_eq!(m.source, "steps");
    }
    let eight = r
        .experiments
        .iter()
        .find(|e| e.experiment == "eight")
        .unwrap();
    assert_eq!(eight.trials, TRIALS);
    assert_eq!(eight.completed, Some(TRIALS - 1), "one timeout");
    // Trial means are 1, 2, 3 → 2; worst 2 + 2.
    assert!(close(eight.mean_error_um.unwrap(), 2.0));
    assert!(close(eight.max_error_um.unwrap(), 4.0));
    assert_eq!(eight.r_s_um, None);

    // Obstacle line: min ρ is the bypass radius (x = 100 is sampled), compliance counts.
    for trial in 0..TRIALS {
        let m = r
            .trials
            .iter()
            .find(|m| m.experiment == "obstacle_line" && m.trial == trial as i64)
            .unwrap();
        assert!(close(m.min_rho_um.unwrap(), bypass_radius(trial)));
        assert_eq!(
            m.applied_steps,
            Some(N_STEPS as u64 - 1),
            "last step stopped"
        );
        let (bound, incr) = if trial == 1 { (1, 2) } else { (0, 0) };
        assert_eq!(m.bound_violations, Some(bound), "trial {trial}");
        assert_eq!(m.increment_violations, Some(incr), "trial {trial}");
    }
    let line = r
        .experiments
        .iter()
        .find(|e| e.experiment == "obstacle_line")
        .unwrap();
    assert!(close(line.min_rho_um.unwrap(), 22.0));
    assert_eq!(line.r_s_um, Some(20.0));
    assert_eq!(line.clearance_ok, Some(true));
    assert_eq!(line.bound_violations, Some(1));
    assert_eq!(line.increment_violations, Some(2));
    assert_eq!(line.applied_steps, Some(TRIALS * (N_STEPS as u64 - 1)));

    let step = r
        .experiments
        .iter()
        .find(|e| e.experiment == "step")
        .unwrap();
    assert!(close(
        step.mean_duration_s.unwrap(),
        (N_STEPS - 1) as f64 * DT_S
    ));

    // Fit quality against the map evaluated here.
    let maps = MapSet::load(dir.join("maps.json")).unwrap();
    let rows = sweep_rows();
    assert_eq!(r.fits.len(), 4);
    for q in &r.fits {
        let axis: Axis = q.axis.parse().unwrap();
        let dir: Direction = q.direction.parse().unwrap();
        let res: Vec<f64> = rows
            .iter()
            .filter(|s| s.axis == q.axis && s.direction == q.direction && s.amplitude_v >= 35.0)
            .map(|s| s.velocity_um_s - maps.velocity_um_s(axis, dir, s.amplitude_v, s.frequency_hz))
            .collect();
        let rmse = (res.iter().map(|e| e * e).sum::<f64>() / res.len() as f64).sqrt();
        let max = res.iter().fold(0.0f64, |m, e| m.max(e.abs()));
        assert_eq!(q.points, 55);
        assert_eq!((q.amplitudes, q.frequencies), (5, 11));
        assert_eq!(q.fitted_points, Some(res.len() as u64));
        assert!(
            close(q.rmse_um_s.unwrap(), rmse),
            "{} vs {rmse}",
            q.rmse_um_s.unwrap()
        );
        assert!(close(q.max_abs_residual_um_s.unwrap(), max));
        assert!(q.r2.unwrap() > 0.99);
        assert_eq!(q.degree, Some((1, 1)));
        assert_eq!(q.map_source.as_deref(), Some("maps.json"));
        let extreme = rows
            .iter()
            .filter(|s| s.axis == q.axis && s.direction == q.direction)
            .map(|s| s.velocity_um_s)
            .fold(0.0f64, |m, v| if v.abs() > m.abs() { v } else { m });
        assert!(close(q.extreme_velocity_um_s.unwrap(), extreme));
    }
    // Forward before backward within an axis.
    assert_eq!(
        r.fits
            .iter()
            .map(|q| format!("{}/{}", q.axis, q.direction))
            .collect::<Vec<_>>(),
        ["x/forward", "x/backward", "y/forward", "y/backward"]
    );

    // Every figure drawn, valid PNG; report.md links them.
    let drawn: Vec<u32> = r.figures.iter().map(|f| f.id.number()).collect();
    assert_eq!(drawn, vec![2, 5, 6, 7, 8, 9, 10], "notes: {:?}", r.notes);
    for f in &r.figures {
        assert_png(&f.png);
    }
    let md = std::fs::read_to_string(dir.join("report.md")).unwrap();
    assert!(md.contains("![Fig. 9](figures/fig09_rho.png)"), "{md}");
    assert!(md.contains("| obstacle_line | 3 | 3 |"), "{md}");
    assert!(md.contains("## Paper vs. this run"), "{md}");
    let paper = r.paper_comparison();
    let step_row = paper
        .iter()
        .find(|p| p.experiment == "step")
        .expect("step compared with the paper's 33 s");
    assert_eq!(step_row.run, format!("{:.1}", (N_STEPS - 1) as f64 * DT_S));
    assert!(paper
        .iter()
        .any(|p| p.experiment == "map y backward" && p.paper == "-22.96"));
    let summary = r.summary_table();
    assert!(summary.contains("obstacle_line"), "{summary}");
    assert!(summary.contains("22.00 (r_s 20) ok"), "{summary}");
}

#[test]
fn plot_writes_svg_and_png_and_rejects_unknown_figures() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = full_run(tmp.path());
    let svg = report::plot(&dir, 9, ImageFormat::Svg).unwrap();
    assert_eq!(svg, dir.join("figures/fig09_rho.svg"));
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(text.starts_with("<svg"), "{}", &text[..60.min(text.len())]);
    assert!(text.trim_end().ends_with("</svg>"));
    assert!(text.contains("distance ρ [µm]"), "y label in the SVG");
    assert!(text.contains("r_s = 20 µm"), "legend entry for r_s");
    assert!(text.len() as u64 > MIN_FIGURE_BYTES);
    let png = report::plot(&dir, 2, ImageFormat::Png).unwrap();
    assert_png(&png);
    let e = report::plot(&dir, 3, ImageFormat::Png).unwrap_err();
    assert!(matches!(e, ReportError::UnknownFigure(3)), "{e}");
    assert!(e.to_string().contains("2, 5, 6, 7, 8, 9 and 10"), "{e}");
    let spec = report::figure_spec(&dir, 10).unwrap();
    assert_eq!(spec.panels.len(), 4, "one obstacle experiment × 4 inputs");
    // Bounds (15) drawn on every input panel: a_x ∈ [34, 80] V.
    let ys: Vec<f64> = spec.panels[0].hlines.iter().map(|h| h.y).collect();
    assert_eq!(ys, vec![34.0, 80.0]);
    assert!("svg".parse::<ImageFormat>().is_ok());
    assert!(matches!(
        "gif".parse::<ImageFormat>(),
        Err(ReportError::UnknownFormat(_))
    ));
}

#[test]
fn missing_tables_give_notes_not_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let mut run = Run::create(tmp.path(), spec("eight_only")).unwrap();
    // Only `steps`, without experiment, stopped, ρ or input columns.
    let t: Vec<f64> = (0..20).map(|k| k as f64).collect();
    let mut df = df!(
        "trial" => vec![0i64; 20],
        "k" => (0..20i64).collect::<Vec<_>>(),
        "t_s" => t.clone(),
        "x_um" => t.iter().map(|v| v * 3.0).collect::<Vec<_>>(),
        "y_um" => vec![0.0; 20],
        "err_um" => t.iter().map(|v| v * 0.1).collect::<Vec<_>>(),
    )
    .unwrap();
    run.write_table("steps", "steps", &mut df).unwrap();
    let dir = run.dir().to_path_buf();
    run.finish(RunStatus::Completed, None).unwrap();
    let r = report::build_report(&dir).unwrap();
    let notes = r.notes.join("\n");
    for expected in [
        "no table `sweep`",
        "no table `obstacles`",
        "Fig. 2 skipped",
        "Fig. 7 skipped",
        "Fig. 9 skipped",
        "Fig. 10 skipped: table `steps` lacks column `amplitude_x_v`",
        "no `experiment` column",
    ] {
        assert!(
            notes.contains(expected),
            "missing note `{expected}` in:\n{notes}"
        );
    }
    assert_eq!(r.trials.len(), 1);
    let m = &r.trials[0];
    assert_eq!(m.experiment, "all");
    assert!(close(m.mean_error_um.unwrap(), 0.95));
    assert_eq!(m.bound_violations, None, "no input columns");
    assert_eq!(m.outcome, None);
    let drawn: Vec<FigureId> = r.figures.iter().map(|f| f.id).collect();
    assert_eq!(
        drawn,
        vec![FigureId::EightTrajectories, FigureId::EightErrorSpeed]
    );
    let md = std::fs::read_to_string(dir.join("report.md")).unwrap();
    assert!(md.contains("## Notes (skipped sections)"));
    assert!(md.contains("Fig. 2 skipped: no `sweep` table"), "{md}");
    let e = report::plot(&dir, 9, ImageFormat::Png).unwrap_err();
    assert!(
        matches!(e, ReportError::FigureUnavailable { figure: 9, .. }),
        "{e}"
    );
}

#[test]
fn bad_run_dir_is_a_clear_error() {
    let tmp = tempfile::tempdir().unwrap();
    let missing = tmp.path().join("nope");
    let e = report::build_report(&missing).unwrap_err();
    assert!(matches!(e, ReportError::NotARun { .. }), "{e}");
    assert!(
        e.to_string().contains("nope") && e.to_string().contains("no such folder"),
        "{e}"
    );
    // A folder without a manifest.
    let e = report::build_report(tmp.path()).unwrap_err();
    assert!(e.to_string().contains("no readable manifest.json"), "{e}");
    let e = report::plot(tmp.path(), 2, ImageFormat::Png).unwrap_err();
    assert!(matches!(e, ReportError::NotARun { .. }), "{e}");
}

#[test]
fn trace_residual_table_and_experiment_partitions() {
    let tmp = tempfile::tempdir().unwrap();
    let mut run = Run::create(tmp.path(), spec("mixed")).unwrap();
    // steps partitioned by experiment; trial numbers unique across experiments.
    let mut st = Steps::default();
    for (exp, trials) in [("eight", [0u64, 1]), ("obstacle_sine", [2, 3])] {
        for trial in trials {
            for k in 0..N_STEPS {
                let p = line_point(trial, k);
                st.push(
                    exp,
                    trial,
                    k,
                    p,
                    p.0,
                    99.0,
                    3.0,
                    smooth_inputs(k),
                    99.0,
                    false,
                );
            }
        }
    }
    let mut sdf = st.frame();
    run.write_partitioned("steps", "steps", &mut sdf, "experiment")
        .unwrap();
    // trace (no experiment column): 10 samples per control interval.
    const TRACE_DT_S: f64 = 0.2;
    let (mut tr, mut tt, mut tx, mut ty, mut te, mut trho) =
        (vec![], vec![], vec![], vec![], vec![], vec![]);
    for trial in 0..4u64 {
        for i in 0..=290 {
            let t = 10.0 + i as f64 * TRACE_DT_S;
            tr.push(trial);
            tt.push(t);
            tx.push(i as f64 * 0.6);
            ty.push(0.0);
            te.push(0.01 * (i % 7) as f64 + trial as f64);
            trho.push(if trial >= 2 {
                30.0 + (i as f64 - 100.0).abs() * 0.1
            } else {
                f64::NAN
            });
        }
    }
    let mut trace = df!(
        "trial" => &tr, "t_s" => &tt, "x_true_um" => &tx, "y_true_um" => &ty,
        "err_um" => &te, "rho_true_um" => &trho,
    )
    .unwrap();
    run.write_table("trace", "trace", &mut trace).unwrap();
    let mut trials = df!(
        "trial" => [0u64, 1, 2, 3],
        "outcome" => ["completed", "completed", "collision", "completed"],
    )
    .unwrap();
    run.write_table("trials", "trials", &mut trials).unwrap();
    // Sweep and residual table, no map file.
    let rows = sweep_rows();
    run.write_table("sweep", "sweep", &mut sweep_frame(&rows))
        .unwrap();
    let fit = fit_sweep(&rows, &FitSettings::fixed(1, 1)).unwrap();
    let res = fit.residual_rows();
    let mut rdf = df!(
        "axis" => res.iter().map(|r| r.axis.as_str()).collect::<Vec<_>>(),
        "direction" => res.iter().map(|r| r.direction.as_str()).collect::<Vec<_>>(),
        "row" => res.iter().map(|r| r.row as u64).collect::<Vec<_>>(),
        "amplitude_v" => res.iter().map(|r| r.amplitude_v).collect::<Vec<_>>(),
        "frequency_hz" => res.iter().map(|r| r.frequency_hz).collect::<Vec<_>>(),
        "velocity_um_s" => res.iter().map(|r| r.velocity_um_s).collect::<Vec<_>>(),
        "fitted_um_s" => res.iter().map(|r| r.fitted_um_s).collect::<Vec<_>>(),
        "residual_um_s" => res.iter().map(|r| r.residual_um_s).collect::<Vec<_>>(),
    )
    .unwrap();
    run.write_table("map_residuals", "fit", &mut rdf).unwrap();
    let dir = run.dir().to_path_buf();
    run.finish(RunStatus::Completed, None).unwrap();

    let r = report::build_report(&dir).unwrap();
    assert_eq!(r.trials.len(), 4, "{:?}", r.trials);
    for m in &r.trials {
        let exp = if m.trial < 2 {
            "eight"
        } else {
            "obstacle_sine"
        };
        assert_eq!(
            m.experiment, exp,
            "experiment of trial {} from steps",
            m.trial
        );
        assert_eq!(m.source, "trace");
        let i_trial = tr.iter().enumerate().filter(|(_, &t)| t as i64 == m.trial);
        let errs: Vec<f64> = i_trial.clone().map(|(i, _)| te[i]).collect();
        let mean = errs.iter().sum::<f64>() / errs.len() as f64;
        assert!(close(m.mean_error_um.unwrap(), mean));
        assert!(close(m.max_error_um.unwrap(), 0.06 + m.trial as f64));
        assert!(close(m.duration_s.unwrap(), 290.0 * TRACE_DT_S));
        assert!(close(m.mean_speed_um_s.unwrap(), 0.6 / TRACE_DT_S));
        if m.trial >= 2 {
            assert!(close(m.min_rho_um.unwrap(), 30.0));
        } else {
            assert_eq!(m.min_rho_um, None);
        }
    }
    assert_eq!(r.trials[2].outcome.as_deref(), Some("collision"));
    let sine = r
        .experiments
        .iter()
        .find(|e| e.experiment == "obstacle_sine")
        .unwrap();
    assert_eq!(sine.completed, Some(1));
    // Residual statistics from the table, recomputed here.
    for q in &r.fits {
        let e: Vec<f64> = res
            .iter()
            .filter(|x| x.axis.as_str() == q.axis && x.direction.as_str() == q.direction)
            .map(|x| x.residual_um_s)
            .collect();
        let rmse = (e.iter().map(|v| v * v).sum::<f64>() / e.len() as f64).sqrt();
        assert!(close(q.rmse_um_s.unwrap(), rmse));
        assert_eq!(q.map_source.as_deref(), Some("map_residuals"));
        assert_eq!(q.degree, None, "no map file");
    }
    let drawn: Vec<u32> = r.figures.iter().map(|f| f.id.number()).collect();
    // No `obstacles` table, but the experiment name says obstacle: 7–9 drawn without circles.
    assert_eq!(drawn, vec![2, 5, 6, 7, 8, 9, 10], "notes: {:?}", r.notes);
    let fig2 = report::figure_spec(&dir, 2).unwrap();
    assert!(fig2.title.contains("map_residuals"), "{}", fig2.title);
    assert!(
        fig2.panels.iter().all(|p| p.lines.len() == 5),
        "a curve per amplitude"
    );
}

#[test]
fn cli_report_and_plot() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = full_run(tmp.path());
    let exe = env!("CARGO_BIN_EXE_nanompc");
    let out = std::process::Command::new(exe)
        .arg("report")
        .arg(&dir)
        .arg("--svg")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("obstacle_line") && stdout.contains("report:"),
        "{stdout}"
    );
    assert!(dir.join("figures/fig05_eight_trajectories.svg").is_file());
    let out = std::process::Command::new(exe)
        .args(["plot"])
        .arg(&dir)
        .args(["--figure", "6", "--format", "svg"])
        .output()
        .unwrap();
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stdout).contains("fig06_error_speed.svg"));
    let out = std::process::Command::new(exe)
        .args(["plot"])
        .arg(&dir)
        .args(["--figure", "4"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("no figure 4"));
    let out = std::process::Command::new(exe)
        .arg("report")
        .arg(tmp.path().join("missing"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("is not a nanompc run folder"));
}

#[test]
fn unmatched_trace_is_ignored_with_a_note() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = full_run(tmp.path());
    // A trace without `experiment`, while trial numbers repeat across experiments in `steps`.
    let mut trace = df!(
        "trial" => [0u64, 0, 1],
        "t_s" => [0.0, 0.1, 0.0],
        "err_um" => [50.0, 60.0, 70.0],
    )
    .unwrap();
    let file = std::fs::File::create(dir.join("trace.parquet")).unwrap();
    ParquetWriter::new(file).finish(&mut trace).unwrap();
    let r = report::build_report(&dir).unwrap();
    assert!(
        r.notes
            .iter()
            .any(|n| n.contains("table `trace` has no `experiment` column and its trials cannot")),
        "{:?}",
        r.notes
    );
    assert!(r
        .trials
        .iter()
        .all(|m| m.experiment != "all" && m.source == "steps"));
    assert!(r.trials.iter().all(|m| m.max_error_um.unwrap() < 50.0));
}
