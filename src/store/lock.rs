//! The run lock: an OS advisory lock (std `File::try_lock`, `flock` on Unix) on `<run>/.lock`,
//! held by the process that owns the run for the run's whole lifetime. The OS drops it when that
//! process ends, however it ends (kill -9 included), so "is the run live" is answered by "is the
//! lock held" — never by whether some process has the recorded pid (in a container every run is
//! pid 1). The file's content (host, boot id, pid, process start time) only says who holds it,
//! for messages.
//!
//! Invariants: at most one process owns a run at a time; only the holder unlinks the lock file
//! (when the run ends), and an acquirer checks after locking that the file it locked is still the
//! one at the path, so the lock of an unlinked file is never mistaken for the run's lock.
//! Readers probe with a shared lock that they drop at once; an acquirer retries for a short while
//! so that a probing reader is not mistaken for a live run.

use super::StoreError;
use serde::{Deserialize, Serialize};
use std::fs::{self, File, OpenOptions, TryLockError};
use std::io::{Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// File name of the lock inside a run folder.
pub const LOCK: &str = ".lock";

/// How often and how long an acquirer retries a lock held (maybe only by a probing reader).
const ATTEMPTS: usize = 25;
const RETRY: Duration = Duration::from_millis(20);

/// Who holds (or last held) a run's lock. For display only: liveness is the OS lock.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct LockHolder {
    pub host: String,
    /// Linux boot id (`/proc/sys/kernel/random/boot_id`): tells a pid of this boot from one
    /// of an earlier boot or another container host.
    #[serde(default)]
    pub boot_id: Option<String>,
    pub pid: u32,
    /// Start time of the process in clock ticks since boot (`/proc/self/stat` field 22).
    #[serde(default)]
    pub process_start_ticks: Option<u64>,
    /// When the lock was taken (UTC, RFC 3339).
    pub since: String,
}

impl std::fmt::Display for LockHolder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "process {} on host {}", self.pid, self.host)?;
        if let Some(b) = &self.boot_id {
            write!(f, " (boot {})", b.get(..8).unwrap_or(b))?;
        }
        write!(f, " since {}", self.since)
    }
}

impl LockHolder {
    fn this_process() -> LockHolder {
        LockHolder {
            host: super::run::host_name(),
            boot_id: fs::read_to_string("/proc/sys/kernel/random/boot_id")
                .ok()
                .map(|s| s.trim().to_string())
                .filter(|s| !s.is_empty()),
            pid: std::process::id(),
            process_start_ticks: process_start_ticks(),
            since: jiff::Timestamp::now().to_string(),
        }
    }
}

/// Field 22 (`starttime`) of `/proc/self/stat`; the fields after the parenthesized command
/// name start at field 3.
fn process_start_ticks() -> Option<u64> {
    let stat = fs::read_to_string("/proc/self/stat").ok()?;
    let after = &stat[stat.rfind(')')? + 1..];
    after.split_whitespace().nth(22 - 3)?.parse().ok()
}

/// Description of the holder recorded in a lock file (None when empty or unreadable).
pub fn read_holder(dir: &Path) -> Option<LockHolder> {
    let text = fs::read_to_string(dir.join(LOCK)).ok()?;
    serde_json::from_str(&text).ok()
}

/// The lock of a run, held until [`RunLock::release`] or drop (or the process's end).
#[derive(Debug)]
pub struct RunLock {
    file: File,
    path: PathBuf,
}

/// Whether the file open as `file` is the one now at `path` (it was not unlinked or replaced).
fn still_linked(file: &File, path: &Path) -> std::io::Result<bool> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        let (a, b) = match (file.metadata(), fs::metadata(path)) {
            (Ok(a), Ok(b)) => (a, b),
            (Err(e), _) => return Err(e),
            (_, Err(e)) if e.kind() == std::io::ErrorKind::NotFound => return Ok(false),
            (_, Err(e)) => return Err(e),
        };
        Ok(a.dev() == b.dev() && a.ino() == b.ino())
    }
    #[cfg(not(unix))]
    {
        let _ = (file, path);
        Ok(true)
    }
}

impl RunLock {
    /// Takes the lock of the run folder `dir`, or fails with [`StoreError::Live`] naming the
    /// holder when another process holds it.
    pub fn acquire(dir: &Path) -> Result<RunLock, StoreError> {
        let path = dir.join(LOCK);
        let io = |e| StoreError::io(&path, e);
        for attempt in 1..=ATTEMPTS {
            let file = OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(&path)
                .map_err(io)?;
            match file.try_lock() {
                Ok(()) => {
                    if !still_linked(&file, &path).map_err(io)? {
                        // The previous holder unlinked the file between our open and our lock.
                        continue;
                    }
                    let mut lock = RunLock { file, path };
                    lock.write_holder()?;
                    return Ok(lock);
                }
                Err(TryLockError::WouldBlock) if attempt < ATTEMPTS => std::thread::sleep(RETRY),
                Err(TryLockError::WouldBlock) => {
                    return Err(StoreError::Live {
                        path: dir.display().to_string(),
                        holder: read_holder(dir)
                            .map(|h| h.to_string())
                            .unwrap_or_else(|| "another process".into()),
                    })
                }
                Err(TryLockError::Error(e)) => return Err(io(e)),
            }
        }
        Err(StoreError::Live {
            path: dir.display().to_string(),
            holder: "another process (the lock file keeps being replaced)".into(),
        })
    }

    fn write_holder(&mut self) -> Result<(), StoreError> {
        let text = serde_json::to_string(&LockHolder::this_process()).expect("holder serializes");
        let io = |e| StoreError::io(&self.path, e);
        self.file.set_len(0).map_err(io)?;
        self.file.seek(SeekFrom::Start(0)).map_err(io)?;
        self.file.write_all(text.as_bytes()).map_err(io)?;
        self.file.sync_all().map_err(io)
    }

    /// Ends ownership: the lock file is unlinked while still locked, then the lock is dropped.
    pub fn release(self) {
        #[cfg(unix)]
        let _ = fs::remove_file(&self.path);
        drop(self.file);
    }
}

/// Whether some process holds the lock of run folder `dir` now. Takes a shared lock and drops
/// it at once (an acquirer retries past such a probe).
pub fn is_held(dir: &Path) -> bool {
    let Ok(file) = File::open(dir.join(LOCK)) else {
        return false;
    };
    match file.try_lock_shared() {
        Ok(()) => {
            let _ = file.unlock();
            false
        }
        Err(TryLockError::WouldBlock) => true,
        // A file system without locks: nobody can hold one.
        Err(TryLockError::Error(_)) => false,
    }
}

/// Waits (up to 5 s) until nobody holds the lock of `dir`. For tests: a child process that
/// another thread forks (to run `git`, say) shares this process's open files until it execs,
/// so an `flock` can outlive its `File` by that window; a dying process frees it the same way.
#[cfg(test)]
pub(crate) fn wait_released(dir: &Path) -> bool {
    for _ in 0..500 {
        if !is_held(dir) {
            return true;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_holder_at_a_time_and_released_on_drop() {
        let d = tempfile::tempdir().unwrap();
        assert!(!is_held(d.path()));
        let lock = RunLock::acquire(d.path()).unwrap();
        assert!(is_held(d.path()));
        let holder = read_holder(d.path()).unwrap();
        assert_eq!(holder.pid, std::process::id());
        if cfg!(target_os = "linux") {
            assert!(holder.boot_id.is_some() && holder.process_start_ticks.is_some());
        }
        // A second acquirer (another open file description, as another process would have)
        // is refused and told who holds the lock.
        let e = RunLock::acquire(d.path()).unwrap_err();
        assert!(
            matches!(&e, StoreError::Live { holder, .. } if holder.contains(&format!("process {}", std::process::id()))),
            "{e}"
        );
        // Dropping (as a dying process does) frees it; the stale file stays and is reused.
        drop(lock);
        assert!(wait_released(d.path()));
        let lock = RunLock::acquire(d.path()).unwrap();
        lock.release();
        assert!(!d.path().join(LOCK).exists());
        assert!(!is_held(d.path()));
    }

    #[test]
    fn a_recorded_pid_of_a_live_process_does_not_make_a_run_live() {
        // pid 1 exists in every container: only the OS lock counts.
        let d = tempfile::tempdir().unwrap();
        let stale = LockHolder {
            pid: 1,
            ..LockHolder::this_process()
        };
        fs::write(d.path().join(LOCK), serde_json::to_string(&stale).unwrap()).unwrap();
        assert!(!is_held(d.path()));
        let lock = RunLock::acquire(d.path()).unwrap();
        assert_eq!(read_holder(d.path()).unwrap().pid, std::process::id());
        lock.release();
    }

    #[test]
    fn concurrent_acquirers_get_exactly_one_lock() {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().to_path_buf();
        let barrier = std::sync::Arc::new(std::sync::Barrier::new(8));
        let handles: Vec<_> = (0..8)
            .map(|_| {
                let (dir, barrier) = (dir.clone(), barrier.clone());
                std::thread::spawn(move || {
                    barrier.wait();
                    // Hold a won lock long past the losers' retries.
                    RunLock::acquire(&dir).inspect(|_lock| {
                        std::thread::sleep(RETRY * (ATTEMPTS as u32 + 10));
                    })
                })
            })
            .collect();
        let results: Vec<_> = handles.into_iter().map(|h| h.join().unwrap()).collect();
        let won = results.iter().filter(|r| r.is_ok()).count();
        assert_eq!(won, 1, "{results:?}");
    }
}
