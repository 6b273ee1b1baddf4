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

/// An error and its causes, as the programs print them (`{:#}`).
fn chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        s += &format!(": {c}");
        cause = c.source();
    }
    s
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
        let got = weights::load(data(file)).unwrap_or_else(|e| panic!("{}", chain(&e)));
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

/// Hostile pickles, each from a finding of the fuzz campaign (see
/// TESTING.md): each must be refused with an error naming what is wrong,
/// quickly and in little memory, and never crash.
mod hostile {
    use nn::pth::pickle::Op;
    use nn::pth::{self, PthError};
    use std::io::Write;

    /// A pickle written opcode by opcode.
    #[derive(Default)]
    struct P(Vec<u8>);

    impl P {
        fn op(&mut self, op: Op) -> &mut Self {
            self.0.push(op as u8);
            self
        }
        fn raw(&mut self, b: &[u8]) -> &mut Self {
            self.0.extend_from_slice(b);
            self
        }
        fn str(&mut self, s: &str) -> &mut Self {
            self.op(Op::BinUnicode)
                .raw(&(s.len() as u32).to_le_bytes())
                .raw(s.as_bytes())
        }
        fn int(&mut self, i: i32) -> &mut Self {
            self.op(Op::BinInt).raw(&i.to_le_bytes())
        }
        fn long(&mut self, i: i64) -> &mut Self {
            self.op(Op::Long1).raw(&[8]).raw(&i.to_le_bytes())
        }
        fn global(&mut self, m: &str, n: &str) -> &mut Self {
            self.op(Op::Global).raw(format!("{m}\n{n}\n").as_bytes())
        }
        fn put(&mut self, i: u8) -> &mut Self {
            self.op(Op::BinPut).raw(&[i])
        }
        fn get(&mut self, i: u8) -> &mut Self {
            self.op(Op::BinGet).raw(&[i])
        }
        fn ints(&mut self, v: &[i64]) -> &mut Self {
            self.op(Op::Mark);
            for &x in v {
                self.long(x);
            }
            self.op(Op::Tuple)
        }
        /// `_rebuild_tensor_v2(storage "0" of f32, offset, size, stride, ...)`
        /// with `extra` further arguments (torch gives 3: requires_grad,
        /// hooks, and metadata in newer versions).
        fn tensor(&mut self, offset: i64, size: &[i64], stride: &[i64], extra: bool) -> &mut Self {
            self.global("torch._utils", "_rebuild_tensor_v2")
                .op(Op::Mark);
            self.op(Op::Mark)
                .str("storage")
                .global("torch", "FloatStorage")
                .str("0")
                .str("cpu")
                .int(4)
                .op(Op::Tuple)
                .op(Op::BinPersId);
            self.long(offset).ints(size);
            if !stride.is_empty() || extra {
                self.ints(stride);
            }
            if extra {
                self.op(Op::NewFalse)
                    .global("collections", "OrderedDict")
                    .op(Op::EmptyTuple)
                    .op(Op::Reduce);
            }
            self.op(Op::Tuple).op(Op::Reduce)
        }
        /// `{name: tensor}` as a whole pickle.
        fn state_dict(offset: i64, size: &[i64], stride: &[i64], extra: bool) -> P {
            let mut p = P::default();
            p.raw(&[Op::Proto as u8, 2]).op(Op::EmptyDict).str("w");
            p.tensor(offset, size, stride, extra)
                .op(Op::SetItem)
                .op(Op::Stop);
            p
        }
    }

    /// A zip `.pth` with this pickle and a 4-float storage "0".
    fn zip_pth(pkl: &[u8]) -> Vec<u8> {
        let mut z = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
        let o = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Stored);
        z.start_file("archive/data.pkl", o).unwrap();
        z.write_all(pkl).unwrap();
        z.start_file("archive/data/0", o).unwrap();
        for v in [1.0f32, 2.0, 3.0, 4.0] {
            z.write_all(&v.to_le_bytes()).unwrap();
        }
        z.finish().unwrap().into_inner()
    }

    fn refused(pkl: &P) -> String {
        match pth::read(&zip_pth(&pkl.0)) {
            Ok(d) => panic!("accepted with {} tensors", d.len()),
            Err(e) => {
                let s = e.to_string();
                assert!(s.len() < 300, "a one-line message, not a dump: {s}");
                s
            }
        }
    }

    #[test]
    fn the_builder_makes_a_loadable_file() {
        // the hostile cases below differ from this one in one respect each
        let d = pth::read(&zip_pth(&P::state_dict(1, &[2], &[1], true).0)).unwrap();
        assert_eq!(d["w"].to_vec_f64(), vec![2.0, 3.0]);
        let d = pth::read(&zip_pth(&P::state_dict(0, &[2, 2], &[1, 2], true).0)).unwrap();
        assert_eq!(d["w"].to_vec_f64(), vec![1.0, 3.0, 2.0, 4.0]);
    }

    #[test]
    fn deep_nesting_is_data_not_recursion() {
        // a million nested lists: the old reader overflowed its stack
        // formatting, collecting or dropping them
        let mut p = P::default();
        for _ in 0..1_000_000 {
            p.op(Op::EmptyList);
        }
        for _ in 0..999_999 {
            p.op(Op::Append);
        }
        p.op(Op::Stop);
        let e = refused(&p);
        assert!(e.contains("not weights"), "{e}");
        // nested tuples through MARK
        let mut p = P::default();
        for _ in 0..300_000 {
            p.op(Op::Mark);
        }
        p.op(Op::None);
        for _ in 0..300_000 {
            p.op(Op::Tuple);
        }
        p.op(Op::Stop);
        refused(&p);
    }

    #[test]
    fn self_reference_is_detected() {
        // a list appended to itself, then a dict whose state_dict is itself
        let mut p = P::default();
        p.op(Op::EmptyList)
            .put(0)
            .get(0)
            .op(Op::Append)
            .op(Op::Stop);
        refused(&p);
        let mut p = P::default();
        p.op(Op::EmptyDict)
            .put(0)
            .str("state_dict")
            .get(0)
            .op(Op::SetItem)
            .op(Op::Stop);
        let e = refused(&p);
        assert!(e.contains("contains itself"), "{e}");
    }

    #[test]
    fn memo_and_dup_share_instead_of_copying() {
        // L = [L_prev, L_prev], 64 times: 2^64 elements if copied
        let mut p = P::default();
        p.op(Op::EmptyList).put(0);
        for _ in 0..64 {
            p.op(Op::Mark).get(0).op(Op::Dup).op(Op::List).put(0);
            p.op(Op::Pop);
        }
        p.get(0).op(Op::Stop);
        refused(&p);
        // a module tree shared at every level: 2^40 paths, 40 deep
        let mut p = P::default();
        p.global("m", "M").op(Op::EmptyTuple).op(Op::NewObj).put(0);
        p.op(Op::EmptyDict).op(Op::Build).op(Op::Pop);
        for _ in 0..40 {
            p.global("m", "M").op(Op::EmptyTuple).op(Op::NewObj);
            p.op(Op::EmptyDict).str("_modules").op(Op::EmptyDict);
            p.str("a").get(0).op(Op::SetItem);
            p.str("b").get(0).op(Op::SetItem);
            p.op(Op::SetItem).op(Op::Build).put(0).op(Op::Pop);
        }
        p.get(0).op(Op::Stop);
        let e = refused(&p);
        assert!(e.contains("shared more often"), "{e}");
    }

    #[test]
    fn calls_get_their_argument_counts_checked() {
        let mut p = P::default();
        p.op(Op::EmptyDict).str("w");
        p.global("torch._utils", "_rebuild_tensor_v2")
            .op(Op::Mark)
            .op(Op::None)
            .int(0)
            .op(Op::Tuple)
            .op(Op::Reduce)
            .op(Op::SetItem)
            .op(Op::Stop);
        let e = refused(&p);
        assert!(e.contains("at least 4 arguments"), "{e}");
        let mut p = P::default();
        p.op(Op::EmptyDict).str("w");
        p.global("torch._utils", "_rebuild_parameter")
            .op(Op::EmptyTuple)
            .op(Op::Reduce)
            .op(Op::SetItem)
            .op(Op::Stop);
        let e = refused(&p);
        assert!(e.contains("without its data"), "{e}");
    }

    #[test]
    fn an_odd_dict_is_refused() {
        let mut p = P::default();
        p.op(Op::Mark)
            .str("a")
            .int(1)
            .str("b")
            .op(Op::Dict)
            .op(Op::Stop);
        let e = refused(&p);
        assert!(e.contains("Dict") && e.contains("key-value pairs"), "{e}");
        let mut p = P::default();
        p.op(Op::EmptyDict)
            .op(Op::Mark)
            .str("a")
            .op(Op::SetItems)
            .op(Op::Stop);
        refused(&p);
    }

    #[test]
    fn sizes_are_checked_against_the_storage() {
        // a product that wraps around a 64-bit count
        let e = refused(&P::state_dict(0, &[1 << 32, 1 << 32], &[0, 0], true));
        assert!(e.contains("more elements than a usize"), "{e}");
        // far larger than its 4-element storage: the old reader panicked
        // with "capacity overflow"
        let e = refused(&P::state_dict(0, &[1 << 40], &[1], true));
        assert!(e.contains("storage holds 4"), "{e}");
        // fits the storage's reach, but only by overlapping itself
        let e = refused(&P::state_dict(0, &[1 << 40], &[0], true));
        assert!(e.contains("expanded view"), "{e}");
        // negative sizes and offsets, a stride missing, an offset past the end
        let e = refused(&P::state_dict(0, &[-1], &[1], true));
        assert!(e.contains("negative"), "{e}");
        let e = refused(&P::state_dict(0, &[2, 2], &[1], true));
        assert!(e.contains("2 sizes but 1 strides"), "{e}");
        let e = refused(&P::state_dict(4, &[1], &[1], true));
        assert!(e.contains("reaches element 4"), "{e}");
        let e = refused(&P::state_dict(0, &[1, 2], &[i64::MAX, 1 << 62], true));
        assert!(e.contains("strides past") || e.contains("reaches"), "{e}");
    }

    #[test]
    fn declared_lengths_past_the_end_allocate_nothing() {
        for op in [Op::BinUnicode8, Op::BinBytes8] {
            let mut p = P::default();
            p.op(op).raw(&u64::MAX.to_le_bytes()).op(Op::Stop);
            let e = refused(&p);
            assert!(e.contains("bytes of argument"), "{e}");
        }
        let mut p = P::default();
        p.op(Op::Long4).raw(&u32::MAX.to_le_bytes());
        refused(&p);
    }

    #[test]
    fn nothing_is_executed() {
        // os.system("touch FILE") as a pickle would call it
        let mark = std::env::temp_dir().join(format!("pth-exec-{}", std::process::id()));
        let mut p = P::default();
        p.global("os", "system")
            .op(Op::Mark)
            .str(&format!("touch {}", mark.display()))
            .op(Op::Tuple)
            .op(Op::Reduce)
            .op(Op::Stop);
        let e = refused(&p);
        assert!(e.contains("no module state"), "{e}");
        assert!(!mark.exists());
    }

    #[test]
    fn errors_name_the_opcode_and_offset() {
        let mut p = P::default();
        p.op(Op::None).op(Op::Append).op(Op::Stop);
        match pth::read(&zip_pth(&p.0)) {
            Err(PthError::Pickle(e)) => {
                assert_eq!((e.offset, e.op.as_str()), (1, "Append"), "{e}");
            }
            other => panic!("{other:?}"),
        }
        let e = refused(P::default().raw(&[0xfe]));
        assert!(e.contains("0xfe") && e.contains("byte 0"), "{e}");
    }
}

/// The ImageNet start: a file in the exact format of Cadene's
/// `se_resnext50_32x4d` weights (legacy `torch.save`, no prefix, with the
/// classifier; closed-form values, see the fixture's README) loads into
/// the encoder: every tensor's sum matches the fixture's table, the
/// classifier is dropped and named, counters start at 0, and the rest of
/// the network is untouched.
#[test]
fn an_imagenet_encoder_loads_into_the_encoder_only() {
    let dir = nn::fixtures::fixtures_dir().join("imagenet-like");
    let model = nn::viper::Viper::new(tensor::DType::F32, 0);
    use nn::module::ModuleExt;
    let before = model.state_dict();
    let start = weights::load_imagenet_encoder(
        dir.join("se_resnext50_32x4d_imagenet_like.pth"),
        &model.encoder,
    )
    .unwrap_or_else(|e| panic!("{}", chain(&e)));
    assert_eq!(start.dropped, ["last_linear.bias", "last_linear.weight"]);
    let table =
        std::fs::read_to_string(dir.join("se_resnext50_32x4d_imagenet_like.keys.txt")).unwrap();
    let after = model.state_dict();
    let mut checked = 0;
    for line in table.lines() {
        let f: Vec<&str> = line.split('\t').collect();
        let (key, sum): (&str, f64) = (f[0], f[2].parse().unwrap());
        if key.starts_with("last_linear.") {
            continue;
        }
        let got: f64 = after[&format!("encoder.{key}")].to_vec_f64().iter().sum();
        assert!(
            (got - sum).abs() <= 1e-6 * sum.abs().max(1.0),
            "{key}: {got} vs {sum}"
        );
        checked += 1;
    }
    assert_eq!(checked, start.loaded);
    for (k, v) in &after {
        if k.ends_with("num_batches_tracked") {
            assert_eq!(v.item(), 0.0, "{k}");
        } else if !k.starts_with("encoder.") {
            assert_eq!(v.to_vec_f64(), before[k].to_vec_f64(), "{k} changed");
        }
    }
    // the same tensors as safetensors (as newer releases ship them) load alike
    let raw =
        nn::pth::read(&std::fs::read(dir.join("se_resnext50_32x4d_imagenet_like.pth")).unwrap())
            .unwrap();
    let st = std::env::temp_dir().join(format!("imagenet-{}.safetensors", std::process::id()));
    let tensors: Vec<_> = raw
        .iter()
        .map(|(k, t)| (k.clone(), t.clone(), StoreAs::Native))
        .collect();
    std::fs::write(&st, safetensors_io::serialize(&tensors, None).unwrap()).unwrap();
    let other = nn::viper::Viper::new(tensor::DType::F32, 1);
    let s2 = weights::load_imagenet_encoder(&st, &other.encoder).unwrap();
    assert_eq!(s2.loaded, start.loaded);
    assert_eq!(
        other.state_dict()["encoder.layer4.2.se_module.fc2.bias"].to_vec_f64(),
        after["encoder.layer4.2.se_module.fc2.bias"].to_vec_f64()
    );
    std::fs::remove_file(&st).ok();
    // a file of another network is refused whole, naming what is wrong
    let e = weights::load_imagenet_encoder(data("sd.pth"), &model.encoder).unwrap_err();
    let e = chain(&e);
    assert!(
        e.contains("sd.pth") && e.contains("not an SE-ResNeXt-50"),
        "{e}"
    );
    assert_eq!(
        model.state_dict()["encoder.layer0.conv1.weight"].to_vec_f64(),
        after["encoder.layer0.conv1.weight"].to_vec_f64(),
        "nothing changed"
    );
}
