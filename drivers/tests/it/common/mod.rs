//! The contact world the controller tests share: two fingertip pressure
//! blobs as the network would output them.

use drivers::control::Estimate;
use drivers::pressure::{BIN_VALUES_KPA, bin_of};
use drivers::sim::stretch::SimStretch;

pub const W: usize = 112;

/// Two fingertip blobs at fixed image places (the camera rides on the
/// gripper) `sep` px either side of column 56, row 70, with amplitude
/// `amp` kPa; quantised to the bin values the network outputs.
pub fn blobs(amp: f64, sep: f64, fz: f64) -> Estimate {
    let mut kpa = vec![0f32; W * W];
    for y in 0..W {
        for x in 0..W {
            let mut p = 0.0;
            for c in [56.0 - sep, 56.0 + sep] {
                let d2 = (x as f64 - c).powi(2) + (y as f64 - 70.0).powi(2);
                p += amp * (-d2 / 32.0).exp();
            }
            kpa[y * W + x] = BIN_VALUES_KPA[bin_of(p)] as f32;
        }
    }
    Estimate {
        kpa,
        width: W,
        height: W,
        ft: [0.0, 0.0, fz, 0.0, 0.0, 0.0],
    }
}

pub const TABLE_Z: f64 = 0.86;

/// The grasp world: fingertips sink into a table below z = 0.86 m.
pub fn grasp_world(r: &SimStretch) -> Estimate {
    let depth = (TABLE_Z - r.lift.pos).max(0.0);
    let sep = (10.0 + 0.3 * (r.gripper.pos + 50.0)).max(12.0);
    blobs(5000.0 * depth, sep, 2000.0 * depth)
}
