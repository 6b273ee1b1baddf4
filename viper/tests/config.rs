//! The config's defaults are the reference's final config; the ablations
//! switch off the terms the paper's Table II says.

use viper::config::{Ablation, Config};

#[test]
fn defaults_mirror_the_final_config() {
    let c = Config::default();
    assert_eq!(
        (c.batch_size, c.num_epochs, c.train_iters_per_epoch),
        (14, 30, 10000)
    );
    assert_eq!(
        (c.learning_rate_initial, c.lr_milestones.clone(), c.lr_gamma),
        (1e-3, vec![15], 0.1)
    );
    assert_eq!(c.image_size, 448);
    assert_eq!(c.transform, vec!["jitter".to_string()]);
    assert_eq!(
        (
            c.jitter.brightness,
            c.jitter.contrast,
            c.jitter.saturation,
            c.jitter.hue
        ),
        (0.5, 0.5, 0.5, 0.5)
    );
    let w = c.loss_weights();
    assert_eq!(
        (w.pressure, w.domain, w.weak_source, w.weak_target),
        (1.0, 0.001, 0.005, 0.005)
    );
    assert_eq!((w.torque_ratio, w.omega), (5.6, 1.0));
    assert!(w.class_weights.is_none());
    // a written config reads back the same
    let back: Config = toml::from_str(&c.to_toml()).unwrap();
    assert_eq!(back, c);
}

#[test]
fn ablations_drop_their_terms() {
    let with = |a| Config {
        ablation: a,
        ..Config::default()
    };
    let w = with(Ablation::DomainOnly).loss_weights();
    assert_eq!((w.domain, w.weak_source, w.weak_target), (0.001, 0.0, 0.0));
    let w = with(Ablation::FtOnly).loss_weights();
    assert_eq!(
        (w.domain, w.weak_source, w.weak_target),
        (0.0, 0.005, 0.005)
    );
    let w = with(Ablation::Neither).loss_weights();
    assert_eq!((w.domain, w.weak_source, w.weak_target), (0.0, 0.0, 0.0));
    assert!(!with(Ablation::Neither).uses_weak_data());
    assert!(with(Ablation::FtOnly).uses_weak_data());
    let c: Config =
        toml::from_str("ablation = \"ft_only\"\nforce_classification_nonzero_weight = 2.0")
            .unwrap();
    let w = c.loss_weights();
    assert_eq!(
        w.class_weights.unwrap(),
        vec![1.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0]
    );
    assert!(
        toml::from_str::<Config>("lambda_domian = 1.0").is_err(),
        "unknown keys are refused"
    );
}

#[test]
fn pad_pose_parses_and_redetection_needs_opencv() {
    let c: Config = toml::from_str("pad_pose = \"saved\"").unwrap();
    assert_eq!(c.pad_pose, viper::config::PadPose::Saved);
    let c: Config = toml::from_str("pad_pose = \"redetect\"").unwrap();
    let r = c.validate();
    if cfg!(feature = "opencv") {
        r.unwrap();
    } else {
        let e = format!("{:#}", r.unwrap_err());
        assert!(e.contains("pad_pose") && e.contains("opencv"), "{e}");
    }
    assert!(toml::from_str::<Config>("pad_pose = \"guess\"").is_err());
}

#[test]
fn accumulation_and_rank_timeout_are_checked() {
    let c = Config::from_toml("accumulate = 7\nrank_timeout_s = 30\n").unwrap();
    assert_eq!((c.accumulate, c.rank_timeout_s), (7, 30.0));
    assert_eq!(
        Config::default().accumulate,
        1,
        "one pass per step by default"
    );
    for (text, says) in [
        ("accumulate = 0", "accumulate = 0: expected at least 1"),
        (
            "batch_size = 4\naccumulate = 3",
            "each piece needs at least 2 samples (BatchNorm needs a batch); use batch_size >= 6",
        ),
        (
            "rank_timeout_s = 0",
            "rank_timeout_s = 0: expected a positive number",
        ),
        (
            "rank_timeout_s = nan",
            "rank_timeout_s = NaN: expected a positive number",
        ),
    ] {
        let e = format!("{:#}", Config::from_toml(text).unwrap_err());
        assert!(e.contains(says), "{text}: {e}");
    }
}
