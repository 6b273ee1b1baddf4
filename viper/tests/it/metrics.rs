//! The metrics on small hand-computed cases, against kPa and against the
//! released evaluator's bin-index ground truth.

use viper::metrics::*;

#[test]
fn volumetric_iou_both_ways() {
    // predicted bins 0, 2, 4 -> 0, 1.5, 6 kPa; truth 0, 1.0, 8.0 kPa (bins 0, 2, 5)
    let (pred, gt) = ([0usize, 2, 4], [0.0, 1.0, 8.0]);
    let mut c = PressureMetrics::default();
    c.add(&pred, &gt);
    assert!(
        (c.volumetric_iou() - 7.0 / 9.5).abs() < 1e-12,
        "{}",
        c.volumetric_iou()
    );
    let mut p = PressureMetrics::default();
    let gt_bins = gt.map(|g| bin_of(g) as f64);
    p.add(&pred, &gt_bins);
    // the evaluator sees truth 0, 2, 5: min 0 + 1.5 + 5, max 0 + 2 + 6
    assert!(
        (p.volumetric_iou() - 6.5 / 8.0).abs() < 1e-12,
        "{}",
        p.volumetric_iou()
    );
    // MSE / MAE over the 3 pixels
    assert!((c.mse() - (0.25 + 4.0) / 3.0).abs() < 1e-12);
    assert!((c.mae() - (0.5 + 2.0) / 3.0).abs() < 1e-12);
}

#[test]
fn a_perfect_classifier_scores_below_one_against_bin_indices() {
    // docs/metrics.md: per pixel of true bin c, min(c, v_c) / max(c, v_c)
    let want = [
        0.75,
        0.75,
        1.0,
        2.0 / 3.0,
        5.0 / 12.0,
        0.25,
        7.0 / 48.0,
        0.10,
    ];
    for c in 1..=8 {
        let gt_kpa = THRESHOLDS_KPA[c] + 1e-9;
        let mut m = PressureMetrics::default();
        m.add(&[c], &[bin_of(gt_kpa) as f64]);
        assert!(
            (m.volumetric_iou() - want[c - 1]).abs() < 1e-3,
            "bin {c}: {}",
            m.volumetric_iou()
        );
        let mut ok = PressureMetrics::default();
        ok.add(&[c], &[BIN_VALUES_KPA[c]]);
        assert_eq!(ok.volumetric_iou(), 1.0);
    }
}

#[test]
fn dataset_level_sums_and_contact() {
    let mut m = PressureMetrics::default();
    // image 1: contact in both; image 2: predicted contact, none true; image 3: both empty
    m.add(&[3, 0], &[3.0, 0.0]);
    m.add(&[2, 0], &[0.0, 0.0]);
    m.add(&[0, 0], &[0.0, 0.0]);
    // Σ min = 3 + 0, Σ max = 3 + 1.5: not a mean of per-image IoUs
    assert!((m.volumetric_iou() - 3.0 / 4.5).abs() < 1e-12);
    assert!((m.contact_accuracy() - 2.0 / 3.0).abs() < 1e-12);
    // pixels: TP 1, FP 1, FN 0, TN 4 -> (1/2 + 4/5) / 2
    assert!((m.contact_iou() - 0.65).abs() < 1e-12);
    assert_eq!(m.images(), 3);
    // a bin exactly at the 1 kPa threshold is bin 2; contact needs > 1 kPa
    assert_eq!(bin_of(1.0), 2);
    assert_eq!(bin_of(0.999), 1);
}

#[test]
fn force_metrics() {
    let mut f = ForceMetrics::default();
    f.add(
        &[1.0, 0.0, 4.0, 0.1, 0.0, 0.0],
        &[0.0, 0.0, 4.0, 0.0, 0.0, 0.0],
        Some(true),
    );
    f.add(
        &[0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        &[0.0, 2.0, 0.0, 0.0, 0.0, 0.2],
        Some(false),
    );
    // pooled over 2 images x 3 components
    assert!((f.rmse_force() - ((1.0 + 4.0) / 6.0f64).sqrt()).abs() < 1e-12);
    assert!((f.rmse_torque() - ((0.01 + 0.04) / 6.0f64).sqrt()).abs() < 1e-12);
    let c = f.rmse_components();
    assert!((c[0] - (0.5f64).sqrt()).abs() < 1e-12 && (c[1] - 2.0f64.sqrt()).abs() < 1e-12);
    // magnitudes: |(1,0,4)| - 4 and 0 - 2
    let (mf, _) = f.rmse_magnitudes();
    assert!((mf - (((17f64.sqrt() - 4.0).powi(2) + 4.0) / 2.0).sqrt()).abs() < 1e-12);
    // weak contact: image 1 (4 N > 3 N, predicted contact) right; image 2 (2 N, none) right
    assert_eq!(f.weak_contact_accuracy(), Some(1.0));
    // an F/T-only network has no contact decision: no accuracy, same RMSE
    let mut g = ForceMetrics::default();
    g.add(&[1.0; 6], &[0.0; 6], None);
    assert_eq!(g.weak_contact_accuracy(), None);
    assert_eq!(g.rmse_force(), 1.0);
    let s = resample_with_replacement(10, 1000, 3);
    assert_eq!(s.len(), 1000);
    assert!(s.iter().all(|&i| i < 10));
    assert_eq!(s, resample_with_replacement(10, 1000, 3));
}
