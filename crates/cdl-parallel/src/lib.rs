//! Thread pools for cdl's batched engines that stay usable after `fork()`, a spinning thread
//! team for short repeated parallel regions, and CPU feature detection done once.
//!
//! This is support code of the engines (`cdl-chemical`, `cdl-physical`, `cdl-nn`); it knows
//! nothing of causal graphs. (Where the engines speak of graphs, the convention is the one of
//! `cdl-graph`: a `(d, d + 1)` matrix, row = effect, column = cause, last column = the action.)
//!
//! rayon's worker threads are not copied by `fork()`: in a forked child the global pool, and any
//! pool built before the fork, has no threads, and work handed to it waits forever. This happens
//! whenever a process that has stepped an env forks workers (`multiprocessing` with the fork
//! start method, data-loader workers, ...). [`Pool::for_each`] therefore runs the work items on
//! the calling thread when the pool has no threads in this process. Results are the same either
//! way, because the engines never let an item depend on the thread that runs it.
//!
//! [`Team`] is a set of workers that spin for [`SPIN`] between regions instead of parking, for
//! the fused network passes' regions of a few hundred microseconds; [`cpu_features`] reports
//! the vector extensions every engine's kernels choose from.
//!
//! # Example
//!
//! ```
//! use std::sync::atomic::{AtomicUsize, Ordering};
//!
//! use cdl_parallel::{Pool, Team};
//!
//! // A private pool of two threads: every item runs exactly once, on whichever thread.
//! let pool = Pool::new(Some(2)).expect("two threads");
//! let hits: Vec<AtomicUsize> = (0..100).map(|_| AtomicUsize::new(0)).collect();
//! pool.for_each((0..100).collect(), |i: usize| {
//!     hits[i].fetch_add(1, Ordering::Relaxed);
//! });
//! assert!(hits.iter().all(|h| h.load(Ordering::Relaxed) == 1));
//!
//! // A team writes each chunk of a buffer from one thread.
//! let mut data = vec![0u32; 64];
//! Team::new(2).for_each_chunk_mut(&mut data, 16, |chunk, values| {
//!     values.iter_mut().for_each(|v| *v = chunk as u32);
//! });
//! assert_eq!(data[47], 2);
//!
//! // Wider instruction sets imply the narrower ones.
//! let cpu = cdl_parallel::cpu_features();
//! assert!(!cpu.avx2 || cpu.avx);
//! ```

#![warn(missing_docs)]

use std::sync::atomic::{AtomicBool, Ordering};

use rayon::prelude::*;

mod cpu;
mod team;

pub use cpu::{Features, features as cpu_features};
pub use team::{MAX_ITEMS, SPIN, Team};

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
