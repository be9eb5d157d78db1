//! ThreadPool: every task runs exactly once with a valid thread index, for many task counts
//! (including 0 and fewer tasks than threads), repeated runs, and panics propagate without a
//! hang.

use ftact_kernels::pool::ThreadPool;
use std::sync::atomic::{AtomicUsize, Ordering};

#[test]
fn results_match_serial() {
    for t in [1usize, 2, 3, 4, 7] {
        let pool = ThreadPool::new(t);
        assert_eq!(pool.n_threads(), t);
        for n_tasks in [0usize, 1, 2, 3, 5, 6, 7, 8, 31, 100, 1000] {
            for _rep in 0..3 {
                let hits: Vec<AtomicUsize> = (0..n_tasks).map(|_| AtomicUsize::new(0)).collect();
                let vals: Vec<AtomicUsize> = (0..n_tasks).map(|_| AtomicUsize::new(0)).collect();
                let bad_thread = AtomicUsize::new(0);
                pool.run(n_tasks, &|task, thread| {
                    if thread >= t {
                        bad_thread.fetch_add(1, Ordering::Relaxed);
                    }
                    hits[task].fetch_add(1, Ordering::Relaxed);
                    vals[task].store(task * task + 1, Ordering::Relaxed);
                });
                assert_eq!(bad_thread.load(Ordering::Relaxed), 0);
                for i in 0..n_tasks {
                    assert_eq!(hits[i].load(Ordering::Relaxed), 1, "t={t} n_tasks={n_tasks} task {i}");
                    assert_eq!(vals[i].load(Ordering::Relaxed), i * i + 1);
                }
            }
        }
    }
}

#[test]
fn zero_means_available_parallelism() {
    let pool = ThreadPool::new(0);
    assert!(pool.n_threads() >= 1);
    let c = AtomicUsize::new(0);
    pool.run(10, &|_, _| {
        c.fetch_add(1, Ordering::Relaxed);
    });
    assert_eq!(c.load(Ordering::Relaxed), 10);
}

#[test]
fn many_quick_runs() {
    // The hand-off must not lose a wake-up: thousands of tiny jobs back to back.
    let pool = ThreadPool::new(3);
    let c = AtomicUsize::new(0);
    for _ in 0..5000 {
        pool.run(3, &|_, _| {
            c.fetch_add(1, Ordering::Relaxed);
        });
    }
    assert_eq!(c.load(Ordering::Relaxed), 15000);
}

#[test]
fn sleeping_workers_wake_up() {
    let pool = ThreadPool::new(3);
    let c = AtomicUsize::new(0);
    for _ in 0..5 {
        std::thread::sleep(std::time::Duration::from_millis(20)); // workers are blocked by now
        pool.run(7, &|_, _| {
            c.fetch_add(1, Ordering::Relaxed);
        });
    }
    assert_eq!(c.load(Ordering::Relaxed), 35);
}

#[test]
fn panic_propagates_and_pool_survives() {
    for t in [1usize, 3] {
        let pool = ThreadPool::new(t);
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            pool.run(50, &|task, _| {
                if task == 17 {
                    panic!("task 17 fails");
                }
            });
        }));
        assert!(r.is_err(), "panic must reach the caller of run (threads={t})");
        // still usable afterwards
        let c = AtomicUsize::new(0);
        pool.run(20, &|_, _| {
            c.fetch_add(1, Ordering::Relaxed);
        });
        assert_eq!(c.load(Ordering::Relaxed), 20);
    }
}

#[test]
fn shared_between_threads() {
    let pool = std::sync::Arc::new(ThreadPool::new(2));
    let handles: Vec<_> = (0..3)
        .map(|_| {
            let p = pool.clone();
            std::thread::spawn(move || {
                let c = AtomicUsize::new(0);
                for _ in 0..200 {
                    p.run(5, &|_, _| {
                        c.fetch_add(1, Ordering::Relaxed);
                    });
                }
                c.load(Ordering::Relaxed)
            })
        })
        .collect();
    for h in handles {
        assert_eq!(h.join().ok(), Some(1000));
    }
}

#[test]
fn types_are_send_sync() {
    fn assert_send_sync<T: Send + Sync>() {}
    assert_send_sync::<ThreadPool>();
    assert_send_sync::<ftact_kernels::Kernels>();
    fn assert_copy<T: Copy>() {}
    assert_copy::<ftact_kernels::Kernels>();
}
