//! `viper demo` in simulation, end to end through the command line: the
//! simulated demo's scene written by `viper synth --live-scene`, a network
//! trained on it by `viper train`, then the grasp and the poke controllers
//! closing the loop on its estimates against the robot simulator over the
//! real link on loopback, with the latency of every frame reported.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn viper(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_viper"))
        .args(args)
        .output()
        .expect("runs")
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

fn tmp(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("viper-demo");
    std::fs::create_dir_all(&d).unwrap();
    let p = d.join(name);
    let _ = std::fs::remove_dir_all(&p);
    p
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The number after `prefix` in `text`.
fn number_after(text: &str, prefix: &str) -> Option<f64> {
    let at = text.find(prefix)? + prefix.len();
    text[at..]
        .split(|c: char| !(c.is_ascii_digit() || c == '.' || c == '-'))
        .next()?
        .parse()
        .ok()
}

#[test]
fn the_network_closes_the_grasp_and_poke_loops_in_simulation() {
    let data = tmp("scene");
    ok(&viper(&[
        "synth",
        "--live-scene",
        "1",
        "--out",
        s(&data),
        "--width",
        "128",
        "--height",
        "96",
        "--frames",
        "49",
    ]));
    let run = tmp("run");
    std::fs::create_dir_all(&run).unwrap();
    let cfg = run.with_extension("toml");
    std::fs::write(
        &cfg,
        format!(
            "data_root = \"{}\"\ntrain_folder = [\"train/solid\"]\nweak_test_folder = []\n\
             image_size = 64\nbatch_size = 4\nnum_epochs = 4\ntrain_iters_per_epoch = 96\n\
             learning_rate_initial = 3e-4\nlr_milestones = []\nablation = \"neither\"\n\
             decoder_dropout = 0.0\ntransform = []\nkeep_checkpoints = 1\n",
            s(&data)
        ),
    )
    .unwrap();
    ok(&viper(&[
        "train",
        "--config",
        s(&cfg),
        "--out",
        s(&run),
        "--quiet",
    ]));
    let weights = run.join("model.safetensors");
    for (task, found) in [
        ("grasp", "Hover → Approach"),
        ("poke", "Navigate → AimGripper"),
    ] {
        let out = tmp(task);
        let said = ok(&viper(&[
            "demo",
            task,
            "--weights",
            s(&weights),
            "--simulate",
            "1",
            "--steps",
            "40",
            "--rate",
            "30",
            "--out",
            s(&out),
        ]));
        assert!(said.contains(found), "{task}: {said}");
        // the network saw contact once the fingertips were in the surface,
        // and not deep in it
        let depth = number_after(&said, "contact seen at a true indentation of ")
            .unwrap_or_else(|| panic!("{task}: {said}"));
        assert!(depth > 0.0 && depth <= 5.0, "{task}: {depth} mm\n{said}");
        let total = number_after(&said, "total ").unwrap();
        assert!(total > 0.0, "{said}");
        let log = std::fs::read_to_string(out.join("demo_log.csv")).unwrap();
        assert!(log.lines().count() > 3, "{log}");
        eprintln!("{task}: {said}");
    }
}
