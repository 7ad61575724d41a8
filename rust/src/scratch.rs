//! Per-thread scratch buffers, reused from call to call.

use std::cell::RefCell;
use std::ops::{Deref, DerefMut};

/// A buffer from a per-thread list of spares. A dropped buffer goes back to its thread's list.
///
/// - The chunks of a batched call reuse the same few buffers instead of each asking for zeroed
///   memory: zeroing them was 5 % of a Walker2d-net `hapg_terms` under `perf record` of
///   `benchmarks/time_terms.py`, before the list existed.
/// - The baseline fit's buffers (megabytes on the Humanoid nets) stay with the thread between
///   fits. Freshly allocated, the OS hands their pages over again, one fault per 4 KB, on
///   each fit of a run.
pub struct Scratch(Vec<f64>);

/// Spares kept per thread; a dual pass holds about two per layer at once, and the importance
/// weights' call one per layer for each chunk of a block (see `importance.rs`) besides.
const SPARES: usize = 32;

thread_local! {
    static SPARE: RefCell<Vec<Vec<f64>>> = const { RefCell::new(Vec::new()) };
}

impl Scratch {
    /// `len` values left from earlier use: only for buffers whose every entry that is read is
    /// set first.
    pub fn unset(len: usize) -> Self {
        let spare = SPARE.with(|list| {
            let mut list = list.borrow_mut();
            // The smallest spare that is large enough, so that each size keeps its buffers.
            let best = (0..list.len())
                .filter(|&i| list[i].capacity() >= len)
                .min_by_key(|&i| list[i].capacity());
            best.map(|i| list.swap_remove(i))
        });
        match spare {
            Some(mut values) => {
                // Within the capacity: no reallocation, and zeros only past the old length.
                values.resize(len, 0.0);
                Scratch(values)
            }
            None => Scratch(vec![0.0; len]),
        }
    }

    /// `len` zeros.
    pub fn zeros(len: usize) -> Self {
        let mut buffer = Self::unset(len);
        buffer.0.fill(0.0);
        buffer
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let values = std::mem::take(&mut self.0);
        // `try_with`: a thread that is exiting has no list left to give back to.
        let _ = SPARE.try_with(|list| {
            let mut list = list.borrow_mut();
            if list.len() < SPARES {
                list.push(values);
            }
        });
    }
}

impl Deref for Scratch {
    type Target = [f64];
    fn deref(&self) -> &[f64] {
        &self.0
    }
}

impl DerefMut for Scratch {
    fn deref_mut(&mut self) -> &mut [f64] {
        &mut self.0
    }
}

/// Fills this thread's list of spares with NaN buffers, the `i`-th of `len(i)` values, for
/// tests that a call's results do not depend on what its reused buffers held.
#[cfg(test)]
pub(crate) fn fill_spares_with_nan(len: impl Fn(usize) -> usize) {
    let stale: Vec<Scratch> = (0..SPARES)
        .map(|i| {
            let mut buffer = Scratch::unset(len(i));
            buffer.fill(f64::NAN);
            buffer
        })
        .collect();
    drop(stale);
}
