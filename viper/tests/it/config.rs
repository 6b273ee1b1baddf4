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
fn precision_parses_and_defaults_to_float32() {
    use viper::config::Precision;
    assert_eq!(Config::default().precision, Precision::F32);
    let c = Config::from_toml("precision = \"bf16\"").unwrap();
    assert_eq!(c.precision, Precision::Bf16);
    let e = format!(
        "{:#}",
        Config::from_toml("precision = \"fp16\"").unwrap_err()
    );
    assert!(e.contains("precision") || e.contains("fp16"), "{e}");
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

fn shipped(name: &str) -> Config {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("configs")
        .join(name);
    Config::from_file(&p).unwrap()
}

#[test]
fn the_shipped_configs_are_the_papers_runs() {
    use viper::config::NetworkKind;
    assert_eq!(shipped("viper_final_model.toml"), Config::default());
    let vpec = shipped("vpec_baseline.toml");
    assert_eq!(vpec.network, NetworkKind::Viper);
    assert!(!vpec.soft_cross_entropy);
    assert_eq!((vpec.batch_size, vpec.num_epochs), (8, 60));
    assert_eq!((vpec.lr_milestones.clone(), vpec.lr_gamma), (vec![10], 0.1));
    assert!(!vpec.uses_weak_data());
    let w = vpec.loss_weights();
    assert_eq!(
        (w.pressure, w.domain, w.weak_source, w.weak_target),
        (1.0, 0.0, 0.0, 0.0)
    );
    assert!(!w.soft_targets);
    assert_eq!((vpec.jitter.saturation, vpec.jitter.hue), (0.5, 0.0));
    let vfts = shipped("vfts_baseline.toml");
    assert_eq!(vfts.network, NetworkKind::Vfts);
    assert_eq!(vfts.image_size, nn::resnet::VFTS_INPUT);
    assert_eq!((vfts.learning_rate_initial, vfts.num_epochs), (1e-4, 20));
    assert!(vfts.lr_milestones.is_empty());
    let w = vfts.loss_weights();
    assert_eq!(
        (w.pressure, w.domain, w.weak_source, w.weak_target),
        (0.0, 0.0, 1.0, 1.0)
    );
    assert!((w.torque_ratio - 5.600968717041305).abs() < 1e-15);
}

#[test]
fn the_standard_cross_entropy_refuses_class_weights() {
    let e = Config::from_toml(
        "soft_cross_entropy = false\nforce_classification_nonzero_weight = 2.0\n",
    )
    .unwrap_err();
    assert!(
        format!("{e:#}").contains("needs soft_cross_entropy = true"),
        "{e:#}"
    );
    let e = Config::from_toml("network = \"resnet\"\n").unwrap_err();
    assert!(format!("{e:#}").contains("network"), "{e:#}");
}
