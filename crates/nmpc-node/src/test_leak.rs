//! A test-only fault: a follower that leaks on purpose, so that a soak's growth verdicts are
//! shown to fail on a real process, not only on made-up series (`tests/soak.rs`).
//!
//! `NMPC_TEST_LEAK=ROLE:KIND` in the environment of `launch` (which its processes inherit),
//! `ROLE` `observer` or `controller`, `KIND` `rss` (1 MiB more, written, every second of
//! ticks) or `fds` (one more open `/dev/null` every second). Nothing else sets it; a value
//! that does not parse is said once and ignored.

use std::os::fd::IntoRawFd;

use tracing::warn;

/// The environment variable.
pub const ENV: &str = "NMPC_TEST_LEAK";

/// What leaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LeakKind {
    /// Resident memory: a 1 MiB block, every page written, never freed.
    Rss,
    /// File descriptors: `/dev/null` opened, never closed.
    Fds,
}

/// A leak of `kind` every `every_ticks` ticks.
#[derive(Debug)]
pub struct TestLeak {
    kind: LeakKind,
    every_ticks: u64,
    next: u64,
}

/// Bytes of one step of an RSS leak.
const RSS_STEP: usize = 1 << 20;

impl TestLeak {
    /// The leak `value` (`ROLE:KIND`) asks of `role` at period `h` s: `None` for another role,
    /// `Err` (the value) when it does not parse.
    pub fn parse(value: &str, role: &str, h: f64) -> Result<Option<Self>, String> {
        let (r, k) = value
            .split_once(':')
            .ok_or_else(|| format!("{ENV}={value:?}: ROLE:KIND expected"))?;
        let kind = match k {
            "rss" => LeakKind::Rss,
            "fds" => LeakKind::Fds,
            _ => return Err(format!("{ENV}={value:?}: KIND rss or fds expected")),
        };
        if !matches!(r, "observer" | "controller") {
            return Err(format!(
                "{ENV}={value:?}: ROLE observer or controller expected"
            ));
        }
        let every_ticks = (1.0 / h).round().max(1.0) as u64;
        Ok((r == role).then_some(Self {
            kind,
            every_ticks,
            next: every_ticks,
        }))
    }

    /// The leak of `role` from the environment, if asked (a bad value is warned of).
    pub fn from_env(role: &str, h: f64) -> Option<Self> {
        let value = std::env::var(ENV).ok()?;
        match Self::parse(&value, role, h) {
            Ok(Some(l)) => {
                warn!(
                    "{role}: test-only leak ({ENV}={value}): {:?} every second",
                    l.kind
                );
                Some(l)
            }
            Ok(None) => None,
            Err(e) => {
                warn!("{role}: ignored: {e}");
                None
            }
        }
    }

    /// After the output of tick `seq`: leaks once a second of ticks.
    pub fn after(&mut self, seq: u64) {
        if seq < self.next {
            return;
        }
        self.next = seq.saturating_add(self.every_ticks);
        match self.kind {
            // black_box: a block nobody reads would be optimised away with its pages.
            LeakKind::Rss => std::mem::forget(std::hint::black_box(vec![1u8; RSS_STEP])),
            LeakKind::Fds => {
                if let Ok(f) = std::fs::File::open("/dev/null") {
                    let _ = f.into_raw_fd();
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_value_names_a_role_and_a_kind() {
        let l = TestLeak::parse("observer:fds", "observer", 1e-4)
            .unwrap()
            .unwrap();
        assert_eq!((l.kind, l.every_ticks), (LeakKind::Fds, 10_000));
        assert!(TestLeak::parse("observer:rss", "controller", 1e-4)
            .unwrap()
            .is_none());
        for bad in ["observer", "plant:rss", "observer:cpu"] {
            assert!(TestLeak::parse(bad, "observer", 1e-4).is_err(), "{bad}");
        }
    }

    #[test]
    fn an_fd_leak_opens_one_fd_a_second_of_ticks() {
        let count = || std::fs::read_dir("/proc/self/fd").unwrap().count();
        let mut l = TestLeak::parse("controller:fds", "controller", 0.5)
            .unwrap()
            .unwrap();
        let before = count();
        for seq in 0..6 {
            l.after(seq); // every 2 ticks: at 2 and 4
        }
        assert_eq!(count(), before + 2);
    }
}
