//! The gradient checker every op's tests share: `backward()` against
//! central finite differences, in f64.

use crate::rng::Rng;
use crate::{DType, Tensor, no_grad};

#[derive(Clone, Copy, Debug)]
pub struct Tolerance {
    /// finite-difference step
    pub eps: f64,
    pub atol: f64,
    pub rtol: f64,
}

impl Default for Tolerance {
    fn default() -> Self {
        Tolerance {
            eps: 1e-6,
            atol: 1e-6,
            rtol: 1e-5,
        }
    }
}

/// Checks the gradients of `f` at `inputs` (f64 tensors): the analytic
/// gradient of `sum(f(x) * r)` for a random `r` against central
/// differences of the same scalar, element by element. Returns a report of
/// the worst mismatches on failure.
pub fn check_gradients(
    f: impl Fn(&[Tensor]) -> Tensor,
    inputs: &[Tensor],
    tol: Tolerance,
) -> Result<(), String> {
    for t in inputs {
        if t.dtype() != DType::F64 {
            return Err(format!(
                "gradient checks run in f64, got an input of {:?}",
                t.dtype()
            ));
        }
    }
    let leaves: Vec<Tensor> = inputs
        .iter()
        .map(|t| t.contiguous().detach().requires_grad_(true))
        .collect();
    let y = f(&leaves);
    let r = Tensor::randn(y.shape(), DType::F64, 0x5eed ^ y.numel() as u64);
    let loss = |out: &Tensor| out.mul(&r).sum_all();
    loss(&y).backward();
    let mut failures = Vec::new();
    let mut checked = 0usize;
    for (i, leaf) in leaves.iter().enumerate() {
        let analytic = match leaf.grad() {
            Some(g) => g.to_vec_f64(),
            None => vec![0.0; leaf.numel()],
        };
        let base = leaf.to_vec_f64();
        for j in 0..base.len() {
            let eval = |delta: f64| -> f64 {
                let mut v = base.clone();
                v[j] += delta;
                let mut xs: Vec<Tensor> = leaves.iter().map(|l| l.detach()).collect();
                xs[i] = Tensor::from_f64s(&v, leaf.shape(), DType::F64);
                no_grad(|| loss(&f(&xs)).item())
            };
            let numeric = (eval(tol.eps) - eval(-tol.eps)) / (2.0 * tol.eps);
            let a = analytic[j];
            checked += 1;
            // written so that NaN counts as a failure
            let ok = (a - numeric).abs() <= tol.atol + tol.rtol * numeric.abs();
            if !ok {
                failures.push(format!(
                    "input {i} element {j}: backward {a:.9e}, finite difference {numeric:.9e}"
                ));
            }
        }
    }
    if failures.is_empty() {
        Ok(())
    } else {
        let n = failures.len();
        failures.truncate(8);
        Err(format!(
            "{n} of {checked} gradient entries wrong:\n  {}",
            failures.join("\n  ")
        ))
    }
}

/// Elementwise `|a - b| <= atol + rtol * |b|`, with a report of the worst entries.
pub fn assert_close(a: &[f64], b: &[f64], atol: f64, rtol: f64) -> Result<(), String> {
    if a.len() != b.len() {
        return Err(format!("length {} != {}", a.len(), b.len()));
    }
    let mut worst: Vec<(f64, usize)> = Vec::new();
    for (i, (&x, &y)) in a.iter().zip(b).enumerate() {
        let err = (x - y).abs();
        let ok = x == y || err <= atol + rtol * y.abs();
        if !ok {
            worst.push((if err.is_nan() { f64::INFINITY } else { err }, i));
        }
    }
    if worst.is_empty() {
        return Ok(());
    }
    let n = worst.len();
    worst.sort_by(|p, q| q.0.total_cmp(&p.0));
    let lines: Vec<String> = worst
        .iter()
        .take(6)
        .map(|&(_, i)| format!("[{i}] {} vs {}", a[i], b[i]))
        .collect();
    Err(format!(
        "{n} of {} entries differ: {}",
        a.len(),
        lines.join(", ")
    ))
}

/// A random f64 tensor in [-1, 1) for tests.
pub fn random(shape: &[usize], seed: u64) -> Tensor {
    Tensor::rand_uniform(shape, -1.0, 1.0, DType::F64, seed)
}

/// Random values kept at least `gap` away from each other in rank order,
/// so max/argmax and kinks are not hit by finite differences.
pub fn random_distinct(shape: &[usize], seed: u64, gap: f64) -> Tensor {
    let n: usize = shape.iter().product();
    let mut rng = Rng::new(seed);
    let mut perm: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        perm.swap(i, rng.below(i as u64 + 1) as usize);
    }
    let v: Vec<f64> = perm
        .iter()
        .map(|&p| (p as f64 - n as f64 / 2.0) * gap + 0.3 * gap * rng.uniform())
        .collect();
    Tensor::from_f64s(&v, shape, DType::F64)
}
