//! The one marker of "the run was asked to stop" (Ctrl-C, SIGTERM) inside native work.
//!
//! Invariant: long native work that polls the run's interrupt flag and stops early returns
//! [`Interrupted`] — directly, or as the `#[source]` of its own error variant — never a message
//! string. The script engine recognizes it anywhere in an error's source chain
//! ([`is_interrupt`]) and ends the run as `interrupted` (exit 130 / 143), with the completed
//! tables saved, instead of `failed`.

use std::sync::atomic::{AtomicBool, Ordering};

/// Native work stopped early because the run's interrupt flag was raised.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, thiserror::Error)]
#[error("interrupted")]
pub struct Interrupted;

impl Interrupted {
    /// `Err(Interrupted)` once `flag` is raised: `Interrupted::check(&flag)?` at a safe point.
    pub fn check(flag: &AtomicBool) -> Result<(), Interrupted> {
        if flag.load(Ordering::Relaxed) {
            Err(Interrupted)
        } else {
            Ok(())
        }
    }
}

/// Whether `err` is [`Interrupted`] or has it somewhere in its source chain.
pub fn is_interrupt(err: &(dyn std::error::Error + 'static)) -> bool {
    let mut e = Some(err);
    while let Some(x) = e {
        if x.is::<Interrupted>() {
            return true;
        }
        e = x.source();
    }
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    enum Outer {
        #[error("trial 3 stopped")]
        Stopped(#[source] Interrupted),
        #[error("other")]
        Other,
    }

    #[test]
    fn found_through_the_source_chain() {
        assert!(is_interrupt(&Interrupted));
        assert!(is_interrupt(&Outer::Stopped(Interrupted)));
        assert!(!is_interrupt(&Outer::Other));
        let flag = AtomicBool::new(false);
        assert_eq!(Interrupted::check(&flag), Ok(()));
        flag.store(true, Ordering::Relaxed);
        assert_eq!(Interrupted::check(&flag), Err(Interrupted));
    }
}
