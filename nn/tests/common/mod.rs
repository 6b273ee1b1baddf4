//! The parity fixtures of `../shared/fixtures`: the closed-form fill of
//! `torch-reference/make_fixtures.py`, the inputs, and tolerance lookup.

#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::PathBuf;

use nn::safetensors_io::{self, SafetensorsFile};
use nn::viper::{Viper, from_reference_name};
use nn::{ModuleExt, StateDict};
use tensor::{DType, Tensor};

pub fn fixtures_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/fixtures")
}

pub type FixtureSet = BTreeMap<String, Tensor>;

pub fn load(name: &str) -> SafetensorsFile {
    safetensors_io::read(fixtures_dir().join(name)).unwrap_or_else(|e| panic!("fixture: {e}"))
}

pub fn meta() -> serde_json::Value {
    let p = fixtures_dir().join("meta.json");
    serde_json::from_str(&std::fs::read_to_string(&p).expect("meta.json"))
        .expect("meta.json parses")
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

/// The fixture weights under the model's canonical names.
pub fn fixture_state_dict() -> StateDict {
    let mut d = StateDict::new();
    for (k, (name, shape)) in keys().iter().enumerate() {
        let canon = from_reference_name(name)
            .unwrap_or_else(|| panic!("fixture key {name} has no canonical name"));
        d.insert(canon, Tensor::from_vec(fill(k, name, shape), shape));
    }
    d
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

/// `max|a - ref| / max|ref|` and the L2-relative error.
pub fn errors(a: &Tensor, reference: &Tensor) -> (f64, f64) {
    let (x, y) = (a.to_vec_f64(), reference.to_vec_f64());
    assert_eq!(a.shape(), reference.shape(), "shape mismatch");
    let max_ref = y.iter().fold(0f64, |m, v| m.max(v.abs()));
    let max_err = x
        .iter()
        .zip(&y)
        .fold(0f64, |m, (p, q)| m.max((p - q).abs()));
    let l2e = x
        .iter()
        .zip(&y)
        .map(|(p, q)| (p - q).powi(2))
        .sum::<f64>()
        .sqrt();
    let l2r = y.iter().map(|q| q * q).sum::<f64>().sqrt();
    (max_err / max_ref.max(1e-300), l2e / l2r.max(1e-300))
}

/// Asserts `a` is within `k` times the float32 error the fixture recorded
/// for `what` (both the max-relative and the L2-relative measure), with a
/// floor `floor` for errors that meta.json reports as ~0.
pub fn check(what: &str, a: &Tensor, reference: &Tensor, meta_err: (f64, f64), k: f64, floor: f64) {
    let (m, l) = errors(a, reference);
    if std::env::var("PARITY_VERBOSE").is_ok() {
        eprintln!("{what}: max-rel {m:.3e} l2-rel {l:.3e}");
    }
    let (tm, tl) = ((k * meta_err.0).max(floor), (k * meta_err.1).max(floor));
    assert!(
        m <= tm && l <= tl,
        "{what}: max-rel error {m:.3e} (allowed {tm:.3e}), l2-rel {l:.3e} (allowed {tl:.3e})"
    );
}

/// The recorded `[max_abs_err/max_abs_ref, l2_rel]` of `what` in a meta.json section.
pub fn meta_err(section: &serde_json::Value, what: &str) -> (f64, f64) {
    let e = &section["fp32_vs_fp64 [max_abs_err/max_abs_ref, l2_rel]"][what];
    (
        e[0].as_f64()
            .unwrap_or_else(|| panic!("meta has no error for {what}")),
        e[1].as_f64().expect("l2"),
    )
}

pub fn names_grad_norms() -> Vec<String> {
    let text =
        std::fs::read_to_string(fixtures_dir().join("grad_norms.txt")).expect("grad_norms.txt");
    text.lines()
        .map(|l| l.split_whitespace().next().expect("name").to_string())
        .collect()
}

pub fn canonical(m: &BTreeMap<String, Tensor>, reference_name: &str) -> Tensor {
    let c = from_reference_name(reference_name).expect("mapped");
    m.get(&c)
        .unwrap_or_else(|| panic!("model has no {c}"))
        .clone()
}
