//! The parity fixtures of `../shared/fixtures`: the closed-form fill of
//! `torch-reference/make_fixtures.py`, the inputs, and tolerance lookup.

#![allow(dead_code)]

use std::collections::BTreeMap;

pub use nn::fixtures::*;
use nn::safetensors_io::{self, SafetensorsFile};
use nn::viper::from_reference_name;
use tensor::Tensor;

pub type FixtureSet = BTreeMap<String, Tensor>;

pub fn load(name: &str) -> SafetensorsFile {
    safetensors_io::read(fixtures_dir().join(name)).unwrap_or_else(|e| panic!("fixture: {e}"))
}

pub fn meta() -> serde_json::Value {
    let p = fixtures_dir().join("meta.json");
    serde_json::from_str(&std::fs::read_to_string(&p).expect("meta.json"))
        .expect("meta.json parses")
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
