//! [`Svc`], the iceoryx2 service flavour of this system: iceoryx2's `ipc::Service` (the same
//! shared memory, connections, events and naming, so that its ports meet `ipc::Service`'s),
//! except for the reference counting of a port's process-local state, which comes from a
//! pool ([`PooledRc`]) instead of the heap.
//!
//! Why: in iceoryx2 0.10 every loan of a sample (`Publisher::loan_uninit`, which `send_copy`
//! and `loan` call too) creates the sample's shared state with
//! `Service::ArcThreadSafetyPolicy::new` (`ChunkMutSharedState::new`,
//! `iceoryx2-0.10.0/src/port/details/chunk_mut_shared_state.rs` line 101), and `ipc::Service`'s
//! policy, `SingleThreaded`, is an `Rc::new` (`iceoryx2-cal-0.10.0/src/arc_sync_policy/
//! single_threaded.rs` line 69): one heap allocation a publish, with no port API that avoids
//! it. The service trait lets a flavour name its policy; this one recycles the blocks it
//! freed, so a loop that publishes the same way every tick allocates its blocks in the
//! warm-up and none after it (tests/hygiene.rs).

use core::cell::Cell;
use core::fmt::Debug;
use core::marker::PhantomData;
use core::ops::Deref;
use core::ptr::NonNull;
use std::alloc::Layout;
use std::sync::Mutex;

use iceoryx2::prelude::ZeroCopySend;
use iceoryx2_bb_elementary_traits::testing::abandonable::Abandonable;
use iceoryx2_cal::arc_sync_policy::{ArcSyncPolicy, ArcSyncPolicyCreationError, LockGuard};
use iceoryx2_cal::shm_allocator::bump_allocator::BumpAllocator;
use iceoryx2_cal::shm_allocator::pool_allocator::PoolAllocator;
use iceoryx2_cal::{
    bag, dynamic_storage, event, hash, monitoring, reactor, resizable_shared_memory, serialize,
    shared_memory, static_storage, zero_copy_connection,
};

/// The iceoryx2 service flavour used everywhere: inter-process, single-threaded ports, each
/// associated type as `iceoryx2::service::ipc::Service` has it but the thread-safety policy
/// ([`PooledRc`]; see the module's doc).
#[derive(Debug, Clone)]
pub struct Svc {}

impl iceoryx2::service::Service for Svc {
    type StaticStorage = static_storage::recommended::Ipc;
    type ConfigSerializer = serialize::recommended::Recommended;
    type PersistentDynamicStorage<T: Debug + Send + Sync + ZeroCopySend + 'static> =
        dynamic_storage::recommended::PersistentIpc<T>;
    type Bag = bag::recommended::Recommended;
    type DynamicStorage<T: Debug + Send + Sync + ZeroCopySend + 'static> =
        dynamic_storage::recommended::Ipc<T>;
    type ServiceNameHasher = hash::recommended::Recommended;
    type SharedMemory = shared_memory::recommended::Ipc<PoolAllocator>;
    type ResizableSharedMemory = resizable_shared_memory::recommended::Ipc<PoolAllocator>;
    type Connection = zero_copy_connection::recommended::Ipc;
    type Event = event::recommended::Ipc;
    type Monitoring = monitoring::recommended::Ipc;
    type Reactor = reactor::recommended::Ipc;
    type ArcThreadSafetyPolicy<T: Send + Debug + Abandonable> = PooledRc<T>;
    type BlackboardMgmt<KeyType: Send + Sync + Debug + ZeroCopySend + 'static> =
        dynamic_storage::recommended::Ipc<KeyType>;
    type BlackboardPayload = shared_memory::recommended::Ipc<BumpAllocator>;
    type UniqueId = iceoryx2::unique_id_generator::unique_system_id::UniqueSystemId;
}

impl iceoryx2::service::internal::ServiceInternal<Svc> for Svc {}

/// Size classes of the pool: blocks of 2^4 .. 2^12 bytes, aligned to their size. A larger
/// value is boxed on its own (none of iceoryx2's states is that large).
const MIN_CLASS_LOG2: u32 = 4;
const MAX_CLASS_LOG2: u32 = 12;
const CLASSES: usize = (MAX_CLASS_LOG2 - MIN_CLASS_LOG2 + 1) as usize;

/// The free blocks of each class, linked through their first word. A block comes from the
/// heap the first time its class has none free and is kept for the process's life.
struct FreeLists([*mut u8; CLASSES]);

// SAFETY: the pointers are unused heap blocks owned by the pool; only its mutex reaches them.
unsafe impl Send for FreeLists {}

/// Blocks by size class, recycled.
struct Pool(Mutex<FreeLists>);

/// The pool of every [`PooledRc`] of the process.
static POOL: Pool = Pool::new();

/// The class of a block for `layout`, or `None` when it is larger than the largest class.
fn class_of(layout: Layout) -> Option<usize> {
    let size = layout.size().max(layout.align()).max(1 << MIN_CLASS_LOG2);
    let log2 = size.next_power_of_two().trailing_zeros();
    (log2 <= MAX_CLASS_LOG2).then(|| (log2 - MIN_CLASS_LOG2) as usize)
}

fn class_layout(class: usize) -> Layout {
    let size = 1usize << (class as u32 + MIN_CLASS_LOG2);
    // A power of two of at most 4 KiB: a valid layout.
    Layout::from_size_align(size, size).unwrap_or(Layout::new::<u8>())
}

impl Pool {
    const fn new() -> Self {
        Self(Mutex::new(FreeLists([core::ptr::null_mut(); CLASSES])))
    }

    /// A block for `layout` (of non-zero size): a free one of its class, else a new one
    /// from the heap (null when the heap fails).
    fn take(&self, layout: Layout) -> *mut u8 {
        let Some(class) = class_of(layout) else {
            // SAFETY: a non-zero size (the caller's).
            return unsafe { std::alloc::alloc(layout) };
        };
        if let Ok(mut free) = self.0.lock() {
            let head = free.0[class];
            if !head.is_null() {
                // SAFETY: a free block's first word is the next free block (see `give`).
                free.0[class] = unsafe { head.cast::<*mut u8>().read() };
                return head;
            }
        }
        // SAFETY: a non-zero size.
        unsafe { std::alloc::alloc(class_layout(class)) }
    }

    /// Hands the block of `layout` back to its class's free list (a larger one to the heap).
    ///
    /// # Safety
    /// `block` came from [`Pool::take`] of this pool with the same `layout`, and nothing uses
    /// it any more.
    unsafe fn give(&self, block: *mut u8, layout: Layout) {
        let Some(class) = class_of(layout) else {
            // SAFETY: allocated with this layout by `take`.
            unsafe { std::alloc::dealloc(block, layout) };
            return;
        };
        match self.0.lock() {
            Ok(mut free) => {
                // SAFETY: the block is at least 16 bytes and aligned to its size.
                unsafe { block.cast::<*mut u8>().write(free.0[class]) };
                free.0[class] = block;
            }
            // A poisoned pool (a panic while holding it, which its code cannot): the heap.
            // SAFETY: allocated with the class's layout by `take`.
            Err(_) => unsafe { std::alloc::dealloc(block, class_layout(class)) },
        }
    }
}

/// A value and the count of its [`PooledRc`] handles, in one pool block.
struct Shared<T> {
    count: Cell<usize>,
    value: T,
}

/// `Rc` of one thread, whose block comes from and goes back to a pool of freed blocks
/// (by size class) instead of the heap each time: iceoryx2's thread-safety policy of
/// [`Svc`]. Like `SingleThreaded` (an `Rc`), it is neither `Send` nor `Sync`, so the ports
/// stay on the thread that made them; the pool itself is behind a mutex, taken once per new
/// or last-dropped handle.
pub struct PooledRc<T: Send + Debug + Abandonable> {
    shared: NonNull<Shared<T>>,
    /// Neither `Send` nor `Sync` (the count is a `Cell`), and owns a `T`.
    _owns: PhantomData<(Shared<T>, *const ())>,
}

impl<T: Send + Debug + Abandonable> PooledRc<T> {
    fn shared(&self) -> &Shared<T> {
        // SAFETY: the block lives while a handle does (the count is at least 1).
        unsafe { self.shared.as_ref() }
    }
}

impl<T: Send + Debug + Abandonable> Debug for PooledRc<T> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("PooledRc")
            .field("value", &self.shared().value)
            .finish()
    }
}

impl<T: Send + Debug + Abandonable> Clone for PooledRc<T> {
    fn clone(&self) -> Self {
        let count = &self.shared().count;
        count.set(count.get() + 1);
        Self {
            shared: self.shared,
            _owns: PhantomData,
        }
    }
}

impl<T: Send + Debug + Abandonable> Drop for PooledRc<T> {
    fn drop(&mut self) {
        let count = &self.shared().count;
        let left = count.get() - 1;
        count.set(left);
        if left == 0 {
            let block = self.shared.as_ptr();
            // SAFETY: the last handle: nothing reaches the value or the block any more; the
            // block was taken for `Shared<T>`'s layout in `new`.
            unsafe {
                core::ptr::drop_in_place(block);
                POOL.give(block.cast(), Layout::new::<Shared<T>>());
            }
        }
    }
}

impl<T: Send + Debug + Abandonable> Abandonable for PooledRc<T> {
    /// As `SingleThreaded` does: the last handle abandons its value in place (and leaves its
    /// block where it is); any other handle is dropped.
    unsafe fn abandon_in_place(mut this: NonNull<Self>) {
        // SAFETY: the caller hands over a valid handle that it never uses again.
        let this = unsafe { this.as_mut() };
        if this.shared().count.get() == 1 {
            // SAFETY: the only handle: the value is this one's alone.
            unsafe { T::abandon_in_place(NonNull::from_mut(&mut this.shared.as_mut().value)) };
        } else {
            // SAFETY: a valid handle, not used again by the caller.
            unsafe { core::ptr::drop_in_place(this) };
        }
    }
}

/// What [`PooledRc::lock`] returns: the value, borrowed (one thread: nothing to lock).
pub struct PooledGuard<'parent, T> {
    value: &'parent T,
}

impl<T> Deref for PooledGuard<'_, T> {
    type Target = T;

    fn deref(&self) -> &T {
        self.value
    }
}

impl<'parent, T: Send + Abandonable> LockGuard<'parent, T> for PooledGuard<'parent, T> {}

impl<T: Send + Debug + Abandonable> ArcSyncPolicy<T> for PooledRc<T> {
    type LockGuard<'parent>
        = PooledGuard<'parent, T>
    where
        Self: 'parent,
        T: 'parent;

    fn new(value: T) -> Result<Self, ArcSyncPolicyCreationError> {
        let block = POOL.take(Layout::new::<Shared<T>>()).cast::<Shared<T>>();
        let Some(shared) = NonNull::new(block) else {
            return Err(ArcSyncPolicyCreationError::InsufficientResources);
        };
        // SAFETY: a block of at least `Shared<T>`'s size and alignment, unused.
        unsafe {
            shared.as_ptr().write(Shared {
                count: Cell::new(1),
                value,
            })
        };
        Ok(Self {
            shared,
            _owns: PhantomData,
        })
    }

    fn lock(&self) -> Self::LockGuard<'_> {
        PooledGuard {
            value: &self.shared().value,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug)]
    struct Noisy<'a>(&'a Cell<u32>, [u64; 5]);

    impl Drop for Noisy<'_> {
        fn drop(&mut self) {
            self.0.set(self.0.get() + 1);
        }
    }

    // SAFETY: test only; the tests use one thread.
    unsafe impl Send for Noisy<'_> {}

    impl Abandonable for Noisy<'_> {
        unsafe fn abandon_in_place(_this: NonNull<Self>) {}
    }

    #[test]
    fn the_last_handle_drops_the_value_once() {
        let drops = Cell::new(0);
        let a = PooledRc::new(Noisy(&drops, [1; 5])).unwrap();
        let b = a.clone();
        assert_eq!(b.lock().1, [1; 5]);
        drop(a);
        assert_eq!(drops.get(), 0, "a handle is left");
        drop(b);
        assert_eq!(drops.get(), 1);
        let c = PooledRc::new(Noisy(&drops, [2; 5])).unwrap();
        assert_eq!(c.lock().1, [2; 5]);
        drop(c);
        assert_eq!(drops.get(), 2);
    }

    #[test]
    fn a_freed_block_is_taken_again_and_classes_are_apart() {
        let pool = Pool::new();
        let small = Layout::new::<[u64; 6]>();
        let big = Layout::new::<[u64; 40]>();
        let a = pool.take(small);
        let b = pool.take(small);
        assert_ne!(a, b);
        // SAFETY (all): blocks of this pool, given back with their layouts, unused after.
        unsafe { pool.give(a, small) };
        let c = pool.take(big);
        assert_ne!(c, a, "a block of another class");
        assert_eq!(pool.take(small), a, "the freed block again");
        unsafe {
            pool.give(b, small);
            pool.give(a, small);
            pool.give(c, big);
        }
        // Last in, first out.
        assert_eq!(pool.take(small), a);
        assert_eq!(pool.take(small), b);
        let huge = Layout::from_size_align(8192, 8).unwrap();
        let h = pool.take(huge);
        assert!(!h.is_null());
        unsafe { pool.give(h, huge) };
    }

    #[test]
    fn classes_fit_their_layouts() {
        for (size, align) in [(1, 1), (16, 8), (17, 8), (48, 16), (64, 64), (4096, 8)] {
            let l = Layout::from_size_align(size, align).unwrap();
            let c = class_layout(class_of(l).unwrap());
            assert!(c.size() >= size && c.align() >= align, "{l:?} in {c:?}");
        }
        assert_eq!(class_of(Layout::from_size_align(4097, 8).unwrap()), None);
    }
}
