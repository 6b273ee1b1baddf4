//! The test process as the kernel counts it, for the soak tests.

/// A `kB` or count field of `/proc/self/status` (`VmRSS:`, `Threads:`).
pub fn status(field: &str) -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find(|l| l.starts_with(field))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}
