//! The network as a module: names, counts, strict loading, freezing,
//! safetensors round trips, BatchNorm folding, and training that learns.

use nn::loss::{LossWeights, viper_objective};
use nn::optim::Adam;
use nn::safetensors_io;
use nn::{Ctx, Module, ModuleExt, Viper};
use tensor::{DType, Tensor, no_grad};

#[test]
fn names_and_counts_match_the_reference() {
    let m = Viper::new(DType::F32, 1);
    let sd = m.state_dict();
    assert_eq!(sd.len(), 445);
    assert_eq!(m.num_parameters(), 38_625_153);
    for k in [
        "encoder.layer0.conv1.weight",
        "encoder.layer1.0.downsample.1.num_batches_tracked",
        "encoder.layer4.2.se_module.fc2.bias",
        "decoder.p4.skip_conv.weight",
        "decoder.seg_blocks.0.block.2.block.1.bias",
        "segmentation_head.0.weight",
        "bottleneck_logits_model.mlp.4.weight",
        "domain_classifier_model.5.1.running_var",
    ] {
        assert!(sd.contains_key(k), "missing {k}");
    }
    assert_eq!(sd["encoder.layer2.0.conv2.weight"].shape(), &[256, 8, 3, 3]);
    let count = |p: &str| sd.keys().filter(|k| k.starts_with(p)).count();
    assert_eq!(
        [
            count("encoder."),
            count("decoder."),
            count("segmentation_head."),
            count("domain_classifier_model."),
            count("bottleneck_logits_model.")
        ],
        [382, 29, 2, 16, 16]
    );
    // names map one-to-one to the reference module's and back
    for k in sd.keys() {
        let r = nn::viper::to_reference_name(k).unwrap_or_else(|| panic!("{k} unmapped"));
        assert_eq!(
            nn::viper::from_reference_name(&r).as_deref(),
            Some(k.as_str())
        );
    }
    assert_eq!(nn::viper::from_reference_name("seg.something.else"), None);
}

#[test]
fn strict_loading_names_the_problem() {
    let m = Viper::new(DType::F32, 1);
    let mut sd: nn::StateDict = m
        .state_dict()
        .into_iter()
        .map(|(k, v)| (k, v.detach()))
        .collect();
    sd.remove("decoder.p5.bias");
    sd.insert("decoder.extra".into(), Tensor::zeros(&[2], DType::F32));
    sd.insert(
        "segmentation_head.0.bias".into(),
        Tensor::zeros(&[10], DType::F32),
    );
    let err = m.load_state_dict(&sd).unwrap_err().to_string();
    assert!(err.contains("missing key decoder.p5.bias"), "{err}");
    assert!(err.contains("unexpected key decoder.extra"), "{err}");
    assert!(
        err.contains("segmentation_head.0.bias: file has shape [10], model expects [9]"),
        "{err}"
    );
}

#[test]
fn freezing_and_trainable_parameters() {
    let m = Viper::new(DType::F32, 1);
    let all = m.trainable_parameters().len();
    m.set_trainable("encoder.", false);
    let left = m.trainable_parameters().len();
    assert!(left < all && left > 0);
    assert!(!m.encoder.conv1.weight.requires_grad());
    m.set_trainable("encoder.", true);
    assert_eq!(m.trainable_parameters().len(), all);
}

/// A bf16 tensor is written as safetensors' BF16 and read back as float32,
/// exactly its values.
#[test]
fn safetensors_bf16_is_written_and_read_as_float32() {
    let x = Tensor::rand_uniform(&[3, 5], -2.0, 2.0, DType::F32, 4).to_dtype(DType::BF16);
    let bytes = safetensors_io::serialize(
        &[("w".to_string(), x.clone(), safetensors_io::StoreAs::Native)],
        None,
    )
    .unwrap();
    let f = safetensors_io::parse(&bytes).unwrap();
    let y = &f.tensors["w"];
    assert_eq!((y.dtype(), y.shape()), (DType::F32, &[3usize, 5][..]));
    assert_eq!(y.to_vec_f64(), x.to_vec_f64());
    // stored as bf16: two bytes a value
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let v = st.tensor("w").unwrap();
    assert_eq!((v.dtype(), v.data().len()), (safetensors::Dtype::BF16, 30));
}

#[test]
fn safetensors_round_trip() {
    let dir = std::env::temp_dir().join(format!("nn-st-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("m.safetensors");
    let a = Viper::new(DType::F32, 1);
    a.encoder
        .bn1
        .num_batches_tracked
        .set_data(&Tensor::scalar(7.0, DType::F32));
    safetensors_io::save_module(&a, &path, None).unwrap();
    let f = safetensors_io::read(&path).unwrap();
    assert_eq!(f.tensors.len(), 445);
    assert!(
        f.integer["encoder.layer0.bn1.num_batches_tracked"]
            && !f.integer["encoder.layer0.conv1.weight"]
    );
    let b = Viper::new(DType::F32, 2);
    b.load_state_dict(&f.tensors).unwrap();
    for ((k, x), (_, y)) in a.state_dict().iter().zip(b.state_dict().iter()) {
        assert_eq!(x.to_vec_f64(), y.to_vec_f64(), "{k}");
    }
    // written again, byte for byte the same file
    let path2 = dir.join("m2.safetensors");
    safetensors_io::save_module(&b, &path2, None).unwrap();
    assert_eq!(
        std::fs::read(&path).unwrap(),
        std::fs::read(&path2).unwrap()
    );
    // a damaged file is an error naming it
    std::fs::write(&path2, b"not a safetensors file").unwrap();
    let err = safetensors_io::read(&path2)
        .err()
        .expect("must fail")
        .to_string();
    assert!(err.contains("m2.safetensors"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn folding_batchnorm_is_exact_in_eval() {
    let mut m = Viper::new(DType::F64, 3);
    // non-trivial running statistics
    m.visit(&mut |n, t, _| {
        if n.ends_with("running_var") {
            t.set_data(&Tensor::rand_uniform(
                t.shape(),
                0.5,
                2.0,
                DType::F64,
                t.numel() as u64,
            ));
        } else if n.ends_with("running_mean") {
            t.set_data(&Tensor::rand_uniform(
                t.shape(),
                -0.2,
                0.2,
                DType::F64,
                1 + t.numel() as u64,
            ));
        }
    });
    let x = Tensor::rand_uniform(&[1, 3, 64, 64], 0.0, 1.0, DType::F64, 9);
    let a = no_grad(|| m.forward(&x, 1.0, &mut Ctx::eval()));
    m.fold_batchnorm();
    let b = no_grad(|| m.forward(&x, 1.0, &mut Ctx::eval()));
    for (p, q) in [(&a.seg, &b.seg), (&a.ft, &b.ft), (&a.dom, &b.dom)] {
        let (pv, qv) = (p.to_vec_f64(), q.to_vec_f64());
        let scale = pv.iter().fold(0f64, |s, v| s.max(v.abs()));
        assert!(
            pv.iter()
                .zip(&qv)
                .all(|(u, v)| (u - v).abs() <= 1e-10 * scale)
        );
    }
}

/// bf16 inference as `viper infer` runs it: BatchNorm folded into the
/// float32 weights, then one autocast scope over every frame, in which each
/// weight is rounded once (at the first frame) and reused. Where the CPU
/// has a bf16 unit, the products that run on it round as they pack and
/// take no copy: then only the other routes' weights are copied.
#[test]
fn bf16_inference_rounds_the_folded_weights_once() {
    use tensor::autocast::{bf16_autocast, weight_casts};
    let mut m = Viper::new(DType::F32, 3);
    m.fold_batchnorm();
    let x = Tensor::rand_uniform(&[1, 3, 64, 64], 0.0, 1.0, DType::F32, 9);
    let plain = no_grad(|| m.forward(&x, 1.0, &mut Ctx::eval()));
    let _scope = bf16_autocast();
    let first = no_grad(|| m.forward(&x, 1.0, &mut Ctx::eval()));
    let casts = weight_casts();
    // every convolution and linear weight (the folded biases stay float32)
    let weights = m
        .named_parameters()
        .iter()
        .filter(|(n, t)| n.ends_with("weight") && t.rank() >= 2)
        .count();
    if tensor::isa::bf16_unit() == tensor::isa::Bf16Unit::Fp32 {
        assert_eq!(casts, weights, "one bf16 copy per product weight");
    } else {
        assert!(
            0 < casts && casts < weights,
            "{casts} copies of {weights} weights: the unit's routes take none"
        );
    }
    let second = no_grad(|| m.forward(&x, 1.0, &mut Ctx::eval()));
    assert_eq!(
        weight_casts(),
        casts,
        "the second frame rounds nothing again"
    );
    assert_eq!(first.seg.to_vec_f64(), second.seg.to_vec_f64());
    assert_ne!(first.seg.to_vec_f64(), plain.seg.to_vec_f64());
}

/// One step of the full objective (full + weak batch, two forward passes)
/// repeated on a fixed tiny batch: the loss falls.
/// A weakly labelled batch's forward skips the decoder: the same F/T and
/// domain outputs, bit for bit, and the dropout generator left where the
/// whole forward leaves it (train mode: every later mask unchanged); and
/// gradients only where the whole forward's reach.
#[test]
fn forward_heads_is_the_forward_without_the_decoder() {
    let m = Viper::new(DType::F32, 3);
    let x = Tensor::rand_uniform(&[2, 3, 64, 64], 0.0, 1.0, DType::F32, 9);
    let mut whole = Ctx::train(5);
    let mut heads = Ctx::train(5);
    let a = m.forward(&x, 0.5, &mut whole);
    let b = m.forward_heads(&x, 0.5, &mut heads);
    assert_eq!(a.ft.to_vec_f64(), b.ft.to_vec_f64());
    assert_eq!(a.dom.to_vec_f64(), b.dom.to_vec_f64());
    let next = |c: &mut Ctx| (0..4).map(|_| c.rng.uniform()).collect::<Vec<_>>();
    assert_eq!(next(&mut whole), next(&mut heads), "dropout draws diverge");
    // the heads' losses reach the same parameters either way
    let reached = |t: &Tensor| {
        m.zero_grad();
        t.backward();
        m.named_parameters()
            .into_iter()
            .filter(|(_, p)| {
                p.grad()
                    .is_some_and(|g| g.to_vec_f64().iter().any(|v| *v != 0.0))
            })
            .map(|(n, _)| n)
            .collect::<Vec<_>>()
    };
    let sum = |o: &nn::HeadsOutput| o.ft.sum_all().add(&o.dom.sum_all());
    let via_whole = reached(&sum(&a.heads()));
    let via_heads = reached(&sum(&b));
    assert_eq!(via_whole, via_heads);
    assert!(!via_heads.iter().any(|n| n.starts_with("decoder")));
}

#[test]
fn training_steps_reduce_the_loss() {
    let m = Viper::new(DType::F32, 4);
    let mut opt = Adam::new(m.named_parameters(), 1e-3);
    let full = Tensor::rand_uniform(&[2, 3, 32, 32], 0.0, 1.0, DType::F32, 1);
    let weak = Tensor::rand_uniform(&[2, 3, 32, 32], 0.0, 1.0, DType::F32, 2);
    let bins: Vec<usize> = (0..2 * 32 * 32)
        .map(|i| if (i % 32) > 16 { (i / 64) % 9 } else { 0 })
        .collect();
    let ft_full = Tensor::from_f64s(
        &[
            1.0, -2.0, 3.0, 0.1, 0.0, -0.1, -1.0, 0.5, 2.0, 0.0, 0.2, 0.1,
        ],
        &[2, 6],
        DType::F32,
    );
    let ft_weak = ft_full.mul_scalar(0.5);
    let w = LossWeights::default();
    let mut losses = vec![];
    for step in 0..6 {
        m.zero_grad();
        let mut ctx = Ctx::train(step);
        let of = m.forward(&full, 0.5, &mut ctx);
        let ow = m.forward_heads(&weak, 0.5, &mut ctx);
        let terms = viper_objective(&of, Some(&ow), &bins, &ft_full, Some(&ft_weak), &w);
        losses.push(terms.total.item());
        terms.total.backward();
        opt.step();
    }
    assert!(losses.iter().all(|l| l.is_finite()));
    assert!(losses[5] < 0.8 * losses[0], "loss did not fall: {losses:?}");
}

/// torchvision's ResNet-18 state dict, as `name dtype shape` lines.
fn torchvision_resnet18_keys() -> Vec<(String, Vec<usize>)> {
    include_str!("../data/torchvision_resnet18_keys.txt")
        .lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| {
            let f: Vec<&str> = l.split(' ').collect();
            let shape = match f[2] {
                "scalar" => vec![],
                s => s.split('x').map(|d| d.parse().unwrap()).collect(),
            };
            (f[0].to_string(), shape)
        })
        .collect()
}

#[test]
fn vfts_has_torchvisions_resnet18_and_loads_its_file() {
    use nn::resnet::Vfts;
    let net = Vfts::new(DType::F32, 3);
    let ours: Vec<(String, Vec<usize>)> = net
        .resnet
        .state_dict()
        .into_iter()
        .map(|(n, t)| (n, t.shape().to_vec()))
        .collect();
    let mut theirs = torchvision_resnet18_keys();
    let fc: Vec<_> = theirs
        .iter()
        .filter(|k| k.0.starts_with("fc."))
        .cloned()
        .collect();
    theirs.retain(|k| !k.0.starts_with("fc."));
    theirs.sort();
    // BatchNorm's counter is a 0-d int64 in PyTorch, a one-element tensor here
    let ours: Vec<_> = ours
        .into_iter()
        .map(|(n, s)| {
            if n.ends_with("num_batches_tracked") {
                (n, vec![])
            } else {
                (n, s)
            }
        })
        .collect();
    assert_eq!(ours, theirs, "torchvision's names and shapes");
    assert_eq!(
        fc,
        [
            ("fc.weight".into(), vec![1000, 512]),
            ("fc.bias".into(), vec![1000])
        ]
    );
    // 11,176,512 in the backbone (torchvision's 11,689,512 less its 1000-way
    // classifier) + 512 x 6 + 6
    assert_eq!(net.num_parameters(), 11_176_512 + 3078);
    // an ImageNet file in torchvision's names: the backbone loads, fc is dropped
    let src = nn::resnet::ResNet18::new(DType::F32, &mut tensor::Rng::new(9));
    let mut tensors: Vec<(String, Tensor, safetensors_io::StoreAs)> = src
        .state_dict()
        .into_iter()
        .map(|(n, t)| (n, t, safetensors_io::StoreAs::Native))
        .collect();
    for (n, s) in [("fc.weight", vec![1000, 512]), ("fc.bias", vec![1000])] {
        tensors.push((
            n.into(),
            Tensor::ones(&s, DType::F32),
            safetensors_io::StoreAs::Native,
        ));
    }
    let dir = std::env::temp_dir().join(format!("vfts-load-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("resnet18.safetensors");
    std::fs::write(&file, safetensors_io::serialize(&tensors, None).unwrap()).unwrap();
    let got = nn::weights::load_imagenet_resnet18(&file, &net.resnet).unwrap();
    assert_eq!(got.dropped, ["fc.bias", "fc.weight"]);
    for ((n, a), (_, b)) in src.state_dict().iter().zip(net.resnet.state_dict().iter()) {
        assert_eq!(a.to_vec_f64(), b.to_vec_f64(), "{n}");
    }
    // the other backbone's file is refused by name
    let viper = dir.join("viper.safetensors");
    safetensors_io::save_module(&Viper::new(DType::F32, 0).encoder, &viper, None).unwrap();
    let e = nn::weights::load_imagenet_resnet18(&viper, &net.resnet)
        .unwrap_err()
        .to_string();
    assert!(e.contains("not torchvision's ImageNet ResNet-18"), "{e}");
    // and the network gives 6 values per image
    let x = Tensor::ones(&[2, 3, 64, 64], DType::F32);
    let y = no_grad(|| net.forward(&x, &mut Ctx::eval()));
    assert_eq!(y.shape(), [2, 6]);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_bad_safetensors_file_keeps_its_causes() {
    use std::error::Error as _;
    let dir = std::env::temp_dir().join(format!("nn-bad-st-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("torn.safetensors");
    // a header length past the end of the file
    std::fs::write(&bad, [200u8, 0, 0, 0, 0, 0, 0, 0, b'{']).unwrap();
    let e = safetensors_io::read(&bad).err().expect("refused");
    assert!(matches!(e, nn::Error::Safetensors { .. }), "{e:?}");
    assert_eq!(e.to_string(), bad.display().to_string());
    let why = e.source().expect("the reader's error");
    assert_eq!(why.to_string(), "not a valid safetensors file");
    assert!(why.source().is_some(), "the safetensors crate's own error");
    // the chain as the programs print it (anyhow's `{:#}`)
    let mut shown = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        shown = format!("{shown}: {c}");
        cause = c.source();
    }
    assert!(
        shown.starts_with(&format!(
            "{}: not a valid safetensors file: ",
            bad.display()
        )),
        "{shown}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
