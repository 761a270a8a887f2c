//! The JSON velocity-map file: maps (scaled-variable coefficients, domain, dead zone), a fit
//! summary per map, the fit settings and provenance (source sweep run id, file and SHA-256,
//! creation date in UTC, nanompc version). Saved atomically; loading validates everything.

use super::error::MapFileError;
use super::fit::{CvCandidate, FitOutcome, FitReport, FitSettings, Selection};
use super::poly::{Domain, VelocityMap};
use super::set::MapSet;
use crate::axis::{Axis, Direction};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::io::Read;
use std::path::{Path, PathBuf};

/// Value of the `format` field.
pub const MAP_FORMAT: &str = "nanompc-velocity-map";
/// Version of the file layout written and read by this crate.
pub const MAP_FORMAT_VERSION: u32 = 1;

/// Where the maps came from.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Provenance {
    /// Run id of the sweep that produced the rows.
    pub sweep_run_id: Option<String>,
    /// Path of the sweep table, never a machine's absolute path: relative to its run folder
    /// when it is a table of a run (`sweep.parquet`; the run id names the run), else relative to
    /// the repository holding it, else its file name (see [`portable_path`]).
    pub sweep_file: Option<String>,
    /// Lower-case hex SHA-256 of the sweep table file.
    pub sweep_sha256: Option<String>,
    /// Free text (e.g. "hand-written test map").
    pub note: Option<String>,
}

impl Provenance {
    /// Provenance of a fit from a sweep file: its portable path, SHA-256 and the run id.
    pub fn from_sweep_file(
        path: impl AsRef<Path>,
        sweep_run_id: Option<String>,
    ) -> Result<Provenance, MapFileError> {
        let path = path.as_ref();
        Ok(Provenance {
            sweep_run_id,
            sweep_file: Some(portable_path(path)),
            sweep_sha256: Some(sha256_file(path)?),
            note: None,
        })
    }
}

/// How a file is named in provenance so that the name means the same on every machine: the
/// path relative to the nearest folder above it that is a run folder (holds `manifest.json`)
/// or a repository root (holds `.git`), with `/` separators; the bare file name when there is
/// neither. Never an absolute path.
pub fn portable_path(path: &Path) -> String {
    let abs = std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf());
    let abs = abs.canonicalize().unwrap_or(abs);
    let join = |rel: &Path| {
        rel.components()
            .map(|c| c.as_os_str().to_string_lossy().into_owned())
            .collect::<Vec<_>>()
            .join("/")
    };
    for base in abs.ancestors().skip(1) {
        if base.join("manifest.json").is_file() || base.join(".git").exists() {
            if let Ok(rel) = abs.strip_prefix(base) {
                return join(rel);
            }
        }
    }
    abs.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// Fit statistics of one map kept in the file (the residual table is not).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FitSummary {
    pub selection: Selection,
    pub n_points: usize,
    pub n_dead_zone_rows: usize,
    pub rmse_um_s: f64,
    pub r2: f64,
    pub max_abs_residual_um_s: f64,
    pub cv: Vec<CvCandidate>,
}

impl From<&FitReport> for FitSummary {
    fn from(r: &FitReport) -> Self {
        FitSummary {
            selection: r.selection,
            n_points: r.n_points,
            n_dead_zone_rows: r.n_dead_zone_rows,
            rmse_um_s: r.rmse_um_s,
            r2: r.r2,
            max_abs_residual_um_s: r.max_abs_residual_um_s,
            cv: r.cv.clone(),
        }
    }
}

/// One map in the file. `coefficients[i][j]` multiplies u^i w^j with u, w scaled to [−1, 1]
/// over `domain` (see `docs/velocity_map.md`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MapRecord {
    pub axis: Axis,
    pub direction: Direction,
    pub deg_a: usize,
    pub deg_f: usize,
    pub domain: Domain,
    pub dead_zone_v: f64,
    pub coefficients: Vec<Vec<f64>>,
    pub fit: Option<FitSummary>,
}

impl MapRecord {
    fn of(map: &VelocityMap, fit: Option<FitSummary>) -> MapRecord {
        let (deg_a, deg_f) = map.degree();
        MapRecord {
            axis: map.axis(),
            direction: map.direction(),
            deg_a,
            deg_f,
            domain: *map.domain(),
            dead_zone_v: map.dead_zone_v(),
            coefficients: map.coefficients(),
            fit,
        }
    }
}

/// Contents of a map file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MapFile {
    /// Always [`MAP_FORMAT`].
    pub format: String,
    pub format_version: u32,
    /// Version of nanompc that wrote the file.
    pub nanompc_version: String,
    /// Creation time, RFC 3339 in UTC (e.g. `2026-12-13T07:30:00Z`).
    pub created_utc: String,
    pub provenance: Provenance,
    /// Settings of the fit (None for maps not produced by a fit).
    pub fit_settings: Option<FitSettings>,
    pub maps: Vec<MapRecord>,
}

impl MapFile {
    /// A file for the maps and reports of a fit, created now.
    pub fn from_fit(outcome: &FitOutcome, provenance: Provenance) -> MapFile {
        let maps = outcome
            .maps
            .iter()
            .map(|m| {
                let fit = outcome
                    .reports
                    .iter()
                    .find(|r| r.axis == m.axis() && r.direction == m.direction())
                    .map(FitSummary::from);
                MapRecord::of(m, fit)
            })
            .collect();
        MapFile::with_maps(maps, provenance, Some(outcome.settings))
    }

    /// A file for maps without fit information, created now.
    pub fn from_maps(maps: &MapSet, provenance: Provenance) -> MapFile {
        let maps = maps.iter().map(|m| MapRecord::of(m, None)).collect();
        MapFile::with_maps(maps, provenance, None)
    }

    fn with_maps(
        maps: Vec<MapRecord>,
        provenance: Provenance,
        fit_settings: Option<FitSettings>,
    ) -> MapFile {
        MapFile {
            format: MAP_FORMAT.to_string(),
            format_version: MAP_FORMAT_VERSION,
            nanompc_version: env!("CARGO_PKG_VERSION").to_string(),
            created_utc: jiff::Timestamp::now().to_string(),
            provenance,
            fit_settings,
            maps,
        }
    }

    /// Replaces the creation time (for reproducible files).
    pub fn with_created_utc(mut self, created: jiff::Timestamp) -> MapFile {
        self.created_utc = created.to_string();
        self
    }

    /// Equality ignoring `created_utc` and `nanompc_version` (for regenerate-and-compare).
    pub fn same_content_as(&self, other: &MapFile) -> bool {
        self.format == other.format
            && self.format_version == other.format_version
            && self.provenance == other.provenance
            && self.fit_settings == other.fit_settings
            && self.maps == other.maps
    }

    /// Builds the maps, validating every record.
    pub fn map_set(&self) -> Result<MapSet, MapFileError> {
        self.validate().map_err(|reason| MapFileError::Invalid {
            path: PathBuf::from("<in memory>"),
            reason,
        })
    }

    fn validate(&self) -> Result<MapSet, String> {
        if self.format != MAP_FORMAT {
            return Err(format!(
                "`format` is \"{}\", expected \"{MAP_FORMAT}\"",
                self.format
            ));
        }
        if self.format_version != MAP_FORMAT_VERSION {
            return Err(format!(
                "unsupported `format_version` {} (this nanompc reads {MAP_FORMAT_VERSION})",
                self.format_version
            ));
        }
        self.created_utc.parse::<jiff::Timestamp>().map_err(|e| {
            format!(
                "`created_utc` \"{}\" is not an RFC 3339 time: {e}",
                self.created_utc
            )
        })?;
        if let Some(s) = &self.fit_settings {
            s.validate().map_err(|e| format!("`fit_settings`: {e}"))?;
        }
        let mut set = MapSet::new();
        for (k, r) in self.maps.iter().enumerate() {
            let rows = r.coefficients.len();
            let cols = r.coefficients.first().map_or(0, Vec::len);
            if rows != r.deg_a + 1 || r.coefficients.iter().any(|c| c.len() != r.deg_f + 1) {
                return Err(format!(
                    "maps[{k}] ({}/{}): coefficients are {rows} × {cols}, degree ({}, {}) needs \
                     {} × {}",
                    r.axis,
                    r.direction,
                    r.deg_a,
                    r.deg_f,
                    r.deg_a + 1,
                    r.deg_f + 1
                ));
            }
            let map = VelocityMap::new(
                r.axis,
                r.direction,
                &r.coefficients,
                r.domain,
                r.dead_zone_v,
            )
            .map_err(|e| format!("maps[{k}] ({}/{}): {e}", r.axis, r.direction))?;
            if set.insert(map).is_some() {
                return Err(format!(
                    "maps[{k}]: a second map for {}/{}",
                    r.axis, r.direction
                ));
            }
        }
        Ok(set)
    }

    /// Pretty-printed JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("map file fields serialize to JSON")
    }

    /// Parses and validates JSON; `origin` names the source in errors.
    pub fn from_json(text: &str, origin: impl AsRef<Path>) -> Result<MapFile, MapFileError> {
        let path = origin.as_ref().to_path_buf();
        let file: MapFile = serde_json::from_str(text).map_err(|source| MapFileError::Json {
            path: path.clone(),
            source,
        })?;
        file.validate()
            .map_err(|reason| MapFileError::Invalid { path, reason })?;
        Ok(file)
    }

    /// Writes the file atomically: a temporary name in the same folder, fsync, rename, fsync of
    /// the folder; on an error the temporary is removed and the old file (if any) stays.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), MapFileError> {
        let path = path.as_ref();
        let text = self.to_json() + "\n";
        crate::store::parquet::write_bytes_atomic(path, text.as_bytes()).map_err(|e| match e {
            crate::store::StoreError::Io { source, .. } => MapFileError::Io {
                action: "write",
                path: path.to_path_buf(),
                source,
            },
            other => MapFileError::Io {
                action: "write",
                path: path.to_path_buf(),
                source: std::io::Error::other(other.to_string()),
            },
        })
    }

    /// Reads and validates a map file.
    pub fn load(path: impl AsRef<Path>) -> Result<MapFile, MapFileError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| MapFileError::Io {
            action: "read",
            path: path.to_path_buf(),
            source,
        })?;
        MapFile::from_json(&text, path)
    }
}

/// Lower-case hex SHA-256 of a byte string.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex(&Sha256::digest(bytes))
}

/// Lower-case hex SHA-256 of a file's contents (streamed).
pub fn sha256_file(path: impl AsRef<Path>) -> Result<String, MapFileError> {
    let path = path.as_ref();
    let io = |source| MapFileError::Io {
        action: "hash",
        path: path.to_path_buf(),
        source,
    };
    let mut f = std::fs::File::open(path).map_err(io)?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = f.read(&mut buf).map_err(io)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(hex(&h.finalize()))
}

fn hex(bytes: &[u8]) -> String {
    use std::fmt::Write;
    let mut s = String::with_capacity(bytes.len() * 2);
    for b in bytes {
        let _ = write!(s, "{b:02x}");
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn provenance_paths_are_relative_to_the_run_or_the_repository() {
        let d = tempfile::tempdir().unwrap();
        let run = d.path().join("repo/data/runs/r1");
        std::fs::create_dir_all(run.join("sweep")).unwrap();
        std::fs::create_dir_all(d.path().join("repo/.git")).unwrap();
        std::fs::write(run.join("manifest.json"), "{}").unwrap();
        for f in ["sweep.parquet", "sweep/part.parquet"] {
            std::fs::write(run.join(f), b"x").unwrap();
        }
        assert_eq!(portable_path(&run.join("sweep.parquet")), "sweep.parquet");
        assert_eq!(
            portable_path(&run.join("sweep/part.parquet")),
            "sweep/part.parquet"
        );
        let other = d.path().join("repo/characterization/s.parquet");
        std::fs::create_dir_all(other.parent().unwrap()).unwrap();
        std::fs::write(&other, b"x").unwrap();
        assert_eq!(portable_path(&other), "characterization/s.parquet");
        // Neither a run nor a repository around it: only the file name.
        let lone = tempfile::tempdir().unwrap();
        let p = lone.path().join("s.parquet");
        std::fs::write(&p, b"x").unwrap();
        let name = portable_path(&p);
        assert!(
            !Path::new(&name).is_absolute() && name.ends_with("s.parquet"),
            "{name}"
        );
        let prov = Provenance::from_sweep_file(run.join("sweep.parquet"), None).unwrap();
        assert_eq!(prov.sweep_file.as_deref(), Some("sweep.parquet"));
    }

    #[test]
    fn the_shipped_map_names_no_absolute_path() {
        let text = include_str!("../../characterization/maps/isir-robotex-sim.json");
        let file = MapFile::from_json(text, "isir-robotex-sim.json").unwrap();
        let sweep = file
            .provenance
            .sweep_file
            .expect("the shipped map names its sweep");
        assert!(!Path::new(&sweep).is_absolute(), "{sweep}");
        assert!(!sweep.contains("/tmp"), "{sweep}");
    }

    #[test]
    fn a_failed_save_keeps_the_old_file_and_leaves_no_temporary() {
        let d = tempfile::tempdir().unwrap();
        let file = MapFile::from_json(
            include_str!("../../characterization/maps/isir-robotex-sim.json"),
            "m.json",
        )
        .unwrap();
        // The target is a non-empty folder: the final rename fails after the temporary exists.
        let target = d.path().join("maps.json");
        std::fs::create_dir(&target).unwrap();
        std::fs::write(target.join("keep"), b"x").unwrap();
        let e = file.save(&target).unwrap_err();
        assert!(e.to_string().contains("maps.json"), "{e}");
        let names: Vec<_> = std::fs::read_dir(d.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, vec!["maps.json"], "no temporary left");
        let ok = d.path().join("ok.json");
        file.save(&ok).unwrap();
        assert!(MapFile::load(&ok).unwrap().same_content_as(&file));
        // A full disk while writing: the temporary (a hidden name that run cleanup knows) is
        // removed and the old file is untouched. /dev/full fails every write with ENOSPC.
        #[cfg(target_os = "linux")]
        if Path::new("/dev/full").exists() {
            let tmp = d
                .path()
                .join(format!(".ok.json.{}.tmp", std::process::id()));
            assert!(crate::store::parquet::is_temporary(
                &tmp.file_name().unwrap().to_string_lossy()
            ));
            std::os::unix::fs::symlink("/dev/full", &tmp).unwrap();
            let e = file.save(&ok).unwrap_err();
            assert!(e.to_string().contains("os error 28"), "{e}");
            assert!(
                std::fs::symlink_metadata(&tmp).is_err(),
                "temporary left behind"
            );
            assert!(MapFile::load(&ok).unwrap().same_content_as(&file));
        }
    }

    #[test]
    fn sha256_of_known_string() {
        assert_eq!(
            sha256_hex(b"abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }

    #[test]
    fn validation_rejects_inconsistent_records() {
        let map = VelocityMap::new(
            Axis::X,
            Direction::Forward,
            &[vec![1.0, 2.0], vec![3.0, 4.0]],
            Domain::new(35.0, 90.0, 1.0, 20.0).unwrap(),
            35.0,
        )
        .unwrap();
        let mut set = MapSet::new();
        set.insert(map);
        let file = MapFile::from_maps(&set, Provenance::default());
        assert_eq!(file.map_set().unwrap(), set);
        let mut bad = file.clone();
        bad.maps[0].deg_f = 2;
        let e = bad.map_set().unwrap_err().to_string();
        assert!(
            e.contains("coefficients are 2 × 2, degree (1, 2) needs 2 × 3"),
            "{e}"
        );
        let mut bad = file.clone();
        bad.maps.push(bad.maps[0].clone());
        assert!(bad
            .map_set()
            .unwrap_err()
            .to_string()
            .contains("second map for x/forward"));
        let mut bad = file.clone();
        bad.format_version = 9;
        assert!(bad
            .map_set()
            .unwrap_err()
            .to_string()
            .contains("format_version` 9"));
        let mut bad = file.clone();
        bad.created_utc = "yesterday".into();
        assert!(bad
            .map_set()
            .unwrap_err()
            .to_string()
            .contains("created_utc"));
        let mut bad = file;
        bad.maps[0].domain.amplitude_max_v = 10.0;
        assert!(bad
            .map_set()
            .unwrap_err()
            .to_string()
            .contains("amplitude_max_v = 10"));
    }
}
