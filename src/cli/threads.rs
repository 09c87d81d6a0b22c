//! The tensor kernels' thread count, fixed once at start-up. Unless
//! `RAYON_NUM_THREADS` is set, candle sizes the pool of every matrix product
//! by asking for the number of physical cores, and on Linux that reads
//! `/proc/cpuinfo` (about 40 us) before each product: a third of the time of a
//! short `kubm train`. Setting the variable once, to the count candle would
//! choose, keeps its choice and drops the reads.

use std::sync::OnceLock;

/// The variable candle's products read (candle's `get_num_threads`).
pub const THREADS_VAR: &str = "RAYON_NUM_THREADS";

/// Whether `RAYON_NUM_THREADS` was set when the process started.
static USER_SET: OnceLock<bool> = OnceLock::new();

/// Sets `RAYON_NUM_THREADS` to candle's own choice, unless it is set.
///
/// # Safety
/// No other thread of the process may exist yet (call it first in `main`):
/// changing the environment races with any thread that reads it.
pub unsafe fn pin() {
    let user = std::env::var_os(THREADS_VAR).is_some();
    let _ = USER_SET.set(user);
    if !user {
        let n = candle_core::utils::get_num_threads();
        // SAFETY: the caller guarantees that this thread is the only one.
        unsafe { std::env::set_var(THREADS_VAR, n.to_string()) };
    }
}

/// Whether the user chose the thread count: `RAYON_NUM_THREADS` was set
/// before [`pin`] ran (or is set, if it did not).
pub fn user_chose() -> bool {
    USER_SET
        .get()
        .copied()
        .unwrap_or_else(|| std::env::var_os(THREADS_VAR).is_some())
}
