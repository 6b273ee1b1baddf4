//! The fuzz harness in the suite: a bounded campaign on every reader of
//! untrusted bytes (the long one is in TESTING.md), the saved findings of
//! past campaigns replayed, and proof that the harness can fail.

use std::path::Path;

use tools::fuzz::{self, alloc::Counting, targets};

#[global_allocator]
static ALLOC: Counting = Counting;

/// The allocation count is the process's: one test at a time measures.
static MEASURING: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn measuring() -> std::sync::MutexGuard<'static, ()> {
    MEASURING.lock().unwrap_or_else(|e| e.into_inner())
}

/// Inputs per target: about 30 s in all on 2 cores (the opcode-level
/// pickle target rebuilds a zip per input, so it gets fewer).
fn budget(name: &str) -> u64 {
    match name {
        "pth-pickle" => 100_000,
        _ => 400_000,
    }
}

#[test]
fn a_bounded_campaign_finds_nothing() {
    let _one = measuring();
    assert!(
        fuzz::alloc::counting(),
        "the counting allocator is installed"
    );
    let mut problems = Vec::new();
    for t in targets::all() {
        let r = fuzz::campaign(&t, budget(t.name), 7, None, |_| {}).unwrap();
        assert_eq!(r.inputs, budget(t.name));
        // mutants reached both acceptance and refusal
        assert!(r.accepted > 0 && r.outcomes >= 2, "{}: {r:?}", t.name);
        for f in r.findings.iter().take(3) {
            problems.push(format!(
                "{}: {} ({:?})",
                f.target,
                f.what,
                &f.input[..f.input.len().min(64)]
            ));
        }
    }
    assert!(problems.is_empty(), "{problems:#?}");
}

#[test]
fn past_findings_stay_fixed() {
    let _one = measuring();
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/fuzz");
    let mut replayed = 0;
    for t in targets::all() {
        let Ok(files) = std::fs::read_dir(dir.join(t.name)) else {
            continue;
        };
        for f in files {
            let p = f.unwrap().path();
            let input = std::fs::read(&p).unwrap();
            let verdict = fuzz::check(&t, &input);
            assert!(verdict.is_ok(), "{}: {verdict:?}", p.display());
            // each of these is a refusal: none is a valid file
            assert!(verdict.unwrap().is_err(), "{} was accepted", p.display());
            replayed += 1;
        }
    }
    assert!(replayed >= 7, "{replayed} findings replayed");
}

fn panics_when_short(b: &[u8]) -> Result<(), String> {
    assert!(b.len() >= 4, "planted: short input");
    Ok(())
}

fn allocates_on_ff(b: &[u8]) -> Result<(), String> {
    if b.contains(&0xff) {
        let v = vec![0u8; 64 << 20]; // calloc: counted, never touched
        std::hint::black_box(&v);
    }
    Err("refused".into())
}

#[test]
fn the_harness_catches_planted_faults() {
    let _one = measuring();
    for (read, what) in [
        (
            panics_when_short as fn(&[u8]) -> Result<(), String>,
            "panicked: planted",
        ),
        (allocates_on_ff, "allocated"),
    ] {
        let t = targets::Target {
            name: "planted",
            what: "a reader with a planted fault",
            mutation: targets::Mutation::Bytes,
            seeds: vec![b"hello world".to_vec()],
            read,
            allowance: |len| (1 << 20) + 64 * len,
        };
        let r = fuzz::campaign(&t, 20_000, 1, None, |_| {}).unwrap();
        assert!(
            r.findings.iter().any(|f| f.what.starts_with(what)),
            "{what}: {:?}",
            r.findings.first()
        );
    }
}

/// Large hostile pickles (tens of MB): the unpickler's value limit stops
/// them whatever their length, in bounded memory (a 200 MB file stays far
/// from a 4 GB address-space limit: the bound does not grow with length).
#[test]
fn large_hostile_pickles_stay_in_bounded_memory() {
    let _one = measuring();
    let t = targets::all()
        .into_iter()
        .find(|t| t.name == "pth-pickle")
        .unwrap();
    let n = 24 << 20;
    let cases: [(&str, Vec<u8>); 3] = [
        ("empty lists", vec![b']'; n]),
        ("marks", vec![b'('; n]),
        ("memo gets", {
            let mut p = b"]q\x00".to_vec();
            p.extend(b"h\x00".repeat(n / 2));
            p
        }),
    ];
    for (what, pkl) in cases {
        let base = fuzz::alloc::live();
        fuzz::alloc::reset_peak();
        let r = (t.read)(&pkl);
        let used = fuzz::alloc::peak() - base;
        let e = r.expect_err(what);
        assert!(e.contains("more values than a pickle"), "{what}: {e}");
        // the zip copy of the input (2 x 24 MB) plus the machine's bound
        assert!(used < 600 << 20, "{what}: {} MB", used >> 20);
    }
}

/// Files just under 200 MB, the worst each reader can be handed: none may
/// make it allocate more than a 4 GB address space allows (the input
/// itself included).
#[test]
fn files_under_200_mb_stay_within_4_gb() {
    let _one = measuring();
    const MB: usize = 1 << 20;
    let n = 160 * MB;
    let all = targets::all();
    let target = |name: &str| all.iter().find(|t| t.name == name).unwrap();
    let seed = |name: &str| target(name).seeds[0].clone();
    let grown = |mut v: Vec<u8>, fill: &[u8]| {
        v.extend(fill.iter().copied().cycle().take(n));
        v
    };
    let npy_header = |shape: &str| {
        let h = format!("{{'descr': '<f8', 'fortran_order': False, 'shape': ({shape},), }}\n");
        let mut b = b"\x93NUMPY\x01\x00".to_vec();
        b.extend((h.len() as u16).to_le_bytes());
        b.extend(h.as_bytes());
        b
    };
    let cases: Vec<(&str, Vec<u8>)> = vec![
        ("pth-pickle", vec![b']'; n]),
        ("pth-pickle", grown(b"(".to_vec(), b"\x8c\x01a")),
        ("pth", targets::wrap_pickle(&vec![b'('; n])),
        ("pth", grown(seed("pth"), b"\0")),
        // a whole 160 MB array, and a header promising 4x more than follows
        ("npy", grown(npy_header(&(n / 8).to_string()), &[0x3f])),
        ("npy", grown(npy_header(&(n / 2).to_string()), &[0x3f])),
        ("cam-params", grown(seed("cam-params"), b"PK\x03\x04")),
        ("image", grown(seed("image"), &[0xff, 0xd8, 0x00])),
        ("safetensors", grown(seed("safetensors"), b"\0")),
        ("state", grown(b"[".to_vec(), b"[")),
        ("config", grown(b"data_root = \"".to_vec(), b"a")),
        ("robot-status", grown(b"{\"a\": \"".to_vec(), b"x")),
    ];
    for (name, input) in cases {
        let base = fuzz::alloc::live();
        fuzz::alloc::reset_peak();
        let r = (target(name).read)(&input);
        let used = fuzz::alloc::peak() - base;
        eprintln!(
            "{name}: {} MB in, {} MB at most: {}",
            input.len() / MB,
            used / MB,
            r.as_ref()
                .map_or_else(|e| &e[..e.len().min(80)], |_| "read")
        );
        assert!(input.len() + used < 4000 * MB, "{name}: {} MB", used / MB);
    }
}
