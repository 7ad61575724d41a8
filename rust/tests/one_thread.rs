//! With a pool of one thread, batched calls run on the calling thread: handing the tasks to the
//! pool's one thread would cost two threads a wake-up and a sleep per call, for no parallelism.
//! The test sets the global pool, so it has this file (and this process) to itself.

use hapg_core::parallel::{map_tasks, num_threads, set_num_threads};

#[test]
fn one_thread_runs_the_tasks_on_the_caller_in_order() {
    set_num_threads(1);
    assert_eq!(num_threads(), 1);
    let ran = map_tasks(8, |task| (task, rayon::current_thread_index()));
    assert_eq!(
        ran.iter().map(|&(task, _)| task).collect::<Vec<_>>(),
        (0..8).collect::<Vec<_>>()
    );
    assert!(ran.iter().all(|&(_, thread)| thread.is_none()), "{ran:?}");
    // The control: with two threads the same call runs on the pool.
    set_num_threads(2);
    let pooled = map_tasks(8, |_| rayon::current_thread_index());
    assert!(pooled.iter().all(|thread| thread.is_some()), "{pooled:?}");
}
