//! Threading is the caller's choice: a thread count (0: all cores). Work is split into
//! tasks whose results do not depend on which thread runs them, so outputs are
//! bit-identical for any thread count.
//!
//! The pool is a few lines of its own rather than rayon: dispatching a job allocates
//! nothing (rayon's injector queue allocates a block every few dozen jobs), which the
//! zero-allocation guarantee of steady-state inference needs. Workers take task indices
//! from one atomic counter; the calling thread works too.

use std::cell::UnsafeCell;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;

type Job = *const (dyn Fn(usize, usize) + Sync);

struct Shared {
    /// The current job; written by the caller only while every worker is idle.
    job: UnsafeCell<(Option<Job>, usize)>,
    generation: AtomicUsize,
    next: AtomicUsize,
    done: AtomicUsize,
    panicked: AtomicBool,
    shutdown: AtomicBool,
}

// SAFETY: `job` is written only between generations (no worker reads it then) and the
// closure it points at is `Sync`.
unsafe impl Sync for Shared {}
unsafe impl Send for Shared {}

/// The threads an engine runs on.
pub struct Threads {
    /// Serialises concurrent callers (an engine shared between threads).
    busy: std::sync::Mutex<()>,
    shared: Arc<Shared>,
    workers: Vec<JoinHandle<()>>,
    n: usize,
}

impl std::fmt::Debug for Threads {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Threads({})", self.n)
    }
}

impl Threads {
    /// `n` threads including the caller's; 0 means one per core.
    pub fn new(n: usize) -> Result<Threads, String> {
        let n = if n == 0 { std::thread::available_parallelism().map_or(1, |v| v.get()) } else { n };
        let shared = Arc::new(Shared {
            job: UnsafeCell::new((None, 0)),
            generation: AtomicUsize::new(0),
            next: AtomicUsize::new(0),
            done: AtomicUsize::new(0),
            panicked: AtomicBool::new(false),
            shutdown: AtomicBool::new(false),
        });
        let mut workers = Vec::with_capacity(n.saturating_sub(1));
        for slot in 1..n {
            let sh = shared.clone();
            let h = std::thread::Builder::new()
                .name(format!("sam-{slot}"))
                .spawn(move || worker(&sh, slot))
                .map_err(|e| e.to_string())?;
            workers.push(h);
        }
        Ok(Threads { busy: std::sync::Mutex::new(()), shared, workers, n })
    }

    pub fn count(&self) -> usize {
        self.n
    }

    /// Run `f(task, slot)` for every task in `0..tasks`; `slot < count()` identifies the
    /// running thread (for per-thread scratch), never two concurrent tasks at once.
    pub fn run(&self, tasks: usize, f: &(dyn Fn(usize, usize) + Sync)) {
        if self.n == 1 || tasks <= 1 {
            (0..tasks).for_each(|t| f(t, 0));
            return;
        }
        let _busy = self.busy.lock().unwrap_or_else(|e| e.into_inner());
        let sh = &*self.shared;
        // SAFETY: every worker is idle (the previous run waited for all of them), and
        // this run waits for all of them again before `f` goes out of scope.
        unsafe {
            let job: Job = std::mem::transmute::<&(dyn Fn(usize, usize) + Sync), Job>(f);
            *sh.job.get() = (Some(job), tasks);
        }
        sh.next.store(0, Ordering::SeqCst);
        sh.done.store(0, Ordering::SeqCst);
        sh.generation.fetch_add(1, Ordering::SeqCst);
        for w in &self.workers {
            w.thread().unpark();
        }
        let mine = catch_unwind(AssertUnwindSafe(|| drain(sh, f, tasks, 0)));
        let mut spins = 0u32;
        while sh.done.load(Ordering::Acquire) < self.workers.len() {
            spins += 1;
            if spins < 1 << 12 {
                std::hint::spin_loop();
            } else {
                std::thread::yield_now();
            }
        }
        // SAFETY: all workers are done with this job.
        unsafe { *sh.job.get() = (None, 0) };
        if let Err(p) = mine {
            std::panic::resume_unwind(p);
        }
        if sh.panicked.swap(false, Ordering::SeqCst) {
            panic!("a task panicked on a worker thread");
        }
    }
}

fn drain(sh: &Shared, f: &(dyn Fn(usize, usize) + Sync), tasks: usize, slot: usize) {
    loop {
        let t = sh.next.fetch_add(1, Ordering::AcqRel);
        if t >= tasks {
            break;
        }
        f(t, slot);
    }
}

fn worker(sh: &Shared, slot: usize) {
    let mut seen = 0;
    loop {
        let mut spins = 0u32;
        loop {
            let g = sh.generation.load(Ordering::Acquire);
            if g != seen {
                seen = g;
                break;
            }
            spins += 1;
            if spins < 1 << 14 {
                std::hint::spin_loop();
            } else {
                std::thread::park();
            }
        }
        if sh.shutdown.load(Ordering::Acquire) {
            return;
        }
        // SAFETY: the caller set the job before bumping the generation and keeps it
        // alive until this worker reports done.
        let (job, tasks) = unsafe { *sh.job.get() };
        if let Some(job) = job {
            let f = unsafe { &*job };
            if catch_unwind(AssertUnwindSafe(|| drain(sh, f, tasks, slot))).is_err() {
                sh.panicked.store(true, Ordering::SeqCst);
            }
        }
        sh.done.fetch_add(1, Ordering::AcqRel);
    }
}

impl Drop for Threads {
    fn drop(&mut self) {
        self.shared.shutdown.store(true, Ordering::SeqCst);
        self.shared.generation.fetch_add(1, Ordering::SeqCst);
        for w in &self.workers {
            w.thread().unpark();
        }
        for w in self.workers.drain(..) {
            let _ = w.join();
        }
    }
}

/// One value per thread slot (see [`Threads::run`]).
pub struct PerThread<T> {
    slots: Vec<UnsafeCell<T>>,
}

// SAFETY: a slot is only ever used by the one thread that `Threads::run` gives it to.
unsafe impl<T: Send> Sync for PerThread<T> {}

impl<T> PerThread<T> {
    pub fn new(n: usize, make: impl Fn() -> T) -> Self {
        PerThread { slots: (0..n.max(1)).map(|_| UnsafeCell::new(make())).collect() }
    }

    /// # Safety
    /// Only from inside `Threads::run`, with the slot it passed.
    #[allow(clippy::mut_from_ref)]
    pub unsafe fn get(&self, slot: usize) -> &mut T {
        &mut *self.slots[slot].get()
    }

    pub fn iter_mut(&mut self) -> impl Iterator<Item = &mut T> {
        self.slots.iter_mut().map(|c| c.get_mut())
    }
}

/// A raw pointer that tasks writing disjoint ranges of one buffer can share.
pub struct SyncPtr<T = f32>(pub *mut T);
impl<T> Clone for SyncPtr<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for SyncPtr<T> {}
// SAFETY: users write disjoint ranges only.
unsafe impl<T> Send for SyncPtr<T> {}
unsafe impl<T> Sync for SyncPtr<T> {}

impl<T> SyncPtr<T> {
    pub fn new(s: &mut [T]) -> Self {
        SyncPtr(s.as_mut_ptr())
    }

    /// # Safety
    /// `off..off + len` is inside the buffer and no other task touches it meanwhile.
    #[allow(clippy::mut_from_ref)]
    pub unsafe fn slice(&self, off: usize, len: usize) -> &mut [T] {
        std::slice::from_raw_parts_mut(self.0.add(off), len)
    }

    /// # Safety
    /// `i` is inside the buffer and no other task touches it meanwhile.
    pub unsafe fn write(&self, i: usize, v: T) {
        *self.0.add(i) = v;
    }
}
