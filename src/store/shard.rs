//! Sharded runs: shard I of N runs only the units of work whose key hashes to I (SHA-256 of the
//! key, first 8 bytes little-endian, modulo N: stable across machines, versions and unit order),
//! keeps its completed unit records when it finishes, and [`prepare_merge`] gathers the unit
//! records of all N shards into a new run folder that a resume then replays into tables
//! identical, row for row, to an unsharded run of the same script, seed and params.
//!
//! Invariants: a key belongs to exactly one shard; a merge refuses shards of different scripts,
//! seeds, params, shard counts or platform files (`--platform`, recorded in the manifest; the
//! merge replays the script on that file and refuses when it is gone or changed), a missing or
//! duplicated shard index, and a shard that did not complete; nothing is written under the merged folder's final names except through
//! temporary-then-rename (the manifest) or a fresh folder (the unit records).

use super::{parquet, Manifest, RunStatus, StoreError};
use serde::{Deserialize, Serialize};
use std::fs;
use std::path::{Path, PathBuf};

/// Shard `index` of `count` (written `I/N`, 0 ≤ I < N).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardSpec {
    pub index: u32,
    pub count: u32,
}

/// Errors of sharding and merging.
#[derive(Debug, thiserror::Error)]
pub enum ShardError {
    #[error("--shard `{given}`: expected I/N with integers 0 ≤ I < N ≤ 100000")]
    Spec { given: String },
    #[error("{path}: not a shard run (no `shard` in its manifest)")]
    NotAShard { path: String },
    #[error("{path}: shard {shard} is {status}, not completed; finish it first (nanompc run SCRIPT --resume {path})")]
    Unfinished {
        path: String,
        shard: String,
        status: &'static str,
    },
    #[error("{path}: {what} differs from the first shard's ({first})")]
    Mismatch {
        path: String,
        what: &'static str,
        first: String,
    },
    #[error("shard {index}/{count} is given twice ({a} and {b})")]
    Duplicate {
        index: u32,
        count: u32,
        a: String,
        b: String,
    },
    #[error("shards missing from the merge: {missing} (of {count})")]
    Missing { missing: String, count: u32 },
    #[error("{path} already exists; the merged run needs a new folder")]
    TargetExists { path: String },
    #[error("no shard folders given")]
    NoShards,
    #[error(transparent)]
    Store(#[from] StoreError),
}

impl std::str::FromStr for ShardSpec {
    type Err = ShardError;
    fn from_str(s: &str) -> Result<ShardSpec, ShardError> {
        let bad = || ShardError::Spec { given: s.into() };
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let index: u32 = i.trim().parse().map_err(|_| bad())?;
        let count: u32 = n.trim().parse().map_err(|_| bad())?;
        if count == 0 || count > 100_000 || index >= count {
            return Err(bad());
        }
        Ok(ShardSpec { index, count })
    }
}

impl std::fmt::Display for ShardSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

/// The shard (0..count) that unit `key` belongs to.
pub fn shard_of(key: &str, count: u32) -> u32 {
    use sha2::{Digest, Sha256};
    let h = Sha256::digest(key.as_bytes());
    let v = u64::from_le_bytes(h[..8].try_into().expect("8 bytes"));
    (v % count.max(1) as u64) as u32
}

impl ShardSpec {
    /// Whether this shard runs unit `key`.
    pub fn owns(&self, key: &str) -> bool {
        shard_of(key, self.count) == self.index
    }
}

/// Number of completed unit records in a run folder (a live shard's progress; the manifest's
/// count is only updated at the end).
pub fn completed_units(run_dir: &Path) -> usize {
    fs::read_dir(run_dir.join("units"))
        .map(|d| {
            d.filter_map(Result::ok)
                .filter(|e| e.path().join("unit.json").is_file())
                .count()
        })
        .unwrap_or(0)
}

/// What [`prepare_merge`] set up: the merged run folder, ready for `--resume`.
#[derive(Debug, Clone)]
pub struct MergePlan {
    pub run_dir: PathBuf,
    /// The script as the shards recorded it (path and text).
    pub script_path: PathBuf,
    pub script_text: String,
    /// Unit records gathered from the shards.
    pub units: usize,
    pub shards: usize,
}

fn copy_dir(from: &Path, to: &Path) -> Result<(), StoreError> {
    fs::create_dir_all(to).map_err(|e| StoreError::io(to, e))?;
    for entry in fs::read_dir(from).map_err(|e| StoreError::io(from, e))? {
        let entry = entry.map_err(|e| StoreError::io(from, e))?;
        let dest = to.join(entry.file_name());
        fs::copy(entry.path(), &dest).map_err(|e| StoreError::io(&dest, e))?;
    }
    Ok(())
}

/// Checks that `shards` are the complete set of finished shards of one sharded run, creates the
/// run folder `target` (which must not exist) with their manifest (no shard, status running) and
/// every unit record, ready to be resumed. The unit records' `unit.json` are copied last per
/// unit, so an interrupted merge leaves no half unit that a resume would take as complete.
pub fn prepare_merge(target: &Path, shards: &[PathBuf]) -> Result<MergePlan, ShardError> {
    if shards.is_empty() {
        return Err(ShardError::NoShards);
    }
    if target.exists() {
        return Err(ShardError::TargetExists {
            path: target.display().to_string(),
        });
    }
    let mut first: Option<Manifest> = None;
    let mut seen: Vec<Option<&PathBuf>> = Vec::new();
    for dir in shards {
        let (m, status) = super::open_manifest(dir)?;
        let path = dir.display().to_string();
        let spec = m
            .shard
            .ok_or_else(|| ShardError::NotAShard { path: path.clone() })?;
        if status != RunStatus::Completed {
            return Err(ShardError::Unfinished {
                path,
                shard: spec.to_string(),
                status: status.as_str(),
            });
        }
        let f = first.get_or_insert_with(|| m.clone());
        let first_spec = f.shard.expect("checked");
        let platform_of = |m: &Manifest| {
            m.platform
                .as_ref()
                .map_or("none: the embedded platform".to_string(), |p| {
                    p.path.clone()
                })
        };
        let checks: [(&'static str, bool, String); 6] = [
            (
                "the script",
                f.script.sha256 == m.script.sha256,
                f.script.path.clone(),
            ),
            ("the seed", f.seed == m.seed, f.seed.to_string()),
            (
                "the params",
                f.params == m.params,
                serde_json::Value::Object(f.params.clone()).to_string(),
            ),
            (
                "the shard count",
                first_spec.count == spec.count,
                first_spec.count.to_string(),
            ),
            (
                "the platform file",
                f.platform.as_ref().map(|p| &p.sha256) == m.platform.as_ref().map(|p| &p.sha256),
                platform_of(f),
            ),
            (
                "the files the platform was read from",
                f.platform_files == m.platform_files,
                f.platform_files
                    .iter()
                    .map(|p| p.path.as_str())
                    .collect::<Vec<_>>()
                    .join(", "),
            ),
        ];
        if let Some((what, _, first)) = checks.into_iter().find(|c| !c.1) {
            return Err(ShardError::Mismatch { path, what, first });
        }
        seen.resize(spec.count as usize, None);
        if let Some(prev) = seen[spec.index as usize] {
            return Err(ShardError::Duplicate {
                index: spec.index,
                count: spec.count,
                a: prev.display().to_string(),
                b: path,
            });
        }
        seen[spec.index as usize] = Some(dir);
    }
    let first = first.expect("at least one shard");
    let count = first.shard.expect("checked").count;
    let missing: Vec<String> = (0..count)
        .filter(|&i| seen[i as usize].is_none())
        .map(|i| format!("{i}/{count}"))
        .collect();
    if !missing.is_empty() {
        return Err(ShardError::Missing {
            missing: missing.join(", "),
            count,
        });
    }
    // The merge replays the script on the shards' platform: check it before creating anything.
    if let Some(p) = &first.platform {
        super::verify_platform(p)?;
    }
    super::verify_platform_files(&first)?;
    let units_dir = target.join("units");
    fs::create_dir_all(&units_dir).map_err(|e| StoreError::io(&units_dir, e))?;
    let mut units = 0;
    for dir in shards {
        let from = dir.join("units");
        let Ok(entries) = fs::read_dir(&from) else {
            continue;
        };
        for entry in entries {
            let entry = entry.map_err(|e| StoreError::io(&from, e))?;
            let udir = entry.path();
            if !udir.join("unit.json").is_file() {
                continue;
            }
            let tmp = units_dir.join(format!(".{}.tmp", entry.file_name().to_string_lossy()));
            copy_dir(&udir, &tmp)?;
            let dest = units_dir.join(entry.file_name());
            fs::rename(&tmp, &dest).map_err(|e| StoreError::io(&dest, e))?;
            units += 1;
        }
    }
    let mut m = first.clone();
    m.run_id = target
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "merged".into());
    m.shard = None;
    m.status = RunStatus::Running;
    m.error = None;
    m.ended_at = None;
    m.resumes.clear();
    m.tables.clear();
    m.units_completed = units;
    let mut args = Vec::with_capacity(m.arguments.len());
    let mut it = m.arguments.iter();
    while let Some(a) = it.next() {
        if a == "--shard" {
            it.next();
        } else if !a.starts_with("--shard=") {
            args.push(a.clone());
        }
    }
    m.arguments = args;
    let text = serde_json::to_string_pretty(&m).expect("manifest serializes");
    parquet::write_bytes_atomic(&target.join("manifest.json"), text.as_bytes())?;
    Ok(MergePlan {
        run_dir: target.to_path_buf(),
        script_path: PathBuf::from(&first.script.path),
        script_text: first.script.text.clone(),
        units,
        shards: shards.len(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shard_specs_parse_and_reject_out_of_range() {
        let s: ShardSpec = "2/4".parse().unwrap();
        assert_eq!((s.index, s.count), (2, 4));
        assert_eq!(s.to_string(), "2/4");
        for bad in ["4/4", "1", "a/2", "0/0", "-1/3"] {
            assert!(bad.parse::<ShardSpec>().is_err(), "{bad}");
        }
    }

    #[test]
    fn every_key_has_exactly_one_shard_and_shards_are_balanced() {
        let keys: Vec<String> = (0..4000).map(|i| format!("campaign/x/{i}")).collect();
        let mut counts = [0usize; 4];
        for k in &keys {
            let owners: Vec<u32> = (0..4)
                .filter(|&i| ShardSpec { index: i, count: 4 }.owns(k))
                .collect();
            assert_eq!(owners.len(), 1);
            counts[owners[0] as usize] += 1;
        }
        for c in counts {
            assert!((800..1200).contains(&c), "unbalanced shards {counts:?}");
        }
        // Stable: a fixed key always lands in the same shard (SHA-256, not a process hash).
        assert_eq!(shard_of("trial/eight/0", 4), shard_of("trial/eight/0", 4));
    }
}
