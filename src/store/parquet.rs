//! Parquet files on disk: atomic writes (temporary name, fsync, rename, fsync of the folder) with
//! zstd compression, full statistics and nanompc key-value metadata; reads back to polars frames,
//! including hive-partitioned folders (`steps/trial=3/part-0.parquet`).

use super::StoreError;
use polars::prelude::*;
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// Key-value metadata keys written into every table file.
pub mod keys {
    pub const RUN_ID: &str = "nanompc.run_id";
    pub const TABLE: &str = "nanompc.table";
    pub const KIND: &str = "nanompc.kind";
    pub const SCHEMA_VERSION: &str = "nanompc.schema_version";
    pub const UNITS: &str = "nanompc.units";
    pub const VERSION: &str = "nanompc.version";
}

/// Version of the table layout conventions (column naming, metadata keys).
pub const SCHEMA_VERSION: &str = "1";

/// Writes `df` to `path` atomically: the data goes to a hidden temporary file in the same
/// folder, is fsynced, then renamed over `path`; the folder is fsynced so the rename is durable.
/// A crash leaves either the old file, the new file, or a stray `.tmp` — never a half file under
/// the final name; an error removes the temporary. Returns the number of bytes written.
pub fn write_atomic(
    df: &mut DataFrame,
    path: &Path,
    metadata: &BTreeMap<String, String>,
) -> Result<u64, StoreError> {
    write_atomic_hashed(df, path, metadata).map(|(bytes, _)| bytes)
}

/// Like [`write_atomic`], also returning the lower-case hex SHA-256 of the bytes written (the
/// checksum of a unit's rows).
pub fn write_atomic_hashed(
    df: &mut DataFrame,
    path: &Path,
    metadata: &BTreeMap<String, String>,
) -> Result<(u64, String), StoreError> {
    let dir = parent_dir(path);
    fs::create_dir_all(dir).map_err(|e| StoreError::io(dir, e))?;
    let tmp = temp_name(path);
    let result = (|| {
        let file = File::create(&tmp).map_err(|e| StoreError::io(&tmp, e))?;
        let kv = KeyValueMetadata::from_static(
            metadata
                .iter()
                .map(|(k, v)| (k.clone(), v.clone()))
                .collect(),
        );
        let mut writer = HashingWriter {
            inner: BufWriter::new(file),
            hash: Sha256::new(),
            bytes: 0,
        };
        ParquetWriter::new(&mut writer)
            .with_compression(ParquetCompression::Zstd(None))
            .with_statistics(StatisticsOptions::full())
            .with_key_value_metadata(Some(kv))
            .finish(df)
            .map_err(parquet_err(path))?;
        let HashingWriter { inner, hash, bytes } = writer;
        let file = inner
            .into_inner()
            .map_err(|e| StoreError::io(&tmp, e.into_error()))?;
        file.sync_all().map_err(|e| StoreError::io(&tmp, e))?;
        fs::rename(&tmp, path).map_err(|e| StoreError::io(path, e))?;
        sync_dir(dir)?;
        Ok((bytes, hex(&hash.finalize())))
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

/// Passes bytes through to `inner` and hashes what was accepted.
struct HashingWriter<W> {
    inner: W,
    hash: Sha256,
    bytes: u64,
}

impl<W: Write> Write for HashingWriter<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.hash.update(&buf[..n]);
        self.bytes += n as u64;
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Writes bytes (JSON, text) atomically, like [`write_atomic`]: temporary name, fsync, rename,
/// fsync of the folder; an error removes the temporary.
pub fn write_bytes_atomic(path: &Path, bytes: &[u8]) -> Result<(), StoreError> {
    write_file_atomic(path, |file| file.write_all(bytes))
}

/// Writes a file atomically through `write`, which fills the open temporary (a hidden name in
/// the same folder that [`is_temporary`] recognizes): then fsync, rename over `path`, fsync of
/// the folder. On any error the temporary is removed and an older file at `path` stays.
pub fn write_file_atomic(
    path: &Path,
    write: impl FnOnce(&mut File) -> std::io::Result<()>,
) -> Result<(), StoreError> {
    let dir = parent_dir(path);
    fs::create_dir_all(dir).map_err(|e| StoreError::io(dir, e))?;
    let tmp = temp_name(path);
    let result = (|| {
        let mut file = File::create(&tmp).map_err(|e| StoreError::io(&tmp, e))?;
        write(&mut file)
            .and_then(|()| file.sync_all())
            .map_err(|e| StoreError::io(path, e))?;
        fs::rename(&tmp, path).map_err(|e| StoreError::io(path, e))?;
        sync_dir(dir)
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

/// The folder holding `path` (`.` for a bare file name).
fn parent_dir(path: &Path) -> &Path {
    path.parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."))
}

fn temp_name(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.{}.tmp", std::process::id()))
}

fn sync_dir(dir: &Path) -> Result<(), StoreError> {
    // Directory fsync makes the rename durable on POSIX file systems.
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|e| StoreError::io(dir, e))
}

/// Whether a file name is a leftover temporary of an interrupted write.
pub fn is_temporary(name: &str) -> bool {
    name.starts_with('.') && name.ends_with(".tmp")
}

fn parquet_err(path: &Path) -> impl Fn(PolarsError) -> StoreError + '_ {
    move |source| StoreError::Parquet {
        path: path.display().to_string(),
        source,
    }
}

fn reader(path: &Path) -> Result<ParquetReader<File>, StoreError> {
    let file = File::open(path).map_err(|e| StoreError::io(path, e))?;
    Ok(ParquetReader::new(file))
}

/// Reads one Parquet file into a frame.
pub fn read_file(path: &Path) -> Result<DataFrame, StoreError> {
    reader(path)?.finish().map_err(parquet_err(path))
}

/// The key-value metadata of one Parquet file.
pub fn read_metadata(path: &Path) -> Result<BTreeMap<String, String>, StoreError> {
    let mut reader = reader(path)?;
    let md = reader.get_metadata().map_err(parquet_err(path))?;
    Ok(md
        .key_value_metadata()
        .iter()
        .flatten()
        .filter_map(|kv| kv.value.clone().map(|v| (kv.key.clone(), v)))
        .collect())
}

/// Number of rows of one Parquet file (from its footer, without reading data).
pub fn count_rows(path: &Path) -> Result<usize, StoreError> {
    reader(path)?.num_rows().map_err(parquet_err(path))
}

/// Lazily scans a table: a single `.parquet` file, or a hive-partitioned folder whose
/// partition columns (`trial=3`) are restored from the paths.
pub fn scan(path: &Path) -> Result<LazyFrame, StoreError> {
    let wrap = parquet_err(path);
    if path.is_dir() {
        let glob = format!("{}/**/*.parquet", path.display());
        let args = ScanArgsParquet {
            hive_options: HiveOptions::new_enabled(),
            glob: true,
            ..Default::default()
        };
        LazyFrame::scan_parquet(PlRefPath::new(glob.as_str()), args).map_err(wrap)
    } else {
        LazyFrame::scan_parquet(
            PlRefPath::new(path.to_string_lossy().as_ref()),
            ScanArgsParquet::default(),
        )
        .map_err(wrap)
    }
}

/// Reads a table (file or partitioned folder) whole.
pub fn read_table(path: &Path) -> Result<DataFrame, StoreError> {
    if path.is_dir() {
        scan(path)?.collect().map_err(parquet_err(path))
    } else {
        read_file(path)
    }
}

/// All Parquet files of a table (one file, or every part under a partitioned folder), sorted.
pub fn table_files(path: &Path) -> Result<Vec<PathBuf>, StoreError> {
    if !path.is_dir() {
        return Ok(vec![path.to_path_buf()]);
    }
    let mut out = Vec::new();
    let mut stack = vec![path.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in fs::read_dir(&dir).map_err(|e| StoreError::io(&dir, e))? {
            let entry = entry.map_err(|e| StoreError::io(&dir, e))?;
            let p = entry.path();
            let name = entry.file_name().to_string_lossy().into_owned();
            if p.is_dir() {
                stack.push(p);
            } else if name.ends_with(".parquet") && !is_temporary(&name) {
                out.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atomic_write_round_trip_with_metadata() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.parquet");
        let mut df = df!("t_s" => [0.0, 1.0], "axis" => ["x", "y"]).unwrap();
        let md = BTreeMap::from([(keys::TABLE.to_string(), "t".to_string())]);
        write_atomic(&mut df, &path, &md).unwrap();
        assert_eq!(read_file(&path).unwrap(), df);
        assert_eq!(read_metadata(&path).unwrap()[keys::TABLE], "t");
        assert_eq!(count_rows(&path).unwrap(), 2);
        let names: Vec<_> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, vec!["t.parquet"], "no temporary left behind");
    }

    #[test]
    fn a_failed_write_keeps_the_old_file_and_removes_the_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("maps.json");
        write_bytes_atomic(&path, b"old").unwrap();
        let e = write_file_atomic(&path, |f| {
            f.write_all(b"half")?;
            Err(std::io::Error::from_raw_os_error(28)) // ENOSPC midway
        })
        .unwrap_err();
        assert!(
            e.to_string().starts_with(&path.display().to_string()),
            "{e}"
        );
        assert_eq!(fs::read(&path).unwrap(), b"old");
        let names: Vec<_> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, vec!["maps.json"], "no temporary left behind");
        assert_eq!(parent_dir(Path::new("maps.json")), Path::new("."));
    }
}
