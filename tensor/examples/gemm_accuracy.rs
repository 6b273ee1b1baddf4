//! RMS error of f32 products (ours and faer's) against f64, by depth.
use tensor::{DType, Tensor};
fn main() {
    for k in [64usize, 300, 512, 1000, 4000, 12544] {
        let (m, n) = (64, 256);
        let a = Tensor::randn(&[m, k], DType::F64, 1);
        let b = Tensor::randn(&[k, n], DType::F64, 2);
        let exact = a.matmul(&b).to_vec_f64();
        let (a32, b32) = (a.to_dtype(DType::F32), b.to_dtype(DType::F32));
        let exact32 = a32
            .to_dtype(DType::F64)
            .matmul(&b32.to_dtype(DType::F64))
            .to_vec_f64();
        let _ = exact;
        let err = |faer: bool, tb: bool| {
            tensor::ops::matmul::force_faer(faer);
            let bb = if tb {
                b32.t().contiguous().t()
            } else {
                b32.clone()
            };
            let r = a32.matmul(&bb).to_vec_f64();
            let num: f64 = r.iter().zip(&exact32).map(|(x, y)| (x - y).powi(2)).sum();
            let den: f64 = exact32.iter().map(|y| y * y).sum();
            (num / den).sqrt()
        };
        println!(
            "k={k}: ours {:.3e} faer {:.3e} | B transposed: ours {:.3e} faer {:.3e}",
            err(false, false),
            err(true, false),
            err(false, true),
            err(true, true)
        );
    }
}
