//! Weight initialisation as PyTorch's `torch.nn.init`.

use tensor::{DType, Rng, Tensor};

/// fan_in and fan_out of a weight shaped `[out, in, k...]`.
pub fn fans(shape: &[usize]) -> (usize, usize) {
    let rf: usize = shape[2..].iter().product();
    (shape[1] * rf, shape[0] * rf)
}

fn uniform(shape: &[usize], bound: f64, dt: DType, rng: &mut Rng) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f64> = (0..n)
        .map(|_| (2.0 * rng.uniform() - 1.0) * bound)
        .collect();
    Tensor::from_f64s(&v, shape, dt)
}

/// `kaiming_uniform_(w, a, mode="fan_in", nonlinearity="leaky_relu"/"relu")`:
/// bound = gain * sqrt(3 / fan_in), gain = sqrt(2 / (1 + a^2)).
pub fn kaiming_uniform(shape: &[usize], a: f64, dt: DType, rng: &mut Rng) -> Tensor {
    let gain = (2.0 / (1.0 + a * a)).sqrt();
    uniform(shape, gain * (3.0 / fans(shape).0 as f64).sqrt(), dt, rng)
}

/// `xavier_uniform_(w)`: bound = sqrt(6 / (fan_in + fan_out)).
pub fn xavier_uniform(shape: &[usize], dt: DType, rng: &mut Rng) -> Tensor {
    let (fi, fo) = fans(shape);
    uniform(shape, (6.0 / (fi + fo) as f64).sqrt(), dt, rng)
}

/// PyTorch's default bias init for Conv/Linear: U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
pub fn default_bias(n: usize, fan_in: usize, dt: DType, rng: &mut Rng) -> Tensor {
    uniform(&[n], 1.0 / (fan_in as f64).sqrt(), dt, rng)
}

/// How a layer's weights start.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Init {
    /// PyTorch's layer default (kaiming_uniform a = sqrt(5), bias U(±1/sqrt(fan_in)))
    Default,
    /// smp `initialize_decoder`: kaiming_uniform fan_in relu, bias 0
    KaimingRelu,
    /// smp `initialize_head`: xavier_uniform, bias 0
    Xavier,
}

/// A weight and optional bias initialised by `init`.
pub fn weight_and_bias(
    shape: &[usize],
    bias: bool,
    init: Init,
    dt: DType,
    rng: &mut Rng,
) -> (Tensor, Option<Tensor>) {
    let fan_in = fans(shape).0;
    let w = match init {
        Init::Default => kaiming_uniform(shape, 5f64.sqrt(), dt, rng),
        Init::KaimingRelu => kaiming_uniform(shape, 0.0, dt, rng),
        Init::Xavier => xavier_uniform(shape, dt, rng),
    };
    let b = bias.then(|| match init {
        Init::Default => default_bias(shape[0], fan_in, dt, rng),
        _ => Tensor::zeros(&[shape[0]], dt),
    });
    (w, b)
}
