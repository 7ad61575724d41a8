//! The thread pool and the one way batched math is split over it.
//!
//! A batch of `n` samples is cut into fixed chunks of [`CHUNK`] samples, and consecutive chunks
//! are grouped into at most [`MAX_GROUPS`] groups. The cut depends on `n` alone, and group results
//! are added in group order, so every call returns the same bits whatever the thread count.

use rayon::prelude::*;
use std::cell::Cell;
use std::ops::Range;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, RwLock};

/// Samples per chunk: a chunk's activations for the paper's nets stay within a core's L2 cache.
pub const CHUNK: usize = 128;
/// Upper bound on the number of partial sums a batched call keeps (one per group).
pub const MAX_GROUPS: usize = 16;

/// The pool, or `None` when the OS refused threads (then every call runs on its caller's thread).
static POOL: RwLock<Option<Option<Arc<rayon::ThreadPool>>>> = RwLock::new(None);

/// The most threads a pool may have. rayon starts every thread up front, so a mistyped count
/// (`2**40`) would spawn threads until the machine ran out.
pub const MAX_THREADS: usize = 1024;

/// `HAPG_NUM_THREADS` if it is a count from 1 to [`MAX_THREADS`], else the number of cores (at
/// most that).
fn default_threads() -> usize {
    std::env::var("HAPG_NUM_THREADS")
        .ok()
        .and_then(|s| s.parse().ok())
        .filter(|&n: &usize| (1..=MAX_THREADS).contains(&n))
        .unwrap_or_else(|| {
            std::thread::available_parallelism().map_or(1, |n| n.get().min(MAX_THREADS))
        })
}

fn build_pool(threads: usize) -> Option<Arc<rayon::ThreadPool>> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("hapg-{i}"))
        .build()
        .ok()
        .map(Arc::new)
}

fn pool() -> Option<Arc<rayon::ThreadPool>> {
    if let Some(pool) = POOL.read().unwrap_or_else(|e| e.into_inner()).as_ref() {
        return pool.clone();
    }
    let mut slot = POOL.write().unwrap_or_else(|e| e.into_inner());
    slot.get_or_insert_with(|| build_pool(default_threads()))
        .clone()
}

/// Sets the number of threads batched calls use (at least 1, at most [`MAX_THREADS`]). The
/// default is the `HAPG_NUM_THREADS` environment variable, else the number of cores.
pub fn set_num_threads(threads: usize) {
    let pool = build_pool(threads.clamp(1, MAX_THREADS));
    *POOL.write().unwrap_or_else(|e| e.into_inner()) = Some(pool);
}

/// The number of threads batched calls use.
pub fn num_threads() -> usize {
    pool().map_or(1, |pool| pool.current_num_threads())
}

thread_local! {
    /// Whether this thread's batched calls stay on it (see [`set_caller_only`]).
    static CALLER_ONLY: Cell<bool> = const { Cell::new(false) };
}

/// While `on`, batched calls made from the calling thread run on that thread alone and wake
/// no pool thread. The algorithms weigh a worker's part of a batch while another worker still
/// steps its env: one core is idle then, and a pool thread on the other would slow that worker.
/// The bits do not change: a call's result does not depend on the thread count.
pub fn set_caller_only(on: bool) {
    CALLER_ONLY.with(|caller_only| caller_only.set(on));
}

/// The chunks of `0..n`.
pub fn chunks(n: usize) -> impl Iterator<Item = Range<usize>> + Clone {
    (0..n.div_ceil(CHUNK)).map(move |c| c * CHUNK..((c + 1) * CHUNK).min(n))
}

/// `run(0), …, run(n_tasks − 1)` in order, computed over the pool.
///
/// Every pool thread is woken at once (a broadcast) and takes the next task from a shared
/// counter; each result goes to its task's slot, so the order of the results, and every bit of
/// what callers add up from them, does not depend on which thread ran what. In training the
/// pool sleeps through each batch of env steps; a parallel iterator then wakes the threads one
/// after the other, and a 2-thread HAPG correction took 2.8 ms after a pause against 2.1-2.4 ms
/// this way (`benchmarks/bench_pause.py`; benchmarks/results_pause.txt).
///
/// Called from inside the pool (a task that itself splits its work, as a trajectory longer than
/// a chunk does in `hapg_correction`), the threads are awake already, and a broadcast would
/// make the caller wait until the other thread had run its copy, which it does only once its
/// own task is done. There the work goes to rayon's work stealing instead.
fn run_tasks<T: Send>(n_tasks: usize, run: impl Fn(usize) -> T + Sync) -> Vec<T> {
    if n_tasks <= 1 || CALLER_ONLY.with(Cell::get) {
        // One sample, or one chunk (or the caller asked): no thread is woken, and the pool is
        // not even looked up.
        return (0..n_tasks).map(run).collect();
    }
    if rayon::current_thread_index().is_some() {
        return (0..n_tasks).into_par_iter().map(&run).collect();
    }
    match pool() {
        // One thread: the caller runs the tasks itself. Handing them to the pool's one thread
        // would cost a wake-up and a sleep of two threads per call, for no parallelism: 30 %
        // of the CPU time of back-to-back 500-row `importance_terms` calls on the Reacher net
        // went to the kernel's futex paths under `perf record`. A study job runs so.
        Some(pool) if pool.current_num_threads() > 1 => {
            let next = AtomicUsize::new(0);
            let slots: Vec<Mutex<Option<T>>> = (0..n_tasks).map(|_| Mutex::new(None)).collect();
            pool.broadcast(|_| loop {
                let task = next.fetch_add(1, Ordering::Relaxed);
                if task >= n_tasks {
                    break;
                }
                let result = run(task);
                *slots[task].lock().unwrap_or_else(|e| e.into_inner()) = Some(result);
            });
            slots
                .into_iter()
                .map(|slot| {
                    slot.into_inner()
                        .unwrap_or_else(|e| e.into_inner())
                        .expect("every task ran")
                })
                .collect()
        }
        _ => (0..n_tasks).map(run).collect(),
    }
}

/// `run(0), …, run(n_tasks − 1)` over the pool, the results in task order: for callers that cut
/// their work themselves, by their input alone, so that the bits do not depend on the threads.
pub fn map_tasks<T: Send>(n_tasks: usize, run: impl Fn(usize) -> T + Sync) -> Vec<T> {
    run_tasks(n_tasks, run)
}

/// Runs `f` on every chunk of `0..n` and returns the results in chunk order.
pub fn map_chunks<T: Send>(n: usize, f: impl Fn(Range<usize>) -> T + Sync) -> Vec<T> {
    let ranges: Vec<Range<usize>> = chunks(n).collect();
    run_tasks(ranges.len(), |c| f(ranges[c].clone()))
}

/// `0..n` cut into at most [`MAX_GROUPS`] groups of consecutive items, by `n` alone. The sizes
/// differ by at most one (the larger groups first), so that threads taking groups one after the
/// other end close together: with 40 chunks, groups of 3 and one of 1 left one of 2 threads
/// with 21 chunks to the other's 19.
fn groups(n: usize) -> Vec<Range<usize>> {
    split_even(n, MAX_GROUPS)
}

/// `0..n` cut into `min(n, parts)` runs of consecutive items (at least one), whose sizes differ
/// by at most one, the larger first: [`groups`] with another bound.
pub fn split_even(n: usize, parts: usize) -> Vec<Range<usize>> {
    let count = n.clamp(1, parts.max(1));
    let (size, larger) = (n / count, n % count);
    let mut start = 0;
    (0..count)
        .map(|g| {
            let end = start + size + usize::from(g < larger);
            let group = start..end;
            start = end;
            group
        })
        .collect()
}

/// Runs `step` on every chunk of `0..n`, group by group: each group of consecutive chunks
/// (see [`groups`]) starts from `init()` and visits its chunks in order. Returns the groups'
/// states in order.
pub fn fold_chunks<S: Send>(
    n: usize,
    init: impl Fn() -> S + Sync,
    step: impl Fn(&mut S, Range<usize>) + Sync,
) -> Vec<S> {
    let ranges: Vec<Range<usize>> = chunks(n).collect();
    let groups = groups(ranges.len());
    run_tasks(groups.len(), |g| {
        let mut state = init();
        ranges[groups[g].clone()]
            .iter()
            .for_each(|r| step(&mut state, r.clone()));
        state
    })
}

/// Runs `step` on every item of `0..n` (a batch's trajectories, say), group by group: each
/// group of consecutive items (see [`groups`]) starts from `init()` and visits its items in
/// order. Returns the groups' states in order.
pub fn fold_items<S: Send>(
    n: usize,
    init: impl Fn() -> S + Sync,
    step: impl Fn(&mut S, usize) + Sync,
) -> Vec<S> {
    let groups = groups(n);
    run_tasks(groups.len(), |g| {
        let mut state = init();
        groups[g].clone().for_each(|i| step(&mut state, i));
        state
    })
}

/// `Σ_chunks f(chunk)` for a function that adds its chunk's share into a buffer of `len`
/// zeros. The sum is taken per group of consecutive chunks, then over groups in order.
pub fn sum_over_chunks(
    n: usize,
    len: usize,
    f: impl Fn(Range<usize>, &mut [f64]) + Sync,
) -> Vec<f64> {
    let mut partials = fold_chunks(n, || vec![0.0; len], |acc, r| f(r, acc)).into_iter();
    let mut total = partials.next().unwrap_or_else(|| vec![0.0; len]);
    for partial in partials {
        total.iter_mut().zip(&partial).for_each(|(t, p)| *t += p);
    }
    total
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The groups cover `0..n` in order, there are at most `MAX_GROUPS` (and at least one), and
    /// their sizes differ by at most one, the larger first.
    #[test]
    fn groups_are_consecutive_and_near_equal() {
        for n in 0..200 {
            let groups = groups(n);
            assert!(!groups.is_empty() && groups.len() <= MAX_GROUPS, "n = {n}");
            assert_eq!(groups[0].start, 0);
            assert_eq!(groups[groups.len() - 1].end, n);
            for pair in groups.windows(2) {
                assert_eq!(pair[0].end, pair[1].start, "n = {n}");
                assert!(pair[0].len() >= pair[1].len(), "n = {n}");
            }
            let sizes: Vec<usize> = groups.iter().map(|g| g.len()).collect();
            let (min, max) = (sizes.iter().min(), sizes.iter().max());
            assert!(
                max.zip(min).is_some_and(|(a, b)| a - b <= 1),
                "n = {n}: {sizes:?}"
            );
        }
        // The case that motivated the even cut: 40 chunks.
        let sizes: Vec<usize> = groups(40).iter().map(|g| g.len()).collect();
        assert_eq!(sizes, [[3; 8], [2; 8]].concat());
    }

    /// With `set_caller_only(true)`, every task runs on the calling thread, in order; without
    /// it, a pool thread takes part. The results are the same either way.
    #[test]
    fn caller_only_calls_wake_no_pool_thread() {
        // The pool is global and the test threads share it: this test may build its own.
        if num_threads() < 2 {
            set_num_threads(2);
        }
        let run = || {
            fold_items(64, Vec::new, |seen: &mut Vec<(usize, Option<usize>)>, i| {
                std::thread::sleep(std::time::Duration::from_micros(200));
                seen.push((i, rayon::current_thread_index()));
            })
        };
        let pooled = run();
        set_caller_only(true);
        let alone = run();
        set_caller_only(false);
        let items = |groups: &[Vec<(usize, Option<usize>)>]| -> Vec<usize> {
            groups.iter().flatten().map(|&(i, _)| i).collect()
        };
        assert_eq!(items(&alone), (0..64).collect::<Vec<_>>());
        assert_eq!(items(&pooled), items(&alone));
        assert!(alone.iter().flatten().all(|&(_, thread)| thread.is_none()));
        assert!(pooled.iter().flatten().any(|&(_, thread)| thread.is_some()));
    }
}
