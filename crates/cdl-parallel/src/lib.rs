//! Thread pools for the batched engines that stay usable after `fork()`.
//!
//! rayon's worker threads are not copied by `fork()`: in a forked child the global pool, and any
//! pool built before the fork, has no threads, and work handed to it waits forever. This happens
//! whenever a process that has stepped an env forks workers (`multiprocessing` with the fork
//! start method, data-loader workers, ...). [`Pool::for_each`] therefore runs the work items on
//! the calling thread when the pool has no threads in this process. Results are the same either
//! way, because the engines never let an item depend on the thread that runs it.
//!
//! [`cpu`] detects the CPU's vector extensions once for every engine.

use std::sync::atomic::{AtomicBool, Ordering};

use rayon::prelude::*;

pub mod cpu;
pub mod team;
pub use team::Team;

/// Set in the child of a `fork()` (once [`install_fork_guard`] has run in the parent).
static FORKED: AtomicBool = AtomicBool::new(false);

#[cfg(unix)]
extern "C" fn mark_forked() {
    FORKED.store(true, Ordering::Relaxed);
}

/// Registers the fork handler (idempotent). [`Pool::new`] calls it; call it early too (e.g. when
/// a Python module is imported) so that forks before the first pool are noticed.
pub fn install_fork_guard() {
    #[cfg(unix)]
    {
        static ONCE: std::sync::Once = std::sync::Once::new();
        ONCE.call_once(|| {
            // SAFETY: the child handler only stores to an atomic, which is async-signal-safe.
            unsafe {
                libc::pthread_atfork(None, None, Some(mark_forked));
            }
        });
    }
}

/// Whether this process is the child of a `fork()` that happened after [`install_fork_guard`].
pub fn forked() -> bool {
    FORKED.load(Ordering::Relaxed)
}

/// A private rayon pool of a fixed size, or rayon's global pool, plus the process that made it.
#[derive(Debug)]
pub struct Pool {
    private: Option<rayon::ThreadPool>,
    pid: u32,
}

impl Pool {
    /// A private pool of `threads` threads (`threads >= 1`), or the global pool for `None` (sized
    /// by `RAYON_NUM_THREADS`).
    pub fn new(threads: Option<usize>) -> Result<Pool, rayon::ThreadPoolBuildError> {
        install_fork_guard();
        let private = match threads {
            Some(t) => Some(rayon::ThreadPoolBuilder::new().num_threads(t).build()?),
            None => None,
        };
        Ok(Pool {
            private,
            pid: std::process::id(),
        })
    }

    /// rayon's global pool.
    pub fn global() -> Pool {
        install_fork_guard();
        Pool {
            private: None,
            pid: std::process::id(),
        }
    }

    /// Whether the pool has its threads in this process.
    pub fn has_threads(&self) -> bool {
        match self.private {
            Some(_) => std::process::id() == self.pid,
            None => !forked(),
        }
    }

    /// Runs `work` on every item: on the calling thread for a single item or when the pool has
    /// no threads here (a forked child), else in parallel on the pool.
    pub fn for_each<T: Send, F: Fn(T) + Sync + Send>(&self, items: Vec<T>, work: F) {
        if items.len() <= 1 || !self.has_threads() {
            items.into_iter().for_each(work);
            return;
        }
        match &self.private {
            Some(pool) => pool.install(|| items.into_par_iter().for_each(work)),
            None => items.into_par_iter().for_each(work),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicUsize;

    #[test]
    fn runs_every_item_once() {
        for pool in [
            Pool::global(),
            Pool::new(Some(2)).unwrap(),
            Pool::new(Some(1)).unwrap(),
        ] {
            assert!(pool.has_threads());
            let hits: Vec<AtomicUsize> = (0..100).map(|_| AtomicUsize::new(0)).collect();
            pool.for_each((0..100).collect(), |i: usize| {
                hits[i].fetch_add(1, Ordering::Relaxed);
            });
            assert!(hits.iter().all(|h| h.load(Ordering::Relaxed) == 1));
        }
    }

    #[test]
    fn a_pool_from_another_process_has_no_threads() {
        let mut pool = Pool::new(Some(2)).unwrap();
        pool.pid = pool.pid.wrapping_add(1);
        assert!(!pool.has_threads());
        let sum = AtomicUsize::new(0);
        pool.for_each(vec![1, 2, 3], |i| {
            sum.fetch_add(i, Ordering::Relaxed);
        });
        assert_eq!(sum.load(Ordering::Relaxed), 6);
    }
}
