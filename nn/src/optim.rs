//! Optimisers with PyTorch's update rules (Adam, SGD with momentum) and
//! learning-rate schedules (StepLR, MultiStepLR); their state is a set of
//! named tensors, saved beside the model.

use std::collections::BTreeMap;

use rayon::prelude::*;
use tensor::{Float, Tensor, no_grad};

use crate::error::{Error, Result};

/// Learning rate and weight decay of one parameter group.
#[derive(Clone, Debug, PartialEq)]
pub struct Group {
    pub lr: f64,
    pub weight_decay: f64,
}

/// Adam (`torch.optim.Adam`, `amsgrad = False`, L2 weight decay added to
/// the gradient), with parameter groups as PyTorch's `param_groups`.
pub struct Adam {
    pub betas: (f64, f64),
    pub eps: f64,
    /// hyper-parameters per group; schedules set `groups[i].lr`
    pub groups: Vec<Group>,
    params: Vec<(String, Tensor)>,
    group_of: Vec<usize>,
    exp_avg: Vec<Option<Tensor>>,
    exp_avg_sq: Vec<Option<Tensor>>,
    step: u64,
}

impl Adam {
    /// One group with learning rate `lr`, no weight decay.
    pub fn new(params: Vec<(String, Tensor)>, lr: f64) -> Self {
        Adam::with_groups(vec![(
            params,
            Group {
                lr,
                weight_decay: 0.0,
            },
        )])
    }
    /// Several groups, each with its own learning rate and weight decay.
    pub fn with_groups(groups: Vec<(Vec<(String, Tensor)>, Group)>) -> Self {
        let (mut params, mut group_of, mut hyper) = (Vec::new(), Vec::new(), Vec::new());
        for (gi, (ps, h)) in groups.into_iter().enumerate() {
            group_of.extend(std::iter::repeat_n(gi, ps.len()));
            params.extend(ps);
            hyper.push(h);
        }
        let n = params.len();
        Adam {
            betas: (0.9, 0.999),
            eps: 1e-8,
            groups: hyper,
            params,
            group_of,
            exp_avg: vec![None; n],
            exp_avg_sq: vec![None; n],
            step: 0,
        }
    }
    /// Sets the learning rate of every group.
    pub fn set_lr(&mut self, lr: f64) {
        self.groups.iter_mut().for_each(|g| g.lr = lr);
    }
    pub fn steps(&self) -> u64 {
        self.step
    }
    /// One update of every parameter that has a gradient: one fused pass
    /// over parameter, gradient and both moments.
    pub fn step(&mut self) {
        self.step += 1;
        let (b1, b2) = self.betas;
        let t = self.step as i32;
        let (bc1, bc2) = (1.0 - b1.powi(t), 1.0 - b2.powi(t));
        let eps = self.eps;
        for (i, (_, p)) in self.params.iter().enumerate() {
            let Some(g) = p.grad() else { continue };
            let Group {
                lr,
                weight_decay: wd,
            } = self.groups[self.group_of[i]].clone();
            let m = self.exp_avg[i].get_or_insert_with(|| p.zeros_like());
            let v = self.exp_avg_sq[i].get_or_insert_with(|| p.zeros_like());
            tensor::with_dtype!(p.dtype(), T, {
                let gs = g.contig::<T>();
                let (b1t, b2t, wdt) = (T::from_f64(b1), T::from_f64(b2), T::from_f64(wd));
                let (one_b1, one_b2) = (T::from_f64(1.0 - b1), T::from_f64(1.0 - b2));
                let (step, sbc2, epst) = (
                    T::from_f64(lr / bc1),
                    T::from_f64(1.0 / bc2.sqrt()),
                    T::from_f64(eps),
                );
                // in place; elementwise, so the result does not depend on
                // the split; memory-bound, so both cores' bandwidth counts
                const CHUNK: usize = 1 << 14;
                p.update_data(|ps: &mut [T]| {
                    m.update_data(|ms: &mut [T]| {
                        v.update_data(|vs: &mut [T]| {
                            ps.par_chunks_mut(CHUNK)
                                .zip(ms.par_chunks_mut(CHUNK))
                                .zip(vs.par_chunks_mut(CHUNK))
                                .zip(gs.par_chunks(CHUNK))
                                .for_each(|(((ps, ms), vs), gs)| {
                                    adam_update_wide(
                                        ps,
                                        ms,
                                        vs,
                                        gs,
                                        [b1t, b2t, wdt, one_b1, one_b2, step, sbc2, epst],
                                    );
                                })
                        })
                    })
                })
            });
        }
    }
    /// The optimizer state as named tensors (`<param>.exp_avg`, `.exp_avg_sq`, `step`):
    /// a snapshot (later steps do not change it).
    pub fn state(&self) -> BTreeMap<String, Tensor> {
        let mut s = BTreeMap::new();
        s.insert(
            "step".to_string(),
            Tensor::scalar(self.step as f64, tensor::DType::F64),
        );
        for (i, (n, _)) in self.params.iter().enumerate() {
            if let (Some(m), Some(v)) = (&self.exp_avg[i], &self.exp_avg_sq[i]) {
                s.insert(format!("{n}.exp_avg"), m.detach());
                s.insert(format!("{n}.exp_avg_sq"), v.detach());
            }
        }
        s
    }
    pub fn load_state(&mut self, s: &BTreeMap<String, Tensor>) -> Result<()> {
        let step = s
            .get("step")
            .ok_or_else(|| Error::StateDict("optimizer state has no step".into()))?;
        for (i, (n, p)) in self.params.iter().enumerate() {
            let (m, v) = (
                s.get(&format!("{n}.exp_avg")),
                s.get(&format!("{n}.exp_avg_sq")),
            );
            match (m, v) {
                (Some(m), Some(v)) => {
                    if m.shape() != p.shape() || v.shape() != p.shape() {
                        return Err(Error::StateDict(format!(
                            "optimizer state of {n}: shape {:?}, parameter {:?}",
                            m.shape(),
                            p.shape()
                        )));
                    }
                    self.exp_avg[i] = Some(m.to_dtype(p.dtype()));
                    self.exp_avg_sq[i] = Some(v.to_dtype(p.dtype()));
                }
                (None, None) => {
                    self.exp_avg[i] = None;
                    self.exp_avg_sq[i] = None;
                }
                _ => {
                    return Err(Error::StateDict(format!(
                        "optimizer state of {n} is incomplete"
                    )));
                }
            }
        }
        self.step = step.item() as u64;
        Ok(())
    }
}

/// SGD with momentum (`torch.optim.SGD`, dampening 0, not Nesterov).
pub struct Sgd {
    pub lr: f64,
    pub momentum: f64,
    pub weight_decay: f64,
    params: Vec<(String, Tensor)>,
    buf: Vec<Option<Tensor>>,
}

impl Sgd {
    pub fn new(params: Vec<(String, Tensor)>, lr: f64, momentum: f64) -> Self {
        let n = params.len();
        Sgd {
            lr,
            momentum,
            weight_decay: 0.0,
            params,
            buf: vec![None; n],
        }
    }
    pub fn step(&mut self) {
        no_grad(|| {
            for (i, (_, p)) in self.params.iter().enumerate() {
                let Some(mut g) = p.grad() else { continue };
                if self.weight_decay != 0.0 {
                    g = g.add(&p.mul_scalar(self.weight_decay));
                }
                if self.momentum != 0.0 {
                    let b = match &self.buf[i] {
                        Some(b) => b.mul_scalar(self.momentum).add(&g),
                        None => g.clone(),
                    };
                    g = b.clone();
                    self.buf[i] = Some(b);
                }
                p.set_data(&p.sub(&g.mul_scalar(self.lr)));
            }
        });
    }
    pub fn state(&self) -> BTreeMap<String, Tensor> {
        let mut s = BTreeMap::new();
        for (i, (n, _)) in self.params.iter().enumerate() {
            if let Some(b) = &self.buf[i] {
                s.insert(format!("{n}.momentum_buffer"), b.clone());
            }
        }
        s
    }
    pub fn load_state(&mut self, s: &BTreeMap<String, Tensor>) -> Result<()> {
        for (i, (n, p)) in self.params.iter().enumerate() {
            self.buf[i] = match s.get(&format!("{n}.momentum_buffer")) {
                Some(b) if b.shape() == p.shape() => Some(b.to_dtype(p.dtype())),
                Some(b) => {
                    return Err(Error::StateDict(format!(
                        "momentum of {n}: shape {:?}, parameter {:?}",
                        b.shape(),
                        p.shape()
                    )));
                }
                None => None,
            };
        }
        Ok(())
    }
}

/// Learning rate after `epoch` epochs: multiplied by `gamma` at every
/// milestone passed (`MultiStepLR`); `StepLR(step, gamma)` is the milestones
/// step, 2*step, ...
#[derive(Clone, Debug, PartialEq)]
pub struct MultiStepLr {
    pub base_lr: f64,
    pub milestones: Vec<usize>,
    pub gamma: f64,
}

impl MultiStepLr {
    pub fn lr_at(&self, epoch: usize) -> f64 {
        let passed = self.milestones.iter().filter(|&&m| epoch >= m).count();
        self.base_lr * self.gamma.powi(passed as i32)
    }
}

/// `StepLR(step_size, gamma)`.
#[derive(Clone, Debug, PartialEq)]
pub struct StepLr {
    pub base_lr: f64,
    pub step_size: usize,
    pub gamma: f64,
}

impl StepLr {
    pub fn lr_at(&self, epoch: usize) -> f64 {
        self.base_lr * self.gamma.powi((epoch / self.step_size.max(1)) as i32)
    }
}

/// One Adam update of a chunk, PyTorch's order of operations:
/// `g += wd p; m = b1 m + (1-b1) g; v = b2 v + (1-b2) g^2;
/// p -= lr / bc1 * m / (sqrt(v) / sqrt(bc2) + eps)`.
/// `k` = [b1, b2, wd, 1-b1, 1-b2, lr/bc1, 1/sqrt(bc2), eps].
#[inline(always)]
fn adam_update<T: tensor::Float>(ps: &mut [T], ms: &mut [T], vs: &mut [T], gs: &[T], k: [T; 8]) {
    let [b1, b2, wd, one_b1, one_b2, step, sbc2, eps] = k;
    for (((p, m), v), &g) in ps.iter_mut().zip(ms.iter_mut()).zip(vs.iter_mut()).zip(gs) {
        let gk = g + wd * *p;
        let mk = b1 * *m + one_b1 * gk;
        let vk = b2 * *v + one_b2 * gk * gk;
        *p -= step * mk / (vk.sqrt() * sbc2 + eps);
        *m = mk;
        *v = vk;
    }
}

// 16 lanes of sqrt and divide where the baseline build has 4
tensor::widened!(adam_update_wide = adam_update, (ps: &mut [T], ms: &mut [T], vs: &mut [T], gs: &[T], k: [T; 8]));
