//! The one atomic write: whole or not at all, even under `kill -9`, and
//! what killed writers leave is removed.

use std::path::Path;

use atomic_file::write_atomic;

/// A writer killed mid-write leaves `.NAME.tmpPID`; the next write of the
/// same file removes it (the process is gone), not another live writer's.
#[test]
fn atomic_writes_remove_what_killed_writers_left() {
    let dir = std::env::temp_dir().join(format!("atomic-file-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // a PID above the kernel's maximum is never alive; PID 1 always is
    let dead = dir.join(".w.safetensors.tmp4294967295");
    let live = dir.join(".w.safetensors.tmp1");
    let other = dir.join(".v.safetensors.tmp4294967295");
    for p in [&dead, &live, &other] {
        std::fs::write(p, b"torn").unwrap();
    }
    write_atomic(&dir.join("w.safetensors"), b"whole").unwrap();
    assert_eq!(std::fs::read(dir.join("w.safetensors")).unwrap(), b"whole");
    assert!(!dead.exists(), "a dead writer's temp file stays");
    assert!(
        live.exists() && other.exists(),
        "only this file's dead temps go"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// `kill -9` at many points of a writer that replaces one file over and
/// over: every time, the file is the old or the new content whole, never a
/// torn mix; the next write removes the temp files the kills left. The
/// writer is this test binary itself, started again with `ATOMIC_WRITER`.
#[test]
fn atomic_writes_survive_kill_at_many_points() {
    let big = |k: u8| vec![k; 3 << 20];
    if let Ok(path) = std::env::var("ATOMIC_WRITER") {
        for k in 0u8.. {
            write_atomic(Path::new(&path), &big(k % 2 + 1)).unwrap();
        }
        return;
    }
    let dir = std::env::temp_dir().join(format!("atomic-kill-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("weights.safetensors");
    let mut seen = [0usize; 3];
    for i in 0..40u64 {
        let mut child = std::process::Command::new(std::env::current_exe().unwrap())
            .args([
                "--exact",
                "atomic_writes_survive_kill_at_many_points",
                "--nocapture",
            ])
            .env("ATOMIC_WRITER", &file)
            .stdout(std::process::Stdio::null())
            .spawn()
            .unwrap();
        // kills spread over the start, the writes and the renames
        std::thread::sleep(std::time::Duration::from_millis(5 + (i * 37) % 60));
        child.kill().unwrap();
        child.wait().unwrap();
        if let Ok(b) = std::fs::read(&file) {
            assert_eq!(b.len(), 3 << 20, "kill {i}: a torn file");
            assert!(b.iter().all(|&x| x == b[0]), "kill {i}: mixed contents");
            seen[b[0] as usize] += 1;
        }
    }
    assert!(
        seen[1] > 0 && seen[2] > 0,
        "both contents were seen: {seen:?}"
    );
    write_atomic(&file, b"last").unwrap();
    let left: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(left, ["weights.safetensors"], "temp files left behind");
    std::fs::remove_dir_all(&dir).ok();
}
