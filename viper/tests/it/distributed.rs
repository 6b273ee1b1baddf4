//! Gradient accumulation and data-parallel training.
//!
//! In process: how a step's batch is cut into pieces, a step in pieces
//! against the same step whole (BatchNorm frozen, so only the float
//! rounding of the sums differs), and the running statistics after a step
//! in pieces against the pieces run one by one.
//!
//! With the `mpi` feature, through `mpirun` on this machine (2 ranks,
//! oversubscribed): 2 ranks give the weights, logs and validation metrics
//! of 1 rank accumulating 2 pieces; a killed rank ends the job with a clear
//! error and the run resumes (on another rank count) to the same weights;
//! a hanging rank ends the job within `rank_timeout_s`.

use nn::loss::LossWeights;
use nn::{Ctx, Kind, Module, ModuleExt, Viper};
use tensor::{DType, Rng, Tensor};
use viper::data::{Batch, Split, StepBatch};
use viper::dist::Ranks;
use viper::network::Network;
use viper::train::step::{StepSetup, forward_backward};

#[test]
fn pieces_cover_the_batch_alike_for_every_rank_count() {
    for n in 0..40 {
        for (ranks, acc) in [(1, 1), (1, 2), (2, 1), (2, 2), (1, 4), (4, 1), (3, 2)] {
            let total = ranks * acc;
            // the pieces of all ranks, in order, tile 0..n
            let mut next = 0;
            let mut filled = 0;
            for r in 0..ranks {
                let s = Split {
                    rank: r,
                    ranks,
                    accumulate: acc,
                };
                for p in s.piece_numbers() {
                    let range = s.piece(p, n);
                    if range.is_empty() {
                        continue;
                    }
                    assert_eq!(range.start, next, "n {n}, {ranks}x{acc}: piece {p}");
                    assert!(range.len() >= 2 || n < 2, "n {n}: piece {p} has {range:?}");
                    next = range.end;
                    filled += 1;
                }
            }
            assert_eq!(next, n, "n {n}, {ranks}x{acc}: samples left out");
            assert_eq!(filled, if n < 2 { n } else { total.min(n / 2) });
            // the cut depends on ranks x accumulate only
            let one = Split {
                rank: 0,
                ranks: 1,
                accumulate: total,
            };
            for r in 0..ranks {
                let s = Split {
                    rank: r,
                    ranks,
                    accumulate: acc,
                };
                for p in s.piece_numbers() {
                    assert_eq!(s.piece(p, n), one.piece(p, n));
                }
            }
        }
    }
}

fn batch(n: usize, size: usize, seed: u64, dt: DType) -> Batch {
    let mut rng = Rng::new(seed);
    let img: Vec<f32> = (0..n * 3 * size * size)
        .map(|_| rng.uniform() as f32)
        .collect();
    let ft: Vec<f32> = (0..n * 6).map(|_| rng.normal() as f32).collect();
    let bins = (0..n * size * size)
        .map(|_| rng.below(9) as usize)
        .collect();
    Batch {
        images: Tensor::from_vec(img, &[n, 3, size, size]).to_dtype(dt),
        ft: Tensor::from_vec(ft, &[n, 6]).to_dtype(dt),
        bins,
        samples: Vec::new(),
    }
}

fn slice(b: &Batch, from: usize, n: usize) -> Batch {
    let hw = b.images.dim(2) * b.images.dim(3);
    Batch {
        images: b.images.narrow(0, from, n).contiguous(),
        ft: b.ft.narrow(0, from, n).contiguous(),
        bins: b.bins[from * hw..(from + n) * hw].to_vec(),
        samples: Vec::new(),
    }
}

fn in_pieces(b: &Batch, cuts: &[usize]) -> StepBatch {
    let mut pieces = Vec::new();
    let mut at = 0;
    for &n in cuts {
        pieces.push(Some(slice(b, at, n)));
        at += n;
    }
    StepBatch { pieces }
}

fn grads(m: &Network) -> Vec<(String, Vec<f64>)> {
    m.named_parameters()
        .into_iter()
        .filter_map(|(n, t)| Some((n, t.grad()?.to_vec_f64())))
        .collect()
}

fn buffers(m: &Network) -> Vec<Vec<f64>> {
    let mut v = Vec::new();
    m.visit(&mut |_, t, k| {
        if k != Kind::Param {
            v.push(t.to_vec_f64());
        }
    });
    v
}

fn set_buffers(m: &Network, vals: &[Vec<f64>]) {
    let mut i = 0;
    m.visit(&mut |_, t, k| {
        if k != Kind::Param {
            t.set_data(&Tensor::from_f64s(&vals[i], t.shape(), t.dtype()));
            i += 1;
        }
    });
}

fn step(m: &Network, full: &StepBatch, weak: &StepBatch, bn_train: bool) -> [f64; 5] {
    let w = LossWeights::default();
    let ctx = move |p: usize| Ctx {
        bn_train,
        dropout: false,
        rng: Rng::new(p as u64),
    };
    let s = StepSetup {
        alpha: 0.3,
        weights: &w,
        ctx_of_piece: &ctx,
        precision: viper::network::Precision::F32,
    };
    forward_backward(m, &Ranks::single(), full, Some(weak), 0, &s)
        .unwrap()
        .terms
}

#[test]
fn a_step_in_pieces_gives_the_whole_batchs_gradients() {
    // in float64, so that the sums' other order shows as 1e-16, not as the
    // cancellations of float32 in the small gradients of the domain head
    let net = Network::Viper(Viper::new(DType::F64, 5));
    let Network::Viper(m) = &net else {
        unreachable!()
    };
    let (full, weak) = (batch(6, 32, 1, DType::F64), batch(4, 32, 2, DType::F64));
    let whole = step(
        &net,
        &in_pieces(&full, &[6]),
        &in_pieces(&weak, &[4]),
        false,
    );
    let g_whole = grads(&net);
    // the whole batch in one piece is the objective as it stands
    let mut ctx = Ctx {
        bn_train: false,
        dropout: false,
        rng: Rng::new(0),
    };
    m.zero_grad();
    let (of, ow) = (
        m.forward(&full.images, 0.3, &mut ctx),
        m.forward_heads(&weak.images, 0.3, &mut ctx),
    );
    let w = LossWeights::default();
    let t = nn::loss::viper_objective(&of, Some(&ow), &full.bins, &full.ft, Some(&weak.ft), &w);
    t.total.backward();
    let want = [
        &t.pressure,
        &t.ft_full,
        &t.ft_weak,
        &t.domain_full,
        &t.domain_weak,
    ]
    .map(|t| t.item());
    assert_eq!(whole, want, "the step's terms are the objective's");
    assert_eq!(
        g_whole,
        grads(&net),
        "the step's gradients are the objective's"
    );
    // uneven pieces: the shares weigh them
    let cut = step(
        &net,
        &in_pieces(&full, &[2, 4]),
        &in_pieces(&weak, &[2, 2]),
        false,
    );
    let g_cut = grads(&net);
    for (a, b) in whole.iter().zip(&cut) {
        assert!(
            (a - b).abs() <= 1e-12 * a.abs().max(1e-3),
            "terms {whole:?} vs {cut:?}"
        );
    }
    assert_eq!(g_whole.len(), g_cut.len());
    assert_eq!(
        g_whole.len(),
        m.trainable_parameters().len(),
        "every parameter has a gradient"
    );
    for ((n, a), (_, b)) in g_whole.iter().zip(&g_cut) {
        let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
        let d: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
        // the same sums in another order: rounding of float64
        assert!(
            norm(&d) <= 1e-9 * norm(a) + 1e-300,
            "{n}: |difference| {} against |gradient| {}",
            norm(&d),
            norm(a)
        );
    }
}

#[test]
fn running_statistics_are_the_mean_over_the_pieces() {
    let m = Network::Viper(Viper::new(DType::F32, 6));
    let (full, weak) = (batch(4, 32, 3, DType::F32), batch(4, 32, 4, DType::F32));
    let before = buffers(&m);
    let one = |f: &Batch, w: &Batch| {
        set_buffers(&m, &before);
        step(
            &m,
            &in_pieces(f, &[f.len()]),
            &in_pieces(w, &[w.len()]),
            true,
        );
        buffers(&m)
    };
    let first = one(&slice(&full, 0, 2), &slice(&weak, 0, 2));
    let second = one(&slice(&full, 2, 2), &slice(&weak, 2, 2));
    set_buffers(&m, &before);
    step(
        &m,
        &in_pieces(&full, &[2, 2]),
        &in_pieces(&weak, &[2, 2]),
        true,
    );
    let merged = buffers(&m);
    let mut changed = 0;
    for (((a, b), c), z) in first.iter().zip(&second).zip(&merged).zip(&before) {
        for (((a, b), c), z) in a.iter().zip(b).zip(c).zip(z) {
            let want = (a + b) / 2.0;
            assert!(
                (c - want).abs() <= 1e-6 * want.abs().max(1.0),
                "{c} vs {want}"
            );
            changed += (c != z) as usize;
        }
    }
    assert!(changed > 1000, "the step moved the running statistics");
}

#[cfg(feature = "mpi")]
mod over_mpi {
    //! `mpirun -np 2` against one process, through the `viper` program.

    use std::path::{Path, PathBuf};
    use std::process::{Child, Command, Output, Stdio};
    use std::sync::OnceLock;
    use std::time::{Duration, Instant};

    fn bin() -> &'static str {
        env!("CARGO_BIN_EXE_viper")
    }

    fn tmp(name: &str) -> PathBuf {
        let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("viper-mpi");
        std::fs::create_dir_all(&d).unwrap();
        let p = d.join(name);
        let _ = std::fs::remove_dir_all(&p);
        p
    }

    fn s(p: &Path) -> &str {
        p.to_str().unwrap()
    }

    fn ok(o: &Output) -> String {
        assert!(
            o.status.success(),
            "failed: {}\n{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
        String::from_utf8_lossy(&o.stderr).to_string()
    }

    /// One thread per process, in and out of mpirun: results are
    /// bit-identical for a given thread count.
    fn viper_cmd() -> Command {
        let mut c = Command::new(bin());
        c.env("RAYON_NUM_THREADS", "1");
        c
    }

    fn mpirun(np: usize) -> Command {
        let mut c = Command::new("mpirun");
        c.env("RAYON_NUM_THREADS", "1")
            // CI runs as root; Open MPI refuses that unless told twice
            .env("OMPI_ALLOW_RUN_AS_ROOT", "1")
            .env("OMPI_ALLOW_RUN_AS_ROOT_CONFIRM", "1")
            .args([
                "--oversubscribe",
                "-np",
                &np.to_string(),
                "-x",
                "RAYON_NUM_THREADS",
            ])
            .arg(bin());
        c
    }

    fn data() -> &'static Path {
        static D: OnceLock<PathBuf> = OnceLock::new();
        D.get_or_init(|| {
            let d = tmp("data");
            ok(&viper_cmd()
                .args(["synth", "--out", s(&d), "--width", "64", "--height", "48"])
                .args(["--frames", "8", "--recordings", "2,2,1,1", "--seed", "4"])
                .output()
                .unwrap());
            d
        })
    }

    fn config(name: &str, extra: &str) -> PathBuf {
        let dir = tmp(&format!("{name}-cfg"));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("cfg.toml");
        std::fs::write(
            &p,
            format!(
                "data_root = \"{}\"\ntrain_folder = [\"train/solid\"]\nimage_size = 32\nbatch_size = 4\n\
                 num_epochs = 2\ntrain_iters_per_epoch = 8\nlr_milestones = [1]\nval_samples = 6\n\
                 keep_checkpoints = 1\n{extra}",
                s(data())
            ),
        )
        .unwrap();
        p
    }

    fn train_args<'a>(cfg: &'a Path, out: &'a Path) -> [&'a str; 6] {
        ["train", "--config", s(cfg), "--out", s(out), "--quiet"]
    }

    fn resume_args<'a>(cfg: &'a Path, out: &'a Path) -> [&'a str; 7] {
        [
            "train",
            "--config",
            s(cfg),
            "--out",
            s(out),
            "--resume",
            "--quiet",
        ]
    }

    fn weights(run: &Path) -> Vec<(String, Vec<f64>)> {
        let f = nn::safetensors_io::read(run.join("model.safetensors")).unwrap();
        f.tensors
            .into_iter()
            .map(|(k, t)| (k, t.to_vec_f64()))
            .collect()
    }

    /// The largest difference of two runs' weights relative to the largest
    /// weight of its tensor.
    fn weight_difference(a: &Path, b: &Path) -> f64 {
        let (wa, wb) = (weights(a), weights(b));
        assert_eq!(wa.len(), wb.len());
        let mut worst = 0f64;
        for ((ka, va), (kb, vb)) in wa.iter().zip(&wb) {
            assert_eq!(ka, kb);
            let scale = va.iter().fold(1e-6f64, |m, x| m.max(x.abs()));
            for (x, y) in va.iter().zip(vb) {
                worst = worst.max((x - y).abs() / scale);
            }
        }
        worst
    }

    fn log(run: &Path, name: &str, fields: usize) -> Vec<Vec<f64>> {
        std::fs::read_to_string(run.join(name))
            .unwrap()
            .lines()
            .skip(1)
            .map(|l| {
                l.split(',')
                    .take(fields)
                    .filter_map(|f| f.parse().ok())
                    .collect()
            })
            .collect()
    }

    fn close(a: &[Vec<f64>], b: &[Vec<f64>], what: &str) {
        assert_eq!(a.len(), b.len(), "{what}: rows");
        for (ra, rb) in a.iter().zip(b) {
            for (x, y) in ra.iter().zip(rb) {
                assert!(
                    (x - y).abs() <= 1e-5 * x.abs().max(1.0),
                    "{what}: {ra:?} vs {rb:?}"
                );
            }
        }
    }

    /// Float tolerance of the comparisons of weights: the two runs add the
    /// same two gradients in the same order, so they agree exactly in
    /// practice; 1e-6 of a tensor's largest weight leaves room for an MPI
    /// library that sums in another order.
    const SAME_WEIGHTS: f64 = 1e-6;

    /// One uninterrupted 2-rank run, shared by the tests.
    fn two_ranks() -> &'static Path {
        static R: OnceLock<PathBuf> = OnceLock::new();
        R.get_or_init(|| {
            let out = tmp("two-ranks");
            let cfg = config("two-ranks", "");
            ok(&mpirun(2).args(train_args(&cfg, &out)).output().unwrap());
            out
        })
    }

    #[test]
    fn two_ranks_train_as_one_rank_accumulating_two_pieces() {
        let two = two_ranks();
        let one = tmp("one-rank-acc2");
        let cfg = config("one-rank-acc2", "accumulate = 2\n");
        // the one-process path: outside a launcher no MPI call is made
        ok(&viper_cmd().args(train_args(&cfg, &one)).output().unwrap());
        let d = weight_difference(two, &one);
        assert!(d <= SAME_WEIGHTS, "weights differ by {d:e}");
        // the loss terms of every step, and the sharded validation
        close(
            &log(two, "train_log.csv", 11),
            &log(&one, "train_log.csv", 11),
            "train log",
        );
        let val = |r: &Path| {
            std::fs::read_to_string(r.join("val_log.csv"))
                .unwrap()
                .lines()
                .skip(1)
                .map(|l| l.split(',').skip(2).map(|f| f.parse().unwrap()).collect())
                .collect::<Vec<Vec<f64>>>()
        };
        let (va, vb) = (val(two), val(&one));
        assert_eq!(va.len(), 4, "2 epochs x 2 sets");
        close(&va, &vb, "validation");
        // one process alone writes the run
        for f in [
            "config.toml",
            "training_curves.png",
            "checkpoints/epoch_001.safetensors",
        ] {
            assert!(two.join(f).is_file(), "{f}");
        }
        // the same run cut into more ranks than a batch has pairs of samples
        let cfg = config("too-many", "");
        let text = std::fs::read_to_string(&cfg).unwrap();
        std::fs::write(&cfg, text.replace("batch_size = 4", "batch_size = 2")).unwrap();
        let o = mpirun(2)
            .args(train_args(&cfg, &tmp("too-many")))
            .output()
            .unwrap();
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && e.contains("each piece needs at least 2 samples"),
            "{e}"
        );
        let _ = std::fs::remove_dir_all(&one);
    }

    #[test]
    fn other_commands_refuse_to_run_as_many_ranks() {
        let o = mpirun(2)
            .args(["synth", "--out", s(&tmp("synth-ranks")), "--frames", "2"])
            .output()
            .unwrap();
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{e}");
        assert!(e.contains("only `viper train` runs over ranks"), "{e}");
    }

    /// The pid of the `viper` process of `rank` that trains into `out`.
    fn pid_of_rank(rank: usize, out: &Path) -> Option<u32> {
        let want = format!("OMPI_COMM_WORLD_RANK={rank}");
        for e in std::fs::read_dir("/proc").ok()?.flatten() {
            let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else {
                continue;
            };
            let cmd = std::fs::read(e.path().join("cmdline")).unwrap_or_default();
            let env = std::fs::read(e.path().join("environ")).unwrap_or_default();
            let has = |hay: &[u8], s: &str| hay.split(|&b| b == 0).any(|w| w == s.as_bytes());
            if has(&cmd, s(out)) && has(&env, &want) && has(&cmd, "train") {
                return Some(pid);
            }
        }
        None
    }

    /// Starts a 2-rank run and returns it once its first checkpoint is on disk.
    fn started(name: &str, extra: &str) -> (Child, PathBuf, PathBuf) {
        let out = tmp(name);
        let cfg = config(name, extra);
        let mut child = mpirun(2)
            .args(train_args(&cfg, &out))
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let first = out.join("checkpoints/epoch_000.safetensors");
        let t0 = Instant::now();
        while !first.exists() {
            if let Some(st) = child.try_wait().unwrap() {
                let mut err = String::new();
                let _ = std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut err);
                panic!("the run ended ({st}) before its first checkpoint:\n{err}");
            }
            assert!(t0.elapsed() < Duration::from_secs(300), "no checkpoint");
            std::thread::sleep(Duration::from_millis(5));
        }
        (child, out, cfg)
    }

    fn signal(pid: u32, sig: &str) {
        let st = Command::new("kill")
            .args([sig, &pid.to_string()])
            .status()
            .unwrap();
        assert!(st.success());
    }

    /// Waits for the job to end; its stderr and how long it took.
    fn ended(child: Child, since: Instant, limit: Duration) -> (bool, String, Duration) {
        let o = child.wait_with_output().unwrap();
        let took = since.elapsed();
        assert!(took < limit, "the job took {took:?} to stop");
        (
            o.status.success(),
            String::from_utf8_lossy(&o.stderr).to_string(),
            took,
        )
    }

    #[test]
    fn a_killed_rank_stops_the_job_and_the_run_resumes_on_one_rank() {
        let (child, out, _) = started("killed", "");
        let pid = pid_of_rank(1, &out).expect("rank 1 is running");
        let t = Instant::now();
        signal(pid, "-KILL");
        let (success, err, _) = ended(child, t, Duration::from_secs(60));
        assert!(!success, "the job went on without rank 1");
        assert!(err.contains("rank 1") && err.contains("signal 9"), "{err}");
        assert!(
            !out.join("model.safetensors").exists(),
            "finished before the kill"
        );
        // resumed by one process accumulating the two ranks' pieces
        let cfg = config("killed-resume", "accumulate = 2\n");
        ok(&viper_cmd().args(resume_args(&cfg, &out)).output().unwrap());
        let d = weight_difference(two_ranks(), &out);
        assert!(d <= SAME_WEIGHTS, "the resumed run differs by {d:e}");
        let _ = std::fs::remove_dir_all(&out);
    }

    #[test]
    fn a_hanging_rank_stops_the_job_within_the_timeout() {
        let (child, out, cfg) = started("hung", "rank_timeout_s = 4\n");
        let pid = pid_of_rank(1, &out).expect("rank 1 is running");
        let t = Instant::now();
        signal(pid, "-STOP");
        let (success, err, took) = ended(child, t, Duration::from_secs(90));
        assert!(!success);
        assert!(
            err.contains("rank 0: ") && err.contains("waited more than 4 s for the other ranks"),
            "{err}"
        );
        assert!(
            took >= Duration::from_secs(4),
            "stopped before the timeout: {took:?}"
        );
        // the run resumes on two ranks from its last checkpoint
        ok(&mpirun(2).args(resume_args(&cfg, &out)).output().unwrap());
        assert!(out.join("model.safetensors").is_file());
        let _ = std::fs::remove_dir_all(&out);
    }
}
