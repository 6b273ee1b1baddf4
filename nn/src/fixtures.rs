//! The closed-form weights and inputs of the PyTorch parity fixtures (the
//! fixtures' generator fills every tensor from its name and shape by a
//! formula, reproduced here), so tests and tools can rebuild the fixture
//! network without any weight file. The fixtures themselves are test data
//! kept beside the repository (`fixtures_dir`).

use std::path::{Path, PathBuf};

use tensor::{DType, Tensor};

use crate::module::{ModuleExt, StateDict};
use crate::viper::{Viper, from_reference_name};

/// `../shared/fixtures` beside the workspace.
pub fn fixtures_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/fixtures")
}

/// (name, shape) of every key, in fill order (`state_dict_keys.txt`).
pub fn keys() -> Vec<(String, Vec<usize>)> {
    let text = std::fs::read_to_string(fixtures_dir().join("state_dict_keys.txt"))
        .expect("state_dict_keys.txt");
    text.lines()
        .map(|l| {
            let (name, shape) = l.split_once(' ').expect("name [shape]");
            let inner = shape.trim().trim_start_matches('[').trim_end_matches(']');
            let shape = if inner.is_empty() {
                vec![]
            } else {
                inner.split(',').map(|d| d.parse().expect("dim")).collect()
            };
            (name.to_string(), shape)
        })
        .collect()
}

/// The splitmix64-based uniform of key `k`, element `i`, in [-1, 1).
pub fn hash_uniform(k: u64, i: u64) -> f64 {
    let mut x = (k << 40)
        .wrapping_add(i)
        .wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^= x >> 31;
    (x >> 40) as f64 / (1u64 << 23) as f64 - 1.0
}

/// The float32 values of key `k` by the fixture's formulas.
pub fn fill(k: usize, name: &str, shape: &[usize]) -> Vec<f32> {
    let n: usize = shape.iter().product();
    let fan_in = if shape.len() >= 2 { n / shape[0] } else { 1 };
    (0..n)
        .map(|i| {
            let u = hash_uniform(k as u64, i as u64);
            let v = if name.ends_with(".num_batches_tracked") {
                0.0
            } else if name.ends_with(".running_mean") {
                0.1 * u
            } else if name.ends_with(".running_var") {
                1.0 + 0.25 * (1.0 + u)
            } else if name.ends_with(".bias") {
                0.1 * u
            } else if name.ends_with(".weight") && shape.len() >= 2 {
                u * (3.0 / fan_in as f64).sqrt()
            } else if name.ends_with(".weight") {
                1.0 + 0.1 * u
            } else {
                panic!("no fill rule for {name}")
            };
            v as f32
        })
        .collect()
}

/// The fixture weights under the reference module's names.
pub fn reference_state_dict() -> StateDict {
    keys()
        .iter()
        .enumerate()
        .map(|(k, (name, shape))| (name.clone(), Tensor::from_vec(fill(k, name, shape), shape)))
        .collect()
}

/// The fixture weights under the model's canonical names.
pub fn fixture_state_dict() -> StateDict {
    reference_state_dict()
        .into_iter()
        .map(|(k, v)| {
            (
                from_reference_name(&k)
                    .unwrap_or_else(|| panic!("fixture key {k} has no canonical name")),
                v,
            )
        })
        .collect()
}

/// The fixture network in `dt` (trailing head dropout off, as the reference module).
pub fn fixture_model(dt: DType) -> Viper {
    let mut m = Viper::new(dt, 0);
    m.set_trailing_dropout(false);
    m.load_state_dict(&fixture_state_dict())
        .expect("fixture weights load");
    m
}

/// `x.flat[j] = sin(0.013 j + 0.4 + phase) + 0.5 cos(0.29 j)`, rounded to f32.
pub fn image(shape: &[usize], phase: f64) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n)
        .map(|j| ((0.013 * j as f64 + 0.4 + phase).sin() + 0.5 * (0.29 * j as f64).cos()) as f32)
        .collect();
    Tensor::from_vec(v, shape)
}
