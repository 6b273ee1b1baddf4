//! The all-reduce of a training step's gradients between MPI ranks, timed:
//! ViPER's 38.6 M parameters summed in the step's buckets (`Ranks::sum_f32`,
//! 4 Mi elements per call), as `viper train` does after each backward pass.
//!
//! cargo build --release --features mpi --example allreduce
//! mpirun -np 2 target/release/examples/allreduce [repeats]

fn main() -> anyhow::Result<()> {
    use nn::ModuleExt;
    let repeats: usize = std::env::args()
        .nth(1)
        .map_or(Ok(10), |a| a.parse())
        .map_err(|e| anyhow::anyhow!("repeats: {e}"))?;
    let ranks = viper::dist::Ranks::from_launcher()?;
    let n = nn::Viper::new(tensor::DType::F32, 0).num_parameters();
    let mut grads = vec![1.0f32; n];
    let mut times = Vec::with_capacity(repeats);
    for _ in 0..repeats + 1 {
        let t = std::time::Instant::now();
        for bucket in grads.chunks_mut(viper::train::step::BUCKET) {
            ranks.sum_f32("the benchmark's gradients", bucket)?;
        }
        times.push(t.elapsed().as_secs_f64());
    }
    // the first call sets up the connections
    let warm = &mut times[1..];
    warm.sort_by(f64::total_cmp);
    if ranks.is_root() {
        println!(
            "all-reduce of {n} f32 gradients over {} ranks: median {:.1} ms, best {:.1} ms ({repeats} runs; {:.2} GB/s of gradient bytes)",
            ranks.size(),
            warm[warm.len() / 2] * 1e3,
            warm[0] * 1e3,
            n as f64 * 4.0 / warm[warm.len() / 2] / 1e9
        );
    }
    Ok(())
}
