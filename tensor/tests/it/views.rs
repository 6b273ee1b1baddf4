//! View and copy ops: values against index arithmetic, storage sharing,
//! and gradients through every view.

use proptest::prelude::*;
use tensor::gradcheck::{Tolerance, check_gradients, random};
use tensor::{DType, Tensor};

type Case<'a> = (&'static str, Box<dyn Fn(&[Tensor]) -> Tensor + 'a>);

fn tol() -> Tolerance {
    Tolerance::default()
}

#[test]
fn views_share_storage_and_copies_do_not() {
    let x = Tensor::arange(24, DType::F32).reshape(&[2, 3, 4]);
    let t = x.permute(&[2, 0, 1]);
    assert!(t.shares_storage(&x) && !t.is_contiguous());
    assert!(x.narrow(2, 1, 2).shares_storage(&x));
    assert!(x.unsqueeze(1).shares_storage(&x));
    assert!(x.narrow(0, 1, 1).squeeze(0).shares_storage(&x));
    assert!(x.reshape(&[6, 4]).shares_storage(&x));
    assert!(Tensor::ones(&[3, 1], DType::F32).expand(&[3, 5]).strides()[1] == 0);
    for s in x.chunk(2, 0).iter().chain(x.split(3, 2).iter()) {
        assert!(s.shares_storage(&x));
    }
    let c = t.contiguous();
    assert!(!c.shares_storage(&x) && c.is_contiguous());
    // reshape of a non-contiguous view copies
    assert!(!t.reshape(&[24]).shares_storage(&x));
}

#[test]
fn view_values() {
    let x = Tensor::arange(24, DType::F64).reshape(&[2, 3, 4]);
    let at = |i: usize, j: usize, k: usize| (i * 12 + j * 4 + k) as f64;
    let p = x.permute(&[2, 0, 1]).to_vec_f64();
    let mut want = vec![];
    for k in 0..4 {
        for i in 0..2 {
            for j in 0..3 {
                want.push(at(i, j, k));
            }
        }
    }
    assert_eq!(p, want);
    assert_eq!(
        x.narrow(1, 1, 2).narrow(2, 3, 1).to_vec_f64(),
        vec![at(0, 1, 3), at(0, 2, 3), at(1, 1, 3), at(1, 2, 3)]
    );
    assert_eq!(
        x.index_select(1, &[2, 0, 2])
            .narrow(0, 0, 1)
            .narrow(2, 0, 1)
            .to_vec_f64(),
        vec![at(0, 2, 0), at(0, 0, 0), at(0, 2, 0)]
    );
    let c = Tensor::cat(&[x.narrow(2, 0, 1), x.narrow(2, 3, 1)], 2).to_vec_f64();
    assert_eq!(c[..4], [at(0, 0, 0), at(0, 0, 3), at(0, 1, 0), at(0, 1, 3)]);
    let s = Tensor::stack(&[x.clone(), x.affine(1.0, 100.0)], 1);
    assert_eq!(s.shape(), &[2, 2, 3, 4]);
    assert_eq!(s.narrow(1, 1, 1).to_vec_f64()[0], 100.0);
    let parts = x.split(3, 2);
    assert_eq!(parts.len(), 2);
    assert_eq!(parts[1].shape(), &[2, 3, 1]);
    assert_eq!(x.chunk(3, 1).len(), 3);
    assert_eq!(x.flatten(1, 2).shape(), &[2, 12]);
    assert_eq!(
        Tensor::from_f64s(&[1.0, 2.0], &[2, 1], DType::F64)
            .expand(&[2, 3])
            .to_vec_f64(),
        vec![1.0, 1.0, 1.0, 2.0, 2.0, 2.0]
    );
    assert_eq!(
        x.to_dtype(DType::F32).to_dtype(DType::F64).to_vec_f64(),
        x.to_vec_f64()
    );
}

proptest! {
    #![proptest_config(crate::common::config(96))]

    #[test]
    fn view_gradients(a in 1usize..4, b in 1usize..4, c in 2usize..5, seed in 0u64..1000) {
        let x = random(&[a, b, c], seed);
        let y = random(&[a, b, 3], seed + 1);
        let cases: Vec<Case> = vec![
            ("reshape", Box::new(|t| t[0].reshape(&[b, a * c]))),
            ("reshape of strided", Box::new(|t| t[0].permute(&[2, 0, 1]).reshape(&[c * a, b]))),
            ("permute", Box::new(|t| t[0].permute(&[1, 2, 0]))),
            ("transpose", Box::new(|t| t[0].transpose(0, 2))),
            ("narrow", Box::new(|t| t[0].narrow(2, 1, c - 1))),
            ("narrow twice", Box::new(|t| t[0].t().narrow(1, 1, c - 1).narrow(0, 0, 1))),
            ("expand", Box::new(|t| t[0].narrow(2, 0, 1).expand(&[a, b, 5]))),
            ("unsqueeze/squeeze", Box::new(|t| t[0].unsqueeze(1).unsqueeze(4).squeeze(4))),
            ("index_select", Box::new(|t| t[0].index_select(2, &[c - 1, 0, c - 1]))),
            ("cat", Box::new(|t| Tensor::cat(&[t[0].clone(), t[1].clone(), t[0].narrow(2, 0, 1)], 2))),
            ("stack", Box::new(|t| Tensor::stack(&[t[0].narrow(2, 0, 3.min(c)), t[1].narrow(2, 0, 3.min(c))], 0))),
            ("split", Box::new(|t| t[0].split(2, 2).last().unwrap().mul_scalar(2.0))),
            ("chunk", Box::new(|t| t[0].chunk(2, 2)[0].clone())),
            ("contiguous", Box::new(|t| t[0].t().contiguous())),
            ("flatten", Box::new(|t| t[0].t().flatten(0, 1))),
            ("to_dtype", Box::new(|t| t[0].to_dtype(DType::F32).mul_scalar(0.5).to_dtype(DType::F64))),
        ];
        for (name, f) in cases {
            let tol = if name == "to_dtype" { Tolerance { eps: 1e-3, atol: 1e-4, rtol: 1e-3 } } else { tol() };
            check_gradients(|t| f(t), &[x.clone(), y.clone()], tol).map_err(|e| TestCaseError::fail(format!("{name}: {e}")))?;
        }
    }
}

/// `Layout::is_dense`: contiguous and permuted views fill their storage;
/// narrowed, expanded and offset ones do not.
#[test]
fn dense_layouts() {
    let t = Tensor::randn(&[2, 3, 4], DType::F32, 1);
    assert!(t.layout().is_dense());
    assert!(t.permute(&[2, 0, 1]).layout().is_dense());
    assert!(t.transpose(1, 2).layout().is_dense());
    assert!(!t.narrow(2, 0, 3).layout().is_dense());
    assert!(!t.narrow(0, 1, 1).layout().is_dense());
    assert!(!t.narrow(1, 0, 1).expand(&[2, 5, 4]).layout().is_dense());
    assert!(Tensor::randn(&[1, 3], DType::F32, 2).layout().is_dense());
}
