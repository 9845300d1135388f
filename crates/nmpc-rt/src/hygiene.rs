//! [`Hygiene`]: what a real-time loop must not do, counted, so that a process can prove it
//! did none of it after its warm-up: allocations (through [`crate::CountingAlloc`]), page
//! faults (`getrusage(RUSAGE_SELF)`'s minor and major faults), and system calls beyond those
//! its design names ([`crate::SyscallCounts`], of the thread that took the first snapshot).
//!
//! ```ignore
//! let warm = nmpc_rt::Hygiene::now();
//! // ... the loop after its warm-up ...
//! let after = nmpc_rt::Hygiene::now().since(&warm); // "allocations 0, minor faults 0, ..."
//! ```
//!
//! Taking a snapshot neither allocates nor faults (one `getrusage`, one atomic load, one
//! `read` of the system call counters; the first one also opens those), so it may sit at
//! the boundary of the loop itself. The allocation and fault counts cover every thread of
//! the process, the system calls the loop's thread.

use core::fmt;

use crate::alloc::allocations;

/// Allocations and page faults of this process, so far or between two snapshots.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Hygiene {
    /// Allocations through [`crate::CountingAlloc`] (0 when it is not the global allocator).
    pub allocations: u64,
    /// Of `allocations`, those made inside [`crate::foreign`] calls (a library's, not the
    /// loop's own).
    pub foreign_allocations: u64,
    /// Page faults served without I/O (a first touch of a page, a copy-on-write).
    pub minor_faults: u64,
    /// Page faults that needed I/O (a page read back from a file or swap).
    pub major_faults: u64,
    /// System calls of the thread that took the first snapshot.
    pub syscalls: crate::SyscallCounts,
}

impl Hygiene {
    /// [`Hygiene::now`] at the end of a loop's warm-up; with `NMPC_ALLOC_TRAP=1` in the
    /// environment it also arms the allocation trap ([`crate::arm_trap`]), so that the first
    /// allocation of the loop outside iceoryx2's calls leaves its backtrace
    /// ([`crate::trapped`]); with `NMPC_ALLOC_TRAP=all` the first allocation at all, inside
    /// iceoryx2 too. The environment is read before the snapshot.
    pub fn at_warm_up() -> Self {
        let trap = crate::trap_requested();
        let h = Self::now();
        match trap {
            crate::TrapRequest::Own => crate::arm_trap(),
            crate::TrapRequest::All => crate::arm_trap_all(),
            crate::TrapRequest::Off => {}
        }
        h
    }

    /// [`Hygiene::now`] at the end of a loop: disarms the allocation trap of
    /// [`Hygiene::at_warm_up`] if nothing sprang it (the summary that follows allocates).
    pub fn at_loop_end() -> Self {
        crate::disarm_trap();
        Self::now()
    }

    /// The process's counts now (a failed `getrusage`, which cannot happen for
    /// `RUSAGE_SELF`, reads as 0 faults).
    pub fn now() -> Self {
        // The first snapshot opens the counters: before the other counts are read, so that
        // what opening them takes falls before the snapshot.
        crate::SyscallCounts::open();
        // SAFETY: a zeroed rusage filled by getrusage for this process.
        let (minor, major) = unsafe {
            let mut ru: libc::rusage = core::mem::zeroed();
            if libc::getrusage(libc::RUSAGE_SELF, &mut ru) == 0 {
                (ru.ru_minflt, ru.ru_majflt)
            } else {
                (0, 0)
            }
        };
        Self {
            allocations: allocations(),
            foreign_allocations: crate::alloc::foreign_allocations(),
            minor_faults: u64::try_from(minor).unwrap_or(0),
            major_faults: u64::try_from(major).unwrap_or(0),
            syscalls: crate::SyscallCounts::now(),
        }
    }

    /// What happened between `before` and `self` (both snapshots of this process).
    pub fn since(&self, before: &Hygiene) -> Self {
        Self {
            allocations: self.allocations.saturating_sub(before.allocations),
            foreign_allocations: self
                .foreign_allocations
                .saturating_sub(before.foreign_allocations),
            minor_faults: self.minor_faults.saturating_sub(before.minor_faults),
            major_faults: self.major_faults.saturating_sub(before.major_faults),
            syscalls: self.syscalls.since(&before.syscalls),
        }
    }

    /// True when nothing was allocated, no page faulted and no system call was made beyond
    /// the design's.
    pub fn is_clean(&self) -> bool {
        self.allocations == 0
            && self.minor_faults == 0
            && self.major_faults == 0
            && self.syscalls.outside_design() == 0
    }

    /// The allocations that were not made inside [`crate::foreign`] calls: the loop's own.
    pub fn own_allocations(&self) -> u64 {
        self.allocations.saturating_sub(self.foreign_allocations)
    }
}

/// `allocations 0, minor faults 0, major faults 0`, with `(N foreign)` after the allocations
/// when some were made inside [`crate::foreign`] calls.
impl fmt::Display for Hygiene {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "allocations {}", self.allocations)?;
        if self.foreign_allocations > 0 {
            write!(f, " ({} foreign)", self.foreign_allocations)?;
        }
        write!(
            f,
            ", minor faults {}, major faults {}",
            self.minor_faults, self.major_faults
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_touched_page_is_a_minor_fault_and_nothing_else_counts() {
        // A fresh anonymous mapping faults on its first touch (the test allocator is the
        // system's, so the allocation count stays as it is).
        let len = 16 * 4096;
        // SAFETY: a private anonymous mapping, written within its length, then unmapped.
        let touched = unsafe {
            let p = libc::mmap(
                core::ptr::null_mut(),
                len,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_PRIVATE | libc::MAP_ANONYMOUS,
                -1,
                0,
            );
            assert_ne!(p, libc::MAP_FAILED);
            let before = Hygiene::now();
            for i in (0..len).step_by(4096) {
                p.cast::<u8>().add(i).write_volatile(1);
            }
            let touched = Hygiene::now().since(&before);
            libc::munmap(p, len);
            touched
        };
        assert!(touched.minor_faults >= 16, "{touched}");
        // The system calls of this thread (the first snapshot's): five yields, nothing else.
        let before = Hygiene::now();
        for _ in 0..5 {
            // SAFETY: plain syscall.
            unsafe { libc::sched_yield() };
        }
        let yields = Hygiene::now().since(&before).syscalls;
        assert!(
            yields.available,
            "no system call counters: {:?} (root, and tracefs at /sys/kernel/tracing)",
            crate::SyscallCounts::open_error()
        );
        assert_eq!(yields.total, 5, "{yields:?}");
        assert_eq!(yields.by_kind[1], 5, "{yields:?}");
        assert_eq!(yields.outside_design(), 0, "{yields:?}");
        assert_eq!(touched.major_faults, 0, "{touched}");
        assert!(!touched.is_clean());
        assert!(Hygiene::default().is_clean());
        assert_eq!(
            Hygiene {
                allocations: 3,
                foreign_allocations: 2,
                minor_faults: 2,
                major_faults: 1,
                syscalls: crate::SyscallCounts::default(),
            }
            .to_string(),
            "allocations 3 (2 foreign), minor faults 2, major faults 1"
        );
    }
}
