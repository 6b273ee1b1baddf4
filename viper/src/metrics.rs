//! The paper's metrics (docs/metrics.md). One implementation of each; the
//! caller chooses the ground truth it is scored against: the true map in
//! kPa, or the bin indices (0-8) that the released evaluator compares with
//! predicted kPa (`viper::eval` keeps both).
//!
//! Sums are dataset-level (not per-image means), as the reference's.

pub use drivers::pressure::{BIN_VALUES_KPA, CONTACT_KPA, THRESHOLDS_KPA, bin_of};

/// Weak-label contact: force magnitude above this (N).
pub const WEAK_CONTACT_N: f64 = 3.0;

/// Accumulates the pressure metrics of fully labelled images.
#[derive(Clone, Debug, Default)]
pub struct PressureMetrics {
    inter: f64,
    union: f64,
    log_inter: f64,
    log_union: f64,
    se: f64,
    ae: f64,
    pixels: u64,
    images: u64,
    contact_correct: u64,
    // per-pixel contact confusion for contact IoU
    tp: u64,
    fp: u64,
    fn_: u64,
    tn: u64,
}

impl PressureMetrics {
    /// One image: predicted bins (scored as their values in kPa) and the
    /// ground truth map it is compared with, as numbers in kPa (or the bin
    /// indices that the released evaluator puts there).
    pub fn add(&mut self, pred_bins: &[usize], gt: &[f64]) {
        assert_eq!(
            pred_bins.len(),
            gt.len(),
            "prediction and ground truth differ in size"
        );
        let (mut any_p, mut any_g) = (false, false);
        for (&b, &g) in pred_bins.iter().zip(gt) {
            let p = BIN_VALUES_KPA[b.min(8)];
            self.inter += p.min(g);
            self.union += p.max(g);
            self.log_inter += p.ln_1p().min(g.ln_1p());
            self.log_union += p.ln_1p().max(g.ln_1p());
            self.se += (p - g) * (p - g);
            self.ae += (p - g).abs();
            let (cp, cg) = (p > CONTACT_KPA, g > CONTACT_KPA);
            any_p |= cp;
            any_g |= cg;
            match (cp, cg) {
                (true, true) => self.tp += 1,
                (true, false) => self.fp += 1,
                (false, true) => self.fn_ += 1,
                (false, false) => self.tn += 1,
            }
        }
        self.pixels += pred_bins.len() as u64;
        self.images += 1;
        self.contact_correct += (any_p == any_g) as u64;
    }
    /// Σ min / Σ max over all pixels of all images (1 when both are empty).
    pub fn volumetric_iou(&self) -> f64 {
        if self.union == 0.0 {
            1.0
        } else {
            self.inter / self.union
        }
    }
    pub fn log_volumetric_iou(&self) -> f64 {
        if self.log_union == 0.0 {
            1.0
        } else {
            self.log_inter / self.log_union
        }
    }
    /// Share of images whose "any pixel above 1 kPa" agrees.
    pub fn contact_accuracy(&self) -> f64 {
        self.contact_correct as f64 / self.images.max(1) as f64
    }
    /// Mean of the IoUs of the contact and no-contact pixel classes.
    pub fn contact_iou(&self) -> f64 {
        let iou = |a: u64, b: u64, c: u64| {
            if a + b + c == 0 {
                1.0
            } else {
                a as f64 / (a + b + c) as f64
            }
        };
        0.5 * (iou(self.tp, self.fp, self.fn_) + iou(self.tn, self.fn_, self.fp))
    }
    pub fn mse(&self) -> f64 {
        self.se / self.pixels.max(1) as f64
    }
    pub fn mae(&self) -> f64 {
        self.ae / self.pixels.max(1) as f64
    }
    pub fn images(&self) -> u64 {
        self.images
    }
    /// The sums, as numbers that add over the ranks of a sharded
    /// evaluation (counts are exact in f64 up to 2^53).
    pub fn to_sums(&self) -> [f64; 13] {
        [
            self.inter,
            self.union,
            self.log_inter,
            self.log_union,
            self.se,
            self.ae,
            self.pixels as f64,
            self.images as f64,
            self.contact_correct as f64,
            self.tp as f64,
            self.fp as f64,
            self.fn_ as f64,
            self.tn as f64,
        ]
    }
    /// The metrics of [`PressureMetrics::to_sums`] (or a sum of them).
    pub fn from_sums(s: &[f64; 13]) -> PressureMetrics {
        PressureMetrics {
            inter: s[0],
            union: s[1],
            log_inter: s[2],
            log_union: s[3],
            se: s[4],
            ae: s[5],
            pixels: s[6] as u64,
            images: s[7] as u64,
            contact_correct: s[8] as u64,
            tp: s[9] as u64,
            fp: s[10] as u64,
            fn_: s[11] as u64,
            tn: s[12] as u64,
        }
    }
}

/// Accumulates the F/T metrics and the weak contact accuracy.
#[derive(Clone, Debug, Default)]
pub struct ForceMetrics {
    se: [f64; 6],
    mag_se_f: f64,
    mag_se_t: f64,
    n: u64,
    contact_correct: u64,
    /// images with a contact decision (none from an F/T-only network)
    contact_n: u64,
}

impl ForceMetrics {
    /// One image: predicted and true (offset-corrected) F/T, and whether the
    /// predicted pressure map shows contact (any pixel above 1 kPa; `None`
    /// from a network without pressure maps).
    pub fn add(&mut self, pred: &[f64; 6], gt: &[f64; 6], pred_contact: Option<bool>) {
        for i in 0..6 {
            self.se[i] += (pred[i] - gt[i]).powi(2);
        }
        let mag = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
        self.mag_se_f += (mag(&pred[..3]) - mag(&gt[..3])).powi(2);
        self.mag_se_t += (mag(&pred[3..]) - mag(&gt[3..])).powi(2);
        self.n += 1;
        if let Some(p) = pred_contact {
            let gt_contact = mag(&gt[..3]) > WEAK_CONTACT_N;
            self.contact_correct += (gt_contact == p) as u64;
            self.contact_n += 1;
        }
    }
    /// The paper's RMSE_F: pooled over images and the 3 components.
    pub fn rmse_force(&self) -> f64 {
        ((self.se[0] + self.se[1] + self.se[2]) / (3 * self.n.max(1)) as f64).sqrt()
    }
    pub fn rmse_torque(&self) -> f64 {
        ((self.se[3] + self.se[4] + self.se[5]) / (3 * self.n.max(1)) as f64).sqrt()
    }
    /// Per-component RMSE (Fx, Fy, Fz, Tx, Ty, Tz).
    pub fn rmse_components(&self) -> [f64; 6] {
        std::array::from_fn(|i| (self.se[i] / self.n.max(1) as f64).sqrt())
    }
    /// RMSE of the force and torque magnitudes.
    pub fn rmse_magnitudes(&self) -> (f64, f64) {
        let n = self.n.max(1) as f64;
        ((self.mag_se_f / n).sqrt(), (self.mag_se_t / n).sqrt())
    }
    /// Weak contact accuracy: ‖F‖ > 3 N against predicted contact (`None`
    /// when no image had a contact decision).
    pub fn weak_contact_accuracy(&self) -> Option<f64> {
        (self.contact_n > 0).then(|| self.contact_correct as f64 / self.contact_n as f64)
    }
    /// The sums, as [`PressureMetrics::to_sums`].
    pub fn to_sums(&self) -> [f64; 11] {
        let s = &self.se;
        [
            s[0],
            s[1],
            s[2],
            s[3],
            s[4],
            s[5],
            self.mag_se_f,
            self.mag_se_t,
            self.n as f64,
            self.contact_correct as f64,
            self.contact_n as f64,
        ]
    }
    pub fn from_sums(s: &[f64; 11]) -> ForceMetrics {
        ForceMetrics {
            se: [s[0], s[1], s[2], s[3], s[4], s[5]],
            mag_se_f: s[6],
            mag_se_t: s[7],
            n: s[8] as u64,
            contact_correct: s[9] as u64,
            contact_n: s[10] as u64,
        }
    }
}

/// The stand-alone evaluator's sample: `k` indices drawn with replacement
/// from `0..n` (seeded SplitMix64, so reports are reproducible).
pub fn resample_with_replacement(n: usize, k: usize, seed: u64) -> Vec<usize> {
    let mut rng = tensor::Rng::new(seed);
    (0..k).map(|_| rng.below(n as u64) as usize).collect()
}
