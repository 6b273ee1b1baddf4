//! `viper forward` end to end: fixture weights (reference naming, written
//! as safetensors) and the fixture image in, outputs matching PyTorch out;
//! bad inputs give messages and a failing exit status.

use std::path::{Path, PathBuf};
use std::process::Command;

use nn::safetensors_io::{self, StoreAs};

fn tmp(name: &str) -> PathBuf {
    let d = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("viper-cli");
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

fn write(path: &Path, tensors: Vec<(String, tensor::Tensor, StoreAs)>) {
    safetensors_io::write_atomic(path, &safetensors_io::serialize(&tensors, None).unwrap())
        .unwrap();
}

fn viper(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_viper"))
        .args(args)
        .output()
        .expect("runs")
}

/// The fixture's weights (reference naming) and image as files, their
/// names tagged by `tag`.
fn fixture_files(tag: &str) -> (PathBuf, PathBuf) {
    let weights = tmp(&format!("w{tag}.safetensors"));
    let sd = nn::fixtures::reference_state_dict();
    write(
        &weights,
        sd.into_iter()
            .map(|(k, v)| {
                let how = if k.ends_with("num_batches_tracked") {
                    StoreAs::I64
                } else {
                    StoreAs::Native
                };
                (k, v, how)
            })
            .collect(),
    );
    let input = tmp(&format!("in{tag}.safetensors"));
    write(
        &input,
        vec![(
            "input".into(),
            nn::fixtures::image(&[1, 3, 64, 64], 0.0),
            StoreAs::Native,
        )],
    );
    (weights, input)
}

/// `viper forward` with `extra` flags on the fixture's files (tagged by
/// `tag`): (its outputs, the fixture's references).
fn forward_fixture(tag: &str, extra: &[&str]) -> (FixtureSet, FixtureSet) {
    let (weights, input) = fixture_files(tag);
    let output = tmp(&format!("out{tag}.safetensors"));
    let mut args = vec![
        "forward",
        "--weights",
        weights.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--output",
        output.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let o = viper(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let got = safetensors_io::read(&output).unwrap().tensors;
    let want = safetensors_io::read(nn::fixtures::fixtures_dir().join("viper_eval.safetensors"))
        .unwrap()
        .tensors;
    (got, want)
}

/// `max|got - want| / max|want|`, the shapes equal.
fn max_rel_err(got: &tensor::Tensor, want: &tensor::Tensor) -> f64 {
    assert_eq!(got.shape(), want.shape());
    let (g, w) = (got.to_vec_f64(), want.to_vec_f64());
    let scale = w.iter().fold(0f64, |m, v| m.max(v.abs()));
    g.iter()
        .zip(&w)
        .fold(0f64, |m, (a, b)| m.max((a - b).abs()))
        / scale
}

type FixtureSet = std::collections::BTreeMap<String, tensor::Tensor>;

#[test]
fn forward_matches_the_pytorch_fixture() {
    let (got, want) = forward_fixture("", &[]);
    for (name, tol) in [("seg_logits", 1e-5), ("ft", 1e-5), ("dom", 1e-5)] {
        let err = max_rel_err(&got[name], &want[name]);
        assert!(err < tol, "{name}: relative error {err}");
    }
}

/// `--precision bf16`: the same files, outputs within bf16's error of the
/// float64 references (PyTorch's own bf16 autocast is 1.1e-2 off on the
/// seg logits here; nn's parity tests hold ours to 2x that) and not the
/// float32 outputs.
#[test]
fn forward_in_bf16_is_within_bf16s_error() {
    let (got, want) = forward_fixture("16", &["--precision", "bf16"]);
    assert_eq!(
        got["seg_logits"].dtype(),
        tensor::DType::F32,
        "outputs stay float32"
    );
    for name in ["seg_logits", "ft", "dom"] {
        let err = max_rel_err(&got[name], &want[name]);
        assert!(err < 2.3e-2 && err > 1e-4, "{name}: relative error {err}");
    }
}

/// A float32 `input` tensor of `shape` in a file.
fn input_file(name: &str, shape: &[usize]) -> PathBuf {
    let p = tmp(name);
    write(
        &p,
        vec![(
            "input".into(),
            tensor::Tensor::zeros(shape, tensor::DType::F32),
            StoreAs::Native,
        )],
    );
    p
}

fn forward(weights: &Path, input: &Path, output: &Path) -> std::process::Output {
    viper(&[
        "forward",
        "--weights",
        weights.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--output",
        output.to_str().unwrap(),
    ])
}

#[test]
fn bad_inputs_are_messages_not_panics() {
    let weights = tmp("small.safetensors");
    write(
        &weights,
        vec![(
            "foo.weight".into(),
            tensor::Tensor::zeros(&[2], tensor::DType::F32),
            StoreAs::Native,
        )],
    );
    let bad_in = input_file("bad_in.safetensors", &[1, 3, 40, 64]);
    let good_in = input_file("good_in.safetensors", &[1, 3, 32, 32]);
    let out = tmp("o.safetensors");
    let cases = [
        (weights.clone(), bad_in, "multiples of 32"),
        (
            PathBuf::from("/nonexistent.pth"),
            good_in.clone(),
            "No such file",
        ),
        (weights.clone(), weights.clone(), "no tensor named `input`"),
        // wrong weights: the keys are named
        (weights.clone(), good_in, "unexpected key foo.weight"),
    ];
    for (w, i, msg) in cases {
        let o = forward(&w, &i, &out);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains(msg) && !err.contains("panicked"),
            "{w:?} {i:?}: {err}"
        );
        if msg.starts_with("unexpected") {
            assert!(err.contains("missing key"), "{err}");
        }
    }
}
