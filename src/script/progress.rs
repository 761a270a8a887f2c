//! Progress of units of work. On a terminal: an indicatif bar. In the run log, always: one line
//! per batch of units (`progress: 12/40 units (4 reused), 1.9 units/s, eta 15 s`), at most one a
//! second except a phase's last. Without a terminal (stdout redirected, a batch job) and
//! unless `--quiet`: the same line on stderr, at most every [`STDERR_INTERVAL`].
//!
//! A phase starts when a native function or the script announces how many units follow
//! (`sweep`, `trials`, `units_expected`); the rate counts units run in this phase, not units
//! reused from an earlier attempt, so the ETA of a resumed run is honest.

use indicatif::{ProgressBar, ProgressStyle};
use std::time::{Duration, Instant};

/// Least time between two progress lines on stderr.
pub const STDERR_INTERVAL: Duration = Duration::from_secs(5);
/// Least time between two progress lines in the run log (a phase's last line is always written).
pub const LOG_INTERVAL: Duration = Duration::from_secs(1);

pub struct Progress {
    bar: Option<ProgressBar>,
    stderr_lines: bool,
    total: Option<u64>,
    done: u64,
    reused: u64,
    phase_start: Instant,
    last_log: Option<(Instant, u64)>,
    last_stderr: Option<Instant>,
}

impl Progress {
    /// `bar`: draw an indicatif bar (a terminal is attached).
    pub fn new(bar: bool) -> Progress {
        let bar = bar.then(|| {
            let pb = ProgressBar::new_spinner();
            pb.set_style(
                ProgressStyle::with_template(
                    "{spinner} [{elapsed_precise}] {pos}/{len} units ({per_sec}, eta {eta}) {msg}",
                )
                .expect("valid template"),
            );
            pb
        });
        Progress {
            bar,
            stderr_lines: false,
            total: None,
            done: 0,
            reused: 0,
            phase_start: Instant::now(),
            last_log: None,
            last_stderr: None,
        }
    }

    /// Whether progress lines go to stderr too (no terminal, not quiet).
    pub fn set_stderr_lines(&mut self, on: bool) {
        self.stderr_lines = on;
    }

    /// Starts a phase of `n` units.
    pub fn set_expected(&mut self, n: u64) {
        self.total = Some(n);
        self.done = 0;
        self.reused = 0;
        self.phase_start = Instant::now();
        self.last_log = None;
        if let Some(pb) = &self.bar {
            pb.set_length(n);
            pb.set_position(0);
            pb.reset_eta();
        }
    }

    /// One unit finished (run now, or `reused` from an earlier attempt).
    pub fn unit_done(&mut self, key: &str, reused: bool) {
        self.done += 1;
        if reused {
            self.reused += 1;
        }
        if let Some(pb) = &self.bar {
            pb.inc(1);
            pb.set_message(key.to_string());
        }
    }

    /// The progress line: done/total, reused, rate of units run, ETA.
    pub fn line(&self) -> String {
        let ran = self.done - self.reused;
        let secs = self.phase_start.elapsed().as_secs_f64();
        let rate = (secs > 0.0 && ran > 0).then(|| ran as f64 / secs);
        let mut out = match self.total {
            Some(t) => format!("progress: {}/{t} units", self.done),
            None => format!("progress: {} units", self.done),
        };
        if self.reused > 0 {
            out.push_str(&format!(" ({} reused)", self.reused));
        }
        if let Some(r) = rate {
            out.push_str(&format!(", {} units/s", sig3(r)));
            if let Some(t) = self.total {
                let left = t.saturating_sub(self.done);
                out.push_str(&format!(", eta {}", fmt_eta(left as f64 / r)));
            }
        }
        out
    }

    /// A batch of units ended: writes the progress line to the run log (and stderr) when due.
    pub fn batch_done(&mut self) {
        let now = Instant::now();
        let last_of_phase = self.total == Some(self.done);
        let due = match self.last_log {
            None => true,
            Some((_, at_done)) if at_done == self.done => false,
            Some((t, _)) => last_of_phase || now - t >= LOG_INTERVAL,
        };
        if !due || self.done == 0 {
            return;
        }
        let line = self.line();
        tracing::info!(target: "progress", "{line}");
        self.last_log = Some((now, self.done));
        if self.stderr_lines && self.last_stderr.is_none_or(|t| now - t >= STDERR_INTERVAL) {
            self.last_stderr = Some(now);
            // A closed stderr must not end the run; the run log has the line.
            use std::io::Write;
            let _ = writeln!(std::io::stderr(), "{line}");
        }
    }

    /// Writes a line above the bar (or plainly when there is none). A closed stdout (`| head`)
    /// is ignored: the line is in the run log already.
    pub fn println(&self, line: &str) {
        match &self.bar {
            Some(pb) => pb.println(line),
            None => {
                use std::io::Write;
                let _ = writeln!(std::io::stdout(), "{line}");
            }
        }
    }

    pub fn finish(&self) {
        if let Some(pb) = &self.bar {
            pb.finish_and_clear();
        }
    }
}

/// Three significant digits.
fn sig3(x: f64) -> String {
    if x >= 100.0 {
        format!("{x:.0}")
    } else if x >= 10.0 {
        format!("{x:.1}")
    } else {
        format!("{x:.2}")
    }
}

fn fmt_eta(s: f64) -> String {
    if !s.is_finite() {
        "–".into()
    } else if s < 60.0 {
        format!("{s:.0} s")
    } else if s < 3600.0 {
        format!("{}m{:02}s", (s / 60.0) as u64, (s % 60.0) as u64)
    } else {
        format!(
            "{}h{:02}m",
            (s / 3600.0) as u64,
            ((s % 3600.0) / 60.0) as u64
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn line_counts_reused_units_apart_from_the_rate() {
        let mut p = Progress::new(false);
        p.set_expected(10);
        p.unit_done("a", true);
        p.unit_done("b", true);
        assert_eq!(p.line(), "progress: 2/10 units (2 reused)");
        std::thread::sleep(Duration::from_millis(20));
        p.unit_done("c", false);
        let l = p.line();
        assert!(l.starts_with("progress: 3/10 units (2 reused), "), "{l}");
        assert!(l.contains(" units/s, eta "), "{l}");
        assert_eq!(fmt_eta(75.0), "1m15s");
        assert_eq!(fmt_eta(7300.0), "2h01m");
        assert_eq!(sig3(2.345), "2.35");
    }
}
