//! `.pth` import against small files made once by PyTorch
//! (`tests/data/make_test_files.py`), and safetensors byte compatibility.

use std::path::PathBuf;

use nn::safetensors_io::{self, StoreAs};
use nn::weights::{self, WeightFormat, sniff};

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name)
}

/// `sin(i + k)` for key k of the sorted state dict, as the script fills.
fn expected() -> nn::StateDict {
    safetensors_io::read(data("expected.safetensors"))
        .unwrap()
        .tensors
}

#[test]
fn state_dict_zip_legacy_and_whole_module_agree_with_safetensors() {
    let want = expected();
    assert_eq!(want.len(), 16);
    let bytes = |n: &str| std::fs::read(data(n)).unwrap();
    assert_eq!(sniff(&bytes("sd.pth")), Some(WeightFormat::PthZip));
    assert_eq!(
        sniff(&bytes("sd_legacy.pth")),
        Some(WeightFormat::PthLegacy)
    );
    assert_eq!(
        sniff(&bytes("expected.safetensors")),
        Some(WeightFormat::Safetensors)
    );
    for file in ["sd.pth", "sd_legacy.pth", "module.pth", "module_cuda.pth"] {
        let got = weights::load(data(file)).unwrap_or_else(|e| panic!("{file}: {e}"));
        assert_eq!(
            got.keys().collect::<Vec<_>>(),
            want.keys().collect::<Vec<_>>(),
            "{file}: keys"
        );
        for (k, w) in &want {
            let g = &got[k];
            assert_eq!(g.shape(), w.shape(), "{file} {k}");
            assert_eq!(g.to_vec_f64(), w.to_vec_f64(), "{file} {k}");
        }
        assert_eq!(got["batch_norm1.num_batches_tracked"].item(), 5.0, "{file}");
    }
    // the whole-module pickle came from classes this program does not have
    let text = String::from_utf8_lossy(&bytes("module.pth")).to_string();
    assert!(text.contains("prediction.model.feats_to_logits"));
}

#[test]
fn shared_storage_offsets_strides_and_dtypes() {
    let got = nn::pth::read(&std::fs::read(data("views.pth")).unwrap()).unwrap();
    // PyTorch's float32 sin may differ from the correctly rounded one by an ulp
    let s = |i: usize| (i as f64).sin();
    let near = |a: &[f64], b: &[f64]| {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6)
    };
    let whole = got["whole"].to_vec_f64();
    assert!(near(&whole, &(0..24).map(s).collect::<Vec<_>>()));
    // views read the shared storage exactly
    assert_eq!(got["offset"].to_vec_f64(), whole[5..11].to_vec());
    assert_eq!(got["transposed"].shape(), &[4, 3]);
    let t = got["transposed"].to_vec_f64();
    for r in 0..4 {
        for c in 0..3 {
            assert_eq!(t[r * 3 + c], whole[c * 4 + r]);
        }
    }
    assert_eq!(got["f64"].dtype(), tensor::DType::F64);
    assert_eq!(
        got["f64"].to_vec_f64(),
        (0..6).map(|i| (i as f64 * 0.5).sin()).collect::<Vec<_>>()
    );
    for (i, v) in got["f16"].to_vec_f64().iter().enumerate() {
        assert!((v - (i as f64).sin()).abs() < 1e-3, "f16 {i}: {v}");
    }
    assert_eq!(got["i64"].to_vec_f64(), vec![-2.0, 1.0, 4.0, 7.0]);
}

#[test]
fn safetensors_written_byte_for_byte_as_pytorch() {
    // safetensors.torch.save_file(model.state_dict()) of the same tensors
    let f = safetensors_io::read(data("expected.safetensors")).unwrap();
    let tensors: Vec<_> = f
        .tensors
        .iter()
        .map(|(k, t)| {
            (
                k.clone(),
                t.clone(),
                if f.integer[k] {
                    StoreAs::I64
                } else {
                    StoreAs::Native
                },
            )
        })
        .collect();
    let ours = safetensors_io::serialize(&tensors, None).unwrap();
    assert_eq!(ours, std::fs::read(data("expected.safetensors")).unwrap());
}

#[test]
fn bad_files_are_errors_naming_the_file() {
    let dir = std::env::temp_dir().join(format!("nn-pth-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cases: [(&str, Vec<u8>); 4] = [
        ("junk.bin", b"hello world".to_vec()),
        (
            "truncated.pth",
            std::fs::read(data("sd.pth")).unwrap()[..3000].to_vec(),
        ),
        (
            "legacy_cut.pth",
            std::fs::read(data("sd_legacy.pth")).unwrap()[..2000].to_vec(),
        ),
        ("empty.safetensors", vec![]),
    ];
    for (name, bytes) in cases {
        let p = dir.join(name);
        std::fs::write(&p, bytes).unwrap();
        let e = weights::load(&p)
            .err()
            .unwrap_or_else(|| panic!("{name} must fail"))
            .to_string();
        assert!(e.contains(name), "{name}: {e}");
    }
    assert!(
        weights::load(dir.join("missing.pth"))
            .err()
            .unwrap()
            .to_string()
            .contains("missing.pth")
    );
    std::fs::remove_dir_all(&dir).ok();
}
