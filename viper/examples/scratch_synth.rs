use std::path::PathBuf;
use viper::data::{Dataset, Stage};
use viper::synth::*;
fn main() {
    let root = PathBuf::from(std::env::args().nth(1).unwrap());
    let w: usize = std::env::args().nth(2).unwrap().parse().unwrap();
    let h: usize = std::env::args().nth(3).unwrap().parse().unwrap();
    let t = std::time::Instant::now();
    let opts = SynthOptions {
        width: w,
        height: h,
        frames_per_recording: 20,
        recordings: [2, 2, 1, 2],
        seed: 1,
    };
    let s = generate(&root, &opts, &|| {}).unwrap();
    println!("{s:?} {:.2}s", t.elapsed().as_secs_f64());
    for (folder, name) in [(LAB_TRAIN, "lab"), (WILD_TEST, "wild")] {
        let ds = Dataset::open(
            name,
            &[root.join(folder)],
            &root.join(CALIBRATION),
            Stage::Test,
            224,
            None,
        )
        .unwrap();
        for i in [0, 5, 10, 13] {
            let smp = ds.load(i, 0).unwrap();
            let n = 224 * 224;
            let mut img = image::RgbImage::new(448, 224);
            for k in 0..n {
                let (x, y) = ((k % 224) as u32, (k / 224) as u32);
                let px = [smp.image[2 * n + k], smp.image[n + k], smp.image[k]]
                    .map(|v| (v * 255.0) as u8);
                img.put_pixel(x, y, image::Rgb(px));
                let p = (smp.kpa[k] / 40.0).min(1.0);
                let q = [
                    px[0] as f32 * (1.0 - p) + 255.0 * p,
                    px[1] as f32 * (1.0 - p),
                    px[2] as f32 * (1.0 - p),
                ]
                .map(|v| v as u8);
                img.put_pixel(x + 224, y, image::Rgb(q));
            }
            img.save(root.join(format!("{name}_{i}.png"))).unwrap();
            println!(
                "{name} {i} ft {:?} bins max {}",
                smp.ft,
                smp.bins.iter().max().unwrap()
            );
        }
    }
}
