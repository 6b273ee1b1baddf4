//! A mutation fuzzer that runs on the stable toolchain, for every reader
//! of untrusted bytes ([`targets`]). No coverage instrumentation: inputs
//! that give a reader a new *outcome* (success, or an error message not
//! seen before, digits aside) join the corpus, which steers the search
//! into the states behind each check. A finding is a panic, or an input
//! that made the reader allocate more than its length allows (counted
//! when the binary installs [`alloc::Counting`]). Aborts (stack overflow,
//! a failed allocation) end the process: the input in flight is in
//! `current` when the campaign was given a folder.

pub mod alloc;
pub mod mutate;
pub mod targets;

use std::collections::HashSet;
use std::io::Write;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};

use mutate::Rng;
use targets::{Mutation, Target};

/// The most corpus entries kept per target.
const MAX_CORPUS: usize = 512;

/// One input a reader failed on.
#[derive(Debug)]
pub struct Finding {
    pub target: &'static str,
    pub what: String,
    pub input: Vec<u8>,
}

/// What a campaign on one target did.
#[derive(Debug, Default)]
pub struct Report {
    pub inputs: u64,
    pub accepted: u64,
    pub outcomes: usize,
    pub corpus: usize,
    pub seconds: f64,
    pub findings: Vec<Finding>,
}

/// A reader's verdict on one input, or why it is a finding.
pub fn check(t: &Target, input: &[u8]) -> Result<Result<(), String>, String> {
    let counting = alloc::counting();
    let base = alloc::live();
    alloc::reset_peak();
    let r = catch_unwind(AssertUnwindSafe(|| (t.read)(input)));
    let used = alloc::peak().saturating_sub(base);
    let r = r.map_err(|p| {
        let msg = p
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_default();
        format!("panicked: {msg}")
    })?;
    if counting && used > (t.allowance)(input.len()) {
        return Err(format!(
            "allocated {used} bytes for a {}-byte input (allowed {})",
            input.len(),
            (t.allowance)(input.len())
        ));
    }
    Ok(r)
}

/// An outcome's class: its message with numbers left out.
fn outcome_class(r: &Result<(), String>) -> String {
    match r {
        Ok(()) => "ok".into(),
        Err(m) => m
            .chars()
            .filter(|c| !c.is_ascii_digit())
            .take(120)
            .collect(),
    }
}

/// Runs `inputs` mutated inputs against one target. With `current`, each
/// input is written there before it runs (so an abort leaves it behind).
pub fn campaign(
    t: &Target,
    inputs: u64,
    seed: u64,
    current: Option<&Path>,
    mut progress: impl FnMut(u64),
) -> std::io::Result<Report> {
    let started = std::time::Instant::now();
    let mut rng = Rng::new(seed);
    let mut corpus: Vec<Vec<u8>> = t.seeds.clone();
    let mut seen = HashSet::new();
    let mut report = Report::default();
    let mut file = current.map(std::fs::File::create).transpose()?;
    for s in &t.seeds {
        if let Ok(r) = check(t, s) {
            seen.insert(outcome_class(&r));
        }
    }
    let done = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let _watch = Watchdog::start(t.name, current, done.clone());
    for i in 0..inputs {
        done.store(i, std::sync::atomic::Ordering::Relaxed);
        let a = &corpus[rng.below(corpus.len())];
        let b = &corpus[rng.below(corpus.len())];
        let input = match t.mutation {
            Mutation::Bytes => mutate::bytes(&mut rng, a, b),
            Mutation::Pickle => mutate::pickle(&mut rng, a, b),
        };
        if let Some(f) = file.as_mut() {
            use std::io::Seek;
            f.set_len(0)?;
            f.seek(std::io::SeekFrom::Start(0))?;
            f.write_all(&input)?;
        }
        report.inputs += 1;
        match check(t, &input) {
            Ok(r) => {
                report.accepted += r.is_ok() as u64;
                if seen.insert(outcome_class(&r)) && corpus.len() < MAX_CORPUS {
                    corpus.push(input);
                }
            }
            Err(what) => report.findings.push(Finding {
                target: t.name,
                what,
                input,
            }),
        }
        if i % 1024 == 1023 {
            progress(i + 1);
        }
    }
    report.outcomes = seen.len();
    report.corpus = corpus.len();
    report.seconds = started.elapsed().as_secs_f64();
    Ok(report)
}

/// Seconds one input may take before the campaign calls it a hang.
pub const HANG_SECONDS: u64 = 10;

/// Ends the process when one input runs longer than [`HANG_SECONDS`]: a
/// hang is a finding, and the input is in `current`.
struct Watchdog {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
}

impl Watchdog {
    fn start(
        target: &'static str,
        current: Option<&Path>,
        done: std::sync::Arc<std::sync::atomic::AtomicU64>,
    ) -> Watchdog {
        use std::sync::atomic::Ordering::Relaxed;
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let flag = stop.clone();
        let current = current.map_or("(no file given)".into(), |p| p.display().to_string());
        std::thread::spawn(move || {
            let (mut last, mut since) = (u64::MAX, std::time::Instant::now());
            while !flag.load(Relaxed) {
                std::thread::sleep(std::time::Duration::from_millis(200));
                let now = done.load(Relaxed);
                if now != last {
                    (last, since) = (now, std::time::Instant::now());
                } else if since.elapsed().as_secs() >= HANG_SECONDS {
                    eprintln!(
                        "fuzz {target}: one input ran longer than {HANG_SECONDS} s (a hang); it is in {current}"
                    );
                    std::process::exit(3);
                }
            }
        });
        Watchdog { stop }
    }
}

impl Drop for Watchdog {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
    }
}

/// Saves a finding as `DIR/<target>/<hash>.bin` (the regression tests
/// replay that folder) and returns the path.
pub fn save(f: &Finding, dir: &Path) -> std::io::Result<PathBuf> {
    let hash = f.input.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
    });
    let d = dir.join(f.target);
    std::fs::create_dir_all(&d)?;
    let p = d.join(format!("{hash:016x}.bin"));
    std::fs::write(&p, &f.input)?;
    Ok(p)
}
