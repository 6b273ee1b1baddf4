//! Keeps the pool's other workers awake while a run drives the pool.
//!
//! A rayon worker that finds no work for about 20 µs goes to sleep, and
//! the next parallel op has to wake it: measured here (2 threads, a virtual
//! machine), a 2-way op after a serial gap of 20 µs or more took 13–23 µs
//! longer than after none — a futex and a virtual CPU's wake-up. A step
//! has hundreds of such gaps (the graph's bookkeeping, small serial ops
//! between the parallel ones). While [`crate::on_pool`] runs, every other
//! worker runs [`wait_for_work`] instead of sleeping: it takes the pool's
//! jobs as they come, spins while idle for up to [`SPIN`], then naps in
//! growing steps up to [`NAP_MAX`], so a run that waits a long time (for
//! its next batch, for a camera frame) costs the idle cores little. A
//! worker that naps is still "busy" to rayon, which then does not wake it:
//! it finds the work when its nap ends.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

/// Idle time a waiting worker spins through before it starts to nap.
const SPIN: Duration = Duration::from_millis(2);
/// The first nap after `SPIN`; each next one twice as long, up to `NAP_MAX`.
const NAP_MIN: Duration = Duration::from_micros(50);
const NAP_MAX: Duration = Duration::from_millis(1);

/// Whether some run holds the workers awake (one at a time: two sets of
/// waiting workers could each hold a worker the other's run needs).
static HELD: AtomicBool = AtomicBool::new(false);
/// Workers in `wait_for_work` now.
static WAITING: AtomicUsize = AtomicUsize::new(0);

/// Runs `f` (on a worker of the global pool) with the pool's other
/// workers waiting for its work instead of sleeping; where another run
/// holds them already, or the pool has one thread, just runs `f`.
pub(crate) fn with_awake_workers<R>(f: impl FnOnce() -> R) -> R {
    // released on the way out, a panic in `f` included
    let _held = hold();
    f()
}

/// Sets the current pool's other workers waiting, unless another run
/// holds them or the pool has one thread.
fn hold() -> Option<Release> {
    if rayon::current_num_threads() < 2 || HELD.swap(true, Ordering::AcqRel) {
        return None;
    }
    let done = Arc::new(AtomicBool::new(false));
    let me = rayon::current_thread_index();
    let flag = done.clone();
    rayon::spawn_broadcast(move |ctx| {
        if Some(ctx.index()) != me {
            wait_for_work(&flag);
        }
    });
    Some(Release(done))
}

/// Ends the waiting workers and frees the pool for the next run.
struct Release(Arc<AtomicBool>);

impl Drop for Release {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Release);
        HELD.store(false, Ordering::Release);
    }
}

/// A worker's loop while a run holds it: the pool's jobs as they come,
/// spinning, then napping, when there are none; until `done`.
fn wait_for_work(done: &AtomicBool) {
    WAITING.fetch_add(1, Ordering::AcqRel);
    let mut idle_since = Instant::now();
    let mut nap = NAP_MIN;
    while !done.load(Ordering::Acquire) {
        match rayon::yield_now() {
            Some(rayon::Yield::Executed) => {
                idle_since = Instant::now();
                nap = NAP_MIN;
            }
            _ if idle_since.elapsed() < SPIN => std::hint::spin_loop(),
            _ => {
                std::thread::sleep(nap);
                nap = (nap * 2).min(NAP_MAX);
            }
        }
    }
    WAITING.fetch_sub(1, Ordering::AcqRel);
}

#[cfg(test)]
mod tests {
    use super::*;
    use rayon::prelude::*;

    // one test: `HELD` is the process's, so its parts must not overlap;
    // on a thread, so that a run that never ends fails it
    #[test]
    fn held_workers_do_the_work_and_are_released() {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            hold_release_and_run_at_once();
            tx.send(()).unwrap();
        });
        match rx.recv_timeout(Duration::from_secs(60)) {
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => panic!("a run never finished"),
            r => r.expect("the test's thread panicked (above)"),
        }
    }

    fn hold_release_and_run_at_once() {
        let p = Arc::new(
            rayon::ThreadPoolBuilder::new()
                .num_threads(3)
                .build()
                .unwrap(),
        );
        p.install(|| {
            let held = hold();
            assert!(held.is_some(), "the first run holds the workers");
            assert!(hold().is_none(), "a nested run finds them held");
            let a: u64 = (0..100_000u64).into_par_iter().map(|x| x % 7).sum();
            assert_eq!(a, (0..100_000u64).map(|x| x % 7).sum::<u64>());
            // both other workers wait (spinning: the work was just now)
            let t = Instant::now();
            while WAITING.load(Ordering::Acquire) < 2 && t.elapsed() < Duration::from_secs(10) {}
            assert_eq!(WAITING.load(Ordering::Acquire), 2, "two workers wait");
            drop(held);
            let t = Instant::now();
            while WAITING.load(Ordering::Acquire) > 0 && t.elapsed() < Duration::from_secs(10) {}
            assert_eq!(
                WAITING.load(Ordering::Acquire),
                0,
                "released workers stop waiting"
            );
            assert!(hold().is_some(), "released, they can be held again");
        });
        let r =
            p.install(|| std::panic::catch_unwind(|| with_awake_workers(|| panic!("in the run"))));
        assert!(r.is_err());
        assert!(p.install(hold).is_some(), "a panic released them");
        // runs from several threads at once: one holds the workers, the
        // others run beside it, and all of them finish
        let (tx, rx) = std::sync::mpsc::channel();
        for t in 0..3u64 {
            let (p, tx) = (p.clone(), tx.clone());
            std::thread::spawn(move || {
                let s = p.install(|| {
                    with_awake_workers(|| {
                        (0..50)
                            .map(|_| (0..10_000u64).into_par_iter().map(|x| x ^ t).sum::<u64>())
                            .sum::<u64>()
                    })
                });
                tx.send((t, s)).unwrap();
            });
        }
        for _ in 0..3 {
            let (t, s) = rx
                .recv_timeout(Duration::from_secs(60))
                .expect("runs at once: one never finished");
            assert_eq!(s, 50 * (0..10_000u64).map(|x| x ^ t).sum::<u64>());
        }
    }
}
