//! Characterization end to end: sweeps run from scripts, maps fitted from the `sweep` table and
//! from Parquet with `nanompc fit`, accuracy against the simulator's true velocities, resume of a
//! killed sweep, and the shipped default maps regenerated from their script.

mod common;

use common::{bin, root, run_ok, stderr};
use nanompc::axis::{Axis, Direction, VelocityModel};
use nanompc::plant::{calibrate, Integrator, PlatformParams};
use nanompc::store::parquet;
use nanompc::velocity_map::MapFile;
use std::fs;
use std::process::Stdio;
use std::time::{Duration, Instant};

const SHIPPED: &str = "characterization/maps/isir-robotex-sim.json";

/// Coefficients agree to this relative tolerance: the regeneration is deterministic, the
/// tolerance only absorbs libm differences between machines.
const REGEN_REL_TOL: f64 = 1e-9;

#[test]
fn shipped_default_maps_regenerate_from_their_script() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("maps.json");
    run_ok(
        &root().join("scripts/characterize_default_maps.rhai"),
        &d.path().join("runs"),
        &["--seed", "1", "--set", &format!("out={}", out.display())],
        None,
    );
    let shipped = MapFile::load(root().join(SHIPPED)).unwrap();
    let regenerated = MapFile::load(&out).unwrap();
    assert_eq!(shipped.fit_settings, regenerated.fit_settings);
    assert_eq!(shipped.maps.len(), 4);
    for (a, b) in shipped.maps.iter().zip(&regenerated.maps) {
        assert_eq!(
            (a.axis, a.direction, a.deg_a, a.deg_f),
            (b.axis, b.direction, b.deg_a, b.deg_f)
        );
        for (ra, rb) in a.coefficients.iter().zip(&b.coefficients) {
            for (x, y) in ra.iter().zip(rb) {
                assert!(
                    (x - y).abs() <= REGEN_REL_TOL * x.abs().max(1.0),
                    "{:?}/{:?}: {x} vs {y}",
                    a.axis,
                    a.direction
                );
            }
        }
    }
    assert!(shipped.provenance.sweep_run_id.is_some());
}

/// Held-out accuracy target of issue 5 with true-position measurement: RMS ≤ 3 % of the range.
const TRUTH_RMS_FRACTION: f64 = 0.03;

#[test]
fn fitted_maps_match_the_simulator_at_held_out_points() {
    let maps = MapFile::load(root().join(SHIPPED))
        .unwrap()
        .map_set()
        .unwrap();
    let platform = PlatformParams::default_platform();
    // Points between the grid's amplitudes and frequencies (not used by the fit).
    let held_out_a = [50.0, 70.0, 85.0];
    let held_out_f = [4.0, 10.0, 16.0];
    for axis in Axis::PLANE {
        for dir in Direction::BOTH {
            let mut sq = 0.0;
            let mut n = 0.0;
            let (mut lo, mut hi) = (f64::MAX, f64::MIN);
            for a in held_out_a {
                for f in held_out_f {
                    let truth = calibrate::steady_velocity_um_s(
                        &platform,
                        axis,
                        dir,
                        a,
                        f,
                        20,
                        Integrator::EventDriven,
                    )
                    .unwrap();
                    let fit = maps.velocity_um_s(axis, dir, a, f);
                    sq += (fit - truth).powi(2);
                    n += 1.0;
                    lo = lo.min(truth);
                    hi = hi.max(truth);
                }
            }
            let range = hi - lo;
            let rms = (sq / n).sqrt();
            assert!(
                rms <= TRUTH_RMS_FRACTION * range,
                "{axis}/{dir}: held-out RMS {rms:.4} µm/s vs range {range:.3} µm/s"
            );
        }
    }
}

#[test]
fn nanompc_fit_refits_a_sweep_table() {
    let d = tempfile::tempdir().unwrap();
    let script = d.path().join("s.rhai");
    fs::write(
        &script,
        "sweep(#{ axes: [\"y\"], frequencies_hz: [5, 10, 20], amplitudes_v: [40, 60, 90], \
         settle_s: 0.5, window_s: 2 }, #{ rate_hz: 20 });\n",
    )
    .unwrap();
    let run_dir = run_ok(&script, &d.path().join("runs"), &[], None);
    let sweep = run_dir.join("sweep.parquet");
    let out = d.path().join("m.json");
    let o = bin()
        .arg("fit")
        .arg(&sweep)
        .args(["--degree", "1,1", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("y    forward") && text.contains("1,1"),
        "{text}"
    );
    let file = MapFile::load(&out).unwrap();
    let md = parquet::read_metadata(&sweep).unwrap();
    assert_eq!(
        file.provenance.sweep_run_id.as_deref(),
        Some(md["nanompc.run_id"].as_str())
    );
    assert_eq!(file.maps.len(), 2);

    let o = bin()
        .arg("fit")
        .arg(&sweep)
        .args(["--degree", "9,1"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    // A table that is not a sweep: the missing column is named.
    let traj = d.path().join("t.parquet");
    let mut df = polars::prelude::df!("t_s" => [0.0], "x_um" => [1.0]).unwrap();
    parquet::write_atomic(&mut df, &traj, &Default::default()).unwrap();
    let o = bin().arg("fit").arg(&traj).output().unwrap();
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("missing column `axis`"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn a_killed_sweep_resumes_to_the_uninterrupted_table() {
    let d = tempfile::tempdir().unwrap();
    let script = d.path().join("sweep.rhai");
    fs::write(
        &script,
        "sweep(#{ settle_s: 1, window_s: 4 }, #{ rate_hz: 50, noise_um: 0.05 });\n",
    )
    .unwrap();
    let reference = run_ok(&script, &d.path().join("ref"), &["--seed", "3"], None);
    let out = d.path().join("killed");
    let mut child = bin()
        .arg("run")
        .arg(&script)
        .args(["--quiet", "--seed", "3", "--out"])
        .arg(&out)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    let run_dir = loop {
        assert!(Instant::now() < deadline, "no units committed");
        assert!(
            child.try_wait().unwrap().is_none(),
            "the sweep ended before the kill"
        );
        let done = fs::read_dir(&out)
            .ok()
            .and_then(|mut r| r.next())
            .map(|e| e.unwrap().path())
            .filter(|p| {
                fs::read_dir(p.join("units"))
                    .map(|r| {
                        r.filter(|u| u.as_ref().unwrap().path().join("unit.json").is_file())
                            .count()
                            >= 6
                    })
                    .unwrap_or(false)
            });
        if let Some(p) = done {
            break p;
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    child.kill().unwrap();
    child.wait().unwrap();
    let o = bin()
        .arg("run")
        .arg(&script)
        .args(["--quiet", "--resume"])
        .arg(&run_dir)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let a = parquet::read_file(&reference.join("sweep.parquet")).unwrap();
    let b = parquet::read_file(&run_dir.join("sweep.parquet")).unwrap();
    assert_eq!(a.height(), 220);
    assert_eq!(a, b);
}

#[test]
fn sweep_plans_that_cannot_fit_are_refused_with_the_reason() {
    let d = tempfile::tempdir().unwrap();
    let script = d.path().join("s.rhai");
    fs::write(&script, "sweep(#{ window_s: 100 }, #{});\n").unwrap();
    let o = bin()
        .arg("run")
        .arg(&script)
        .arg("--out")
        .arg(d.path())
        .arg("--quiet")
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(e.contains("sweep():") && e.contains("field"), "{e}");
    fs::write(&script, "sweep(#{ window: 1 }, #{});\n").unwrap();
    let o = bin()
        .arg("run")
        .arg(&script)
        .arg("--out")
        .arg(d.path())
        .arg("-q")
        .output()
        .unwrap();
    assert!(
        stderr(&o).contains("unknown field `window`"),
        "{}",
        stderr(&o)
    );
}

/// Held-out accuracy target of issue 5 with SEM measurement: RMS ≤ 5 % of the range.
const SEM_RMS_FRACTION: f64 = 0.05;

#[test]
fn sem_measured_maps_are_accurate_at_held_out_points() {
    let d = tempfile::tempdir().unwrap();
    let script = d.path().join("sem.rhai");
    fs::write(
        &script,
        "sweep(#{ axes: [\"y\"], frequencies_hz: [5, 12, 20], amplitudes_v: [35, 60, 90] }, \
         #{ source: \"sem\" });\nlet m = fit_map(\"sweep\", #{ degree: [2, 1] });\nm.save();\n",
    )
    .unwrap();
    let run_dir = run_ok(&script, &d.path().join("runs"), &[], None);
    let sweep = parquet::read_file(&run_dir.join("sweep.parquet")).unwrap();
    let source = sweep
        .column("source")
        .unwrap()
        .str()
        .unwrap()
        .get(0)
        .unwrap()
        .to_string();
    assert_eq!(source, "sem");
    let maps = MapFile::load(run_dir.join("maps.json"))
        .unwrap()
        .map_set()
        .unwrap();
    let platform = PlatformParams::default_platform();
    for dir in Direction::BOTH {
        let (mut sq, mut n, mut lo, mut hi) = (0.0, 0.0, f64::MAX, f64::MIN);
        for a in [45.0, 75.0] {
            for f in [8.0, 16.0] {
                let truth = calibrate::steady_velocity_um_s(
                    &platform,
                    Axis::Y,
                    dir,
                    a,
                    f,
                    20,
                    Integrator::EventDriven,
                )
                .unwrap();
                sq += (maps.velocity_um_s(Axis::Y, dir, a, f) - truth).powi(2);
                n += 1.0;
                lo = lo.min(truth);
                hi = hi.max(truth);
            }
        }
        let rms = (sq / n).sqrt();
        assert!(
            rms <= SEM_RMS_FRACTION * (hi - lo),
            "y/{dir}: SEM held-out RMS {rms:.4} µm/s vs range {:.3} µm/s",
            hi - lo
        );
    }
}
