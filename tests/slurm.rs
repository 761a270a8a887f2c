//! `nanompc slurm` on a real cluster: a 4-shard campaign submitted as a job array plus a merge
//! job, whose merged tables must equal a single-machine run of the same script and seed. Needs
//! Slurm (`sbatch` on PATH and a cluster answering `sinfo`; `.ci/slurm-up.sh` starts a one-node
//! cluster); without it the test prints `skipped: …`, unless NANOMPC_REQUIRE_EXTERNAL=1.

mod common;

use common::table_without_timings as table;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

fn skip_or_fail(why: &str) {
    common::skip_missing(&format!("Slurm: {why}"));
}

/// None when a cluster answers; else why not.
fn cluster_missing() -> Option<String> {
    match Command::new("sinfo").args(["-h", "-o", "%T"]).output() {
        Err(e) => Some(format!("no `sinfo` on PATH ({e})")),
        Ok(o) if !o.status.success() => Some(format!(
            "no Slurm cluster answers `sinfo`: {}",
            String::from_utf8_lossy(&o.stderr).trim()
        )),
        Ok(o) => {
            let states = String::from_utf8_lossy(&o.stdout);
            if states
                .lines()
                .any(|s| s.starts_with("idle") || s.starts_with("mix") || s.starts_with("alloc"))
            {
                None
            } else {
                Some(format!("no usable Slurm node (states: {})", states.trim()))
            }
        }
    }
    .or_else(|| {
        Command::new("sbatch")
            .arg("--version")
            .output()
            .err()
            .map(|e| format!("no `sbatch` on PATH ({e})"))
    })
}

fn nanompc() -> Command {
    Command::new(env!("CARGO_BIN_EXE_nanompc"))
}

fn script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/robustness/obstacles.rhai")
}

const ARGS: &[&str] = &["--seed", "11", "--set", "sensor=ideal", "--set", "n=6"];

fn status(run: &Path) -> String {
    std::fs::read_to_string(run.join("manifest.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|m| m["status"].as_str().map(str::to_string))
        .unwrap_or_default()
}

#[test]
fn a_four_shard_slurm_campaign_merges_into_the_single_machine_tables() {
    if let Some(why) = cluster_missing() {
        return skip_or_fail(&why);
    }
    // Slurm runs the jobs as this user on this node: the folder must outlive the test process
    // until the jobs end, so it is a tempdir we keep until the end of the test.
    let d = tempfile::tempdir().unwrap();
    let single = d.path().join("single");
    let o = nanompc()
        .arg("run")
        .arg(script())
        .arg("--out")
        .arg(&single)
        .arg("--quiet")
        .args(ARGS)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let single = std::fs::read_dir(&single)
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();

    let jobs = d.path().join("jobs");
    let o = nanompc()
        .arg("slurm")
        .arg(script())
        .args(["--shards", "4", "--time", "00:20:00"])
        .arg("--out")
        .arg(&jobs)
        .args(ARGS)
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(
        o.status.success(),
        "{out}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        out.contains("array job") && out.contains("merge job"),
        "{out}"
    );
    let job_dir = std::fs::read_dir(&jobs)
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    let merged = job_dir.join("merged");
    let merge_id = out
        .lines()
        .find_map(|l| l.strip_prefix("merge job"))
        .map(|s| s.trim().to_string())
        .unwrap();
    let start = Instant::now();
    while status(&merged) != "completed" {
        // A failed shard leaves the merge pending forever: fail at once, with the logs.
        let reason = Command::new("squeue")
            .args(["-h", "-j", &merge_id, "-o", "%r"])
            .output()
            .map(|o| String::from_utf8_lossy(&o.stdout).to_string())
            .unwrap_or_default();
        let stuck = reason.contains("DependencyNeverSatisfied")
            || (reason.trim().is_empty()
                && start.elapsed() > Duration::from_secs(5)
                && status(&merged) != "completed");
        assert!(
            !stuck && start.elapsed() < Duration::from_secs(900),
            "merge did not complete (squeue: {reason:?}); logs: {}",
            std::fs::read_dir(job_dir.join("logs"))
                .unwrap()
                .filter_map(|e| e.ok())
                .map(|e| format!(
                    "\n--- {}\n{}",
                    e.path().display(),
                    std::fs::read_to_string(e.path()).unwrap_or_default()
                ))
                .collect::<String>()
        );
        std::thread::sleep(Duration::from_millis(500));
    }
    let runs = nanompc().arg("runs").arg(&jobs).output().unwrap();
    let listing = String::from_utf8_lossy(&runs.stdout);
    assert!(
        listing.contains("4/4 shards completed") && listing.contains("merge completed"),
        "{listing}"
    );
    for name in [
        "trials",
        "scenarios",
        "clearance",
        "scenario_obstacles",
        "steps",
        "trace",
    ] {
        assert!(
            table(&merged, name).equals_missing(&table(&single, name)),
            "table {name}: the merged Slurm run differs from the single-machine run"
        );
    }
}
