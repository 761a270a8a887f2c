//! Randomized campaigns (`campaign()`), the shipped robustness script, re-running one trial
//! alone, and sharded runs merged into the tables of an unsharded run.

mod common;

use common::{floats, root, run_ok, table_without_timings as table};
use polars::prelude::*;
use std::path::{Path, PathBuf};

fn robustness_script() -> PathBuf {
    root().join("scripts/robustness/obstacles.rhai")
}

fn keys(df: &DataFrame) -> Vec<(String, i64)> {
    let e = df.column("experiment").unwrap().str().unwrap().clone();
    let t = df.column("trial").unwrap().i64().unwrap().clone();
    e.iter()
        .zip(t.iter())
        .map(|(e, t)| (e.unwrap().to_string(), t.unwrap()))
        .collect()
}

fn in_range(df: &DataFrame, col: &str, lo: f64, hi: f64) {
    for v in floats(df, col) {
        assert!((lo..=hi).contains(&v), "{col} = {v} outside [{lo}, {hi}]");
    }
}

#[test]
fn robustness_script_writes_scenarios_joinable_with_trials() {
    let d = tempfile::tempdir().unwrap();
    let run = run_ok(&robustness_script(), d.path(), &["--set", "n=6"], None);
    let trials = table(&run, "trials");
    let scenarios = table(&run, "scenarios");
    let clearance = table(&run, "clearance");
    assert_eq!(trials.height(), 6);
    assert_eq!(
        keys(&scenarios),
        keys(&trials),
        "one scenario per trial, same order"
    );
    assert_eq!(keys(&clearance), keys(&trials));
    // Every drawn parameter is recorded and inside the documented envelope.
    in_range(&scenarios, "desired_speed_um_s", 1.0, 6.0);
    for c in [
        "gain_x_forward",
        "gain_x_backward",
        "gain_y_forward",
        "gain_y_backward",
    ] {
        in_range(&scenarios, c, 0.8, 1.2);
    }
    in_range(&scenarios, "step_variation_rel", 0.0, 0.05);
    in_range(&scenarios, "loss_probability", 0.0, 0.1);
    in_range(&scenarios, "extra_noise_um", 0.0, 0.3);
    in_range(&scenarios, "n_obstacles", 1.0, 3.0);
    // Arclength: 100–250 µm, a sinusoid's 100–250 µm are along x.
    in_range(&scenarios, "path_length_um", 100.0, 400.0);
    for (l, f) in floats(&scenarios, "extra_latency_s")
        .iter()
        .zip(floats(&scenarios, "frame_s"))
    {
        assert!(
            *l <= 0.5 * f + 1e-12,
            "extra latency {l} s > half a frame {f} s"
        );
    }
    let sensors = scenarios.column("sensor").unwrap().str().unwrap().clone();
    assert!(sensors.iter().all(|s| s == Some("sem")));
    let n_obs: f64 = floats(&scenarios, "n_obstacles").iter().sum();
    assert_eq!(table(&run, "scenario_obstacles").height() as f64, n_obs);
    // Scenarios differ from trial to trial (drawn per trial, not once).
    let v = floats(&scenarios, "desired_speed_um_s");
    assert!(v.windows(2).all(|w| w[0] != w[1]));
    // The exact clearance is never above the clearance at the samples.
    for (exact, sampled) in floats(&clearance, "min_margin_um")
        .iter()
        .zip(floats(&clearance, "min_margin_samples_um"))
    {
        assert!(
            *exact <= sampled + 1e-12,
            "exact {exact} > sampled {sampled}"
        );
    }
}

/// Issue 13 "Robustness target" on a seeded slice of the shipped campaign (SEM feedback,
/// trials 0–11 of the default seed): every trial completes, none comes inside r_s (exact ρ
/// between samples) and none collides. Before the robustness additions of the controller, 3 of
/// these trials stalled (QP infeasible in case 2/3 with 32 safe stops, a path cut across) and
/// one collided at V_d = 5.8 µm/s.
#[test]
fn a_seeded_campaign_slice_completes_with_the_clearance() {
    let d = tempfile::tempdir().unwrap();
    let run = run_ok(&robustness_script(), d.path(), &["--set", "n=12"], None);
    let trials = table(&run, "trials");
    let clearance = table(&run, "clearance");
    assert_eq!(trials.height(), 12);
    let outcome = trials.column("outcome").unwrap().str().unwrap().clone();
    let reason = trials.column("reason").unwrap().str().unwrap().clone();
    for (i, (o, r)) in outcome.iter().zip(reason.iter()).enumerate() {
        assert_eq!(o, Some("completed"), "trial {i}: {r:?}");
    }
    for (i, m) in floats(&clearance, "min_margin_um").iter().enumerate() {
        assert!(*m >= 0.0, "trial {i}: exact min ρ − r_s = {m} µm");
    }
    let coll = clearance
        .column("collision_exact")
        .unwrap()
        .bool()
        .unwrap()
        .clone();
    assert!(coll.iter().all(|c| c == Some(false)), "{coll:?}");
}

/// Issue 13, violations fixed: trials 698, 918 and 537 of the shipped campaign (SEM scan mode 2,
/// a frame every 2.4 s) came 2.12, 2.10 and 0.49 µm inside r_s with the second-pass controller
/// (case 3 entered inside the planning radius of a small obstacle, then an 8 s period flown
/// blind; a 3 µm estimate error at 6 µm/s). With the switching radii from the planning radius,
/// the period cap and the margin over the measurement's age they keep ρ ≥ r_s, exactly between
/// samples, and complete.
#[test]
fn former_clearance_violations_of_the_campaign_keep_r_s() {
    for k in [698, 918, 537] {
        assert_trial_completes_outside_r_s(k);
    }
}

/// Re-runs campaign trial `k` alone: `completed`, exact min ρ − r_s ≥ 0.
fn assert_trial_completes_outside_r_s(k: i64) {
    let d = tempfile::tempdir().unwrap();
    let only = format!("only={k}");
    let run = run_ok(&robustness_script(), d.path(), &["--set", &only], None);
    let trials = table(&run, "trials");
    let outcome = trials.column("outcome").unwrap().str().unwrap().clone();
    assert_eq!(outcome.get(0), Some("completed"), "trial {k}");
    let m = floats(&table(&run, "clearance"), "min_margin_um")[0];
    assert!(m >= 0.0, "trial {k}: exact min ρ − r_s = {m} µm");
}

/// Former "no progress" stalls of the n = 1000 campaign (docs/mpc.md "Robustness campaign"):
/// 589 and 684 stopped 4.6 and 16 µm from the end point: the horizon ran on past it into a disc
/// beside the end (QP infeasible, re-planned steps) or the upper layer avoided an obstacle the
/// approach does not pass. With the end approach past clear obstacles they complete, keeping
/// ρ ≥ r_s exactly; so does 15, which started inside a cluster's widened r_h1 and went round
/// the side the path does not take, with the side of a cluster from the path at the start.
#[test]
fn former_stalls_at_the_path_end_and_start_complete() {
    for k in [589, 684, 15] {
        assert_trial_completes_outside_r_s(k);
    }
}

/// Former failures of the n = 1000 campaign at the 40° axis-off angle limit (docs/mpc.md,
/// "fifth pass"): on lines and smooth paths at 40–45°, both axes driven, the avoiding
/// direction v_c + δ j_c lay on an axis and the other axis ran at its floor speed on a noisy
/// sign (182 left the path 72 µm, 298 and 967 stalled in case 3). With the limit replaced by
/// the axis-off ray on the avoidance side they complete, keeping ρ ≥ r_s exactly.
#[test]
fn former_axis_off_limit_failures_on_diagonal_paths_complete() {
    for k in [182, 298, 967] {
        assert_trial_completes_outside_r_s(k);
    }
}

/// Former "path not traversed" trials of the n = 1000 campaign (docs/mpc.md "Robustness
/// campaign"): after the last disc, case 1 with the paper's d = sign(v_s + δ j_s) and both axes
/// at their floor speeds ran parallel to the path 12–25 µm beside it (446: a polyline's last
/// segment at V_d = 1.97 µm/s; 768, 375: sinusoids after clusters of two and three discs) and
/// missed 2–4 checkpoints after the disc. With the aimed return (d and the driven axes from
/// w = V_d v_s + PP_s/τ) they complete, keeping ρ ≥ r_s exactly.
#[test]
fn former_late_returns_after_the_last_disc_complete() {
    for k in [446, 768, 375] {
        assert_trial_completes_outside_r_s(k);
    }
}

/// The ideal sensor keeps these tests fast; `only=K` re-runs trial K alone.
const FAST: &[&str] = &["--set", "sensor=ideal", "--set", "n=4"];

#[test]
fn a_trial_rerun_alone_or_on_one_thread_gives_the_same_rows() {
    let d = tempfile::tempdir().unwrap();
    let full = run_ok(&robustness_script(), &d.path().join("full"), FAST, None);
    let one_thread = run_ok(&robustness_script(), &d.path().join("seq"), FAST, Some(1));
    for name in [
        "trials",
        "scenarios",
        "clearance",
        "scenario_obstacles",
        "steps",
    ] {
        assert!(
            table(&full, name).equals_missing(&table(&one_thread, name)),
            "table {name} differs between parallel and sequential runs"
        );
    }
    let mut args = FAST.to_vec();
    args.extend(["--set", "only=2"]);
    let alone = run_ok(&robustness_script(), &d.path().join("alone"), &args, None);
    for name in ["trials", "scenarios", "clearance"] {
        let all = table(&full, name);
        let mask = all.column("trial").unwrap().i64().unwrap().equal(2);
        let expected = all.filter(&mask).unwrap();
        assert_eq!(expected.height(), 1);
        assert!(
            table(&alone, name).equals_missing(&expected),
            "trial 2 of {name} differs when run alone"
        );
    }
}

/// `nanompc report` on a campaign: Fig. 7 shows the trial with the smallest exact min ρ − r_s
/// (`clearance`) over its own reference (`scenarios.path_spec`) with its own obstacles
/// (`scenario_obstacles`), Fig. 9 that trial's ρ(t) with its r_s; Fig. 8 (trials overlaid at a
/// shared obstacle) and Figs. 5–6 (paths without obstacles) say why they do not apply.
#[test]
fn a_campaign_report_draws_the_worst_trial_with_its_obstacles() {
    let d = tempfile::tempdir().unwrap();
    let run = run_ok(&robustness_script(), d.path(), FAST, None);
    let o = common::bin().arg("report").arg(&run).output().unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", common::stderr(&o));
    let stdout = String::from_utf8_lossy(&o.stdout);
    let clearance = table(&run, "clearance");
    let margins = floats(&clearance, "min_margin_um");
    let trials = clearance.column("trial").unwrap().i64().unwrap().clone();
    let (worst, margin) = margins
        .iter()
        .zip(trials.iter())
        .map(|(m, t)| (t.unwrap(), *m))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap();
    let md = std::fs::read_to_string(run.join("report.md")).unwrap();
    for text in [&*stdout, &*md] {
        assert!(!text.contains("Fig. 7 skipped"), "{text}");
        assert!(!text.contains("Fig. 9 skipped"), "{text}");
        assert!(
            text.contains("Fig. 8 skipped: only campaign experiments (`robustness`)"),
            "{text}"
        );
        assert!(
            text.contains("Fig. 5 skipped: no path-following experiment"),
            "{text}"
        );
        assert!(!text.contains("no `obstacles` table rows"), "{text}");
    }
    assert!(md.contains("fig07_obstacle_trials.png"), "{md}");
    assert!(run.join("figures/fig07_obstacle_trials.png").is_file());
    assert!(run.join("figures/fig09_rho.png").is_file());

    let obstacles = table(&run, "scenario_obstacles");
    let of_worst = obstacles
        .column("trial")
        .unwrap()
        .i64()
        .unwrap()
        .equal(worst);
    let own = obstacles.filter(&of_worst).unwrap();
    assert!(own.height() >= 1);
    let fig7 = nanompc::report::figure_spec(&run, 7).unwrap();
    assert_eq!(fig7.panels.len(), 1);
    let p = &fig7.panels[0];
    assert!(
        p.title.contains(&format!(
            "worst trial {worst} of 4, exact min ρ − r_s = {margin:.2} µm"
        )),
        "{}",
        p.title
    );
    // Filled r_c disc and dashed r_s circle per obstacle of that trial, nobody else's.
    assert_eq!(p.discs.len(), 2 * own.height());
    for (k, (cx, cy)) in floats(&own, "cx_um")
        .iter()
        .zip(floats(&own, "cy_um"))
        .enumerate()
    {
        assert_eq!(p.discs[2 * k].center, (*cx, cy));
        assert_eq!(p.discs[2 * k].radius, floats(&own, "r_c_um")[k]);
        assert_eq!(p.discs[2 * k + 1].radius, floats(&own, "r_s_um")[k]);
    }
    // The reference rebuilt from path_spec starts at the scripts' origin and has the length of
    // `scenarios.path_length_um`.
    let reference = p
        .lines
        .iter()
        .find(|l| l.label.as_deref() == Some("reference"))
        .expect("reference line");
    assert_eq!(reference.points[0], (0.0, 0.0));
    let length: f64 = reference
        .points
        .windows(2)
        .map(|w| ((w[1].0 - w[0].0).powi(2) + (w[1].1 - w[0].1).powi(2)).sqrt())
        .sum();
    let scenarios = table(&run, "scenarios");
    let row = floats(&scenarios, "trial")
        .iter()
        .position(|t| *t == worst as f64)
        .unwrap();
    let expected = floats(&scenarios, "path_length_um")[row];
    assert!(
        (length - expected).abs() < 1e-6 * expected,
        "reference {length} µm, scenario {expected} µm"
    );
    // The tip line is the worst trial's true trajectory (trace rows of that trial).
    let trace = table(&run, "trace");
    let rows = trace.column("trial").unwrap().i64().unwrap().equal(worst);
    let trace = trace.filter(&rows).unwrap();
    let tip = p
        .lines
        .iter()
        .find(|l| l.label.as_deref() == Some("tip (true)"))
        .expect("tip line");
    assert_eq!(tip.points.len(), trace.height());
    assert_eq!(
        tip.points[0],
        (
            floats(&trace, "x_true_um")[0],
            floats(&trace, "y_true_um")[0]
        )
    );
    let fig9 = nanompc::report::figure_spec(&run, 9).unwrap();
    let p = &fig9.panels[0];
    assert_eq!(p.lines.len(), 1, "one trial");
    assert_eq!(p.lines[0].points.len(), trace.height());
    let min_rho = p.lines[0]
        .points
        .iter()
        .map(|q| q.1)
        .fold(f64::INFINITY, f64::min);
    let exact = floats(&clearance, "min_rho_exact_um")
        [trials.iter().position(|t| t == Some(worst)).unwrap()];
    assert!(exact <= min_rho + 1e-9, "exact {exact} > sampled {min_rho}");
    let mut r_s: Vec<f64> = p
        .hlines
        .iter()
        .filter(|h| h.label.as_deref().is_some_and(|l| l.starts_with("r_s")))
        .map(|h| h.y)
        .collect();
    let mut own_r_s = floats(&own, "r_s_um");
    r_s.sort_by(f64::total_cmp);
    own_r_s.sort_by(f64::total_cmp);
    own_r_s.dedup();
    assert_eq!(r_s, own_r_s);
    let e = nanompc::report::figure_spec(&run, 8)
        .unwrap_err()
        .to_string();
    assert!(e.contains("no shared obstacle"), "{e}");
}

fn merge(target: &Path, shards: &[PathBuf]) -> std::process::Output {
    common::bin()
        .arg("merge")
        .arg(target)
        .args(shards)
        .arg("--quiet")
        .output()
        .unwrap()
}

/// [`merge`], asserting that it was refused as a usage error (exit code 2); returns stderr.
fn merge_refused(target: &Path, shards: &[PathBuf]) -> String {
    let o = merge(target, shards);
    assert_eq!(o.status.code(), Some(2), "{}", common::stderr(&o));
    common::stderr(&o)
}

/// [`merge`], asserting that it succeeded.
fn merge_ok(target: &Path, shards: &[PathBuf]) {
    let o = merge(target, shards);
    assert_eq!(o.status.code(), Some(0), "{}", common::stderr(&o));
}

#[test]
fn shards_merge_into_the_tables_of_the_unsharded_run() {
    let d = tempfile::tempdir().unwrap();
    let whole = run_ok(&robustness_script(), &d.path().join("whole"), FAST, None);
    let mut shards = Vec::new();
    let mut rows = 0;
    for i in 0..3 {
        let mut args = FAST.to_vec();
        let spec = format!("{i}/3");
        args.extend(["--shard", spec.as_str()]);
        let s = run_ok(
            &robustness_script(),
            &d.path().join(format!("s{i}")),
            &args,
            None,
        );
        // A shard runs only its own trials and keeps their unit records for the merge.
        if s.join("trials.parquet").exists() {
            rows += table(&s, "trials").height();
        }
        assert_eq!(
            nanompc::store::shard::completed_units(&s),
            table_rows_or_zero(&s, "trials")
        );
        shards.push(s);
    }
    assert_eq!(rows, 4, "the shards ran every trial exactly once");
    let err = merge_refused(&d.path().join("partial"), &shards[..2]);
    assert!(err.contains("shards missing from the merge: 2/3"), "{err}");
    let merged = d.path().join("merged");
    merge_ok(&merged, &shards);
    for name in [
        "trials",
        "scenarios",
        "clearance",
        "scenario_obstacles",
        "steps",
        "trace",
    ] {
        let (a, b) = (table(&merged, name), table(&whole, name));
        let differing: Vec<String> = b
            .get_column_names()
            .iter()
            .filter(|c| a.column(c).ok() != b.column(c).ok())
            .map(|c| c.to_string())
            .collect();
        assert!(
            a.equals_missing(&b),
            "merged table {name} differs from the unsharded run's in {differing:?} ({} vs {} \
             rows)\n{:?}\n{:?}",
            a.height(),
            b.height(),
            a.get_column_names(),
            b.get_column_names()
        );
    }
}

fn table_rows_or_zero(run: &Path, name: &str) -> usize {
    if run.join(format!("{name}.parquet")).exists() {
        table(run, name).height()
    } else {
        0
    }
}

/// A sharded run made with `--platform FILE` records the file; the merge replays the script on
/// it (a table written outside the units names the platform), and refuses — before creating
/// anything, naming the file — when it is gone or changed, or when the shards ran on different
/// platforms.
#[test]
fn a_merge_runs_on_the_shards_platform_file_or_refuses_naming_it() {
    let d = tempfile::tempdir().unwrap();
    let params = root().join("characterization/platforms/isir-robotex-sim.toml");
    let plat = d.path().join("merge-test.toml");
    let plat_text = format!(
        "name = \"merge-test\"\n[stage]\ndriver = \"sim\"\nparameters = {:?}\n\
         [microscope]\nsource = \"sim\"\n",
        params.display().to_string()
    );
    std::fs::write(&plat, &plat_text).unwrap();
    let script = d.path().join("m.rhai");
    std::fs::write(
        &script,
        "let t = table(\"where\", [\"platform\"]);\n\
         t.append(#{ platform: platform().name });\n\
         t.save();\n\
         let line = path(#{ kind: \"line\", start_um: [0, 0], end_um: [10, 0] });\n\
         trials(3, #{ experiment: \"m\", path: line, sensor: \"ideal\" });\n",
    )
    .unwrap();
    let on_plat = ["--platform", plat.to_str().unwrap()];
    let whole = run_ok(&script, &d.path().join("whole"), &on_plat, None);
    let shards: Vec<PathBuf> = (0..2)
        .map(|i| {
            let spec = format!("{i}/2");
            let mut args = on_plat.to_vec();
            args.extend(["--shard", spec.as_str()]);
            run_ok(&script, &d.path().join(format!("s{i}")), &args, None)
        })
        .collect();
    for s in &shards {
        let (m, _) = nanompc::store::open_manifest(s).unwrap();
        let rec = m.platform.expect("the manifest records --platform");
        assert_eq!(
            Path::new(&rec.path),
            std::path::absolute(&plat).unwrap(),
            "absolute path"
        );
        assert_eq!(rec.sha256, nanompc::store::sha256_hex(plat_text.as_bytes()));
    }
    let merged = d.path().join("merged");
    merge_ok(&merged, &shards);
    let names = table(&merged, "where");
    assert_eq!(
        names.column("platform").unwrap().str().unwrap().get(0),
        Some("merge-test"),
        "the merge replayed the script on the shards' platform"
    );
    for name in ["where", "trials", "steps"] {
        assert!(
            table(&merged, name).equals_missing(&table(&whole, name)),
            "merged table {name} differs from the unsharded run's"
        );
    }

    // Shards of different platforms (here: one on the embedded platform) do not merge.
    let other = run_ok(
        &script,
        &d.path().join("s1-embedded"),
        &["--shard", "1/2"],
        None,
    );
    let err = merge_refused(&d.path().join("mixed"), &[shards[0].clone(), other]);
    assert!(err.contains("the platform file differs"), "{err}");

    // A changed or missing platform file is refused, naming it; nothing is created.
    let shown = std::path::absolute(&plat).unwrap().display().to_string();
    std::fs::write(&plat, format!("{plat_text}# edited\n")).unwrap();
    let again = d.path().join("again");
    let err = merge_refused(&again, &shards);
    assert!(
        err.contains(&format!("platform file {shown} changed since")),
        "{err}"
    );
    assert!(!again.exists(), "a refused merge creates no folder");
    std::fs::remove_file(&plat).unwrap();
    let err = merge_refused(&again, &shards);
    assert!(
        err.contains(&format!("platform file {shown} cannot be read")),
        "{err}"
    );
}

/// Runs `nanompc run SCRIPT --out OUT --quiet ARGS…`, expecting the script's `throw` (status
/// `failed`); returns the run folder.
fn run_failed(script: &Path, out: &Path, args: &[&str]) -> PathBuf {
    let (o, run) = common::run_in(script, out, args, None);
    assert_ne!(o.status.code(), Some(0), "the script throws");
    let (m, _) = nanompc::store::open_manifest(&run).unwrap();
    assert_eq!(m.status, nanompc::store::RunStatus::Failed);
    run
}

fn resume(script: &Path, run: &Path) -> std::process::Output {
    common::bin()
        .arg("run")
        .arg(script)
        .args(["--quiet", "--resume"])
        .arg(run)
        .output()
        .unwrap()
}

/// The platform file a script opens with `platform(path)` (what the workspace's generated
/// plan.rhai does for `nanompc serve --platform FILE`) and the files a platform file names (its
/// `[stage] parameters`, for `platform()` and `--platform` alike) are recorded in the manifest
/// with their SHA-256; `--resume` refuses, naming the file, when one changed, and continues once
/// it is restored.
#[test]
fn a_resume_refuses_a_changed_platform_or_parameters_file_naming_it() {
    let d = tempfile::tempdir().unwrap();
    let params = d.path().join("params.toml");
    let params_text =
        std::fs::read_to_string(root().join("characterization/platforms/isir-robotex-sim.toml"))
            .unwrap();
    std::fs::write(&params, &params_text).unwrap();
    let plat = d.path().join("p.toml");
    let plat_text =
        "name = \"p\"\n[stage]\ndriver = \"sim\"\nparameters = \"params.toml\"\n".to_string();
    std::fs::write(&plat, &plat_text).unwrap();
    let abs = |p: &Path| std::path::absolute(p).unwrap().display().to_string();
    let body = "let line = path(#{ kind: \"line\", start_um: [0, 0], end_um: [10, 0] });\n\
                trials(2, #{ experiment: \"r\", path: line, sensor: \"ideal\" });\n";
    let script = d.path().join("served.rhai");
    std::fs::write(
        &script,
        format!("platform(\"p.toml\");\n{body}throw \"stop here\";\n"),
    )
    .unwrap();
    let run = run_failed(&script, &d.path().join("a"), &[]);
    let (m, _) = nanompc::store::open_manifest(&run).unwrap();
    assert_eq!(m.platform, None, "no --platform");
    let files: Vec<(String, String, String)> = m
        .platform_files
        .iter()
        .map(|f| (f.path.clone(), f.sha256.clone(), f.named_by.clone()))
        .collect();
    let sha = |t: &str| nanompc::store::sha256_hex(t.as_bytes());
    assert_eq!(
        files,
        vec![
            (abs(&plat), sha(&plat_text), "platform()".to_string()),
            (
                abs(&params),
                sha(&params_text),
                format!("{} [stage] parameters", abs(&plat))
            ),
        ]
    );
    // The resumed script no longer throws (a changed script is allowed; its units are reused).
    std::fs::write(&script, format!("platform(\"p.toml\");\n{body}")).unwrap();
    for (file, text) in [(&plat, &plat_text), (&params, &params_text)] {
        std::fs::write(file, format!("{text}# edited\n")).unwrap();
        let o = resume(&script, &run);
        assert_eq!(o.status.code(), Some(2), "{}", common::stderr(&o));
        let err = common::stderr(&o);
        assert!(
            err.contains(&format!("platform file {} changed since", abs(file))),
            "{err}"
        );
        std::fs::write(file, text).unwrap();
    }
    let o = resume(&script, &run);
    assert_eq!(o.status.code(), Some(0), "{}", common::stderr(&o));
    assert_eq!(table(&run, "trials").height(), 2);

    // `--platform FILE`: the file is the manifest's `platform`, the files it names are listed.
    let cli = d.path().join("cli.rhai");
    std::fs::write(&cli, format!("{body}throw \"stop here\";\n")).unwrap();
    let run = run_failed(
        &cli,
        &d.path().join("b"),
        &["--platform", plat.to_str().unwrap()],
    );
    let (m, _) = nanompc::store::open_manifest(&run).unwrap();
    assert_eq!(m.platform.unwrap().sha256, sha(&plat_text));
    assert_eq!(m.platform_files.len(), 1);
    assert_eq!(m.platform_files[0].path, abs(&params));
    std::fs::write(&cli, body).unwrap();
    std::fs::remove_file(&params).unwrap();
    let o = resume(&cli, &run);
    assert_eq!(o.status.code(), Some(2), "{}", common::stderr(&o));
    let err = common::stderr(&o);
    assert!(
        err.contains(&format!("platform file {} cannot be read", abs(&params))),
        "{err}"
    );
    std::fs::write(&params, &params_text).unwrap();
    let o = resume(&cli, &run);
    assert_eq!(o.status.code(), Some(0), "{}", common::stderr(&o));
}
