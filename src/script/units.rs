//! The one runner of units of work in a session (trials, sweep points, and whatever else runs
//! as keyed units): reuse completed units (resume), run the pending ones, commit each unit's rows
//! and result in key order.
//!
//! Two ways to run, chosen by the devices:
//! - [`Work::PerUnitCopies`] — devices that can be cloned (simulations): every unit builds its
//!   own copy seeded by its key, so units run in parallel batches (rayon) and tables equal a
//!   sequential run's row for row.
//! - [`Work::OnRunDevices`] — a physical device opened once for the run: units run one after
//!   another on it, each starting where the device is (re-centring is the script's business).
//!
//! Invariants: units are committed in the order of `keys`; a unit whose commit fails is rolled
//! back (none of its rows stay); an interrupt (Ctrl-C, stop request)
//! is seen before every unit (sequential) or batch (parallel), and long native work inside a
//! unit polls the same flag; an error leaves the units before it committed.

use super::args::{self, fail, lib_err, RhaiResult};
use super::session::SessionRef;
use rayon::prelude::*;

/// How the pending units are executed; `O` is one unit's output.
pub enum Work<'a, O> {
    /// Independent per-unit device copies: `run(i)` may run on any thread.
    PerUnitCopies(&'a (dyn Fn(usize) -> Result<O, String> + Sync)),
    /// The run's devices, used by one unit at a time, in key order.
    OnRunDevices(&'a mut dyn FnMut(usize) -> Result<O, String>),
}

/// Runs units `keys` (index `i` is unit `keys[i]`). A completed unit of an earlier attempt is
/// not run: `reused(i, result)` gets its stored result. A new unit's output goes to
/// `commit(i, output)` between `begin_unit` and `commit_unit`; it appends the unit's rows and
/// returns the unit's result (stored for resume) and, for a unit that ended the run's work (an
/// aborted trial: device error, lost frames, stop request), the error raised after the unit was
/// committed (its tables are kept).
pub fn run_units<O: Send>(
    session: &SessionRef,
    func: &str,
    keys: &[String],
    work: Work<'_, O>,
    reused: &mut dyn FnMut(usize, serde_json::Value),
    commit: &mut dyn FnMut(usize, O) -> RhaiResult<(serde_json::Value, Option<String>)>,
) -> RhaiResult<()> {
    run_units_prepared(session, func, keys, &mut |_| Ok(()), work, reused, commit)
}

/// [`run_units`] with `prepare(pending)` called once on the calling (script) thread after the
/// reuse pass, with the indices of the units that will run — e.g. to draw their options from
/// script closures, which cannot run on worker threads.
pub fn run_units_prepared<O: Send>(
    session: &SessionRef,
    func: &str,
    keys: &[String],
    prepare: &mut dyn FnMut(&[usize]) -> RhaiResult<()>,
    work: Work<'_, O>,
    reused: &mut dyn FnMut(usize, serde_json::Value),
    commit: &mut dyn FnMut(usize, O) -> RhaiResult<(serde_json::Value, Option<String>)>,
) -> RhaiResult<()> {
    let mut pending = Vec::new();
    for (i, key) in keys.iter().enumerate() {
        match session
            .borrow_mut()
            .reuse_unit(key)
            .map_err(lib_err(func))?
        {
            Some(json) => reused(i, json),
            None => pending.push(i),
        }
    }
    let mut finish = |i: usize, out: Result<O, String>| -> RhaiResult<()> {
        let out = match out {
            Ok(out) => out,
            // Whatever a unit reports once the run was interrupted is the interrupt.
            Err(_) if session.borrow().interrupted() => return args::interrupted(),
            Err(e) => return fail(format!("{func}(): {e}")),
        };
        session
            .borrow_mut()
            .begin_unit(&keys[i])
            .map_err(lib_err(func))?;
        // A unit whose rows cannot be appended leaves nothing behind.
        let (result, then_fail) = match commit(i, out) {
            Ok(r) => r,
            Err(e) => {
                session
                    .borrow_mut()
                    .rollback_unit()
                    .map_err(lib_err(func))?;
                return Err(e);
            }
        };
        session
            .borrow_mut()
            .commit_unit(result)
            .map_err(lib_err(func))?;
        match then_fail {
            Some(e) => fail(format!("{func}(): {e}")),
            None => Ok(()),
        }
    };
    prepare(&pending)?;
    session.borrow_mut().progress_batch();
    let interrupted = || session.borrow().interrupted();
    match work {
        Work::PerUnitCopies(run) => {
            let threads = rayon::current_num_threads().max(1);
            for batch in pending.chunks(threads) {
                if interrupted() {
                    return args::interrupted();
                }
                let outs: Vec<Result<O, String>> = batch.par_iter().map(|&i| run(i)).collect();
                for (&i, out) in batch.iter().zip(outs) {
                    finish(i, out)?;
                }
                session.borrow_mut().progress_batch();
            }
        }
        Work::OnRunDevices(run) => {
            for &i in &pending {
                if interrupted() {
                    return args::interrupted();
                }
                finish(i, run(i))?;
                session.borrow_mut().progress_batch();
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::script::Session;
    use crate::store::{Run, RunSpec};
    use polars::prelude::*;
    use std::cell::RefCell;
    use std::rc::Rc;

    fn session(dir: &std::path::Path) -> SessionRef {
        let run = Run::create(
            dir,
            RunSpec {
                script_path: "units.rhai".into(),
                script_text: String::new(),
                arguments: vec![],
                params: Default::default(),
                seed: 7,
            },
        )
        .unwrap();
        Rc::new(RefCell::new(Session::new(
            run,
            rhai::Map::new(),
            dir.to_path_buf(),
            Default::default(),
            false,
        )))
    }

    /// Runs 7 units either way; returns the committed table column and the results.
    fn run_all(parallel: bool, fail_at: Option<usize>) -> (Vec<i64>, RhaiResult<()>) {
        let d = tempfile::tempdir().unwrap();
        let s = session(d.path());
        let keys: Vec<String> = (0..7).map(|i| format!("u/{i}")).collect();
        let work_fn = |i: usize| -> Result<i64, String> {
            if Some(i) == fail_at {
                return Err(format!("unit {i} failed"));
            }
            Ok((i * i) as i64)
        };
        let mut seq = work_fn;
        let work = if parallel {
            Work::PerUnitCopies(&work_fn)
        } else {
            Work::OnRunDevices(&mut seq)
        };
        let r = run_units(
            &s,
            "test",
            &keys,
            work,
            &mut |_, _| panic!("nothing to reuse"),
            &mut |i, v: i64| {
                let df = df!("i" => [i as i64], "v" => [v]).unwrap();
                s.borrow_mut().append_frame("t", "t", df).unwrap();
                Ok((
                    serde_json::json!(v),
                    (v == 16).then(|| "stop after 4".to_string()),
                ))
            },
        );
        let col = s
            .borrow_mut()
            .table_ref("t")
            .map(|t| {
                let f = t.frame().unwrap();
                f.column("i")
                    .unwrap()
                    .i64()
                    .unwrap()
                    .into_no_null_iter()
                    .collect()
            })
            .unwrap_or_default();
        (col, r)
    }

    #[test]
    fn both_ways_commit_in_key_order_and_stop_after_an_aborting_unit() {
        let (par, rp) = run_all(true, None);
        let (seq, rs) = run_all(false, None);
        assert_eq!(par, seq);
        // Unit 4 (v = 16) is committed, then the error ends the work.
        assert_eq!(seq, vec![0, 1, 2, 3, 4]);
        for r in [rp, rs] {
            let e = r.unwrap_err().to_string();
            assert!(e.contains("test(): stop after 4"), "{e}");
        }
        // A failing unit leaves the units before it committed, and not itself.
        let (seq, r) = run_all(false, Some(2));
        assert_eq!(seq, vec![0, 1]);
        assert!(r.unwrap_err().to_string().contains("test(): unit 2 failed"));
    }
}
