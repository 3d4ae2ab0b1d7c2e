//! Standard output that ends quietly when its reader goes away.
//!
//! Rust ignores SIGPIPE, so writing to a closed pipe (`flowvel hil | head -1`)
//! fails with EPIPE, and `println!` panics on that. [`outln!`] and [`out!`]
//! write through the same handle; after the first failed write they drop the
//! rest, so the command still finishes what it writes elsewhere (reports,
//! JSON, recordings) and exits with its own status.

use std::io::{ErrorKind, Write};
use std::sync::atomic::{AtomicBool, Ordering};

/// Set by the first failed write: nobody reads the rest.
static CLOSED: AtomicBool = AtomicBool::new(false);

/// Writes `args` to stdout unless an earlier write failed.
pub fn write_fmt(args: std::fmt::Arguments<'_>) {
    if CLOSED.load(Ordering::Relaxed) {
        return;
    }
    let mut out = std::io::stdout().lock();
    if let Err(e) = out.write_fmt(args) {
        CLOSED.store(true, Ordering::Relaxed);
        // A closed pipe is the reader's choice; anything else is worth a word.
        if e.kind() != ErrorKind::BrokenPipe {
            eprintln!("warning: standard output failed ({e}); the rest of it is dropped");
        }
    }
}

/// `println!` that stops writing, without a panic, once stdout is closed.
macro_rules! outln {
    () => {
        $crate::out::write_fmt(format_args!("\n"))
    };
    ($($arg:tt)*) => {
        $crate::out::write_fmt(format_args!("{}\n", format_args!($($arg)*)))
    };
}

/// `print!` that stops writing, without a panic, once stdout is closed.
macro_rules! out {
    ($($arg:tt)*) => {
        $crate::out::write_fmt(format_args!($($arg)*))
    };
}
