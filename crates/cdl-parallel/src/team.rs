//! A team of worker threads that spin between short parallel regions.
//!
//! One fused training update runs about eight parallel regions of a few hundred microseconds
//! each, separated by serial code and, between updates, by a millisecond or two of Python.
//! rayon's idle workers go to sleep within microseconds, so every region starts by waking a
//! sleeping thread: on this kind of (virtual) machine that costs tens to hundreds of
//! microseconds per region, and the region's work meanwhile runs on the calling thread alone.
//! A [`Team`]'s workers instead spin for [`SPIN`] after each region before they park, as
//! OpenMP runtimes do by default, so the regions of one update follow each other without
//! wake-ups.
//!
//! Items are handed out one at a time from a shared counter, so which thread runs an item
//! varies; callers must make every item's result independent of that (the engines do). The
//! caller claims items too and only waits for items a worker has claimed, never for a worker
//! to start, so a region completes even when the workers are asleep, busy or gone.
//! [`Team::for_each`] runs the items on the calling thread when the team has no workers, when
//! another thread is using the team (so nested and concurrent calls cannot deadlock), and in
//! the child of a `fork()`, where the workers do not exist (and the wake-up lock may have been
//! copied while held).

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicBool, AtomicPtr, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, OnceLock};
use std::time::{Duration, Instant};

use crate::forked;

/// How long an idle worker spins for the next region before it parks.
pub const SPIN: Duration = Duration::from_millis(2);

/// Bits of the claim word that count items (the rest hold the region's generation).
const INDEX_BITS: u32 = 20;
/// Items per region that the workers share; larger regions run on the calling thread.
pub const MAX_ITEMS: usize = (1 << INDEX_BITS) - 1;
const INDEX_MASK: u64 = (1 << INDEX_BITS) - 1;
/// Generations wrap around; a worker only compares them for equality.
const GENERATION_MASK: u64 = (1 << (64 - 2 * INDEX_BITS)) - 1;

type Job = dyn Fn(usize) + Sync;

/// What the caller publishes for a region.
struct Shared {
    /// `generation << 2 * INDEX_BITS | items << INDEX_BITS | next item`: a worker claims an
    /// item with one compare-and-swap, which fails once the region is over or replaced.
    claim: AtomicU64,
    /// The region's work, `*const &Job` on the caller's stack, valid while any item it
    /// claimed is unfinished.
    job: AtomicPtr<&'static Job>,
    /// Items finished in the current region.
    finished: AtomicUsize,
    /// Whether an item of the current region panicked (on any thread).
    panicked: AtomicBool,
    /// Set when the team is dropped: workers exit at the next region.
    shutdown: AtomicBool,
    /// Workers parked (or about to park) on `wake`.
    sleeping: AtomicUsize,
    lock: Mutex<()>,
    wake: Condvar,
}

impl Shared {
    fn generation(&self) -> u64 {
        // SeqCst: a parking worker's check must be ordered after its `sleeping` increment,
        // against the caller's publish-then-read-`sleeping` (see `wait_for_region`).
        self.claim.load(Ordering::SeqCst) >> (2 * INDEX_BITS)
    }

    /// Claims the next item of region `generation`, or `None` once it has none left.
    fn next_item(&self, generation: u64) -> Option<usize> {
        let mut word = self.claim.load(Ordering::Acquire);
        loop {
            let items = (word >> INDEX_BITS) & INDEX_MASK;
            let next = word & INDEX_MASK;
            if word >> (2 * INDEX_BITS) != generation || next >= items {
                return None;
            }
            match self.claim.compare_exchange_weak(
                word,
                word + 1,
                Ordering::AcqRel,
                Ordering::Acquire,
            ) {
                Ok(_) => return Some(next as usize),
                Err(now) => word = now,
            }
        }
    }

    /// Runs items of region `generation` until none is left. A panicking item sets
    /// `panicked` before it counts as finished, so the caller sees the flag.
    fn run_items(&self, generation: u64) {
        while let Some(i) = self.next_item(generation) {
            // SAFETY: the caller keeps the job alive until every claimed item is finished,
            // and this item is claimed and not yet counted as finished.
            let job: &Job = unsafe { *self.job.load(Ordering::Acquire) };
            if catch_unwind(AssertUnwindSafe(|| job(i))).is_err() {
                self.panicked.store(true, Ordering::Relaxed);
            }
            self.finished.fetch_add(1, Ordering::Release);
        }
    }
}

/// A fixed set of spinning worker threads plus the calling thread (module docs).
pub struct Team {
    shared: Arc<Shared>,
    workers: usize,
    /// Held by the thread running a region.
    busy: Mutex<()>,
}

impl std::fmt::Debug for Team {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Team")
            .field("threads", &self.threads())
            .finish()
    }
}

impl Team {
    /// A team of `threads` threads in all: the caller and `threads - 1` workers (none for 0 or 1).
    pub fn new(threads: usize) -> Team {
        crate::install_fork_guard();
        let shared = Arc::new(Shared {
            claim: AtomicU64::new(0),
            job: AtomicPtr::new(std::ptr::null_mut()),
            finished: AtomicUsize::new(0),
            panicked: AtomicBool::new(false),
            shutdown: AtomicBool::new(false),
            sleeping: AtomicUsize::new(0),
            lock: Mutex::new(()),
            wake: Condvar::new(),
        });
        let workers = threads.saturating_sub(1);
        for index in 0..workers {
            let shared = Arc::clone(&shared);
            std::thread::Builder::new()
                .name(format!("cdl-team-{index}"))
                .spawn(move || worker(&shared))
                .expect("spawning a team worker");
        }
        Team {
            shared,
            workers,
            busy: Mutex::new(()),
        }
    }

    /// The process-wide team of `threads` threads (made on first use, kept for the process).
    pub fn shared(threads: usize) -> &'static Team {
        static TEAMS: OnceLock<Mutex<Vec<&'static Team>>> = OnceLock::new();
        let mut teams = TEAMS
            .get_or_init(Default::default)
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        if let Some(team) = teams.iter().find(|t| t.threads() == threads.max(1)) {
            return team;
        }
        let team: &'static Team = Box::leak(Box::new(Team::new(threads)));
        teams.push(team);
        team
    }

    /// The team as large as rayon's current pool (the global one, or the pool this thread is
    /// running in), so that `RAYON_NUM_THREADS` and `ThreadPool::install` size it too, but no
    /// larger than the CPUs this process may use: spinning threads beyond those would take
    /// turns on a core for whole scheduler time slices.
    pub fn current() -> &'static Team {
        static CPUS: OnceLock<usize> = OnceLock::new();
        let cpus = *CPUS.get_or_init(|| {
            std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get)
        });
        Team::shared(rayon::current_num_threads().min(cpus))
    }

    /// Threads that run items: the workers and the caller.
    pub fn threads(&self) -> usize {
        self.workers + 1
    }

    /// Runs `job(i)` for every `i` in `0..items`, each exactly once, and returns when all have
    /// run. A panic in an item is re-raised here after every item has finished.
    pub fn for_each<F: Fn(usize) + Sync>(&self, items: usize, job: F) {
        let guard = match self.busy.try_lock() {
            Ok(guard) if self.workers > 0 && items > 1 && items <= MAX_ITEMS && !forked() => guard,
            _ => {
                (0..items).for_each(job);
                return;
            }
        };
        let shared = &*self.shared;
        let job_ref: &(dyn Fn(usize) + Sync + '_) = &job;
        // SAFETY: only the lifetime is erased; the pointer is cleared below before `job` dies,
        // and no worker reads it for this region after every claimed item has finished.
        let job_static: &'static Job =
            unsafe { std::mem::transmute::<&(dyn Fn(usize) + Sync + '_), &'static Job>(job_ref) };
        let slot = &job_static as *const &'static Job as *mut &'static Job;
        shared.job.store(slot, Ordering::Release);
        shared.finished.store(0, Ordering::Relaxed);
        shared.panicked.store(false, Ordering::Relaxed);
        let generation = (shared.generation() + 1) & GENERATION_MASK;
        shared.claim.store(
            (generation << (2 * INDEX_BITS)) | ((items as u64) << INDEX_BITS),
            Ordering::SeqCst,
        );
        if shared.sleeping.load(Ordering::SeqCst) > 0 {
            let _lock = shared.lock.lock().unwrap_or_else(|e| e.into_inner());
            shared.wake.notify_all();
        }
        shared.run_items(generation);
        // Items the workers claimed may still run.
        let mut spins = 0u32;
        while shared.finished.load(Ordering::Acquire) < items {
            pause(&mut spins);
        }
        shared.job.store(std::ptr::null_mut(), Ordering::Release);
        let panicked = shared.panicked.load(Ordering::Relaxed);
        drop(guard);
        if panicked {
            panic!("an item of a parallel region panicked (its message is printed above)");
        }
    }

    /// Runs `job` on every element of `items` (each once, on some thread of the team).
    pub fn for_each_mut<T: Send, F: Fn(&mut T) + Sync>(&self, items: &mut [T], job: F) {
        let base = SendPtr(items.as_mut_ptr());
        let n = items.len();
        self.for_each(n, |i| {
            let base = &base;
            // SAFETY: `i < n` and every index is handed out exactly once, so the `&mut`s are
            // disjoint and live no longer than `items`' borrow.
            job(unsafe { &mut *base.0.add(i) })
        });
    }

    /// Runs `job(index, chunk)` on every `chunk`-long piece of `items` (the last may be
    /// shorter), as `chunks_mut(chunk).enumerate()` does.
    pub fn for_each_chunk_mut<T: Send, F: Fn(usize, &mut [T]) + Sync>(
        &self,
        items: &mut [T],
        chunk: usize,
        job: F,
    ) {
        assert!(chunk > 0, "chunk must be > 0");
        let base = SendPtr(items.as_mut_ptr());
        let len = items.len();
        self.for_each(len.div_ceil(chunk), |i| {
            let base = &base;
            let start = i * chunk;
            let end = (start + chunk).min(len);
            // SAFETY: chunks of distinct indices are disjoint ranges inside `items`.
            job(i, unsafe {
                std::slice::from_raw_parts_mut(base.0.add(start), end - start)
            })
        });
    }
}

impl Drop for Team {
    fn drop(&mut self) {
        let shared = &*self.shared;
        shared.shutdown.store(true, Ordering::Release);
        // An empty region wakes every worker, which then sees `shutdown` and exits.
        let generation = (shared.generation() + 1) & GENERATION_MASK;
        shared
            .claim
            .store(generation << (2 * INDEX_BITS), Ordering::SeqCst);
        let _lock = shared.lock.lock().unwrap_or_else(|e| e.into_inner());
        shared.wake.notify_all();
    }
}

/// A raw pointer that may be shared with the team (the users above keep accesses disjoint).
struct SendPtr<T>(*mut T);
// SAFETY: see the users: every element is accessed by one thread at a time.
unsafe impl<T: Send> Sync for SendPtr<T> {}
unsafe impl<T: Send> Send for SendPtr<T> {}

fn worker(shared: &Shared) {
    let mut seen = 0;
    loop {
        seen = wait_for_region(shared, seen);
        if shared.shutdown.load(Ordering::Acquire) {
            return;
        }
        shared.run_items(seen);
    }
}

/// One round of a spin-wait: a pause instruction at first, then a yield of the CPU, so that a
/// thread the wait depends on gets the core if it shares this one.
fn pause(spins: &mut u32) {
    *spins = spins.wrapping_add(1);
    if *spins < 1 << 14 {
        std::hint::spin_loop();
    } else {
        std::thread::yield_now();
    }
}

/// Spins (then parks) until a region newer than `seen` is published; returns its generation.
fn wait_for_region(shared: &Shared, seen: u64) -> u64 {
    let start = Instant::now();
    let mut spins = 0u32;
    loop {
        let generation = shared.generation();
        if generation != seen {
            return generation;
        }
        if spins.is_multiple_of(256) && start.elapsed() >= SPIN {
            break;
        }
        pause(&mut spins);
    }
    let mut lock = shared.lock.lock().unwrap_or_else(|e| e.into_inner());
    shared.sleeping.fetch_add(1, Ordering::SeqCst);
    loop {
        let generation = shared.generation();
        if generation != seen {
            shared.sleeping.fetch_sub(1, Ordering::SeqCst);
            return generation;
        }
        lock = shared.wake.wait(lock).unwrap_or_else(|e| e.into_inner());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_item_runs_once_over_many_regions() {
        for threads in [1, 2, 3] {
            let team = Team::new(threads);
            for items in [0, 1, 2, 7, 100] {
                for _ in 0..50 {
                    let hits: Vec<AtomicUsize> = (0..items).map(|_| AtomicUsize::new(0)).collect();
                    team.for_each(items, |i| {
                        hits[i].fetch_add(1, Ordering::Relaxed);
                    });
                    assert!(hits.iter().all(|h| h.load(Ordering::Relaxed) == 1));
                }
            }
        }
    }

    #[test]
    fn workers_wake_after_parking() {
        let team = Team::new(2);
        for _ in 0..3 {
            std::thread::sleep(SPIN * 2);
            let sum = AtomicUsize::new(0);
            team.for_each(64, |i| {
                sum.fetch_add(i, Ordering::Relaxed);
            });
            assert_eq!(sum.load(Ordering::Relaxed), 63 * 64 / 2);
        }
    }

    #[test]
    fn the_workers_take_part() {
        let team = Team::new(2);
        let caller = std::thread::current().id();
        let on_worker = AtomicUsize::new(0);
        // Items that wait long enough for the spinning worker to claim some.
        for _ in 0..20 {
            team.for_each(8, |_| {
                std::thread::sleep(Duration::from_micros(200));
                if std::thread::current().id() != caller {
                    on_worker.fetch_add(1, Ordering::Relaxed);
                }
            });
        }
        assert!(on_worker.load(Ordering::Relaxed) > 0);
    }

    #[test]
    fn nested_and_concurrent_calls_run_inline() {
        let team = Arc::new(Team::new(2));
        let total = AtomicUsize::new(0);
        team.for_each(4, |_| {
            team.for_each(5, |_| {
                total.fetch_add(1, Ordering::Relaxed);
            });
        });
        assert_eq!(total.load(Ordering::Relaxed), 20);
        let handles: Vec<_> = (0..4)
            .map(|_| {
                let team = Arc::clone(&team);
                std::thread::spawn(move || {
                    let count = AtomicUsize::new(0);
                    for _ in 0..100 {
                        team.for_each(10, |_| {
                            count.fetch_add(1, Ordering::Relaxed);
                        });
                    }
                    count.load(Ordering::Relaxed)
                })
            })
            .collect();
        for h in handles {
            assert_eq!(h.join().unwrap(), 1000);
        }
    }

    #[test]
    fn mut_helpers_touch_every_element_once() {
        let team = Team::new(2);
        let mut v: Vec<usize> = vec![0; 103];
        team.for_each_mut(&mut v, |x| *x += 1);
        assert!(v.iter().all(|&x| x == 1));
        team.for_each_chunk_mut(&mut v, 10, |i, chunk| {
            assert!(chunk.len() == 10 || (i == 10 && chunk.len() == 3));
            for x in chunk {
                *x += i;
            }
        });
        assert_eq!(v[0], 1);
        assert_eq!(v[102], 11);
    }

    #[test]
    fn a_panicking_item_is_reraised_after_the_others() {
        let team = Team::new(2);
        let done = AtomicUsize::new(0);
        let result = catch_unwind(AssertUnwindSafe(|| {
            team.for_each(50, |i| {
                if i == 7 {
                    panic!("item 7");
                }
                done.fetch_add(1, Ordering::Relaxed);
            })
        }));
        assert!(result.is_err());
        assert_eq!(done.load(Ordering::Relaxed), 49);
        // The team still works afterwards.
        let count = AtomicUsize::new(0);
        team.for_each(30, |_| {
            count.fetch_add(1, Ordering::Relaxed);
        });
        assert_eq!(count.load(Ordering::Relaxed), 30);
    }
}
