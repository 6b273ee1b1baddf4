//! What a parallel op pays for the serial gap before it: a 2-way op of
//! 2 x `work` µs after `gap` µs of serial work, run from a pool worker
//! (as `tensor::on_pool` runs a program); the overhead is the time per op
//! beyond gap + work. A worker idle for ~20 µs goes to sleep, and the op
//! after a longer gap pays for waking it.
//! Usage: `RAYON_NUM_THREADS=2 cargo run --release -p tensor --example wake_probe`
use std::time::Instant;

use rayon::prelude::*;

fn spin(us: f64) {
    let t = Instant::now();
    while t.elapsed().as_secs_f64() * 1e6 < us {
        std::hint::spin_loop();
    }
}

fn table() {
    for gap in [0.0, 5.0, 20.0, 50.0, 100.0, 300.0] {
        print!("gap {gap:5.0} us:");
        for work in [10.0, 50.0] {
            let n = 2000;
            let t = Instant::now();
            for _ in 0..n {
                spin(gap);
                (0..2).into_par_iter().for_each(|_| spin(work));
            }
            let per = t.elapsed().as_secs_f64() * 1e6 / n as f64;
            print!("  work {work:3.0} us: overhead {:5.1} us", per - gap - work);
        }
        println!();
    }
}

fn main() {
    println!("threads {}", rayon::current_num_threads());
    rayon::join(table, || ());
}
