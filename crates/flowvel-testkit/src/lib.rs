//! Test support: a global allocator that counts allocations, to prove that
//! a steady-state loop allocates nothing. A test binary installs it with
//! `#[global_allocator] static A: flowvel_testkit::Counting = flowvel_testkit::Counting;`
//! and compares [`allocations`] before and after the loop. [`pyenv`] gives
//! the tests that talk to Python peers an interpreter with the pinned
//! packages, bootstrapped on first use.
#![allow(unsafe_code)] // a GlobalAlloc impl is unsafe by definition; it only forwards to System.

pub mod pyenv;

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

static ALLOCS: AtomicUsize = AtomicUsize::new(0);

std::thread_local! {
    // Const-initialised and without a destructor: safe to touch from the allocator.
    static THREAD_ALLOCS: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

fn count() {
    ALLOCS.fetch_add(1, Ordering::SeqCst);
    let _ = THREAD_ALLOCS.try_with(|c| c.set(c.get() + 1));
}

/// Forwards to the system allocator and counts allocations and reallocations.
#[derive(Debug)]
pub struct Counting;

// SAFETY: every call is forwarded unchanged to `System`, which upholds the contract.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        count();
        // SAFETY: same layout contract as the caller's.
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: `p` came from `System.alloc` with this layout.
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        count();
        // SAFETY: forwarded unchanged.
        unsafe { System.realloc(p, l, n) }
    }
}

/// Allocations (and reallocations) so far on the calling thread: a loop
/// with helper threads (the recorder's writer) is measured on its own.
pub fn thread_allocations() -> usize {
    THREAD_ALLOCS.try_with(std::cell::Cell::get).unwrap_or(0)
}

/// Allocations (and reallocations) so far in this process.
pub fn allocations() -> usize {
    ALLOCS.load(Ordering::SeqCst)
}
