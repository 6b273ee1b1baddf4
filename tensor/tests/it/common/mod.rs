//! Shared proptest settings: a fixed seed, so the suite is deterministic
//! (set `TENSOR_TEST_SEED` to explore other cases), and no regression files
//! written into the source tree.

use proptest::test_runner::{Config, RngSeed};

pub fn config(cases: u32) -> Config {
    let seed = std::env::var("TENSOR_TEST_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0x7e57_5eed);
    Config {
        cases,
        rng_seed: RngSeed::Fixed(seed),
        failure_persistence: None,
        ..Config::default()
    }
}
