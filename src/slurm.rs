//! Sharded runs on a Slurm cluster: `nanompc slurm SCRIPT --shards N` writes a job folder with
//! an `sbatch` job array (task I runs `nanompc run SCRIPT --shard I/N`, or resumes its shard if a
//! requeued task finds it started) and a merge job (`nanompc merge`) that depends on the whole
//! array (`--dependency=afterok:<array id>`), submits both with `sbatch --parsable` unless
//! dry-run, and reports a job folder's progress for `nanompc runs`.
//!
//! Invariants: every shard gets the same seed and params (written into the job scripts), so the
//! merged tables equal an unsharded run's; nothing is submitted before both job scripts are
//! written (atomically); no scheduler of our own: Slurm runs, retries and orders the jobs.

use crate::store::{self, shard::completed_units, RunStatus};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::process::Command;

/// File describing a Slurm job folder.
pub const JOB_FILE: &str = "slurm.json";

/// Errors of job preparation and submission.
#[derive(Debug, thiserror::Error)]
pub enum SlurmError {
    #[error("--shards {0}: allowed 1 to 10000")]
    Shards(u32),
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    #[error("`{command}` failed: {message}")]
    Submit { command: String, message: String },
}

/// What to run and where.
#[derive(Debug, Clone)]
pub struct SlurmSpec {
    /// The script (made absolute).
    pub script: PathBuf,
    pub shards: u32,
    pub partition: Option<String>,
    pub time: Option<String>,
    /// Folder under which the job folder is created.
    pub out: PathBuf,
    pub seed: u64,
    /// `KEY=VALUE` params, passed to every shard as `--set`.
    pub sets: Vec<String>,
    /// The nanompc binary the jobs run.
    pub exe: PathBuf,
    /// Working directory of the jobs.
    pub workdir: PathBuf,
}

/// A written (and possibly submitted) job folder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SlurmJob {
    pub dir: PathBuf,
    pub script: PathBuf,
    pub shards: u32,
    pub seed: u64,
    pub sets: Vec<String>,
    pub array_script: PathBuf,
    pub merge_script: PathBuf,
    pub array_job_id: Option<String>,
    pub merge_job_id: Option<String>,
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> SlurmError + '_ {
    move |e| SlurmError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// `s` quoted for a POSIX shell.
fn quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

fn header(spec: &SlurmSpec, name: &str, log: &Path) -> String {
    let mut h = format!(
        "#!/bin/bash\n#SBATCH --job-name={name}\n#SBATCH --output={}\n#SBATCH --chdir={}\n\
         #SBATCH --ntasks=1\n",
        log.display(),
        spec.workdir.display()
    );
    if let Some(p) = &spec.partition {
        h.push_str(&format!("#SBATCH --partition={p}\n"));
    }
    if let Some(t) = &spec.time {
        h.push_str(&format!("#SBATCH --time={t}\n"));
    }
    h
}

/// Writes the job folder `<out>/<UTC time>-<script stem>-x<N>/` with `array.sbatch`,
/// `merge.sbatch` and `slurm.json` (not submitted).
pub fn write_job(spec: &SlurmSpec) -> Result<SlurmJob, SlurmError> {
    if spec.shards == 0 || spec.shards > 10_000 {
        return Err(SlurmError::Shards(spec.shards));
    }
    let stem = spec
        .script
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "script".into());
    let stamp = jiff::Timestamp::now()
        .strftime("%Y%m%dT%H%M%SZ")
        .to_string();
    let dir = spec.out.join(format!("{stamp}-{stem}-x{}", spec.shards));
    let dir = std::path::absolute(&dir).map_err(io(&dir))?;
    std::fs::create_dir_all(dir.join("logs")).map_err(io(&dir))?;
    let exe = quote(&spec.exe.display().to_string());
    let script = quote(&spec.script.display().to_string());
    let shards_dir = dir.join("shards");
    let sets: String = spec
        .sets
        .iter()
        .map(|s| format!(" --set {}", quote(s)))
        .collect();
    let n = spec.shards;
    let array = format!(
        "{}#SBATCH --array=0-{last}\nset -euo pipefail\n\
         i=\"${{SLURM_ARRAY_TASK_ID}}\"\nshard_dir={shards}/\"$i\"\n\
         # A requeued task resumes its shard instead of starting a second one.\n\
         existing=$(find \"$shard_dir\" -mindepth 2 -maxdepth 2 -name manifest.json 2>/dev/null | head -n 1 || true)\n\
         if [ -n \"$existing\" ]; then\n  \
           exec {exe} run {script} --quiet --resume \"$(dirname \"$existing\")\"\nfi\n\
         exec {exe} run {script} --quiet --shard \"$i/{n}\" --out \"$shard_dir\" --seed {seed}{sets}\n",
        header(spec, &format!("nanompc-{stem}"), &dir.join("logs/shard-%a.out")),
        last = n - 1,
        shards = quote(&shards_dir.display().to_string()),
        seed = spec.seed,
    );
    let merge = format!(
        "{}set -euo pipefail\nexec {exe} merge {merged} {shards}/*/*/\n",
        header(
            spec,
            &format!("nanompc-{stem}-merge"),
            &dir.join("logs/merge.out")
        ),
        merged = quote(&dir.join("merged").display().to_string()),
        shards = quote(&shards_dir.display().to_string()),
    );
    let array_script = dir.join("array.sbatch");
    let merge_script = dir.join("merge.sbatch");
    for (p, text) in [(&array_script, &array), (&merge_script, &merge)] {
        store::parquet::write_bytes_atomic(p, text.as_bytes()).map_err(|e| SlurmError::Io {
            path: p.display().to_string(),
            message: e.to_string(),
        })?;
    }
    let job = SlurmJob {
        dir,
        script: spec.script.clone(),
        shards: n,
        seed: spec.seed,
        sets: spec.sets.clone(),
        array_script,
        merge_script,
        array_job_id: None,
        merge_job_id: None,
    };
    save(&job)?;
    Ok(job)
}

fn save(job: &SlurmJob) -> Result<(), SlurmError> {
    let p = job.dir.join(JOB_FILE);
    let text = serde_json::to_string_pretty(job).expect("job serializes");
    store::parquet::write_bytes_atomic(&p, text.as_bytes()).map_err(|e| SlurmError::Io {
        path: p.display().to_string(),
        message: e.to_string(),
    })
}

fn sbatch(args: &[&str]) -> Result<String, SlurmError> {
    let command = format!("sbatch {}", args.join(" "));
    let o = Command::new("sbatch")
        .args(args)
        .output()
        .map_err(|e| SlurmError::Submit {
            command: command.clone(),
            message: e.to_string(),
        })?;
    if !o.status.success() {
        return Err(SlurmError::Submit {
            command,
            message: String::from_utf8_lossy(&o.stderr).trim().to_string(),
        });
    }
    // `--parsable` prints `<id>` or `<id>;<cluster>`.
    let out = String::from_utf8_lossy(&o.stdout);
    let id = out.trim().split(';').next().unwrap_or("").to_string();
    if id.is_empty() {
        return Err(SlurmError::Submit {
            command,
            message: "no job id in the output".into(),
        });
    }
    Ok(id)
}

/// Submits the array, then the merge job depending on it (`afterok`); records both ids.
pub fn submit(job: &mut SlurmJob) -> Result<(), SlurmError> {
    let array = sbatch(&["--parsable", &job.array_script.display().to_string()])?;
    let dep = format!("--dependency=afterok:{array}");
    job.array_job_id = Some(array);
    save(job)?;
    let merge = sbatch(&["--parsable", &dep, &job.merge_script.display().to_string()])?;
    job.merge_job_id = Some(merge);
    save(job)
}

/// Progress of a job folder.
#[derive(Debug, Clone, PartialEq)]
pub struct SlurmProgress {
    pub job: SlurmJob,
    /// Per shard index: its run's status (None: not started) and completed units.
    pub shards: Vec<(Option<RunStatus>, usize)>,
    /// The merged run's status (None: not started).
    pub merged: Option<RunStatus>,
}

/// Reads the progress of the job folder `dir` (None if it is not one).
pub fn progress(dir: &Path) -> Option<SlurmProgress> {
    let text = std::fs::read_to_string(dir.join(JOB_FILE)).ok()?;
    let mut job: SlurmJob = serde_json::from_str(&text).ok()?;
    job.dir = dir.to_path_buf();
    let shards = (0..job.shards)
        .map(|i| {
            let run = std::fs::read_dir(dir.join("shards").join(i.to_string()))
                .ok()
                .and_then(|mut d| d.find_map(|e| e.ok().map(|e| e.path())));
            match run {
                Some(r) => (
                    store::open_manifest(&r).ok().map(|(_, s)| s),
                    completed_units(&r),
                ),
                None => (None, 0),
            }
        })
        .collect();
    let merged = store::open_manifest(&dir.join("merged"))
        .ok()
        .map(|(_, s)| s);
    Some(SlurmProgress {
        job,
        shards,
        merged,
    })
}

/// Job folders directly under `root`.
pub fn list_jobs(root: &Path) -> Vec<SlurmProgress> {
    let mut out: Vec<SlurmProgress> = std::fs::read_dir(root)
        .map(|d| {
            d.filter_map(Result::ok)
                .filter_map(|e| progress(&e.path()))
                .collect()
        })
        .unwrap_or_default();
    out.sort_by(|a, b| a.job.dir.cmp(&b.job.dir));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn job_scripts_run_every_shard_with_one_seed_and_merge_after_all() {
        let d = tempfile::tempdir().unwrap();
        let spec = SlurmSpec {
            script: PathBuf::from("/x/it's.rhai"),
            shards: 3,
            partition: Some("debug".into()),
            time: Some("00:10:00".into()),
            out: d.path().to_path_buf(),
            seed: 7,
            sets: vec!["n=5".into()],
            exe: PathBuf::from("/bin/nanompc"),
            workdir: PathBuf::from("/work"),
        };
        let job = write_job(&spec).unwrap();
        let array = std::fs::read_to_string(&job.array_script).unwrap();
        assert!(array.contains("#SBATCH --array=0-2\n"));
        assert!(array.contains("#SBATCH --partition=debug\n#SBATCH --time=00:10:00\n"));
        assert!(array.contains("--shard \"$i/3\""));
        assert!(array.contains("--seed 7 --set 'n=5'"));
        assert!(array.contains(r"'/x/it'\''s.rhai'"));
        let merge = std::fs::read_to_string(&job.merge_script).unwrap();
        assert!(merge.contains("merge '") && merge.contains("/shards'/*/*/"));
        let p = progress(&job.dir).unwrap();
        assert_eq!(p.shards, vec![(None, 0); 3]);
        assert_eq!(p.merged, None);
        assert_eq!(list_jobs(d.path()).len(), 1);
    }
}
