//! The one way the project writes a file that must never be seen torn
//! (checkpoints, weights, recordings, reports): the bytes go to a temporary
//! file beside the target, are synced, and are renamed over it, so a reader
//! sees the old content or the new, whole. Used by `nn` and `drivers`,
//! which share no other dependency (the drivers never depend on the ML
//! crates).
//!
//! The temporary file is `.NAME.tmpPID`: writers in different processes
//! never share one, and the next write of `NAME` removes what killed
//! writers left (their process is gone; a checkpoint's temp is ~460 MB,
//! and nothing else would ever remove it). A live PID's file is another
//! writer's, in flight: left alone.

use std::io::Write;
use std::path::Path;

/// Writes `bytes` to `path` atomically (see the crate's doc). The error is
/// the operating system's; callers name the file in theirs.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path
        .file_name()
        .ok_or_else(|| std::io::Error::new(std::io::ErrorKind::InvalidInput, "not a file path"))?;
    let name = name.to_string_lossy();
    let tmp = dir.join(format!(".{name}.tmp{}", std::process::id()));
    let res = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if res.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    res?;
    remove_stale_temps(dir, &name);
    Ok(())
}

/// Removes the `.NAME.tmpPID` files of writers of `name` in `dir` whose
/// process is gone.
fn remove_stale_temps(dir: &Path, name: &str) {
    let prefix = format!(".{name}.tmp");
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let file = e.file_name();
        let Some(pid) = file.to_str().and_then(|f| f.strip_prefix(&prefix)) else {
            continue;
        };
        let Ok(pid) = pid.parse::<u32>() else {
            continue;
        };
        let alive = pid == std::process::id() || Path::new("/proc").join(pid.to_string()).exists();
        if !alive {
            let _ = std::fs::remove_file(e.path());
        }
    }
}
