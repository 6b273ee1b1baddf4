//! Every `viper` subcommand end to end on small synthetic data: synth,
//! train (and a killed run resumed to the same weights), eval with its
//! report, infer on a folder and on a stream, import, quickstart; and the
//! bad inputs each must refuse clearly.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_viper")
}

fn viper(args: &[&str]) -> Output {
    Command::new(bin()).args(args).output().expect("runs")
}

fn ok(o: &Output) -> String {
    assert!(
        o.status.success(),
        "failed: {}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).to_string()
}

fn fails(o: &Output) -> String {
    assert!(!o.status.success(), "should have failed");
    let e = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(!e.contains("panicked"), "a panic, not an error: {e}");
    e
}

fn tmp(name: &str) -> PathBuf {
    let d = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("viper-cmd");
    std::fs::create_dir_all(&d).unwrap();
    let p = d.join(name);
    let _ = std::fs::remove_dir_all(&p);
    p
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// `viper synth` once for the file's tests.
fn data() -> &'static Path {
    static D: OnceLock<PathBuf> = OnceLock::new();
    D.get_or_init(|| {
        let d = tmp("data");
        let out = ok(&viper(&[
            "synth",
            "--out",
            s(&d),
            "--width",
            "64",
            "--height",
            "48",
            "--frames",
            "8",
            "--recordings",
            "2,2,1,1",
            "--seed",
            "3",
        ]));
        assert!(
            out.contains("train/solid: 2 recordings, 16 frames"),
            "{out}"
        );
        d
    })
}

fn config(dir: &Path, extra: &str) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let p = dir.join("cfg.toml");
    std::fs::write(
        &p,
        format!(
            "data_root = \"{}\"\ntrain_folder = [\"train/solid\"]\nimage_size = 32\nbatch_size = 2\n\
             num_epochs = 2\ntrain_iters_per_epoch = 4\nlr_milestones = [1]\nval_samples = 4\n{extra}",
            s(data())
        ),
    )
    .unwrap();
    p
}

/// A trained run shared by the eval / infer tests.
fn trained() -> &'static Path {
    static R: OnceLock<PathBuf> = OnceLock::new();
    // each checkpoint holds the Adam moments too (~460 MB): keep one
    R.get_or_init(|| train_small("trained", "keep_checkpoints = 1\n"))
}

#[test]
fn train_writes_checkpoints_logs_and_curves() {
    let r = trained();
    for f in [
        "config.toml",
        "train_log.csv",
        "val_log.csv",
        "training_curves.png",
        "model.safetensors",
        "checkpoints/epoch_001.safetensors",
    ] {
        assert!(r.join(f).is_file(), "{f} missing");
    }
    assert!(
        !r.join("checkpoints/epoch_000.safetensors").exists(),
        "keep_checkpoints = 1 keeps only the newest"
    );
    let log = std::fs::read_to_string(r.join("train_log.csv")).unwrap();
    // 2 epochs x 4 samples / batch 2, plus the header
    assert_eq!(log.lines().count(), 5, "{log}");
    let lrs: Vec<&str> = log
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(3).unwrap())
        .collect();
    assert_eq!(
        lrs,
        ["1e-3", "1e-3", "1e-4", "1e-4"],
        "MultiStepLR at epoch 1"
    );
    let val = std::fs::read_to_string(r.join("val_log.csv")).unwrap();
    assert_eq!(val.lines().count(), 5, "2 epochs x 2 sets: {val}");
    // validation logs the metrics both ways: kPa vs kPa and as released
    let head: Vec<&str> = val.lines().next().unwrap().split(',').collect();
    for col in [
        "vol_iou",
        "contact_acc",
        "vol_iou_released",
        "contact_acc_released",
    ] {
        let k = head.iter().position(|h| *h == col).expect(col);
        for row in val.lines().skip(1) {
            let v: f64 = row.split(',').nth(k).unwrap().parse().expect(row);
            assert!((0.0..=1.0).contains(&v), "{col} in {row}");
        }
    }
    assert!(image::open(r.join("training_curves.png")).unwrap().width() > 500);
    // a second run into the same folder must not overwrite it silently
    let cfg = config(&tmp("again-cfg"), "");
    let e = fails(&viper(&[
        "train",
        "--config",
        s(&cfg),
        "--out",
        s(r),
        "--quiet",
    ]));
    assert!(e.contains("--resume"), "{e}");
}

fn weights_of(path: &Path) -> Vec<(String, Vec<f32>)> {
    let f = nn::safetensors_io::read(path).unwrap();
    f.tensors
        .into_iter()
        .map(|(k, t)| (k, t.to_vec_f64().iter().map(|&v| v as f32).collect()))
        .collect()
}

#[test]
fn a_killed_run_resumes_to_the_same_weights() {
    let extra = "validate = false\nkeep_checkpoints = 1\n";
    let whole = tmp("whole");
    let cfg = config(&tmp("whole-cfg"), extra);
    ok(&viper(&[
        "train",
        "--config",
        s(&cfg),
        "--out",
        s(&whole),
        "--quiet",
    ]));

    let cut = tmp("cut");
    let cfg2 = config(&tmp("cut-cfg"), extra);
    let mut child = Command::new(bin())
        .args(["train", "--config", s(&cfg2), "--out", s(&cut), "--quiet"])
        .spawn()
        .unwrap();
    let first = cut.join("checkpoints/epoch_000.safetensors");
    let t0 = Instant::now();
    while !first.exists() {
        assert!(t0.elapsed() < Duration::from_secs(300), "no checkpoint");
        if child.try_wait().unwrap().is_some() {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let _ = child.kill(); // SIGKILL: no chance to clean up
    child.wait().unwrap();
    assert!(
        !cut.join("model.safetensors").exists(),
        "the run finished before it could be killed"
    );
    // the folder is readable as it was left: the last checkpoint is whole
    ok(&viper(&["train", "--out", s(&cut), "--resume", "--quiet"]));
    let a = weights_of(&whole.join("model.safetensors"));
    let b = weights_of(&cut.join("model.safetensors"));
    assert_eq!(a.len(), b.len());
    for ((ka, va), (kb, vb)) in a.iter().zip(&b) {
        assert_eq!(ka, kb);
        assert_eq!(va, vb, "{ka} differs after resuming");
    }
    let la = std::fs::read_to_string(whole.join("train_log.csv")).unwrap();
    let lb = std::fs::read_to_string(cut.join("train_log.csv")).unwrap();
    let losses = |t: &str| -> Vec<String> {
        t.lines()
            .map(|l| l.split(',').take(6).collect::<Vec<_>>().join(","))
            .collect()
    };
    assert_eq!(losses(&la), losses(&lb), "the logs agree too");
    resume_skips_a_torn_checkpoint(&cut);
    // ~1 GB of checkpoints each: not left behind on success
    let _ = std::fs::remove_dir_all(&whole);
    let _ = std::fs::remove_dir_all(&cut);
}

/// A newer checkpoint torn (cut in half): `--resume` says so and goes on
/// from the older one; with none intact it stops, says what to do, and
/// leaves the run's config as it was.
fn resume_skips_a_torn_checkpoint(run: &Path) {
    let dir = run.join("checkpoints");
    let intact = dir.join("epoch_001.safetensors");
    let bytes = std::fs::read(&intact).unwrap();
    let torn = dir.join("epoch_002.safetensors");
    std::fs::write(&torn, &bytes[..bytes.len() / 2]).unwrap();
    let o = viper(&["train", "--out", s(run), "--resume", "--quiet"]);
    ok(&o);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("epoch_002.safetensors: cannot resume from it") && e.contains("older"),
        "{e}"
    );
    std::fs::write(&intact, &bytes[..bytes.len() / 3]).unwrap();
    let config = std::fs::read(run.join("config.toml")).unwrap();
    let e = fails(&viper(&["train", "--out", s(run), "--resume", "--quiet"]));
    assert!(e.contains("no intact checkpoint"), "{e}");
    assert_eq!(std::fs::read(run.join("config.toml")).unwrap(), config);
}

#[test]
fn eval_writes_a_report_with_pictures() {
    let r = trained();
    let out = tmp("eval");
    ok(&viper(&[
        "eval",
        "--weights",
        s(&r.join("model.safetensors")),
        "--data",
        s(data()),
        "--out",
        s(&out),
        "--examples",
        "3",
        "--quiet",
    ]));
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    for want in [
        "## test",
        "## weak_test",
        "volumetric IoU",
        "zero guesser",
        "RMSE force",
        "released evaluator",
    ] {
        assert!(md.contains(want), "report lacks {want}:\n{md}");
    }
    let pics: Vec<_> = std::fs::read_dir(out.join("report_images"))
        .unwrap()
        .collect();
    assert_eq!(pics.len(), 6, "3 examples x 2 sets");
    for p in pics {
        let img = image::open(p.unwrap().path()).unwrap();
        assert!(img.width() >= 700 && img.height() >= 500);
    }
    // the first lab example is the frame with the most true pressure, found
    // here from the labels themselves
    let ds = viper::data::Dataset::open(
        "test",
        &[data().join("final_test_DONT_TOUCH")],
        &data().join("calibration_data.npz"),
        viper::data::Stage::Test,
        32,
        None,
    )
    .unwrap();
    let load = |i: usize| -> f64 { ds.load(i, 0).unwrap().kpa.iter().map(|&v| v as f64).sum() };
    let most = (0..ds.len())
        .max_by(|&a, &b| load(a).total_cmp(&load(b)))
        .unwrap();
    assert!(load(most) > 0.0, "the lab test set has contact");
    let cam = ds.load(most, 0).unwrap().cam;
    let file = cam.file_name().unwrap().to_str().unwrap();
    let first = md
        .lines()
        .find(|l| l.starts_with("![") && l.contains("report_images/test_"))
        .unwrap();
    assert!(
        first.contains(&format!("{file} (largest true load)")),
        "{first} should show {file}"
    );
    for why in ["(worst error)", "(evenly spaced)"] {
        assert!(md.contains(why), "no example {why}:\n{md}");
    }
    // the released evaluator's sample
    let out2 = tmp("eval-paper");
    ok(&viper(&[
        "eval",
        "--weights",
        s(&r.join("model.safetensors")),
        "--data",
        s(data()),
        "--out",
        s(&out2),
        "--examples",
        "0",
        "--paper-compatible",
        "--quiet",
    ]));
    let md = std::fs::read_to_string(out2.join("report.md")).unwrap();
    assert!(
        md.contains("1000 images per set drawn with replacement"),
        "{md}"
    );
    assert!(md.contains("## test (1000 images"), "{md}");
}

#[test]
fn infer_on_a_folder_and_on_a_stream() {
    let r = trained();
    let rec = data().join("final_weak_test_DONT_TOUCH");
    let out = tmp("infer");
    let o = viper(&[
        "infer",
        "--weights",
        s(&r.join("checkpoints/epoch_001.safetensors")),
        "--input",
        s(&rec),
        "--out",
        s(&out),
        "--calibration",
        s(&data().join("calibration_data.npz")),
        "--batch",
        "3",
        "--quiet",
    ]);
    ok(&o);
    let no_calibration = "warning: no --calibration, so frames reach the network distorted";
    assert!(!String::from_utf8_lossy(&o.stderr).contains(no_calibration));
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(out.join("predictions.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 8, "one line per frame of the recording");
    for l in &lines {
        assert_eq!(l["ft"].as_array().unwrap().len(), 6);
        assert!(out.join(l["overlay"].as_str().unwrap()).is_file());
    }
    // streaming: paths on stdin, and the trained size taken from the weights
    let out2 = tmp("infer-stream");
    let mut child = Command::new(bin())
        .args([
            "infer",
            "--weights",
            s(&r.join("model.safetensors")),
            "--input",
            "-",
            "--out",
            s(&out2),
            "--quiet",
        ])
        .stdin(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    {
        use std::io::Write;
        let mut stdin = child.stdin.take().unwrap();
        for l in lines.iter().take(2) {
            writeln!(stdin, "{}", l["image"].as_str().unwrap()).unwrap();
        }
    }
    assert!(child.wait().unwrap().success());
    let n = std::fs::read_to_string(out2.join("predictions.jsonl"))
        .unwrap()
        .lines()
        .count();
    assert_eq!(n, 2);
    let img = image::open(
        out2.join("overlays").join(
            std::fs::read_dir(out2.join("overlays"))
                .unwrap()
                .next()
                .unwrap()
                .unwrap()
                .file_name(),
        ),
    )
    .unwrap();
    assert_eq!(img.width(), 32, "the size recorded at training");
    // live: frames from a camera, the newest overlay kept in overlays/live.png
    let out3 = tmp("infer-live");
    let o = viper(&[
        "infer",
        "--weights",
        s(&r.join("model.safetensors")),
        "--input",
        "camera:synthetic",
        "--frames",
        "3",
        "--out",
        s(&out3),
        "--quiet",
    ]);
    ok(&o);
    // without a calibration it runs, and says what that costs, even when quiet
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains(no_calibration), "{e}");
    let live: Vec<serde_json::Value> = std::fs::read_to_string(out3.join("predictions.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(live.len(), 3);
    assert_eq!(live[2]["image"], "camera:synthetic#2");
    assert_eq!(live[2]["overlay"], "overlays/live.png");
    assert!(out3.join("overlays/live.png").is_file());
    let e = viper(&[
        "infer",
        "--weights",
        s(&r.join("model.safetensors")),
        "--input",
        "camera:/nowhere",
        "--out",
        s(&out3),
    ]);
    assert!(!e.status.success());
    assert!(String::from_utf8_lossy(&e.stderr).contains("camera:/nowhere"));
}

#[test]
fn import_converts_and_refuses_what_does_not_fit() {
    // a .pth that is not a ViPER network: refused with the file named
    let small = Path::new(env!("CARGO_MANIFEST_DIR")).join("../nn/tests/data/sd.pth");
    let out = tmp("import").with_extension("safetensors");
    let e = fails(&viper(&["import", "--pth", s(&small), "--output", s(&out)]));
    assert!(e.contains("sd.pth") && e.contains("do not fit"), "{e}");
    assert!(!out.exists());
    // a whole ViPER state dict converts to safetensors under the authors' names
    let r = trained();
    let out2 = tmp("import2").with_extension("safetensors");
    ok(&viper(&[
        "import",
        "--pth",
        s(&r.join("checkpoints/epoch_001.safetensors")),
        "--output",
        s(&out2),
    ]));
    let f = nn::safetensors_io::read(&out2).unwrap();
    assert_eq!(f.tensors.len(), 445);
    assert!(
        f.tensors
            .contains_key("bottleneck_logits_model.mlp.0.weight")
    );
}

#[test]
fn bad_inputs_fail_clearly() {
    let d = data();
    // missing data folder
    let e = fails(&viper(&[
        "train",
        "--data",
        "/nonexistent/viper",
        "--out",
        s(&tmp("x1")),
        "--quiet",
    ]));
    assert!(e.contains("/nonexistent/viper"), "{e}");
    // bad config value and unknown key
    let cfg = config(&tmp("badcfg"), "image_size = 33\n");
    let e = fails(&viper(&[
        "train",
        "--config",
        s(&cfg),
        "--out",
        s(&tmp("x2")),
        "--quiet",
    ]));
    assert!(
        e.contains("image_size = 33") && e.contains("cfg.toml"),
        "{e}"
    );
    let cfg = config(&tmp("badcfg2"), "learning_rate = 0.1\n");
    let e = fails(&viper(&[
        "train",
        "--config",
        s(&cfg),
        "--out",
        s(&tmp("x3")),
        "--quiet",
    ]));
    assert!(e.contains("learning_rate"), "{e}");
    // truncated checkpoint
    let r = trained();
    let bytes = std::fs::read(r.join("model.safetensors")).unwrap();
    let cut = tmp("cut-weights").with_extension("safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = fails(&viper(&[
        "eval",
        "--weights",
        s(&cut),
        "--data",
        s(d),
        "--out",
        s(&tmp("x4")),
        "--quiet",
    ]));
    assert!(e.contains("cut-weights"), "{e}");
    let e = fails(&viper(&[
        "infer",
        "--weights",
        s(&cut),
        "--input",
        s(d),
        "--out",
        s(&tmp("x5")),
        "--quiet",
    ]));
    assert!(e.contains("cut-weights"), "{e}");
    // a corrupt JPEG in an eval set: named, or skipped and counted with --skip-bad
    let broken = tmp("broken");
    copy_dir(
        &d.join("final_test_DONT_TOUCH"),
        &broken.join("final_test_DONT_TOUCH"),
    );
    std::fs::copy(
        d.join("calibration_data.npz"),
        broken.join("calibration_data.npz"),
    )
    .unwrap();
    let cams = viper::infer::collect_images(&broken).unwrap();
    std::fs::write(&cams[3], b"\xff\xd8 broken").unwrap();
    let w = r.join("model.safetensors");
    let e = fails(&viper(&[
        "eval",
        "--weights",
        s(&w),
        "--data",
        s(&broken),
        "--out",
        s(&tmp("x6")),
        "--quiet",
    ]));
    assert!(e.contains(&cams[3].display().to_string()), "{e}");
    let out = tmp("x7");
    ok(&viper(&[
        "eval",
        "--weights",
        s(&w),
        "--data",
        s(&broken),
        "--out",
        s(&out),
        "--skip-bad",
        "--quiet",
    ]));
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(
        md.contains("1 samples could not be read and were skipped"),
        "{md}"
    );
    assert!(md.contains("## test (7 images"), "{md}");
    // infer on a missing input
    let e = fails(&viper(&[
        "infer",
        "--weights",
        s(&w),
        "--input",
        "/nonexistent.jpg",
        "--out",
        s(&tmp("x8")),
    ]));
    assert!(e.contains("/nonexistent.jpg"), "{e}");
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let p = e.path();
        if p.is_dir() {
            copy_dir(&p, &to.join(e.file_name()));
        } else {
            std::fs::copy(&p, to.join(e.file_name())).unwrap();
        }
    }
}

#[test]
fn quickstart_runs_end_to_end_small() {
    let out = tmp("quick");
    let o = ok(&viper(&[
        "quickstart",
        "--out",
        s(&out),
        "--size",
        "32",
        "--epochs",
        "1",
        "--samples-per-epoch",
        "4",
        "--batch",
        "2",
        "--frames",
        "6",
        "--recordings",
        "1,1,1,1",
        "--quiet",
    ]));
    assert!(o.contains("zero guesser"), "{o}");
    let md = std::fs::read_to_string(out.join("run/report.md")).unwrap();
    // the quickstart keeps only its newest checkpoint
    let cks: Vec<_> = std::fs::read_dir(out.join("run/checkpoints"))
        .unwrap()
        .collect();
    assert_eq!(cks.len(), 1);
    assert!(
        md.contains("## wild_test") && md.contains("training_curves.png"),
        "{md}"
    );
    let _ = std::fs::remove_dir_all(&out);
}

/// A run that starts from an ImageNet encoder (a file in the exact format
/// of Cadene's weights, from the shared fixtures) says so and trains from
/// it; a run started from that run (`--init-from`) starts from its
/// weights; a file of another network is refused before training.
#[test]
fn runs_start_from_imagenet_weights_or_another_run() {
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/fixtures/imagenet-like/se_resnext50_32x4d_imagenet_like.pth");
    // a step too small to move the weights: what the run starts from shows
    let extra = "validate = false\nkeep_checkpoints = 1\nlearning_rate_initial = 1e-12\n";
    let a = tmp("imagenet");
    let cfg = config(&tmp("imagenet-cfg"), extra);
    let o = viper(&[
        "train",
        "--config",
        s(&cfg),
        "--out",
        s(&a),
        "--quiet",
        "--encoder-weights",
        s(&fixture),
    ]);
    ok(&o);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("encoder_weights: 329 encoder tensors from")
            && e.contains("dropped last_linear.bias, last_linear.weight"),
        "{e}"
    );
    let map =
        |v: Vec<(String, Vec<f32>)>| v.into_iter().collect::<std::collections::BTreeMap<_, _>>();
    let wa = map(weights_of(&a.join("model.safetensors")));
    // layer0.conv1.weight's sum in the fixture's table
    let sum: f64 = wa["encoder.layer0.conv1.weight"]
        .iter()
        .map(|&v| v as f64)
        .sum();
    assert!((sum - (-3.199999905e-03)).abs() < 1e-5, "{sum}");
    let b = tmp("finetune");
    let o = viper(&[
        "train",
        "--config",
        s(&cfg),
        "--out",
        s(&b),
        "--quiet",
        "--init-from",
        s(&a),
    ]);
    ok(&o);
    assert!(String::from_utf8_lossy(&o.stderr).contains("init_from: the network starts from"));
    let wb = map(weights_of(&b.join("model.safetensors")));
    let close = |k: &str| {
        wa[k]
            .iter()
            .zip(&wb[k])
            .all(|(x, y)| (x - y).abs() <= 1e-6 * x.abs().max(1.0))
    };
    assert!(close("encoder.layer0.conv1.weight") && close("segmentation_head.0.weight"));
    let small = Path::new(env!("CARGO_MANIFEST_DIR")).join("../nn/tests/data/sd.pth");
    let e = fails(&viper(&[
        "train",
        "--config",
        s(&cfg),
        "--out",
        s(&tmp("wrong")),
        "--quiet",
        "--encoder-weights",
        s(&small),
    ]));
    assert!(
        e.contains("sd.pth") && e.contains("not an SE-ResNeXt-50"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&a);
    let _ = std::fs::remove_dir_all(&b);
}

/// `viper export` round-trips against the dataset reader bit for bit, and
/// the metrics of `viper eval` recomputed from the exported `.npy` files
/// alone (volumetric IoU, contact accuracy, F/T RMSE, written out here
/// from their definitions) agree with what the report prints.
#[test]
fn export_round_trips_and_its_files_give_evals_metrics() {
    use drivers::npy::parse_npy;
    use viper::metrics::{BIN_VALUES_KPA, CONTACT_KPA};
    let run = trained();
    let out = tmp("export");
    let weights = run.join("model.safetensors");
    ok(&viper(&[
        "export",
        "--data",
        s(data()),
        "--out",
        s(&out),
        "--size",
        "32",
        "--weights",
        s(&weights),
        "--quiet",
    ]));
    let index: Vec<viper::export::IndexEntry> = std::fs::read_to_string(out.join("index.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let read = |e: &viper::export::IndexEntry, kind: &str| {
        parse_npy(&std::fs::read(out.join(&e.files[kind])).unwrap()).unwrap()
    };
    // the round trip, for the test split
    let cal = data().join("calibration_data.npz");
    let folders = vec![data().join("final_test_DONT_TOUCH")];
    let ds = viper::data::Dataset::open("test", &folders, &cal, viper::data::Stage::Test, 32, None)
        .unwrap();
    let test: Vec<_> = index.iter().filter(|e| e.split == "test").collect();
    assert_eq!(test.len(), ds.len());
    for e in &test {
        let want = ds.load(e.index, 0).unwrap();
        assert_eq!(e.sample, want.cam);
        let input = read(e, "input");
        assert_eq!(input.shape, [3, 32, 32]);
        assert!(
            input
                .data
                .iter()
                .zip(&want.image)
                .all(|(a, &b)| *a == b as f64)
        );
        assert!(
            read(e, "ft")
                .data
                .iter()
                .zip(&want.ft)
                .all(|(a, &b)| *a == b as f64)
        );
        assert_eq!(e.has_pose, want.has_pose);
        if want.has_pose {
            assert!(
                read(e, "bins")
                    .data
                    .iter()
                    .zip(&want.bins)
                    .all(|(a, &b)| *a == b as f64)
            );
            assert!(
                read(e, "kpa")
                    .data
                    .iter()
                    .zip(&want.kpa)
                    .all(|(a, &b)| *a == b as f64)
            );
        }
    }
    // the metrics, from the files alone
    let (mut inter, mut union, mut agree, mut images) = (0.0, 0.0, 0, 0);
    let (mut se_f, mut n_f) = (0.0, 0);
    for e in &test {
        let (pred, gft) = (read(e, "pred_ft").data, read(e, "ft").data);
        for i in 0..3 {
            se_f += (pred[i] - gft[i]).powi(2);
            n_f += 1;
        }
        if !e.has_pose {
            continue;
        }
        let pb = read(e, "pred_bins").data;
        let gt = read(e, "kpa").data;
        let p: Vec<f64> = pb.iter().map(|&b| BIN_VALUES_KPA[b as usize]).collect();
        inter += p.iter().zip(&gt).map(|(a, b)| a.min(*b)).sum::<f64>();
        union += p.iter().zip(&gt).map(|(a, b)| a.max(*b)).sum::<f64>();
        let contact = |v: &[f64]| v.iter().any(|&x| x > CONTACT_KPA);
        agree += (contact(&p) == contact(&gt)) as usize;
        images += 1;
    }
    let o = viper::eval::EvalOptions {
        weights,
        sets: vec![("test".into(), folders)],
        calibration: cal,
        size: Some(32),
        out: tmp("export-eval"),
        paper_compatible: false,
        examples: 0,
        batch: 4,
        skip_bad: false,
        quiet: true,
        seed: 0,
        pad_pose: viper::data::PadPose::Saved,
        precision: viper::network::Precision::F32,
    };
    let ev = viper::eval::run(&o).unwrap();
    viper::report::write_evaluation(&o, &ev, "t", "t").unwrap();
    let sets = ev.sets;
    let r = &sets[0];
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-4 * a.abs().max(b.abs()).max(1e-3);
    assert_eq!(r.pressure.kpa_posed.images(), images as u64);
    let iou = if union == 0.0 { 1.0 } else { inter / union };
    assert!(
        close(r.pressure.kpa_posed.volumetric_iou(), iou),
        "{} vs {iou}",
        r.pressure.kpa_posed.volumetric_iou()
    );
    assert!(close(
        r.pressure.kpa_posed.contact_accuracy(),
        agree as f64 / images as f64
    ));
    let rmse_f = (se_f / n_f as f64).sqrt();
    assert!(
        close(r.force.rmse_force(), rmse_f),
        "{} vs {rmse_f}",
        r.force.rmse_force()
    );
    let md = std::fs::read_to_string(o.out.join("report.md")).unwrap();
    // the report prints these very numbers
    assert!(md.contains(&format!("{rmse_f:.3}")), "{md}");
}

/// The cells of the report's table row that starts with `name`.
fn table_row(md: &str, name: &str) -> Vec<String> {
    let line = md
        .lines()
        .find(|l| l.starts_with(&format!("| {name}")))
        .unwrap_or_else(|| panic!("no row {name}:\n{md}"));
    line.trim_matches('|')
        .split('|')
        .skip(1)
        .map(|c| c.trim().to_string())
        .collect()
}

#[test]
fn eval_scores_frames_without_a_pose_as_the_released_evaluator_and_beside() {
    use drivers::npy::parse_npy;
    use viper::metrics::{BIN_VALUES_KPA, CONTACT_KPA};
    // the lab test set with pressure put on its first five frames (20 kPa
    // on one half of the pad, 3 kPa on the other; the synthetic presses are
    // too light at 32 x 32), then the board pose taken from frames 1 and 3
    // (with contact) and 6 (without)
    let root = tmp("unposed");
    copy_dir(data(), &root);
    for weak in ["train", "weak_train", "final_weak_test_DONT_TOUCH"] {
        std::fs::remove_dir_all(root.join(weak)).unwrap();
    }
    let rec = std::fs::read_dir(root.join("final_test_DONT_TOUCH"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    // the modalities of a frame are paired by rank, not by name
    let sorted = |m: &str| {
        let mut v: Vec<_> = std::fs::read_dir(rec.join(m))
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        v.sort();
        v
    };
    let (cam_params, sensel) = (sorted("cam_params"), sorted("sensel"));
    assert_eq!(cam_params.len(), 8);
    use drivers::pressure::{COUNTS_PER_NEWTON, SENSEL_SHAPE, cell_force_n};
    let (rows, cols) = SENSEL_SHAPE;
    let counts = |kpa: f64| (cell_force_n(kpa) * COUNTS_PER_NEWTON) as f32;
    let press: Vec<f32> = (0..rows * cols)
        .map(|i| counts(if i % cols < cols / 2 { 20.0 } else { 3.0 }))
        .collect();
    for f in &sensel[..5] {
        std::fs::write(
            f,
            drivers::npy::npy_f32(&press, &[rows as u64, cols as u64]),
        )
        .unwrap();
    }
    for k in [1, 3, 6] {
        std::fs::write(&cam_params[k], drivers::recording::cam_params_npz(None)).unwrap();
    }
    let weights = trained().join("model.safetensors");
    let (exported, report) = (tmp("unposed-export"), tmp("unposed-eval"));
    let common = [
        "--data",
        s(&root),
        "--size",
        "32",
        "--weights",
        s(&weights),
        "--quiet",
    ];
    ok(&viper(
        &[&["export", "--out", s(&exported)][..], &common].concat(),
    ));
    ok(&viper(
        &[
            &["eval", "--out", s(&report), "--examples", "0"][..],
            &common,
        ]
        .concat(),
    ));
    // the metrics by hand from the exported files: truth in kPa, as bin
    // indices, and over the posed frames only
    let index: Vec<viper::export::IndexEntry> =
        std::fs::read_to_string(exported.join("index.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
    let read = |e: &viper::export::IndexEntry, kind: &str| {
        parse_npy(&std::fs::read(exported.join(&e.files[kind])).unwrap())
            .unwrap()
            .data
    };
    #[derive(Default)]
    struct Hand {
        inter: f64,
        union: f64,
        agree: usize,
        images: usize,
    }
    let mut hand: [Hand; 3] = Default::default();
    let unposed = index.iter().filter(|e| !e.has_pose).count();
    assert_eq!(unposed, 3);
    for e in &index {
        let p: Vec<f64> = read(e, "pred_bins")
            .iter()
            .map(|&b| BIN_VALUES_KPA[b as usize])
            .collect();
        let empty = vec![0.0; p.len()];
        let truths = if e.has_pose {
            [
                Some(read(e, "kpa")),
                Some(read(e, "bins")),
                Some(read(e, "kpa")),
            ]
        } else {
            [Some(empty.clone()), Some(empty), None]
        };
        for (h, g) in hand.iter_mut().zip(truths) {
            let Some(g) = g else { continue };
            h.inter += p.iter().zip(&g).map(|(a, b)| a.min(*b)).sum::<f64>();
            h.union += p.iter().zip(&g).map(|(a, b)| a.max(*b)).sum::<f64>();
            let contact = |v: &[f64]| v.iter().any(|&x| x > CONTACT_KPA);
            h.agree += (contact(&p) == contact(&g)) as usize;
            h.images += 1;
        }
    }
    let md = std::fs::read_to_string(report.join("report.md")).unwrap();
    assert!(
        md.contains(&format!(
            "{unposed} of {} frames have no board pose",
            index.len()
        )),
        "{md}"
    );
    let pct = |v: f64| format!("{:.1}", 100.0 * v);
    let iou = table_row(&md, "volumetric IoU, %");
    let acc = table_row(&md, "contact accuracy, %");
    assert_eq!(iou.len(), 6, "three ways, model and zero guesser: {iou:?}");
    for (k, h) in hand.iter().enumerate() {
        let v = if h.union == 0.0 {
            1.0
        } else {
            h.inter / h.union
        };
        assert_eq!(iou[k], pct(v), "volumetric IoU, column {k}");
        assert_eq!(
            acc[k],
            pct(h.agree as f64 / h.images as f64),
            "contact accuracy, column {k}"
        );
    }
    // the zero guesser, over the posed frames: right where there is no contact
    let no_contact = index
        .iter()
        .filter(|e| e.has_pose && !read(e, "kpa").iter().any(|&x| x > CONTACT_KPA))
        .count();
    assert_eq!(
        acc[5],
        pct(no_contact as f64 / (index.len() - unposed) as f64)
    );
}

fn own_report(out: &Path, label: &str) -> String {
    std::fs::read_to_string(out.join(label).join("report.md")).unwrap()
}

/// A small run of `extra` config keys into `tmp(name)`.
fn train_small(name: &str, extra: &str) -> PathBuf {
    let dir = tmp(name);
    let cfg = config(&tmp(&format!("{name}-cfg")), extra);
    ok(&viper(&[
        "train",
        "--config",
        s(&cfg),
        "--out",
        s(&dir),
        "--quiet",
    ]));
    dir
}

#[test]
fn the_baselines_train_and_evaluate_in_the_papers_table_one() {
    let vpec = train_small(
        "vpec",
        "keep_checkpoints = 1\nsoft_cross_entropy = false\nablation = \"neither\"\n",
    );
    // VFTS from an ImageNet file in torchvision's names (with its 1000-way fc)
    let imagenet = tmp("resnet18-imagenet.safetensors");
    let src = nn::resnet::ResNet18::new(tensor::DType::F32, &mut tensor::Rng::new(4));
    let mut tensors: Vec<_> = nn::ModuleExt::state_dict(&src)
        .into_iter()
        .map(|(n, t)| (n, t, nn::safetensors_io::StoreAs::Native))
        .collect();
    for (n, sh) in [("fc.weight", vec![1000, 512]), ("fc.bias", vec![1000])] {
        let t = tensor::Tensor::zeros(&sh, tensor::DType::F32);
        tensors.push((n.to_string(), t, nn::safetensors_io::StoreAs::Native));
    }
    std::fs::write(
        &imagenet,
        nn::safetensors_io::serialize(&tensors, None).unwrap(),
    )
    .unwrap();
    let vfts = tmp("vfts");
    let cfg = config(
        &tmp("vfts-cfg"),
        &format!(
            "keep_checkpoints = 1\nnetwork = \"vfts\"\nablation = \"ft_only\"\nlambda_pressure = 0.0\n\
             lambda_domain = 0.0\nlambda_weak_source = 1.0\nlambda_weak_target = 1.0\n\
             encoder_weights = \"{}\"\n",
            s(&imagenet)
        ),
    );
    let o = viper(&["train", "--config", s(&cfg), "--out", s(&vfts), "--quiet"]);
    ok(&o);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("encoder tensors from") && e.contains("dropped fc.bias, fc.weight"),
        "{e}"
    );
    // VPEC: pressure alone, no weak batch; VFTS: F/T alone, both batches
    let col = |run: &Path, file: &str, name: &str| -> Vec<String> {
        let t = std::fs::read_to_string(run.join(file)).unwrap();
        let head: Vec<&str> = t.lines().next().unwrap().split(',').collect();
        let k = head.iter().position(|h| *h == name).unwrap();
        t.lines()
            .skip(1)
            .map(|l| l.split(',').nth(k).unwrap().to_string())
            .collect()
    };
    let num = |v: &[String]| -> Vec<f64> { v.iter().map(|x| x.parse().unwrap()).collect() };
    assert!(
        num(&col(&vpec, "train_log.csv", "pressure"))
            .iter()
            .all(|&v| v > 0.0)
    );
    for t in ["ft_full", "ft_weak", "domain_full", "domain_weak"] {
        assert!(
            num(&col(&vpec, "train_log.csv", t))
                .iter()
                .all(|&v| v == 0.0),
            "VPEC {t}"
        );
    }
    assert!(
        num(&col(&vfts, "train_log.csv", "pressure"))
            .iter()
            .all(|&v| v == 0.0)
    );
    for t in ["ft_full", "ft_weak"] {
        assert!(
            num(&col(&vfts, "train_log.csv", t))
                .iter()
                .all(|&v| v > 0.0),
            "VFTS {t}"
        );
    }
    // VFTS estimates no pressure: its validation leaves those columns empty
    for c in ["vol_iou", "contact_acc_released", "weak_contact_acc"] {
        assert!(
            col(&vfts, "val_log.csv", c).iter().all(String::is_empty),
            "{c}"
        );
    }
    assert!(
        num(&col(&vfts, "val_log.csv", "rmse_force"))
            .iter()
            .all(|&v| v > 0.0)
    );
    // the three in one evaluation
    let out = tmp("table-one");
    ok(&viper(&[
        "eval",
        "--weights",
        &format!("ViPER={}", s(trained())),
        "--weights",
        &format!("VPEC={}", s(&vpec)),
        "--weights",
        &format!("VFTS={}", s(&vfts.join("model.safetensors"))),
        "--data",
        s(data()),
        "--out",
        s(&out),
        "--examples",
        "1",
        "--quiet",
    ]));
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    let row = |name: &str| table_row(&md, name);
    let (viper_row, vfts_row) = (row("ViPER"), row("VFTS"));
    assert_eq!(vfts_row[..4], ["–", "–", "–", "–"], "VFTS: F/T only");
    // VPEC's F/T head is not trained: no F/T figures in the table, a note in its report
    assert_eq!(row("VPEC")[4..], ["–", "–"], "VPEC: pressure only");
    assert!(row("VPEC")[0] != "–");
    assert!(own_report(&out, "VPEC").contains("F/T head was not trained"));
    assert_eq!(row("zero guesser").len(), 6);
    // each row is what the network's own report says
    let viper_md = own_report(&out, "ViPER");
    let lab = &viper_md[viper_md.find("## test").unwrap()..viper_md.find("## weak_test").unwrap()];
    assert_eq!(viper_row[0], table_row(lab, "contact accuracy, %")[0]);
    assert_eq!(viper_row[1], table_row(lab, "volumetric IoU, %")[0]);
    assert_eq!(viper_row[2], table_row(lab, "volumetric IoU, %")[1]);
    // VFTS's force RMSE by hand: its crop of every weak test frame through
    // the network
    let (net, _) =
        viper::forward::load_network(&vfts.join("model.safetensors"), tensor::DType::F32).unwrap();
    assert_eq!(net.kind(), viper::network::NetworkKind::Vfts);
    let ds = viper::data::Dataset::open(
        "weak_test",
        &[data().join("final_weak_test_DONT_TOUCH")],
        &data().join("calibration_data.npz"),
        viper::data::Stage::Test,
        32,
        None,
    )
    .unwrap();
    let (mut se, mut n) = (0.0, 0);
    for i in 0..ds.len() {
        let raw = ds.paths(i).cam.clone();
        let (bgr, w, h) = viper::data::read_bgr(&raw).unwrap();
        let x = tensor::Tensor::from_vec(viper::data::vfts_input(&bgr, w, h, 32), &[1, 3, 32, 32]);
        let p = net.predict(&x).ft.to_vec_f64();
        let gt = ds.load(i, 0).unwrap().ft;
        for k in 0..3 {
            se += (p[k] - gt[k] as f64).powi(2);
            n += 1;
        }
    }
    assert_eq!(vfts_row[4], format!("{:.3}", (se / n as f64).sqrt()));
    // the ViPER-only commands refuse VFTS weights by name
    let e = fails(&viper(&[
        "infer",
        "--weights",
        s(&vfts.join("model.safetensors")),
        "--input",
        s(&data().join("final_weak_test_DONT_TOUCH")),
        "--out",
        s(&tmp("vfts-infer")),
        "--quiet",
    ]));
    assert!(e.contains("VFTS") && e.contains("viper eval"), "{e}");
}
