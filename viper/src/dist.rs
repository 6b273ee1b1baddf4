//! The ranks of a data-parallel run: this process alone, or (cargo feature
//! `mpi`) the processes an MPI launcher (`mpirun`, `srun`) started, joined
//! over the system's MPI through the `mpi` crate.
//!
//! Every collective runs under a watchdog: when one waits longer than the
//! timeout for the other ranks (one died, hangs, or its node went away),
//! the job is stopped with MPI_Abort and a line saying which rank gave up
//! waiting on what, instead of hanging forever.

use std::time::Duration;

use anyhow::{Result, bail};

/// Environment variables by which MPI launchers tell a process its world
/// size (Open MPI, MPICH/Hydra and Intel MPI, PMIx launchers).
const LAUNCHER_SIZE_VARS: [&str; 3] = ["OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "PMIX_SIZE"];

/// The default of `rank_timeout_s`: far above a paper-scale step (about a
/// minute here) plus a checkpoint write.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(600);

/// The world size a launcher announced, if any.
pub fn launcher_size() -> Option<usize> {
    LAUNCHER_SIZE_VARS
        .iter()
        .find_map(|v| std::env::var(v).ok()?.trim().parse().ok())
}

/// This process's place among the ranks, and the collectives between them.
pub struct Ranks {
    rank: usize,
    size: usize,
    #[cfg(feature = "mpi")]
    mpi: Option<with_mpi::World>,
}

impl std::fmt::Debug for Ranks {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "rank {} of {}", self.rank, self.size)
    }
}

impl Ranks {
    /// A run of one process.
    pub fn single() -> Ranks {
        Ranks {
            rank: 0,
            size: 1,
            #[cfg(feature = "mpi")]
            mpi: None,
        }
    }

    /// The ranks the launcher started, or this process alone when none did.
    pub fn from_launcher() -> Result<Ranks> {
        let Some(n) = launcher_size() else {
            return Ok(Ranks::single());
        };
        #[cfg(feature = "mpi")]
        {
            let _ = n;
            with_mpi::World::join()
        }
        #[cfg(not(feature = "mpi"))]
        {
            if n > 1 {
                bail!(
                    "started as one of {n} MPI ranks, but this viper was built without the `mpi` feature (cargo build --release --features mpi)"
                );
            }
            Ok(Ranks::single())
        }
    }

    pub fn rank(&self) -> usize {
        self.rank
    }
    pub fn size(&self) -> usize {
        self.size
    }
    /// Rank 0 writes the logs, progress and checkpoints.
    pub fn is_root(&self) -> bool {
        self.rank == 0
    }

    /// How long a collective may wait for the other ranks.
    pub fn set_timeout(&self, t: Duration) {
        #[cfg(feature = "mpi")]
        if let Some(w) = &self.mpi {
            w.set_timeout(t);
        }
        let _ = t;
    }

    /// Sums `buf` element-wise over the ranks, in place (`what` names it
    /// in the watchdog's message).
    pub fn sum_f32(&self, what: &str, buf: &mut [f32]) -> Result<()> {
        #[cfg(feature = "mpi")]
        if let Some(w) = &self.mpi {
            return w.sum_f32(what, buf);
        }
        let _ = (what, buf);
        Ok(())
    }

    /// As [`Ranks::sum_f32`], in f64 (counts, metric sums).
    pub fn sum_f64(&self, what: &str, buf: &mut [f64]) -> Result<()> {
        #[cfg(feature = "mpi")]
        if let Some(w) = &self.mpi {
            return w.sum_f64(what, buf);
        }
        let _ = (what, buf);
        Ok(())
    }

    /// Overwrites `buf` on every rank with rank 0's.
    pub fn broadcast_f32(&self, what: &str, buf: &mut [f32]) -> Result<()> {
        #[cfg(feature = "mpi")]
        if let Some(w) = &self.mpi {
            return w.broadcast_f32(what, buf);
        }
        let _ = (what, buf);
        Ok(())
    }

    /// Ends the whole job after an error on this rank (the others would
    /// otherwise wait for it until their watchdogs fire). Returns on a run
    /// of one process.
    pub fn abort_others(&self, code: i32) {
        #[cfg(feature = "mpi")]
        if let Some(w) = &self.mpi {
            w.abort(code);
        }
        let _ = code;
    }
}

/// Checks that each piece of a step has the two samples BatchNorm needs.
pub fn check_batch_split(batch: usize, ranks: usize, accumulate: usize) -> Result<()> {
    if batch < 2 * ranks * accumulate {
        bail!(
            "batch_size = {batch} over {ranks} rank(s) x accumulate = {accumulate}: each piece needs at least 2 samples (BatchNorm needs a batch); use batch_size >= {}",
            2 * ranks * accumulate
        );
    }
    Ok(())
}

#[cfg(feature = "mpi")]
mod with_mpi {
    use std::cell::RefCell;
    use std::sync::atomic::{AtomicU64, Ordering};
    use std::sync::{Arc, Mutex};
    use std::time::{Duration, Instant};

    use anyhow::{Result, bail};
    use mpi::collective::SystemOperation;
    use mpi::environment::Universe;
    use mpi::topology::SimpleCommunicator;
    use mpi::traits::*;

    use super::{DEFAULT_TIMEOUT, Ranks};

    /// Elements per reduction call: large enough to run at the link's
    /// bandwidth, small enough that the copy beside it stays small.
    const CHUNK: usize = 1 << 22;

    /// What a rank is waiting on, and since when.
    struct Watch {
        waiting: Mutex<Option<(String, Instant)>>,
        timeout_ms: AtomicU64,
    }

    pub(super) struct World {
        // drop order: the communicator before the universe (MPI_Finalize)
        world: SimpleCommunicator,
        _universe: Universe,
        watch: Arc<Watch>,
        scratch32: RefCell<Vec<f32>>,
        scratch64: RefCell<Vec<f64>>,
    }

    impl World {
        pub(super) fn join() -> Result<Ranks> {
            let Some((universe, threading)) =
                mpi::initialize_with_threading(mpi::Threading::Multiple)
            else {
                bail!("MPI was already initialised in this process");
            };
            // the watchdog calls MPI_Abort from its own thread
            if threading != mpi::Threading::Multiple {
                bail!(
                    "the MPI library grants thread level {threading:?}; the rank watchdog needs Multiple"
                );
            }
            let world = universe.world();
            let (rank, size) = (world.rank() as usize, world.size() as usize);
            let watch = Arc::new(Watch {
                waiting: Mutex::new(None),
                timeout_ms: AtomicU64::new(DEFAULT_TIMEOUT.as_millis() as u64),
            });
            let w = watch.clone();
            std::thread::Builder::new()
                .name("rank-watchdog".into())
                .spawn(move || watchdog(rank, &w))?;
            Ok(Ranks {
                rank,
                size,
                mpi: Some(World {
                    world,
                    _universe: universe,
                    watch,
                    scratch32: RefCell::new(Vec::new()),
                    scratch64: RefCell::new(Vec::new()),
                }),
            })
        }

        pub(super) fn set_timeout(&self, t: Duration) {
            self.watch
                .timeout_ms
                .store(t.as_millis() as u64, Ordering::Relaxed);
        }

        fn watched<R>(&self, what: &str, f: impl FnOnce() -> R) -> R {
            *self.watch.waiting.lock().unwrap_or_else(|e| e.into_inner()) =
                Some((what.to_string(), Instant::now()));
            let r = f();
            *self.watch.waiting.lock().unwrap_or_else(|e| e.into_inner()) = None;
            r
        }

        pub(super) fn sum_f32(&self, what: &str, buf: &mut [f32]) -> Result<()> {
            self.sum(what, buf, &mut self.scratch32.borrow_mut());
            Ok(())
        }

        pub(super) fn sum_f64(&self, what: &str, buf: &mut [f64]) -> Result<()> {
            self.sum(what, buf, &mut self.scratch64.borrow_mut());
            Ok(())
        }

        /// In place, a chunk at a time through one reused copy (the crate
        /// has no MPI_IN_PLACE).
        fn sum<T: Equivalence + Copy>(&self, what: &str, buf: &mut [T], scratch: &mut Vec<T>) {
            for chunk in buf.chunks_mut(CHUNK) {
                scratch.clear();
                scratch.extend_from_slice(chunk);
                self.watched(what, || {
                    self.world
                        .all_reduce_into(&scratch[..], chunk, SystemOperation::sum())
                });
            }
        }

        pub(super) fn broadcast_f32(&self, what: &str, buf: &mut [f32]) -> Result<()> {
            let root = self.world.process_at_rank(0);
            for chunk in buf.chunks_mut(CHUNK) {
                self.watched(what, || root.broadcast_into(chunk));
            }
            Ok(())
        }

        pub(super) fn abort(&self, code: i32) {
            self.world.abort(code)
        }
    }

    /// Stops the job when a collective has waited past the timeout.
    fn watchdog(rank: usize, w: &Watch) {
        loop {
            std::thread::sleep(Duration::from_millis(200));
            let limit = Duration::from_millis(w.timeout_ms.load(Ordering::Relaxed));
            let late = w
                .waiting
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .as_ref()
                .filter(|(_, since)| since.elapsed() > limit)
                .map(|(what, _)| what.clone());
            if let Some(what) = late {
                eprintln!(
                    "viper: rank {rank}: {what} waited more than {} s for the other ranks (rank_timeout_s): a rank died or hangs; stopping the job",
                    limit.as_secs_f64()
                );
                SimpleCommunicator::world().abort(3);
            }
        }
    }
}
