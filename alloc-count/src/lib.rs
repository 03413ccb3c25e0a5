//! Counts heap allocations and frees made on one thread, so a test can show that a hot path (the
//! spline's `*_into` calls, the server's chunk fit, the client's control tick) allocates nothing.
//!
//! A test binary installs [`Counting`] as its global allocator and wraps the call under test in
//! [`allocations_in`]; only the calling thread is counted, so the test harness's own threads do not
//! disturb the figure. Everything is forwarded unchanged to the system allocator.
//!
//! ```ignore
//! #[global_allocator]
//! static ALLOCATOR: abp_alloc_count::Counting = abp_alloc_count::Counting;
//!
//! assert_eq!(abp_alloc_count::allocations_in(|| hot_path(&mut buffers)), 0);
//! ```

// A GlobalAlloc implementation is unsafe by definition; this one only forwards to the system allocator.
#![allow(unsafe_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

thread_local! {
    static ARMED: Cell<bool> = const { Cell::new(false) };
    static COUNT: Cell<u64> = const { Cell::new(0) };
}

/// The system allocator with a per-thread count of allocations, frees and reallocations while
/// [`allocations_in`] runs on that thread.
#[derive(Debug, Clone, Copy, Default)]
pub struct Counting;

/// Adds one to this thread's count when counting is armed.
fn tally() {
    // `try_with`: during thread teardown the thread-locals may be gone; such a call is not counted.
    if ARMED.try_with(Cell::get).unwrap_or(false) {
        let _ = COUNT.try_with(|c| c.set(c.get() + 1));
    }
}

// SAFETY: every method forwards its arguments unchanged to `System`, which upholds the contract.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        tally();
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        tally();
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        tally();
        // SAFETY: `ptr` and `layout` come from this allocator, which is the system allocator's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        tally();
        // SAFETY: `ptr` came from the system allocator with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
}

/// Runs `f` and returns how many allocations, reallocations and frees it made on this thread (0 is
/// what a no-allocation promise means). Meaningful only where [`Counting`] is the global allocator.
pub fn allocations_in(f: impl FnOnce()) -> u64 {
    COUNT.with(|c| c.set(0));
    ARMED.with(|a| a.set(true));
    f();
    ARMED.with(|a| a.set(false));
    COUNT.with(Cell::get)
}
