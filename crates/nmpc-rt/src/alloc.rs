//! [`CountingAlloc`]: the system allocator plus a counter, so that a loop can prove it does not
//! allocate (read [`allocations`] before and after it).
//!
//! ```ignore
//! #[global_allocator]
//! static ALLOC: nmpc_rt::CountingAlloc = nmpc_rt::CountingAlloc;
//!
//! let before = nmpc_rt::allocations();
//! // ... the loop ...
//! let in_loop = nmpc_rt::allocations() - before;
//! ```
//!
//! The count covers every thread of the process. Its cost is one relaxed atomic increment per
//! allocation and one relaxed load (deallocations are not counted).
//!
//! Where an unwanted allocation comes from: [`arm_trap`] (the loop processes call it at the
//! end of their warm-up when `NMPC_ALLOC_TRAP=1` is set) makes the first allocation outside
//! [`foreign`] calls capture its backtrace, which [`trapped`] then returns for the summary;
//! [`arm_trap_all`] (`NMPC_ALLOC_TRAP=all`) the first allocation at all.
//! The capture itself allocates (counted), and takes milliseconds: a diagnostic, never on in a
//! measured run.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU32, AtomicU64, AtomicU8, Ordering};
use std::sync::Mutex;

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

/// [`TRAP`]'s states.
const TRAP_OFF: u8 = 0;
const TRAP_ARMED: u8 = 1;
const TRAP_FIRED: u8 = 2;
/// Armed for every allocation, [`foreign`] calls' too (`NMPC_ALLOC_TRAP=all`).
const TRAP_ARMED_ALL: u8 = 3;
static TRAP: AtomicU8 = AtomicU8::new(TRAP_OFF);
/// How many [`foreign`] calls are running (nested ones too).
static FOREIGN_DEPTH: AtomicU32 = AtomicU32::new(0);
static TRAPPED: Mutex<Option<String>> = Mutex::new(None);

/// Counts one allocation; captures its backtrace when the trap is armed and no [`foreign`]
/// call is running. The trap fires once: the capture's own allocations find it fired.
#[inline]
fn note_allocation() {
    ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
    let trap = TRAP.load(Ordering::Relaxed);
    if (trap == TRAP_ARMED_ALL || trap == TRAP_ARMED && FOREIGN_DEPTH.load(Ordering::Relaxed) == 0)
        && TRAP
            .compare_exchange(trap, TRAP_FIRED, Ordering::Relaxed, Ordering::Relaxed)
            .is_ok()
    {
        let trace = std::backtrace::Backtrace::force_capture().to_string();
        if let Ok(mut t) = TRAPPED.lock() {
            *t = Some(trace);
        }
    }
}

/// Arms the trap (see the module's doc): the next allocation outside [`foreign`] calls, on
/// any thread, records its backtrace. A second call after it fired does nothing.
pub fn arm_trap() {
    let _ = TRAP.compare_exchange(TRAP_OFF, TRAP_ARMED, Ordering::Relaxed, Ordering::Relaxed);
}

/// Arms the trap for every allocation, those inside [`foreign`] calls too: to find which
/// library call allocates.
pub fn arm_trap_all() {
    let _ = TRAP.compare_exchange(
        TRAP_OFF,
        TRAP_ARMED_ALL,
        Ordering::Relaxed,
        Ordering::Relaxed,
    );
}

/// Disarms a trap that has not fired (the loop is over: what follows may allocate).
pub fn disarm_trap() {
    for armed in [TRAP_ARMED, TRAP_ARMED_ALL] {
        let _ = TRAP.compare_exchange(armed, TRAP_OFF, Ordering::Relaxed, Ordering::Relaxed);
    }
}

/// What `NMPC_ALLOC_TRAP` asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TrapRequest {
    /// Unset (or another value): no trap.
    Off,
    /// `1`: the first allocation outside [`foreign`] calls ([`arm_trap`]).
    Own,
    /// `all`: the first allocation at all ([`arm_trap_all`]).
    All,
}

/// What `NMPC_ALLOC_TRAP` asks for (`1`: allocations of our own, `all`: any).
pub fn trap_requested() -> TrapRequest {
    match std::env::var_os("NMPC_ALLOC_TRAP") {
        Some(v) if v == "1" => TrapRequest::Own,
        Some(v) if v == "all" => TrapRequest::All,
        _ => TrapRequest::Off,
    }
}

/// The backtrace the armed trap caught, if an allocation sprang it.
pub fn trapped() -> Option<String> {
    TRAPPED.lock().ok().and_then(|t| t.clone())
}

/// The system allocator, counting `alloc`, `alloc_zeroed` and `realloc` calls. Install it with
/// `#[global_allocator]` in a binary; [`allocations`] then reads the count.
#[derive(Debug, Clone, Copy, Default)]
pub struct CountingAlloc;

// SAFETY: every call is forwarded unchanged to `System`, which upholds the contract.
unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note_allocation();
        // SAFETY: forwarded with the caller's layout.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note_allocation();
        // SAFETY: forwarded with the caller's layout.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` was allocated by `System` with `layout` (we forward every allocation).
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note_allocation();
        // SAFETY: `ptr`/`layout` come from `System` through us; forwarded unchanged.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// Allocations made through [`CountingAlloc`] so far (0 when it is not the global allocator).
pub fn allocations() -> u64 {
    ALLOCATIONS.load(Ordering::Relaxed)
}

static FOREIGN: AtomicU64 = AtomicU64::new(0);

/// Runs `f`, a call into another crate that allocates where this workspace cannot stop it,
/// and counts the allocations made meanwhile apart ([`foreign_allocations`]): so that a loop's
/// summary says which of its allocations are its own (none) and which are a library's, and a
/// test can hold the first at zero while the second waits for that library. Two relaxed
/// loads and, when `f` allocated, one increment. The count is process-wide: an allocation of
/// another thread meanwhile is counted as `f`'s (the loop processes have one thread).
#[inline]
pub fn foreign<R>(f: impl FnOnce() -> R) -> R {
    let before = allocations();
    FOREIGN_DEPTH.fetch_add(1, Ordering::Relaxed);
    let r = f();
    FOREIGN_DEPTH.fetch_sub(1, Ordering::Relaxed);
    let made = allocations().wrapping_sub(before);
    if made > 0 {
        FOREIGN.fetch_add(made, Ordering::Relaxed);
    }
    r
}

/// Of [`allocations`], those made inside [`foreign`] calls so far.
pub fn foreign_allocations() -> u64 {
    FOREIGN.load(Ordering::Relaxed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_what_goes_through_it() {
        let a = CountingAlloc;
        let layout = Layout::from_size_align(64, 8).unwrap();
        let before = allocations();
        // SAFETY: a valid, non-zero layout; the pointers are released with the same layout.
        unsafe {
            let p = a.alloc(layout);
            assert!(!p.is_null());
            let p = a.realloc(p, layout, 128);
            assert!(!p.is_null());
            a.dealloc(p, Layout::from_size_align(128, 8).unwrap());
            let z = a.alloc_zeroed(layout);
            assert_eq!(*z, 0);
            a.dealloc(z, layout);
        }
        // Other tests of this binary use the system allocator directly, so exactly ours count.
        assert_eq!(allocations() - before, 3);

        // In the same test: the count is the binary's, and no other test may allocate through
        // `CountingAlloc` meanwhile.
        let layout = Layout::from_size_align(16, 8).unwrap();
        let before = foreign_allocations();
        let n = foreign(|| 7);
        assert_eq!((n, foreign_allocations() - before), (7, 0));
        // SAFETY: a valid layout, released with the same layout.
        foreign(|| unsafe { a.dealloc(a.alloc(layout), layout) });
        assert_eq!(foreign_allocations() - before, 1);

        // The trap: off, it catches nothing; armed, a foreign allocation does not spring it,
        // the first own one does, with the backtrace of the allocating function.
        // SAFETY (all three): a valid layout, released with the same layout.
        unsafe { a.dealloc(a.alloc(layout), layout) };
        assert!(trapped().is_none());
        arm_trap();
        foreign(|| unsafe { a.dealloc(a.alloc(layout), layout) });
        assert!(trapped().is_none());
        unsafe { a.dealloc(a.alloc(layout), layout) };
        // Which frames a release build without debug info names depends on its inlining:
        // the capture's own frame at least.
        let trace = trapped().expect("the armed trap caught the allocation");
        assert!(trace.contains("note_allocation"), "{trace}");
    }
}
