//! Graph mechanics: accumulation, detach, no-grad, freeing after backward,
//! gradient reversal, custom ops, and a checker that rejects wrong rules.

use tensor::gradcheck::{Tolerance, check_gradients, random};
use tensor::{DType, Tensor, no_grad};

#[test]
fn checker_rejects_a_wrong_backward() {
    let x = random(&[3, 4], 1);
    // y = x^2 with the gradient rule of 2x * 1.01 (1% off)
    let wrong = |xs: &[Tensor]| {
        let x = xs[0].clone();
        let y = tensor::no_grad(|| x.sqr());
        let xin = x.clone();
        Tensor::custom_op(
            &y,
            &[x],
            Box::new(move |_out, g| vec![Some(g.mul(&xin.mul_scalar(2.02)))]),
        )
    };
    let err = check_gradients(wrong, std::slice::from_ref(&x), Tolerance::default()).unwrap_err();
    assert!(err.contains("12 of 12"), "{err}");
    // the same op with the right rule passes
    let right = |xs: &[Tensor]| {
        let x = xs[0].clone();
        let y = tensor::no_grad(|| x.sqr());
        let xin = x.clone();
        Tensor::custom_op(
            &y,
            &[x],
            Box::new(move |_out, g| vec![Some(g.mul(&xin.mul_scalar(2.0)))]),
        )
    };
    check_gradients(right, std::slice::from_ref(&x), Tolerance::default()).unwrap();
    // a rule that forgets an input is caught too
    let y2 = random(&[3, 4], 2);
    let forgets = |xs: &[Tensor]| {
        let (a, b) = (xs[0].clone(), xs[1].clone());
        let out = tensor::no_grad(|| a.mul(&b));
        let bb = b.clone();
        Tensor::custom_op(
            &out,
            &[a, b],
            Box::new(move |_o, g| vec![Some(g.mul(&bb)), None]),
        )
    };
    assert!(check_gradients(forgets, &[x, y2], Tolerance::default()).is_err());
}

#[test]
fn gradients_accumulate_across_backward_calls() {
    let x = Tensor::from_f64s(&[1.0, 2.0, 3.0], &[3], DType::F64).requires_grad_(true);
    x.sqr().sum_all().backward();
    assert_eq!(x.grad().unwrap().to_vec_f64(), vec![2.0, 4.0, 6.0]);
    x.mul_scalar(3.0).sum_all().backward();
    assert_eq!(x.grad().unwrap().to_vec_f64(), vec![5.0, 7.0, 9.0]);
    x.zero_grad();
    assert!(x.grad().is_none());
    // a leaf used twice in one graph gets both contributions
    x.mul(&x).add(&x).sum_all().backward();
    assert_eq!(x.grad().unwrap().to_vec_f64(), vec![3.0, 5.0, 7.0]);
}

#[test]
fn backward_with_a_given_output_gradient() {
    let x = Tensor::from_f64s(&[1.0, 2.0], &[2], DType::F64).requires_grad_(true);
    let y = x.mul_scalar(3.0);
    y.backward_with(&Tensor::from_f64s(&[10.0, -1.0], &[2], DType::F64));
    assert_eq!(x.grad().unwrap().to_vec_f64(), vec![30.0, -3.0]);
}

#[test]
fn detach_and_no_grad_record_nothing() {
    let x = Tensor::ones(&[2], DType::F64).requires_grad_(true);
    let d = x.detach();
    assert!(!d.requires_grad() && d.shares_storage(&x));
    let y = no_grad(|| x.mul_scalar(2.0));
    assert!(!y.requires_grad());
    let z = x.mul_scalar(2.0).detach().mul(&x).sum_all();
    z.backward();
    assert_eq!(x.grad().unwrap().to_vec_f64(), vec![2.0, 2.0]);
    assert!(tensor::grad_enabled());
}

#[test]
fn backward_frees_the_graph() {
    let x = Tensor::ones(&[1000], DType::F32).requires_grad_(true);
    let h = x.exp();
    let weak = {
        // a handle on an intermediate's storage, to see it released
        let s = h.storage();
        std::sync::Arc::downgrade(&s)
    };
    let loss = h.sqr().sum_all();
    drop(h);
    assert!(
        weak.upgrade().is_some(),
        "graph keeps the intermediate alive before backward"
    );
    loss.backward();
    assert!(
        weak.upgrade().is_none(),
        "backward must free intermediates it no longer needs"
    );
    // the graph is gone: a second backward over it is refused
    let again = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| loss.backward()));
    assert!(again.is_err());
}

#[test]
fn the_graph_keeps_only_what_gradient_rules_read() {
    // add, relu's mask (its output), a conv whose weight is frozen: the
    // sum `h` and the relu's input are read by no rule, so dropping the
    // forward's handles frees them before backward
    let x = Tensor::randn(&[1, 2, 5, 5], DType::F64, 1).requires_grad_(true);
    let w = Tensor::randn(&[3, 2, 3, 3], DType::F64, 2);
    let h = x.add(&x);
    let r = h.add_scalar(0.5).relu();
    let y = r.conv2d(&w, None, tensor::Conv2dParams::default());
    let weak = |t: &Tensor| std::sync::Arc::downgrade(&t.storage());
    let (wh, wr, wx) = (weak(&h), weak(&r), weak(&x));
    let loss = y.sum_all();
    drop((h, r, y));
    assert!(wh.upgrade().is_none(), "an add's inputs are not kept");
    assert!(wr.upgrade().is_some(), "relu keeps its output (the mask)");
    assert!(wx.upgrade().is_some());
    loss.backward();
    assert!(wr.upgrade().is_none(), "and frees it after backward");
    // d/dx of sum(conv(relu(2x + 0.5), w)): 2 * mask * (conv's input gradient)
    let ones = Tensor::ones(&[1, 3, 3, 3], DType::F64);
    let gin = tensor::ops::conv::conv2d_backward_input(
        &[1, 2, 5, 5],
        &w,
        &tensor::Conv2dParams::default(),
        &ones,
    );
    let got = x.grad().unwrap().to_vec_f64();
    let xs = x.to_vec_f64();
    for ((g, gi), xv) in got.iter().zip(gin.to_vec_f64()).zip(xs) {
        let want = if 2.0 * xv + 0.5 > 0.0 { 2.0 * gi } else { 0.0 };
        assert!((g - want).abs() < 1e-12, "{g} vs {want}");
    }
    // a BatchNorm's output read by a conv is remade from the norm's input
    let bn = tensor::BatchNormParams {
        training: true,
        ..Default::default()
    };
    let z = x.batch_norm_relu(None, None, None, None, bn);
    let wz = weak(&z);
    let loss = z
        .conv2d(
            &w.requires_grad_(true),
            None,
            tensor::Conv2dParams::default(),
        )
        .sum_all();
    drop(z);
    assert!(wz.upgrade().is_none(), "a norm's output is not kept");
    loss.backward();
}

#[test]
fn deep_graphs_drop_without_overflowing_the_stack() {
    let x = Tensor::ones(&[4], DType::F32).requires_grad_(true);
    let mut y = x.clone();
    for _ in 0..200_000 {
        y = y.add_scalar(1e-6);
    }
    drop(y);
}

#[test]
fn gradient_reversal() {
    let x = random(&[2, 3], 5);
    let xl = x.requires_grad_(true);
    let y = xl.grad_reverse(0.7);
    assert_eq!(y.to_vec_f64(), x.to_vec_f64());
    y.mul_scalar(2.0).sum_all().backward();
    for g in xl.grad().unwrap().to_vec_f64() {
        assert!((g + 1.4).abs() < 1e-12);
    }
    // it is, by design, not the derivative of its forward: the checker must say so
    assert!(
        check_gradients(
            |t| t[0].grad_reverse(0.3),
            std::slice::from_ref(&x),
            Tolerance::default()
        )
        .is_err()
    );
}

#[test]
fn dropout_is_seeded_and_scaled() {
    let x = Tensor::ones(&[4, 8, 5, 5], DType::F64);
    let a = x.dropout(0.3, true, &mut tensor::Rng::new(3)).to_vec_f64();
    let b = x.dropout(0.3, true, &mut tensor::Rng::new(3)).to_vec_f64();
    assert_eq!(a, b);
    let zeros = a.iter().filter(|&&v| v == 0.0).count() as f64 / a.len() as f64;
    assert!((zeros - 0.3).abs() < 0.05, "drop rate {zeros}");
    assert!(a.iter().all(|&v| v == 0.0 || (v - 1.0 / 0.7).abs() < 1e-12));
    assert_eq!(
        x.dropout(0.3, false, &mut tensor::Rng::new(3)).to_vec_f64(),
        x.to_vec_f64()
    );
    // dropout2d zeroes whole channels
    let c = x
        .dropout2d(0.5, true, &mut tensor::Rng::new(4))
        .to_vec_f64();
    for ch in c.chunks(25) {
        assert!(ch.iter().all(|&v| v == ch[0]));
    }
    assert!(c.chunks(25).any(|ch| ch[0] == 0.0) && c.chunks(25).any(|ch| ch[0] == 2.0));
    // its gradient is the mask
    let xs = random(&[2, 3, 2, 2], 9);
    check_gradients(
        |t| t[0].dropout2d(0.5, true, &mut tensor::Rng::new(11)),
        std::slice::from_ref(&xs),
        Tolerance::default(),
    )
    .unwrap();
    check_gradients(
        |t| t[0].dropout(0.5, true, &mut tensor::Rng::new(12)),
        std::slice::from_ref(&xs),
        Tolerance::default(),
    )
    .unwrap();
}

/// Same thread count, same bits: conv, matmul, norms and their gradients.
#[test]
fn results_are_deterministic_for_a_thread_count() {
    let run = || {
        let x = Tensor::randn(&[2, 64, 20, 20], DType::F32, 1).requires_grad_(true);
        let w = Tensor::randn(&[64, 2, 3, 3], DType::F32, 2).requires_grad_(true);
        let w2 = Tensor::randn(&[32, 64, 3, 3], DType::F32, 3).requires_grad_(true);
        let y = x
            .conv2d(&w, None, tensor::Conv2dParams::new(1, 1, 1, 32))
            .group_norm(8, None, None, 1e-5)
            .relu();
        let z = y.conv2d(&w2, None, tensor::Conv2dParams::new(2, 1, 1, 1));
        let m = z.flatten(1, 3).matmul(&z.flatten(1, 3).t());
        let loss = m.sqr().mean_all().add(
            &z.batch_norm(
                None,
                None,
                None,
                None,
                tensor::BatchNormParams {
                    training: true,
                    ..Default::default()
                },
            )
            .sum_all(),
        );
        loss.backward();
        let mut bits: Vec<u32> = vec![loss.to_vec::<f32>()[0].to_bits()];
        for t in [&x, &w, &w2] {
            bits.extend(
                t.grad()
                    .unwrap()
                    .to_vec::<f32>()
                    .iter()
                    .map(|v| v.to_bits()),
            );
        }
        bits
    };
    for threads in [1, 2, 3] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        let a = pool.install(run);
        let b = pool.install(run);
        assert!(a == b, "two runs on {threads} threads differ");
    }
}

#[test]
fn on_pool_runs_on_a_worker_with_gradients_on() {
    assert!(rayon::current_thread_index().is_none(), "a test thread");
    let (worker, grad) = tensor::on_pool(|| {
        let x = random(&[3, 4], 1).requires_grad_(true);
        let y = x.matmul(&x.t()).sum_all();
        y.backward();
        (
            rayon::current_thread_index(),
            x.grad().map(|g| g.to_vec_f64()),
        )
    });
    assert!(worker.is_some(), "ran on a pool worker");
    let x = random(&[3, 4], 1).to_vec_f64();
    // d/dx[r][c] of sum(x x^T) = 2 * sum_i x[i][c]
    let want: Vec<f64> = (0..12)
        .map(|k| 2.0 * (0..3).map(|i| x[i * 4 + k % 4]).sum::<f64>())
        .collect();
    let got = grad.expect("a gradient");
    for (g, w) in got.iter().zip(&want) {
        assert!((g - w).abs() < 1e-9, "{g} vs {w}");
    }
}

/// Gradients accumulate in place into a buffer nothing else holds; an op
/// that hands one gradient tensor to two inputs (add) must not see it
/// changed under the other (u and v below get the same tensor from the
/// first add, then u's grows by the exp branch).
#[test]
fn in_place_accumulation_keeps_shared_gradients() {
    let x = random(&[3, 5], 21);
    check_gradients(
        |t| {
            let (u, v) = (t[0].mul_scalar(2.0), t[0].mul_scalar(3.0));
            u.add(&v).add(&u.exp()).add(&v.sqr())
        },
        &[x],
        Tolerance::default(),
    )
    .unwrap();
}

#[test]
fn update_data_is_seen_by_every_handle_and_no_other_tensor() {
    let p = Tensor::from_f64s(&[1.0, 2.0, 3.0, 4.0], &[2, 2], DType::F64).requires_grad_(true);
    let same = p.clone();
    let snapshot = p.detach();
    p.update_data(|v: &mut [f64]| v.iter_mut().for_each(|x| *x *= 10.0));
    assert_eq!(same.to_vec_f64(), vec![10.0, 20.0, 30.0, 40.0]);
    assert_eq!(snapshot.to_vec_f64(), vec![1.0, 2.0, 3.0, 4.0]);
    // alone, the buffer is written where it is
    let before = std::sync::Arc::as_ptr(&p.storage());
    drop(snapshot);
    p.update_data(|v: &mut [f64]| v[0] = -1.0);
    assert_eq!(std::sync::Arc::as_ptr(&p.storage()), before);
    assert_eq!(p.to_vec_f64(), vec![-1.0, 20.0, 30.0, 40.0]);
    // a strided leaf is rewritten through its layout
    let t = p.detach().t();
    t.update_data(|v: &mut [f64]| v[1] = 7.0);
    assert_eq!(t.to_vec_f64(), vec![-1.0, 7.0, 20.0, 40.0]);
    assert_eq!(p.to_vec_f64(), vec![-1.0, 20.0, 30.0, 40.0]);
}

/// A weight read transposed by two ops gets two gradients laid out alike
/// (transposed views, as the heads' weights in the network do), which are
/// added in one buffer, storage against storage (`add_in_place`; a leaf's
/// stored gradient is made contiguous after, so this is seen only in the
/// values): the sum is the two gradients added elementwise.
#[test]
fn gradients_laid_out_alike_accumulate_in_place() {
    let w = Tensor::randn(&[6, 5], DType::F32, 1).requires_grad_(true);
    let (c1, c2) = (
        Tensor::randn(&[5, 6], DType::F32, 2),
        Tensor::randn(&[5, 6], DType::F32, 3),
    );
    let grad_of = |cs: &[&Tensor]| {
        let w = w.detach().requires_grad_(true);
        let mut loss: Option<Tensor> = None;
        for c in cs {
            let y = w.t().mul(c).sqr().sum_all();
            loss = Some(match loss {
                Some(l) => l.add(&y),
                None => y,
            });
        }
        loss.unwrap().backward();
        w.grad().unwrap()
    };
    let both = grad_of(&[&c1, &c2]);
    let (g1, g2) = (grad_of(&[&c1]), grad_of(&[&c2]));
    let want: Vec<f32> = g1
        .to_vec::<f32>()
        .iter()
        .zip(g2.to_vec::<f32>())
        .map(|(a, b)| a + b)
        .collect();
    assert_eq!(both.to_vec::<f32>(), want);
}
