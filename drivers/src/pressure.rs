//! Sensel units and the reference's pressure binning (docs/data.md).

/// Sensel counts per newton (`SENSEL_COUNTS_TO_NEWTON`).
pub const COUNTS_PER_NEWTON: f64 = 1736.0;
/// Sensel cell pitch in metres.
pub const PIXEL_PITCH_M: f64 = 0.00125;
/// Sensel Morph frame size (rows, columns).
pub const SENSEL_SHAPE: (usize, usize) = (105, 185);
/// Bin lower edges in kPa (`FORCE_THRESHOLDS`).
pub const THRESHOLDS_KPA: [f64; 9] = [0.0, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0];
/// The value of each bin (`classes_to_scalar`).
pub const BIN_VALUES_KPA: [f64; 9] = [0.0, 0.75, 1.5, 3.0, 6.0, 12.0, 24.0, 48.0, 80.0];
/// Contact when the pressure exceeds this (kPa, `CONTACT_THRESH`).
pub const CONTACT_KPA: f64 = 1.0;

/// Counts to kPa (negative values clamped to 0): counts / 1736 / pitch² / 1000.
pub fn counts_to_kpa(counts: f64) -> f64 {
    (counts / COUNTS_PER_NEWTON / (PIXEL_PITCH_M * PIXEL_PITCH_M) / 1000.0).max(0.0)
}

/// Newtons carried by one cell at `kpa`.
pub fn cell_force_n(kpa: f64) -> f64 {
    kpa * 1000.0 * PIXEL_PITCH_M * PIXEL_PITCH_M
}

/// The largest bin whose threshold `kpa` reaches (ties go up).
pub fn bin_of(kpa: f64) -> usize {
    THRESHOLDS_KPA.iter().rposition(|&t| kpa >= t).unwrap_or(0)
}
