//! Loss terms on hand-computed cases; Adam, SGD and the schedules against
//! values printed by PyTorch 2.15 (snippet in each test).

use nn::loss::{domain_cross_entropy, pixel_cross_entropy, soft_cross_entropy, weighted_ft_mse};
use nn::optim::{Adam, Group, MultiStepLr, Sgd, StepLr};
use tensor::{DType, Tensor};

#[test]
fn soft_cross_entropy_uses_unnormalised_targets() {
    // zero logits: log_softmax = -ln 9 everywhere, so the loss of a pixel
    // with bin g is ln 9 * sum_c exp(-|c - g|)
    let logits = Tensor::zeros(&[1, 9, 1, 3], DType::F64);
    let bins = [0usize, 4, 8];
    let mass = |g: usize| {
        (0..9)
            .map(|c| (-((c as f64 - g as f64).abs())).exp())
            .sum::<f64>()
    };
    // the unnormalised targets' sums for bins 0 and 4 (docs/training.md)
    assert!((mass(0) - 1.5818).abs() < 1e-4 && (mass(4) - 2.1426).abs() < 1e-4);
    let want = 9f64.ln() * (mass(0) + mass(4) + mass(8)) / 3.0;
    assert!((soft_cross_entropy(&logits, &bins, 1.0, None).item() - want).abs() < 1e-12);
    // omega scales the distance; class weights scale each class's term
    let want_w2 = 9f64.ln() * (0..9).map(|c| (-(c as f64) / 2.0).exp()).sum::<f64>();
    assert!(
        (soft_cross_entropy(&Tensor::zeros(&[1, 9, 1, 1], DType::F64), &[0], 2.0, None).item()
            - want_w2)
            .abs()
            < 1e-12
    );
    let mut cw = vec![1.0; 9];
    cw[0] = 3.0;
    let want_cw = 9f64.ln() * (mass(0) + 2.0);
    assert!(
        (soft_cross_entropy(
            &Tensor::zeros(&[1, 9, 1, 1], DType::F64),
            &[0],
            1.0,
            Some(&cw)
        )
        .item()
            - want_cw)
            .abs()
            < 1e-12
    );
    // a confident correct prediction costs less than a confident wrong one
    let mut v = vec![0.0; 9];
    v[4] = 5.0;
    let good = Tensor::from_f64s(&v, &[1, 9, 1, 1], DType::F64);
    assert!(
        soft_cross_entropy(&good, &[4], 1.0, None).item()
            < soft_cross_entropy(&good, &[0], 1.0, None).item()
    );
}

#[test]
fn pixel_cross_entropy_is_torchs_on_class_indices() {
    // 2 images x 2 pixels: per pixel -log softmax(logits)[bin], mean over 4
    let v: Vec<f64> = (0..2 * 9 * 2)
        .map(|i| ((i * 7) % 11) as f64 * 0.3 - 1.0)
        .collect();
    let logits = Tensor::from_f64s(&v, &[2, 9, 1, 2], DType::F64);
    let bins = [3usize, 0, 8, 5];
    let mut want = 0.0;
    for (pos, &g) in bins.iter().enumerate() {
        let (n, p) = (pos / 2, pos % 2);
        let z: Vec<f64> = (0..9).map(|c| v[(n * 9 + c) * 2 + p]).collect();
        let lse = z.iter().map(|x| x.exp()).sum::<f64>().ln();
        want += lse - z[g];
    }
    want /= 4.0;
    let got = pixel_cross_entropy(&logits, &bins).item();
    assert!((got - want).abs() < 1e-12, "{got} vs {want}");
    // torch: F.cross_entropy(torch.zeros(1, 9, 1, 1), torch.tensor([[[4]]])) = ln 9
    let zero = pixel_cross_entropy(&Tensor::zeros(&[1, 9, 1, 1], DType::F64), &[4]).item();
    assert!((zero - 9f64.ln()).abs() < 1e-12);
}

#[test]
fn weighted_mse_and_domain_ce() {
    let p = Tensor::from_f64s(
        &[1.0, 2.0, 3.0, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        &[2, 6],
        DType::F64,
    );
    let t = Tensor::zeros(&[2, 6], DType::F64);
    let force = (1.0 + 4.0 + 9.0) / 6.0;
    let torque = (0.01 + 0.04 + 0.09) / 6.0;
    assert!((weighted_ft_mse(&p, &t, 5.6).item() - (force + 5.6 * torque)).abs() < 1e-12);
    let logits = Tensor::from_f64s(&[2.0, 0.0, 0.0, 2.0], &[2, 2], DType::F64);
    let ln = |x: f64| x.ln();
    let want = (ln(1.0 + (-2f64).exp()) + ln(1.0 + 2f64.exp())) / 2.0;
    assert!((domain_cross_entropy(&logits, 0).item() - want).abs() < 1e-12);
}

/// Three steps on loss sum(p^2 * [1, 2, 3]) from p = [1, -2, 0.5], as
/// ```python
/// p = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64, requires_grad=True)
/// opt = torch.optim.Adam([p], lr=0.1, weight_decay=0.01)   # / SGD(lr=0.1, momentum=0.9)
/// for _ in range(3): opt.zero_grad(); (p * p * c).sum().backward(); opt.step()
/// ```
fn run(mut step: impl FnMut(), p: &Tensor) -> Vec<Vec<f64>> {
    let c = Tensor::from_f64s(&[1.0, 2.0, 3.0], &[3], DType::F64);
    (0..3)
        .map(|_| {
            p.zero_grad();
            p.mul(p).mul(&c).sum_all().backward();
            step();
            p.to_vec_f64()
        })
        .collect()
}

fn close(a: &[Vec<f64>], b: &[[f64; 3]]) {
    for (x, y) in a.iter().zip(b) {
        for (p, q) in x.iter().zip(y) {
            assert!((p - q).abs() < 1e-12, "{x:?} vs {y:?}");
        }
    }
}

#[test]
fn adam_matches_pytorch() {
    let p = Tensor::from_f64s(&[1.0, -2.0, 0.5], &[3], DType::F64).requires_grad_(true);
    let mut opt = Adam::with_groups(vec![(
        vec![("p".into(), p.clone())],
        Group {
            lr: 0.1,
            weight_decay: 0.01,
        },
    )]);
    let got = run(|| opt.step(), &p);
    close(
        &got,
        &[
            [0.9000000004975124, -1.9000000001246882, 0.4000000003327787],
            [0.8004122286867155, -1.800166485862375, 0.30118742027703554],
            [0.701586272938277, -1.700623391662686, 0.20487125043910198],
        ],
    );
    // the state restores into a fresh optimizer and continues identically
    let state = opt.state();
    let q = Tensor::from_f64s(&p.to_vec_f64(), &[3], DType::F64).requires_grad_(true);
    let mut o2 = Adam::with_groups(vec![(
        vec![("p".into(), q.clone())],
        Group {
            lr: 0.1,
            weight_decay: 0.01,
        },
    )]);
    o2.load_state(&state).unwrap();
    for (t, o) in [(&p, &mut opt as &mut Adam), (&q, &mut o2)] {
        t.zero_grad();
        t.sqr().sum_all().backward();
        o.step();
    }
    assert_eq!(p.to_vec_f64(), q.to_vec_f64());
    assert_eq!(o2.steps(), 4);
}

/// Adam's float32 update (compiled for the CPU's widest vectors) is the
/// scalar formula to the bit, over two of its parallel chunks and a tail
/// that no vector fills (2^14 + 37 values), for two steps.
#[test]
fn adam_float32_update_is_the_scalar_formula() {
    let n = (1 << 14) + 37;
    let p0 = Tensor::randn(&[n], DType::F32, 3);
    let c = Tensor::randn(&[n], DType::F32, 4);
    let p = p0.detach().requires_grad_(true);
    let (lr, wd) = (0.01, 0.02);
    let mut opt = Adam::with_groups(vec![(
        vec![("p".into(), p.clone())],
        Group {
            lr,
            weight_decay: wd,
        },
    )]);
    let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-8f64);
    let (mut want, cs) = (p0.to_vec::<f32>(), c.to_vec::<f32>());
    let (mut m, mut v) = (vec![0f32; n], vec![0f32; n]);
    for t in 1..=2 {
        p.zero_grad();
        p.mul(&c).sum_all().backward();
        opt.step();
        let (bc1, bc2) = (1.0 - b1.powi(t), 1.0 - b2.powi(t));
        let (step, sbc2) = ((lr / bc1) as f32, (1.0 / bc2.sqrt()) as f32);
        for i in 0..n {
            let gk = cs[i] + wd as f32 * want[i];
            let mk = b1 as f32 * m[i] + (1.0 - b1) as f32 * gk;
            let vk = b2 as f32 * v[i] + (1.0 - b2) as f32 * gk * gk;
            want[i] -= step * mk / (vk.sqrt() * sbc2 + eps as f32);
            (m[i], v[i]) = (mk, vk);
        }
        let got = p.to_vec::<f32>();
        let bad = (0..n).find(|&i| got[i].to_bits() != want[i].to_bits());
        assert!(bad.is_none(), "step {t}: first difference at {bad:?}");
    }
}

#[test]
fn sgd_momentum_matches_pytorch() {
    let p = Tensor::from_f64s(&[1.0, -2.0, 0.5], &[3], DType::F64).requires_grad_(true);
    let mut opt = Sgd::new(vec![("p".into(), p.clone())], 0.1, 0.9);
    let got = run(|| opt.step(), &p);
    close(
        &got,
        &[
            [0.8, -1.2, 0.19999999999999998],
            [
                0.45999999999999996,
                1.1102230246251565e-16,
                -0.19000000000000009,
            ],
            [0.0619999999999999, 1.0800000000000003, -0.42700000000000005],
        ],
    );
    assert!(opt.state().contains_key("p.momentum_buffer"));
}

#[test]
fn schedules_match_pytorch() {
    // MultiStepLR(opt(lr=1), [2, 5], 0.1) over 7 epochs, as printed by PyTorch
    let s = MultiStepLr {
        base_lr: 1.0,
        milestones: vec![2, 5],
        gamma: 0.1,
    };
    let want = [
        1.0,
        1.0,
        0.1,
        0.1,
        0.1,
        0.010000000000000002,
        0.010000000000000002,
    ];
    for (e, w) in want.iter().enumerate() {
        assert!((s.lr_at(e) - w).abs() < 1e-15);
    }
    let st = StepLr {
        base_lr: 0.5,
        step_size: 3,
        gamma: 0.5,
    };
    assert_eq!(
        (0..7).map(|e| st.lr_at(e)).collect::<Vec<_>>(),
        vec![0.5, 0.5, 0.5, 0.25, 0.25, 0.25, 0.125]
    );
    assert!((nn::viper::grl_alpha(1.0 / 30.0) - 0.1651).abs() < 1e-4);
    assert!((nn::viper::grl_alpha(10.0 / 30.0) - 0.9311).abs() < 1e-4);
    assert_eq!(nn::viper::grl_alpha(0.0), 0.0);
}

/// Two groups: one frozen by lr 0, one trained; the Sequential names its
/// children like PyTorch; a checkpoint restores model and optimizer.
#[test]
fn groups_sequential_and_checkpoints() {
    use nn::init::Init;
    use nn::layers::{BatchNorm, Linear};
    use nn::sequential::{Layer, ReLU, Sequential};
    use nn::{Ctx, ModuleExt};
    let mut rng = tensor::Rng::new(1);
    let net = Sequential::new()
        .push(Linear::new(3, 4, true, Init::Default, DType::F64, &mut rng))
        .push(BatchNorm::new(4, DType::F64))
        .push(ReLU)
        .push(Linear::new(4, 2, true, Init::Xavier, DType::F64, &mut rng));
    let names: Vec<String> = net.state_dict().keys().cloned().collect();
    assert_eq!(
        names,
        [
            "0.bias",
            "0.weight",
            "1.bias",
            "1.num_batches_tracked",
            "1.running_mean",
            "1.running_var",
            "1.weight",
            "3.bias",
            "3.weight"
        ]
    );
    let params = net.named_parameters();
    let (first, rest): (Vec<_>, Vec<_>) =
        params.into_iter().partition(|(n, _)| n.starts_with("0."));
    let before: Vec<f64> = first.iter().flat_map(|(_, t)| t.to_vec_f64()).collect();
    let mut opt = Adam::with_groups(vec![
        (
            first.clone(),
            Group {
                lr: 0.0,
                weight_decay: 0.0,
            },
        ),
        (
            rest,
            Group {
                lr: 0.01,
                weight_decay: 0.0,
            },
        ),
    ]);
    let x = Tensor::randn(&[5, 3], DType::F64, 2);
    let step = |opt: &mut Adam| {
        net.zero_grad();
        net.forward(&x, &mut Ctx::train(0))
            .sqr()
            .mean_all()
            .backward();
        opt.step();
    };
    step(&mut opt);
    let after: Vec<f64> = first.iter().flat_map(|(_, t)| t.to_vec_f64()).collect();
    assert_eq!(before, after, "a group with lr 0 does not move");
    // checkpoint, continue; restore into a fresh copy, continue: same result
    let path = std::env::temp_dir().join(format!("ckpt-{}.safetensors", std::process::id()));
    let extra =
        std::collections::BTreeMap::from([("epoch".to_string(), Tensor::scalar(3.0, DType::F64))]);
    nn::checkpoint::save(&path, &net, &opt.state(), &extra, Default::default()).unwrap();
    step(&mut opt);
    let want = net
        .state_dict()
        .values()
        .flat_map(|t| t.to_vec_f64())
        .collect::<Vec<_>>();
    let ck = nn::checkpoint::load(&path, &net).unwrap();
    assert_eq!(ck.extra["epoch"].item(), 3.0);
    let mut opt2 = Adam::with_groups(vec![
        (
            net.named_parameters()
                .into_iter()
                .filter(|(n, _)| n.starts_with("0."))
                .collect(),
            Group {
                lr: 0.0,
                weight_decay: 0.0,
            },
        ),
        (
            net.named_parameters()
                .into_iter()
                .filter(|(n, _)| !n.starts_with("0."))
                .collect(),
            Group {
                lr: 0.01,
                weight_decay: 0.0,
            },
        ),
    ]);
    opt2.load_state(&ck.optim).unwrap();
    step(&mut opt2);
    let got = net
        .state_dict()
        .values()
        .flat_map(|t| t.to_vec_f64())
        .collect::<Vec<_>>();
    assert_eq!(got, want);
    std::fs::remove_file(&path).ok();
}
