//! Grad mode: whether ops on this thread record a graph.

use std::cell::Cell;

thread_local! {
    static GRAD_ENABLED: Cell<bool> = const { Cell::new(true) };
}

/// Whether ops on this thread record a graph.
pub fn grad_enabled() -> bool {
    GRAD_ENABLED.with(|g| g.get())
}

/// Restores the previous grad mode when dropped.
pub struct GradModeGuard(bool);
impl Drop for GradModeGuard {
    fn drop(&mut self) {
        GRAD_ENABLED.with(|g| g.set(self.0));
    }
}
/// Turns graph recording off on this thread until the guard is dropped.
pub fn no_grad_guard() -> GradModeGuard {
    GradModeGuard(GRAD_ENABLED.with(|g| g.replace(false)))
}
/// Runs `f` with graph recording off (inference mode).
pub fn no_grad<R>(f: impl FnOnce() -> R) -> R {
    let _g = no_grad_guard();
    f()
}
