//! Threading is the caller's choice: a thread count (0: all cores) or a rayon pool. Work
//! is split into tasks whose results do not depend on which thread runs them, so outputs
//! are bit-identical for any thread count.

use std::cell::UnsafeCell;

/// The threads an engine runs on.
pub struct Threads {
    pool: Option<rayon::ThreadPool>,
    n: usize,
}

impl std::fmt::Debug for Threads {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Threads({})", self.n)
    }
}

impl Threads {
    /// `n` threads; 0 means one per core.
    pub fn new(n: usize) -> Result<Threads, String> {
        let n = if n == 0 { std::thread::available_parallelism().map_or(1, |v| v.get()) } else { n };
        if n == 1 {
            return Ok(Threads { pool: None, n });
        }
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .thread_name(|i| format!("sam-{i}"))
            .build()
            .map_err(|e| e.to_string())?;
        Ok(Threads { pool: Some(pool), n })
    }

    /// Use a pool the caller owns.
    pub fn from_pool(pool: rayon::ThreadPool) -> Threads {
        let n = pool.current_num_threads();
        Threads { pool: Some(pool), n }
    }

    pub fn count(&self) -> usize {
        self.n
    }

    /// Run `f(task, slot)` for every task in `0..tasks`; `slot < count()` identifies the
    /// running thread (for per-thread scratch) and never two concurrent tasks at once.
    pub fn run(&self, tasks: usize, f: &(dyn Fn(usize, usize) + Sync)) {
        match &self.pool {
            Some(pool) if tasks > 1 => pool.install(|| {
                use rayon::prelude::*;
                (0..tasks).into_par_iter().for_each(|t| f(t, rayon::current_thread_index().unwrap_or(0)));
            }),
            _ => (0..tasks).for_each(|t| f(t, 0)),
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
#[derive(Clone, Copy)]
pub struct SyncPtr(pub *mut f32);
// SAFETY: users write disjoint ranges only.
unsafe impl Send for SyncPtr {}
unsafe impl Sync for SyncPtr {}

impl SyncPtr {
    pub fn new(s: &mut [f32]) -> Self {
        SyncPtr(s.as_mut_ptr())
    }

    /// # Safety
    /// `off..off + len` is inside the buffer and no other task touches it meanwhile.
    #[allow(clippy::mut_from_ref)]
    pub unsafe fn slice(&self, off: usize, len: usize) -> &mut [f32] {
        std::slice::from_raw_parts_mut(self.0.add(off), len)
    }

    /// # Safety
    /// `i` is inside the buffer and no other task touches it meanwhile.
    pub unsafe fn write(&self, i: usize, v: f32) {
        *self.0.add(i) = v;
    }
}
