//! The AMX instructions the bf16 tile kernel (`amx.rs`) uses, twice: on
//! the CPU's tiles (`Hardware`, inline assembly) and on a model of them in
//! plain Rust (`Model`), which follows Intel's pseudo-code for each
//! instruction (rows and bytes per row from the configuration, loads that
//! zero what they do not fill, `tdpbf16ps`'s two products per float32 in
//! order, bf16 denormals read as zero, float32 denormals flushed). The
//! kernel's tile program is written once over [`Tiles`]; the model is how
//! it is tested on a CPU without AMX (`isa::emulate_amx`), and a check of
//! the hardware's results where there is AMX.
//!
//! Tiles are named by number (0..8) in const parameters, as the
//! instructions name them; the palette is 1 (8 tiles of at most 16 rows of
//! 64 bytes).

/// One thread's tile configuration: `ldtilecfg`'s 64-byte operand.
#[repr(C, align(64))]
pub(super) struct Config {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

impl Config {
    /// Palette 1 with tiles `0..8` of `rows[t]` rows of `colsb[t]` bytes.
    pub(super) const fn new(rows: [u8; 8], colsb: [u16; 8]) -> Config {
        let mut c = Config {
            palette: 1,
            start_row: 0,
            reserved: [0; 14],
            colsb: [0; 16],
            rows: [0; 16],
        };
        let mut t = 0;
        while t < 8 {
            c.rows[t] = rows[t];
            c.colsb[t] = colsb[t];
            t += 1;
        }
        c
    }
}

/// The tile instructions.
///
/// # Safety
/// Every method but `configure` needs `configure` called before on this
/// thread (and no `release` since); loads and stores read or write
/// `rows` rows of `colsb` bytes (the tile's configuration) at `stride`
/// bytes apart from `p`, which must be valid for that. `dp::<D, A, B>`
/// needs the shapes of a product: D `m x 4n` bytes, A `m x 4k`, B
/// `k x 4n`. The hardware needs the CPU's AMX and the OS's permission
/// (`isa::amx_permitted`).
pub(super) trait Tiles: 'static {
    unsafe fn configure(cfg: &Config);
    unsafe fn release();
    unsafe fn zero<const T: u8>();
    unsafe fn load<const T: u8>(p: *const u8, stride: usize);
    unsafe fn store<const T: u8>(p: *mut u8, stride: usize);
    unsafe fn dp<const D: u8, const A: u8, const B: u8>();
}

/// The CPU's tiles.
pub(super) struct Hardware;

#[cfg(target_arch = "x86_64")]
impl Tiles for Hardware {
    #[inline(always)]
    unsafe fn configure(cfg: &Config) {
        // SAFETY: the trait's contract (AMX permitted); `cfg` is a valid
        // 64-byte palette-1 configuration.
        unsafe {
            std::arch::asm!("ldtilecfg [{p}]", p = in(reg) cfg as *const Config,
                options(nostack, readonly, preserves_flags))
        }
    }
    #[inline(always)]
    unsafe fn release() {
        // SAFETY: the trait's contract.
        unsafe { std::arch::asm!("tilerelease", options(nostack, nomem, preserves_flags)) }
    }
    #[inline(always)]
    unsafe fn zero<const T: u8>() {
        // SAFETY: the trait's contract.
        unsafe {
            std::arch::asm!("tilezero tmm{t}", t = const T, options(nostack, nomem, preserves_flags))
        }
    }
    #[inline(always)]
    unsafe fn load<const T: u8>(p: *const u8, stride: usize) {
        // SAFETY: the trait's contract: `p` valid for the tile's rows.
        unsafe {
            std::arch::asm!("tileloadd tmm{t}, [{p} + {s} * 1]", t = const T, p = in(reg) p,
                s = in(reg) stride, options(nostack, readonly, preserves_flags))
        }
    }
    #[inline(always)]
    unsafe fn store<const T: u8>(p: *mut u8, stride: usize) {
        // SAFETY: the trait's contract: `p` valid for the tile's rows.
        unsafe {
            std::arch::asm!("tilestored [{p} + {s} * 1], tmm{t}", t = const T, p = in(reg) p,
                s = in(reg) stride, options(nostack, preserves_flags))
        }
    }
    #[inline(always)]
    unsafe fn dp<const D: u8, const A: u8, const B: u8>() {
        // SAFETY: the trait's contract: the tiles' shapes make a product.
        unsafe {
            std::arch::asm!("tdpbf16ps tmm{d}, tmm{a}, tmm{b}", d = const D, a = const A,
                b = const B, options(nostack, nomem, preserves_flags))
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
impl Tiles for Hardware {
    unsafe fn configure(_: &Config) {
        unreachable!("AMX runs only where `bf16_unit` says so")
    }
    unsafe fn release() {}
    unsafe fn zero<const T: u8>() {}
    unsafe fn load<const T: u8>(_: *const u8, _: usize) {}
    unsafe fn store<const T: u8>(_: *mut u8, _: usize) {}
    unsafe fn dp<const D: u8, const A: u8, const B: u8>() {}
}

/// The tiles modelled: one thread's eight tiles and their shapes.
pub(super) struct Model;

struct State {
    /// None until configured (a tile instruction then faults, as on the CPU).
    shape: Option<[(usize, usize); 8]>,
    data: [[u8; 1024]; 8],
}

thread_local! {
    static STATE: std::cell::RefCell<State> =
        const { std::cell::RefCell::new(State { shape: None, data: [[0; 1024]; 8] }) };
}

/// `f(shapes, tiles)` on this thread's modelled tiles, configured.
fn with_tiles<R>(f: impl FnOnce(&[(usize, usize); 8], &mut [[u8; 1024]; 8]) -> R) -> R {
    STATE.with(|s| {
        let s = &mut *s.borrow_mut();
        let shape = s
            .shape
            .as_ref()
            .expect("internal: a tile instruction before ldtilecfg (#UD on the CPU)");
        f(shape, &mut s.data)
    })
}

/// A bf16's value, denormals as zero (as `tdpbf16ps` reads its operands).
fn bf16_daz(bits: u16) -> f32 {
    let b = if bits & 0x7f80 == 0 {
        bits & 0x8000
    } else {
        bits
    };
    f32::from_bits(u32::from(b) << 16)
}

/// A float32 denormal flushed to zero of its sign (`tdpbf16ps`'s results).
fn ftz(x: f32) -> f32 {
    if x.is_subnormal() {
        0.0f32.copysign(x)
    } else {
        x
    }
}

fn f32_at(t: &[u8; 1024], row: usize, i: usize) -> f32 {
    f32::from_le_bytes(t[row * 64 + 4 * i..][..4].try_into().expect("4 bytes"))
}

fn bf16_at(t: &[u8; 1024], row: usize, i: usize) -> u16 {
    u16::from_le_bytes(t[row * 64 + 2 * i..][..2].try_into().expect("2 bytes"))
}

impl Tiles for Model {
    unsafe fn configure(cfg: &Config) {
        assert_eq!(cfg.palette, 1, "internal: tile palette");
        let shape = std::array::from_fn(|t| {
            let (rows, colsb) = (usize::from(cfg.rows[t]), usize::from(cfg.colsb[t]));
            assert!(
                rows <= 16 && colsb <= 64,
                "internal: tile {t} is {rows} x {colsb} B"
            );
            (rows, colsb)
        });
        STATE.with(|s| {
            let s = &mut *s.borrow_mut();
            s.shape = Some(shape);
            s.data = [[0; 1024]; 8];
        });
    }
    unsafe fn release() {
        STATE.with(|s| s.borrow_mut().shape = None);
    }
    unsafe fn zero<const T: u8>() {
        with_tiles(|_, d| d[usize::from(T)] = [0; 1024]);
    }
    unsafe fn load<const T: u8>(p: *const u8, stride: usize) {
        with_tiles(|shape, d| {
            let (rows, colsb) = shape[usize::from(T)];
            let t = &mut d[usize::from(T)];
            *t = [0; 1024];
            for r in 0..rows {
                // SAFETY: the trait's contract: `p + r*stride` valid for
                // `colsb` bytes for each configured row.
                let src = unsafe { std::slice::from_raw_parts(p.add(r * stride), colsb) };
                t[r * 64..r * 64 + colsb].copy_from_slice(src);
            }
        });
    }
    unsafe fn store<const T: u8>(p: *mut u8, stride: usize) {
        with_tiles(|shape, d| {
            let (rows, colsb) = shape[usize::from(T)];
            let t = &d[usize::from(T)];
            for r in 0..rows {
                // SAFETY: as for `load`, for writes.
                let dst = unsafe { std::slice::from_raw_parts_mut(p.add(r * stride), colsb) };
                dst.copy_from_slice(&t[r * 64..r * 64 + colsb]);
            }
        });
    }
    unsafe fn dp<const D: u8, const A: u8, const B: u8>() {
        with_tiles(|shape, d| {
            let (sd, sa, sb) = (
                shape[usize::from(D)],
                shape[usize::from(A)],
                shape[usize::from(B)],
            );
            let (m, n, k) = (sd.0, sd.1 / 4, sa.1 / 4);
            assert!(
                D != A && D != B && sa.0 == m && sb.0 == k && sb.1 == sd.1 && sd.1 % 4 == 0,
                "internal: tdpbf16ps of tiles {D} {sd:?}, {A} {sa:?}, {B} {sb:?} (#UD on the CPU)"
            );
            let (a, b) = (d[usize::from(A)], d[usize::from(B)]);
            let c = &mut d[usize::from(D)];
            for i in 0..m {
                let mut row: [f32; 16] = std::array::from_fn(|j| f32_at(c, i, j));
                for p in 0..k {
                    let (a0, a1) = (
                        bf16_daz(bf16_at(&a, i, 2 * p)),
                        bf16_daz(bf16_at(&a, i, 2 * p + 1)),
                    );
                    for (j, x) in row.iter_mut().take(n).enumerate() {
                        *x += a0 * bf16_daz(bf16_at(&b, p, 2 * j));
                        *x += a1 * bf16_daz(bf16_at(&b, p, 2 * j + 1));
                    }
                }
                // the row written as far as the tile is wide, the rest zeroed
                let out = &mut c[i * 64..i * 64 + 64];
                out.fill(0);
                for (j, x) in row.iter().take(n).enumerate() {
                    out[4 * j..4 * j + 4].copy_from_slice(&ftz(*x).to_le_bytes());
                }
            }
        });
    }
}

const _: () = assert!(std::mem::size_of::<Config>() == 64);

#[cfg(test)]
mod tests {
    use super::*;

    /// A 16-bit bf16 of a float32 (truncated: the values below are exact).
    fn bf(x: f32) -> u16 {
        (x.to_bits() >> 16) as u16
    }

    /// The model's `tdpbf16ps` against the product written out: C (m x n)
    /// += A (m x 2k bf16) B (k rows of n pairs) on tiles narrower and
    /// shorter than the 16 x 64 bytes at most, A loaded at a stride wider
    /// than its rows.
    #[test]
    fn the_model_multiplies_as_the_pseudo_code_says() {
        let (m, n, k) = (5, 3, 4);
        let cfg = Config::new(
            [m as u8, m as u8, k as u8, 16, 16, 16, 16, 16],
            [4 * n as u16, 4 * k as u16, 4 * n as u16, 64, 64, 64, 64, 64],
        );
        // A at a stride of 40 bytes (20 bf16 per row, 2k = 8 used)
        let a: Vec<u16> = (0..m * 20).map(|i| bf((i % 7) as f32 - 3.0)).collect();
        let b: Vec<u16> = (0..k * 2 * n).map(|i| bf((i % 5) as f32 * 0.5)).collect();
        let c0: Vec<f32> = (0..m * n).map(|i| i as f32).collect();
        let mut c = vec![0f32; m * n];
        // SAFETY: the model reads and writes the slices within their lengths
        // at the strides given (rows x bytes of the configuration).
        unsafe {
            Model::configure(&cfg);
            Model::load::<0>(c0.as_ptr().cast(), 4 * n);
            Model::load::<1>(a.as_ptr().cast(), 40);
            Model::load::<2>(b.as_ptr().cast(), 4 * n);
            Model::dp::<0, 1, 2>();
            Model::store::<0>(c.as_mut_ptr().cast(), 4 * n);
            Model::release();
        }
        let v = |x: u16| f32::from_bits(u32::from(x) << 16);
        for i in 0..m {
            for j in 0..n {
                let mut want = c0[i * n + j];
                for p in 0..k {
                    want += v(a[i * 20 + 2 * p]) * v(b[p * 2 * n + 2 * j]);
                    want += v(a[i * 20 + 2 * p + 1]) * v(b[p * 2 * n + 2 * j + 1]);
                }
                assert_eq!(c[i * n + j], want, "C[{i}][{j}]");
            }
        }
    }

    #[test]
    fn operands_read_denormals_as_zero_and_results_flush_them() {
        assert_eq!(bf16_daz(0x0001), 0.0);
        assert!(bf16_daz(0x8001).is_sign_negative() && bf16_daz(0x8001) == 0.0);
        assert_eq!(bf16_daz(0x3f80), 1.0);
        assert_eq!(ftz(f32::from_bits(1)), 0.0);
        assert_eq!(ftz(f32::MIN_POSITIVE), f32::MIN_POSITIVE);
    }

    #[test]
    #[should_panic(expected = "before ldtilecfg")]
    fn a_tile_instruction_before_the_configuration_faults() {
        // SAFETY: the model checks the configuration before it touches memory.
        unsafe { Model::zero::<0>() }
    }

    #[test]
    #[should_panic(expected = "#UD")]
    fn a_product_of_mismatched_tiles_faults() {
        let cfg = Config::new([16, 16, 8, 16, 16, 16, 16, 16], [64; 8]);
        // SAFETY: as above; no memory is read.
        unsafe {
            Model::configure(&cfg);
            Model::dp::<0, 1, 2>();
        }
    }
}
