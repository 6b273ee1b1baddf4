//! Fixed convolution cases that reach every branch of every convolution
//! kernel, with shapes derived from the kernels' own tile constants
//! (`tensor::ops::conv::tiles`), so they keep covering when a constant
//! changes. Each case states the branch it is for and the kernels it must
//! be routed to (checked with `conv2d_plan`, so a routing change that
//! would leave a branch untested fails loudly).
//!
//! How the branches are covered:
//! * direct (`ops/conv/direct.rs`), each case checking the layout it is
//!   for (`direct_layout`): the forward along output rows (maps about a
//!   whole number of tiles wide) with a pair and a single tile per row,
//!   whole or partial (`wo = PAIR + LANES`, `PAIR + LANES - 1`), and a
//!   partial pair (`wo = 2*PAIR - 2`); the forward over the flat run with
//!   several `CHUNK`s, the last ending in a partial pair, and runs ending
//!   in a whole single tile, a partial one and whole pairs (AVX-512 f32 has
//!   the pairs; f64 and the other instruction sets run single tiles, see
//!   `isa_paths`); output channels not a multiple of the register block
//!   (`og = OB + 1`), `og = MAX_OG` (and the flipped forward's og' = 1);
//!   the input gradient as the forward of the flipped kernel at stride 1,
//!   and per stride phase (`phases.rs`) at other strides and where the
//!   padding exceeds `k - 1`: phases of 2x2, 2x1, 1x2 and 1x1 taps
//!   (3x3 at stride 2), phases no tap reaches (2x2 at stride 3), row
//!   phases with no row (a one-row input) and column phases with no
//!   column (a one-column input), odd widths (the interleave's last
//!   column), stride 3 (its general interleave); tap counts with a
//!   remainder over `WT` (27, 9 taps: asserted), in the plain loop, AVX2's
//!   tile (in pairs of taps) and AVX-512's;
//!   several weight-gradient blocks, the last partial; the loads of each
//!   phase split: stride 1, column stride 2 with even and odd widths (in
//!   pairs), a one-column input at stride 2 and stride 3 with dilation 2
//!   (the general split), row stride 2 with column stride 1 and the
//!   reverse; the batch loop of the weight gradient (n = 2); the
//!   forward of one-group convolutions of at most `DIRECT_FEW_CHANNELS`
//!   inputs (the stem's, along rows and over the flat run; their gradients
//!   are im2col's). A forward job takes a part of a group's channel blocks
//!   where (image, group) pairs are fewer than threads: the direct cases
//!   also run on 1, 2 and 3 threads
//!   (`direct_forward_split_on_one_to_three_threads`), which reaches parts
//!   along rows and over the flat run, the last part partial. The same
//!   cases run as bf16 convolutions (`check_all_bf16`): on a CPU with
//!   AVX-512-BF16 they reach the pair tiles of the unit (forward and input
//!   gradient in channel pairs, groups of even and odd channel counts; the
//!   weight gradient in pairs of outputs, whose blocks of `PAIR` outputs
//!   the several-blocks case reaches), on the float32 fallback otherwise
//!   (`isa_paths` runs both).
//! * shifted (`ops/conv/shifted.rs`): a grid of more than `SHIFTED_TILE`
//!   columns (two tiles, the second partial) in the forward and weight
//!   gradient, with the weight gradient's per-thread splits; the input
//!   gradient as a flipped convolution and, when padding exceeds
//!   `dilation*(k-1)`, the scatter path in both its sequential-jobs and
//!   parallel-product modes; grouped convolutions with more than `MAX_OG`
//!   channels per group.
//! * winograd (`ops/conv/winograd.rs`): odd heights and widths (the last
//!   tile row and column clipped) and even ones, more than one `WINOGRAD_JOB` of tiles
//!   with a job spanning two images and a partial last job, and the same
//!   for the weight gradient's chunks of `WINOGRAD_WGRAD_JOB`; input and
//!   output channel counts at and just above `WINOGRAD_MIN_CHANNELS`, and
//!   one below it and a map just under `WINOGRAD_MIN_MAP` (both routed to
//!   shifted). The float32 forward and input gradient run F(4x4, 3x3)
//!   (`winograd4.rs`): the same cases give sides 1, 2, 3 and 0 past a
//!   multiple of 4 (clipped tile rows and columns, the last input column
//!   read), and one more case several jobs of `winograd4_job_tiles`, one
//!   spanning two images and the last short; its float32 results are
//!   checked against the bound derived at `winograd4_bound`. Its maps are
//!   too large for element-by-element central differences in reasonable
//!   time: its gradients are checked against the f64 loops of `conv_ref`
//!   (whose formulas the other cases check against central differences).
//! * direct's float32 3x3 input gradient at stride 2, padding 1
//!   (`ops/conv/stride2.rs`), which takes the cases of that geometry above
//!   in float32 (their phase route runs in f64 and bf16): its own cases
//!   give output widths under one `STRIDE2_LANES` tile (a partial upper
//!   half of the interleaved store), of exactly one (both halves whole)
//!   and of three (the last under half a tile, no upper store), odd and
//!   even input sides (the last odd row clipped), a partial and whole
//!   `STRIDE2_OB` channel blocks; `check` asserts that they reach it.
//!   AVX2's tile holds half the lanes and channels, so the same cases
//!   give it a partial and whole lower and upper half and one, two and
//!   five tiles per row; `isa_paths` runs them on every instruction set
//!   and compares the bits.
//! * im2col (`ops/conv/im2col.rs`): more than `IM2COL_TILE_COLS` output
//!   columns (several row tiles, the last partial) for the column path and
//!   the pointwise one (one product per image forward, tiles in its weight
//!   gradient), strided 1x1 (whose forward is the pointwise one of the
//!   subsampled input: at stride 2, and at strides (3, 2) with odd sides,
//!   grouped, n = 2), pointwise with enough jobs to run sequentially, rows with no tap inside the
//!   input and rows entirely in the padding, grouped with more than
//!   `MAX_OG` channels per group at stride 2, enough jobs to run the
//!   products sequentially; the weight gradient's three ways of adding its
//!   splits (one per group; a single group's into the first; several
//!   groups') depend on the thread count: its cases also run on 1 and 3
//!   threads (`im2col_weight_gradient_on_one_to_three_threads`).
//! * batch-wide gradients (maps of at most `SMALL_MAP` pixels, n > 1):
//!   dense 3x3, pointwise, strided, grouped (on a map of
//!   `GROUPED_SMALL_MAP` pixels, where the forward is batch-wide too: of
//!   at most `MAX_OG` channels per group, more at stride 2, more at stride
//!   1 with dilation 2; and per image on one just above), and
//!   more channels than one parallel chunk of column rows; the im2col forward batch-wide on
//!   maps of fewer than `NARROW` pixels (pointwise, 1x1 stride 2, grouped
//!   3x3 stride 2) and per image on a map of `NARROW`.
//! * the transposed narrow product (`ops/matmul.rs`): fewer than `NARROW`
//!   output columns, at least twice as many rows, K >= `NARROW_MIN_K`.

use super::bf16_conv::abs;
use super::conv_ref::Shapes;
use super::winograd_magnitudes::{F4, flipped};
use tensor::gradcheck::{Tolerance, assert_close, check_gradients, random};
use tensor::ops::conv::tiles::*;
use tensor::{Conv2dParams, ConvKernel, ConvPlan, DType, conv2d_plan};

use ConvKernel::{Direct, Im2col, Im2colBatched as Batched, Shifted, Winograd};

pub struct Case {
    pub name: &'static str,
    pub s: Shapes,
    pub plan: [ConvKernel; 3],
    /// checked against central differences too (not for cases so large
    /// that the element-by-element differences take minutes: those are
    /// checked against the f64 loops only)
    pub fd: bool,
    /// for direct cases: what the layout must be for the branch named
    pub layout: Option<fn(&DirectLayout) -> bool>,
}

impl Case {
    fn loops_only(self) -> Case {
        Case { fd: false, ..self }
    }
    fn direct(self, layout: fn(&DirectLayout) -> bool) -> Case {
        Case {
            layout: Some(layout),
            ..self
        }
    }
}

fn p(stride: usize, padding: usize, dilation: usize, groups: usize) -> Conv2dParams {
    Conv2dParams::new(stride, padding, dilation, groups)
}

fn case(
    name: &'static str,
    x: [usize; 4],
    w: [usize; 4],
    p: Conv2dParams,
    plan: [ConvKernel; 3],
) -> Case {
    Case {
        name,
        s: Shapes { x, w, p },
        plan,
        fd: true,
        layout: None,
    }
}

/// Input width giving `wo` outputs for a k-tap kernel at stride s, padding pad, dilation d.
fn width_for(wo: usize, k: usize, s: usize, pad: usize, d: usize) -> usize {
    (wo - 1) * s + d * (k - 1) + 1 - 2 * pad
}

pub fn cases() -> Vec<Case> {
    let (l, ob, mog) = (DIRECT_LANES, DIRECT_OB, DIRECT_MAX_OG);
    let (s2l, s2b) = (STRIDE2_LANES, STRIDE2_OB);
    // the 27- and 9-tap cases below must leave a remainder over the
    // weight-gradient tile's taps
    const { assert!(!27usize.is_multiple_of(DIRECT_WT) && !9usize.is_multiple_of(DIRECT_WT)) };
    // the fewest input channels a one-group convolution with more than one
    // tap takes to a GEMM rather than the direct forward
    let few = DIRECT_FEW_CHANNELS + 1;
    let side = |px: usize| (px as f64).sqrt() as usize; // largest square map within px
    let dd = [Direct, Direct, Direct];
    // im2col: a map of more than TILE_COLS outputs, wo = 40 columns per row
    let (t_wo, t_ho) = (40, IM2COL_TILE_COLS / 40 + 3);
    // shifted: a padded grid of more than SHIFTED_TILE columns (wp = 42)
    let s_h = SHIFTED_TILE / 42 + 3;
    // the smallest square map above SMALL_MAP, so n > 1 stays per image
    let big = side(SMALL_MAP) + 1;
    // the largest square output map of batch-wide grouped gradients
    let gsmall = side(GROUPED_SMALL_MAP);
    // winograd: an odd side whose maps are large enough (and above
    // SMALL_MAP), with more than one job of tiles per image and not a whole
    // number of jobs in two; and a map one row short of the smallest
    let jobs = WINOGRAD_JOB.max(WINOGRAD_WGRAD_JOB);
    let wg_h = (big.max(side(WINOGRAD_MIN_MAP)).max(side(jobs) * 2) + 1) | 1;
    let wg_small = WINOGRAD_MIN_MAP.div_ceil(side(WINOGRAD_MIN_MAP) + 1) - 1;
    // winograd F(4x4): two images of (s + 1)² tiles (sides 4s + 1, 4s + 3)
    // in several jobs, one across the images' boundary, the last one short
    let w4_s = (side(WINOGRAD_MIN_MAP.max(SMALL_MAP + 1)) / 4..)
        .find(|s| {
            let per = (s + 1) * (s + 1);
            let job = winograd4_job_tiles(2 * per);
            job < per && per % job != 0 && (2 * per) % job != 0
        })
        .expect("some side");
    // direct over the flat run (8-wide maps: 10 columns per output row): more
    // than one CHUNK, the last ending in a partial pair (len % PAIR > LANES)
    let flat_h = (DIRECT_CHUNK / 10 + 1..)
        .find(|h| (h * 10) % DIRECT_PAIR > l)
        .expect("some height");
    // a 3-row map longer than one weight-gradient block, not a multiple of it
    let wb = direct_layout(&[2, 4, 3, 8], &[4, 2, 3, 3], p(1, 1, 1, 2)).weight_block;
    let wb_w = wb / 3 + 5;
    vec![
        case(
            "direct along rows: a pair and a partial single tile per row, og = OB+1, 27 taps, stride 1",
            [2, 2 * 3, 3, DIRECT_PAIR + l - 1],
            [2 * (ob + 1), 3, 3, 3],
            p(1, 1, 1, 2),
            dd,
        )
        .direct(|l| l.by_rows),
        case(
            "direct along rows: a pair and a whole single tile per row",
            [1, 2 * 2, 2, DIRECT_PAIR + l],
            [2 * ob, 2, 3, 3],
            p(1, 1, 1, 2),
            dd,
        )
        .direct(|l| l.by_rows),
        case(
            "direct along rows: a whole pair and a partial one per row",
            [1, 2 * 2, 2, 2 * DIRECT_PAIR - 2],
            [2 * ob, 2, 3, 3],
            p(1, 1, 1, 2),
            dd,
        )
        .direct(|l| l.by_rows),
        case(
            "direct over the flat run: several CHUNKs, the last ending in a partial pair",
            [1, 2 * 2, flat_h, 8],
            [2 * (ob + 1), 2, 3, 3],
            p(1, 1, 1, 2),
            dd,
        )
        .direct(|l| !l.by_rows && l.len > DIRECT_CHUNK && l.len % DIRECT_PAIR > DIRECT_LANES),
        case(
            "direct over the flat run: ending in a whole single tile (8x8 map), n = 2",
            [2, 2 * 2, 8, 8],
            [2 * ob, 2, 3, 3],
            p(1, 1, 1, 2),
            dd,
        )
        .direct(|l| !l.by_rows && l.len % DIRECT_PAIR == DIRECT_LANES),
        case(
            "direct over the flat run: ending in a partial single tile",
            [1, 2 * 2, 7, 8],
            [2 * ob, 2, 3, 3],
            p(1, 1, 1, 2),
            dd,
        )
        .direct(|l| !l.by_rows && (1..DIRECT_LANES).contains(&(l.len % DIRECT_PAIR))),
        case(
            "direct over the flat run: whole pairs",
            [1, 2 * 2, 8, 10],
            [2 * ob, 2, 3, 3],
            p(1, 1, 1, 2),
            dd,
        )
        .direct(|l| !l.by_rows && l.len % DIRECT_PAIR == 0),
        case(
            "direct: several weight-gradient blocks, the last partial; n = 2",
            [2, 2 * 2, 3, wb_w],
            [2 * 2, 2, 3, 3],
            p(1, 1, 1, 2),
            dd,
        )
        .loops_only()
        .direct(|l| l.len > l.weight_block && l.len % l.weight_block != 0),
        case(
            "direct: og = MAX_OG, 9 taps, stride 2",
            [1, 2, 5, 2 * (l + 1)],
            [2 * mog, 1, 3, 3],
            p(2, 1, 1, 2),
            dd,
        ),
        case(
            "direct: og = MAX_OG at stride 1 (input gradient by the forward kernel, og' = 1)",
            [1, 2, 4, l + 1],
            [2 * mog, 1, 3, 3],
            p(1, 1, 1, 2),
            dd,
        ),
        case(
            "direct: stride 1 with padding > k-1 (input gradient by one phase, not whole)",
            [1, 2 * 2, 3, l - 2],
            [2 * (ob + 1), 2, 3, 3],
            p(1, 3, 1, 2),
            dd,
        ),
        case(
            "direct: stride 2, odd padding, even width (the load in pairs), n = 2",
            [2, 2 * 4, 9, 2 * (l + 2)],
            [2 * 2 * ob, 4, 3, 3],
            p(2, 1, 1, 2),
            dd,
        ),
        case(
            "direct: stride 2, odd width (the load in pairs and a last column)",
            [1, 3 * 2, 7, width_for(l + 2, 3, 2, 1, 1) + 1],
            [3 * 3, 2, 3, 3],
            p(2, 1, 1, 3),
            dd,
        ),
        case(
            "direct: stride 2 on a one-column input (the general split)",
            [1, 2 * 2, 5, 1],
            [2 * 2, 2, 3, 3],
            p(2, 1, 1, 2),
            dd,
        ),
        case(
            "direct: stride 3, dilation 2, even padding (the general split)",
            [1, 2 * 2, 9, width_for(l + 1, 3, 3, 2, 2)],
            [2 * 3, 2, 3, 3],
            p(3, 2, 2, 2),
            dd,
        ),
        case(
            "direct: 2x2 kernel at stride 3 (phases no tap reaches get zeros)",
            [1, 2 * 2, 7, 2 * l + 1],
            [2 * 2, 2, 2, 2],
            p(3, 0, 1, 2),
            dd,
        ),
        case(
            "direct: stride 2 on a one-row input (row phases with no rows)",
            [1, 2 * 2, 1, l + 3],
            [2 * 2, 2, 3, 3],
            p(2, 1, 1, 2),
            dd,
        ),
        case(
            "direct: row stride 2, column stride 1 (row phases only)",
            [1, 2 * 2, 9, l + 3],
            [2 * ob, 2, 3, 3],
            Conv2dParams {
                stride: (2, 1),
                ..p(1, 1, 1, 2)
            },
            dd,
        ),
        case(
            "direct: row stride 1, column stride 2 (column phases only)",
            [1, 2 * 2, 5, 2 * l + 3],
            [2 * ob, 2, 3, 3],
            Conv2dParams {
                stride: (1, 2),
                ..p(1, 1, 1, 2)
            },
            dd,
        ),
        case(
            "direct: one group of FEW_CHANNELS inputs, 7x7 stride 2 (the stem's forward), 2 OB + 1 outputs",
            [1, DIRECT_FEW_CHANNELS, 9, width_for(DIRECT_PAIR, 7, 2, 3, 1)],
            [2 * ob + 1, DIRECT_FEW_CHANNELS, 7, 7],
            p(2, 3, 1, 1),
            [Direct, Im2col, Im2col],
        )
        .direct(|l| l.by_rows),
        case(
            "direct: one group of 1 input over the flat run, 3x3 stride 1, n = 2",
            [2, 1, 7, 8],
            [ob + 1, 1, 3, 3],
            p(1, 1, 1, 1),
            [Direct, Batched, Batched],
        )
        .direct(|l| !l.by_rows),
        case(
            "batch-wide: grouped og = OB+1 (a direct one above GROUPED_SMALL_MAP), all three passes",
            [2, 2 * 2, gsmall, gsmall],
            [2 * (ob + 1), 2, 3, 3],
            p(1, 1, 1, 2),
            [Im2col, Batched, Batched],
        ),
        // the float32 3x3 stride-2 input gradient (`stride2.rs`): output
        // widths below, at and past STRIDE2_LANES, odd and even input sides
        case(
            "stride-2 input gradient: one partial tile per row (a partial upper half), odd sides, a partial channel block, n = 2",
            [2, 2 * (s2b + 1), 9, 2 * s2l - 3],
            [2 * 3, s2b + 1, 3, 3],
            p(2, 1, 1, 2),
            dd,
        ),
        case(
            "stride-2 input gradient: whole tiles (both halves whole), even sides, two whole channel blocks",
            [1, 2 * 2 * s2b, 4, 2 * s2l],
            [2 * 5, 2 * s2b, 3, 3],
            p(2, 1, 1, 2),
            dd,
        ),
        case(
            "stride-2 input gradient: three tiles per row, the last under half a tile, og = MAX_OG",
            [1, 2 * s2b, 6, 4 * s2l + 6],
            [2 * mog, s2b, 3, 3],
            p(2, 1, 1, 2),
            dd,
        )
        .loops_only(),
        case(
            "winograd: jobs spanning two images, the last partial; odd sides (clipped tiles)",
            [2, WINOGRAD_MIN_CHANNELS, wg_h, wg_h + 2],
            [WINOGRAD_MIN_CHANNELS + 3, WINOGRAD_MIN_CHANNELS, 3, 3],
            p(1, 1, 1, 1),
            [Winograd; 3],
        )
        .loops_only(),
        case(
            "winograd F(4x4): several jobs, one spanning two images, the last short",
            [2, WINOGRAD_MIN_CHANNELS, 4 * w4_s + 1, 4 * w4_s + 3],
            [WINOGRAD_MIN_CHANNELS + 1, WINOGRAD_MIN_CHANNELS, 3, 3],
            p(1, 1, 1, 1),
            [Winograd; 3],
        )
        .loops_only(),
        case(
            "winograd: even sides (the last tiles read the last input column and row)",
            [1, WINOGRAD_MIN_CHANNELS + 1, wg_h - 1, wg_h + 1],
            [WINOGRAD_MIN_CHANNELS, WINOGRAD_MIN_CHANNELS + 1, 3, 3],
            p(1, 1, 1, 1),
            [Winograd; 3],
        )
        .loops_only(),
        case(
            "shifted: a dense 3x3 map one row too small for Winograd",
            [1, WINOGRAD_MIN_CHANNELS, wg_small, wg_small + 1],
            [WINOGRAD_MIN_CHANNELS, WINOGRAD_MIN_CHANNELS, 3, 3],
            p(1, 1, 1, 1),
            [Shifted; 3],
        )
        .loops_only(),
        case(
            "shifted: a dense 3x3 with one channel too few for Winograd",
            [
                1,
                WINOGRAD_MIN_CHANNELS - 1,
                side(WINOGRAD_MIN_MAP),
                side(WINOGRAD_MIN_MAP),
            ],
            [WINOGRAD_MIN_CHANNELS, WINOGRAD_MIN_CHANNELS - 1, 3, 3],
            p(1, 1, 1, 1),
            [Shifted; 3],
        )
        .loops_only(),
        case(
            "shifted: two grid tiles (second partial), weight-gradient splits",
            [1, few, s_h, 40],
            [3, few, 3, 3],
            p(1, 1, 1, 1),
            [Shifted; 3],
        ),
        case(
            "shifted: grouped with og = MAX_OG+1, asymmetric dilation",
            [1, 2 * 2, 6, 7],
            [2 * (mog + 1), 2, 3, 2],
            Conv2dParams {
                dilation: (2, 1),
                ..p(1, 1, 1, 2)
            },
            [Shifted; 3],
        ),
        case(
            "shifted: input gradient by scatter (padding > k-1), parallel products",
            [1, 3, 9, 11],
            [4, 3, 1, 1],
            p(1, 1, 1, 1),
            [Shifted; 3],
        ),
        case(
            "shifted: input gradient by scatter, sequential jobs (n*g >= 2*threads)",
            [4, 2 * 2, big, big],
            [2 * (mog + 1), 2, 2, 2],
            p(1, 2, 1, 2),
            [Shifted; 3],
        ),
        case(
            "im2col: several row tiles (last partial), 3x3 stride 2",
            [1, few, 2 * t_ho, 2 * t_wo],
            [3, few, 3, 3],
            p(2, 1, 1, 1),
            [Im2col; 3],
        ),
        case(
            "im2col: pointwise past TILE_COLS outputs (one product forward, row tiles in the weight gradient)",
            [1, 3, t_ho, t_wo],
            [4, 3, 1, 1],
            p(1, 0, 1, 1),
            [Im2col; 3],
        ),
        case(
            "im2col: 1x1 stride 2, several row tiles",
            [1, 2, 2 * t_ho - 1, 2 * t_wo - 1],
            [3, 2, 1, 1],
            p(2, 0, 1, 1),
            [Im2col; 3],
        ),
        case(
            "im2col: 1x1 at strides (3, 2), odd sides, two groups of MAX_OG+1 outputs, n = 2 (the subsampled pointwise forward)",
            [2, 2 * 2, 3 * big - 1, 2 * big - 1],
            [2 * (mog + 1), 2, 1, 1],
            Conv2dParams {
                stride: (3, 2),
                ..p(1, 0, 1, 2)
            },
            [Im2col; 3],
        ),
        case(
            "im2col: pointwise, sequential products (jobs >= 2*threads)",
            [4, 3, big, big],
            [5, 3, 1, 1],
            p(1, 0, 1, 1),
            [Im2col; 3],
        ),
        case(
            "im2col: rows in the padding and rows with no tap inside the input",
            [1, few, 3, 2],
            [3, few, 3, 3],
            p(2, 3, 3, 1),
            [Im2col; 3],
        ),
        case(
            "im2col: grouped with og = MAX_OG+1, stride 2",
            [1, 2 * 2, 7, 7],
            [2 * (mog + 1), 2, 3, 3],
            p(2, 1, 1, 2),
            [Im2col; 3],
        ),
        case(
            "im2col: grouped, n = 2 (with 3 threads: several splits of several groups)",
            [2, 2 * 2, 2 * big, 2 * big],
            [2 * (mog + 1), 2, 3, 3],
            p(2, 1, 1, 2),
            [Im2col; 3],
        )
        .loops_only(),
        case(
            "im2col: sequential products (jobs >= 2*threads), 1x1 stride 2",
            [4, 2, 2 * big - 1, 2 * big - 1],
            [3, 2, 1, 1],
            p(2, 0, 1, 1),
            [Im2col; 3],
        ),
        case(
            "batch-wide: dense 3x3, more channels than one chunk of column rows",
            [2, 20, 4, 4],
            [4, 20, 3, 3],
            p(1, 1, 1, 1),
            [Shifted, Batched, Batched],
        ),
        case(
            "batch-wide: pointwise (the forward batch-wide too on the packed kernel)",
            [3, 5, 4, 5],
            [6, 5, 1, 1],
            p(1, 0, 1, 1),
            [Im2col, Batched, Batched],
        ),
        case(
            "batch-wide: 1x1 stride 2 (the forward batch-wide through the column matrices)",
            [2, 6, 7, 9],
            [5, 6, 1, 1],
            p(2, 0, 1, 1),
            [Im2col, Batched, Batched],
        ),
        case(
            "batch-wide gradients, the forward per image: 1x1 stride 2 onto NARROW pixels",
            [2, 3, 2 * side(NARROW) - 1, 2 * side(NARROW) - 1],
            [4, 3, 1, 1],
            p(2, 0, 1, 1),
            [Im2col, Batched, Batched],
        ),
        case(
            "batch-wide: 3x3 stride 2, grouped og = MAX_OG+1, GROUPED_SMALL_MAP pixels",
            [2, 2 * 3, 2 * gsmall - 1, 2 * gsmall - 1],
            [2 * (mog + 1), 3, 3, 3],
            p(2, 1, 1, 2),
            [Im2col, Batched, Batched],
        ),
        case(
            "batch-wide: 3x3 stride 1 dilation 2, grouped og = MAX_OG+1 (shifted above GROUPED_SMALL_MAP)",
            [2, 2 * 3, gsmall, gsmall],
            [2 * (mog + 1), 3, 3, 3],
            p(1, 2, 2, 2),
            [Im2col, Batched, Batched],
        ),
        case(
            "per image in a batch: 3x3 stride 2, grouped og = MAX_OG+1, a map above GROUPED_SMALL_MAP",
            [2, 2 * 3, 2 * gsmall + 1, 2 * gsmall + 1],
            [2 * (mog + 1), 3, 3, 3],
            p(2, 1, 1, 2),
            [Im2col; 3],
        ),
        case(
            "narrow product: pointwise with fewer than NARROW columns",
            [1, NARROW_MIN_K, 4, 4],
            [2 * 16 + 3, NARROW_MIN_K, 1, 1],
            p(1, 0, 1, 1),
            [Im2col; 3],
        ),
    ]
}

fn plan_of(c: &Case) -> [ConvKernel; 3] {
    let ConvPlan {
        forward,
        input_grad,
        weight_grad,
    } = conv2d_plan(&c.s.x, &c.s.w, c.s.p);
    [forward, input_grad, weight_grad]
}

fn err<'a>(c: &'a Case, what: &str) -> impl Fn(String) -> String + 'a {
    let what = what.to_string();
    move |e| format!("{}: {what}: {e}", c.name)
}

/// Forward (f64 and f32) and the three gradients (f64 and f32) against the
/// loops of `conv_ref`, and with `finite_differences` the gradients
/// against central differences too.
pub fn check(c: &Case, finite_differences: bool) -> Result<(), String> {
    let got = plan_of(c);
    if got != c.plan {
        return Err(format!(
            "{}: routed to {got:?}, the case is for {:?}",
            c.name, c.plan
        ));
    }
    if let Some(ok) = c.layout {
        let l = direct_layout(&c.s.x, &c.s.w, c.s.p);
        if !ok(&l) {
            return Err(format!("{}: the direct layout is {l:?}", c.name));
        }
    }
    let s = &c.s;
    let stride2 = c.name.starts_with("stride-2 input gradient");
    if stride2 && !stride2_applies(&s.x, &s.w, s.p) {
        return Err(format!("{}: not on the stride-2 kernel", c.name));
    }
    let out = s.out();
    if c.name.starts_with("narrow") && out[2] * out[3] >= NARROW {
        return Err(format!("{}: {out:?} is not narrow", c.name));
    }
    if c.name.contains("forward per image") && out[2] * out[3] < NARROW {
        return Err(format!("{}: {out:?} has fewer than NARROW pixels", c.name));
    }
    let x = random(&s.x, 11);
    let w = random(&s.w, 12);
    let b = random(&[s.w[0]], 13);
    let gy = random(&out, 14);
    let (xv, wv, bv, gyv) = (
        x.to_vec_f64(),
        w.to_vec_f64(),
        b.to_vec_f64(),
        gy.to_vec_f64(),
    );
    let want = s.forward(&xv, &wv, Some(&bv));
    let (gx, gw, gb) = s.backward(&xv, &wv, &gyv);
    for (dt, tol) in [(DType::F64, 1e-11), (DType::F32, 2e-5)] {
        let xl = x.to_dtype(dt).requires_grad_(true);
        let wl = w.to_dtype(dt).requires_grad_(true);
        let bl = b.to_dtype(dt).requires_grad_(true);
        let y = xl.conv2d(&wl, Some(&bl), s.p);
        // float32 Winograd F(4x4, 3x3): against its derived bound
        let wino4 = |pass: usize| dt == DType::F32 && c.plan[pass] == Winograd;
        if wino4(0) {
            let mag = F4.forward(&abs(&xv), &abs(&wv), s.x, s.w[0]);
            winograd4_bound(
                &y.to_vec_f64(),
                &want,
                &mag,
                (&abs(&bv), out[2] * out[3]),
                s.x[1],
            )
            .map_err(err(c, "F32 forward (F(4x4))"))?;
        } else {
            assert_close(&y.to_vec_f64(), &want, tol, tol)
                .map_err(err(c, &format!("{dt:?} forward")))?;
        }
        y.backward_with(&gy.to_dtype(dt));
        for (name, t, r) in [
            ("input", &xl, &gx),
            ("weight", &wl, &gw),
            ("bias", &bl, &gb),
        ] {
            let g = t
                .grad()
                .ok_or_else(|| format!("{}: no {name} gradient", c.name))?;
            if wino4(1) && name == "input" {
                let (o, ci) = (s.w[0], s.x[1]);
                let mag = F4.forward(&abs(&gyv), &flipped(&abs(&wv), o, ci), out, ci);
                winograd4_bound(&g.to_vec_f64(), r, &mag, (&[0.0], 1), o)
                    .map_err(err(c, "F32 input gradient (F(4x4))"))?;
                continue;
            }
            // gradients sum over up to n*ho*wo terms in f32
            let gt = if dt == DType::F32 { 20.0 * tol } else { tol };
            assert_close(&g.to_vec_f64(), r, gt, gt)
                .map_err(err(c, &format!("{dt:?} {name} gradient")))?;
        }
    }
    if finite_differences && c.fd {
        let p = s.p;
        check_gradients(
            |t| t[0].conv2d(&t[1], Some(&t[2]), p),
            &[x, w, b],
            Tolerance::default(),
        )
        .map_err(err(c, "finite differences"))?;
    }
    Ok(())
}

/// The float32 forward of Winograd's F(4x4, 3x3) (`winograd4.rs`) against
/// the exact `want`: every intermediate is a transform or product of
/// exact values with at most `L` roundings on each path from an input to
/// an output, each a factor `(1 + e)`, `|e| <= u = 2^-24`, so to first
/// order `|y - want| <= L u wmag` with `wmag` the transforms on magnitudes
/// (`winograd_magnitudes.rs`). Per path: the kernel transform `G g Gᵀ`
/// (a rounded constant, a product and up to three adds, twice: 10), the
/// input transform `Bᵀ d B` (a product and two adds, twice: 6), the
/// product over `c` channels (a fused multiply-add per channel, and one add
/// per `KC` block: under 2c), the output transform `Aᵀ M A` (6), the bias
/// add (1, with the bias's magnitude): `L = 2c + 24`.
fn winograd4_bound(
    got: &[f64],
    want: &[f64],
    wmag: &[f64],
    (bias, hw): (&[f64], usize),
    c: usize,
) -> Result<(), String> {
    let l = (2 * c + 24) as f64 * 2f64.powi(-24);
    for i in 0..got.len() {
        let bound = l * (wmag[i] + bias[(i / hw) % bias.len()]);
        let e = (got[i] - want[i]).abs();
        if e > bound {
            return Err(format!(
                "[{i}]: {} vs {} off by {e:e}, bound {bound:e}",
                got[i], want[i]
            ));
        }
    }
    Ok(())
}

/// The cases that reach the direct or the Winograd kernel, as bf16
/// convolutions (`bf16_conv::conv_case`): on the bf16 unit the direct
/// forward and input gradient run in pairs of input channels, whose tiles
/// and loads have the float32 kernel's branches (the same tile starts,
/// stores and phase splits), the groups' channel counts even and odd (a
/// last pair with one channel); Winograd's products run on the unit over
/// its jobs and chunks. Failures, one line each.
pub fn check_all_bf16() -> Vec<String> {
    cases()
        .into_iter()
        .filter(|c| c.plan.contains(&Direct) || c.plan.contains(&Winograd))
        .enumerate()
        .filter_map(|(i, c)| {
            let name = c.name;
            super::bf16_conv::conv_case(c.s, 100 + 10 * i as u64)
                .err()
                .map(|e| format!("{name} (bf16): {e}"))
        })
        .collect()
}

/// Runs every case, collecting all failures into one report.
pub fn check_all(finite_differences: bool) {
    let failures: Vec<String> = cases()
        .iter()
        .filter_map(|c| check(c, finite_differences).err())
        .collect();
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
