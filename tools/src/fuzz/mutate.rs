//! Mutations: byte-level ones for any format, and opcode-level ones for
//! pickles (duplicate, drop, insert or reorder whole opcodes), which reach
//! the unpickler's deep states that random bytes rarely do.

use nn::pth::pickle::{Arg, Op};

/// A small fast generator (SplitMix64): reproducible from its seed.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(seed)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in `0..n` (`n > 0`).
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
    fn chance(&mut self, one_in: usize) -> bool {
        self.below(one_in) == 0
    }
    /// Small numbers more often than large: 0..n, log-uniform.
    fn small(&mut self, n: usize) -> usize {
        let bits = self.below(usize::BITS as usize - n.leading_zeros() as usize + 1);
        (self.next_u64() as usize & ((1usize << bits) - 1)) % n.max(1)
    }
}

/// Values that sit on boundaries: lengths, counts and sizes near them are
/// where readers go wrong.
const INTERESTING: [u64; 12] = [
    0,
    1,
    2,
    0x7f,
    0x80,
    0xff,
    0xffff,
    0x7fff_ffff,
    0xffff_ffff,
    1 << 32,
    i64::MAX as u64,
    u64::MAX,
];

/// The longest input made: readers are tested on small files (large ones
/// take the same paths, slower), and repeated spans stay affordable.
pub const MAX_INPUT: usize = 1 << 16;

/// 1 to 4 byte-level mutations of `input`; `other` is a second corpus entry to splice from.
pub fn bytes(rng: &mut Rng, input: &[u8], other: &[u8]) -> Vec<u8> {
    let mut v = input.to_vec();
    for _ in 0..1 + rng.below(4) {
        byte_step(rng, &mut v, other);
        v.truncate(MAX_INPUT);
    }
    v
}

/// How often a span of `len` bytes may repeat within [`MAX_INPUT`].
fn repeats(rng: &mut Rng, len: usize, up_to: usize, room: usize) -> usize {
    (1 + rng.small(up_to)).min(room / len.max(1))
}

fn byte_step(rng: &mut Rng, v: &mut Vec<u8>, other: &[u8]) {
    let n = v.len();
    match rng.below(9) {
        0 if n > 0 => {
            let i = rng.below(n);
            v[i] ^= 1 << rng.below(8);
        }
        1 if n > 0 => {
            let i = rng.below(n);
            v[i] = rng.next_u64() as u8;
        }
        2 if n > 0 => {
            // an interesting value, little- or big-endian, 1/2/4/8 bytes wide
            let w = 1 << rng.below(4);
            let x = INTERESTING[rng.below(INTERESTING.len())];
            let b = if rng.chance(2) {
                x.to_le_bytes()
            } else {
                x.to_be_bytes()
            };
            let src = if rng.chance(2) { &b[..w] } else { &b[8 - w..] };
            let i = rng.below(n);
            for (k, &c) in src.iter().enumerate() {
                if let Some(d) = v.get_mut(i + k) {
                    *d = c;
                }
            }
        }
        3 => {
            let i = rng.below(n + 1);
            let k = 1 + rng.small(64);
            let fill: Vec<u8> = (0..k).map(|_| rng.next_u64() as u8).collect();
            v.splice(i..i, fill);
        }
        4 if n > 0 => {
            let i = rng.below(n);
            let k = (1 + rng.small(n - i)).min(n - i);
            v.drain(i..i + k);
        }
        5 if n > 0 => {
            // repeat a span: lengths and nesting grow
            let i = rng.below(n);
            let k = (1 + rng.small(64)).min(n - i);
            let span = v[i..i + k].to_vec();
            let times = repeats(rng, k, 256, MAX_INPUT.saturating_sub(n));
            let at = i + k;
            v.splice(at..at, span.iter().copied().cycle().take(k * times));
        }
        6 if n > 0 => v.truncate(rng.below(n)),
        7 if !other.is_empty() => {
            // splice: a head of this input and a tail of the other
            let i = rng.below(n + 1);
            let j = rng.below(other.len());
            v.truncate(i);
            v.extend_from_slice(&other[j..]);
        }
        _ if n > 1 => {
            let (a, b) = (rng.below(n), rng.below(n));
            v.swap(a, b);
        }
        _ => v.push(rng.next_u64() as u8),
    }
}

/// The opcodes of a pickle as byte ranges; what cannot be parsed as
/// opcodes stays one final range.
pub fn op_spans(p: &[u8]) -> Vec<(usize, usize)> {
    let mut spans = Vec::new();
    let mut i = 0;
    while i < p.len() {
        let Some(op) = Op::from_byte(p[i]) else { break };
        let len = match op.argument() {
            Arg::Fixed(k) => Some(1 + k),
            Arg::Counted(w) => p.get(i + 1..i + 1 + w).and_then(|b| {
                let n = b.iter().rev().fold(0u64, |a, &x| (a << 8) | x as u64);
                usize::try_from(n).ok()?.checked_add(1 + w)
            }),
            Arg::Lines(k) => lines_len(&p[i + 1..], k).map(|l| 1 + l),
        };
        match len {
            Some(l) if i + l <= p.len() => {
                spans.push((i, i + l));
                i += l;
            }
            _ => break,
        }
    }
    if i < p.len() {
        spans.push((i, p.len()));
    }
    spans
}

/// The length of `k` newline-terminated lines at the start of `p`.
fn lines_len(p: &[u8], k: usize) -> Option<usize> {
    let mut end = 0;
    for _ in 0..k {
        end += p.get(end..)?.iter().position(|&c| c == b'\n')? + 1;
    }
    Some(end)
}

/// Globals a weight pickle names, and some it must never run.
const GLOBALS: [&str; 8] = [
    "torch._utils\n_rebuild_tensor_v2\n",
    "torch._utils\n_rebuild_parameter\n",
    "collections\nOrderedDict\n",
    "torch\nFloatStorage\n",
    "torch\nLongStorage\n",
    "copyreg\n_reconstructor\n",
    "builtins\nset\n",
    "os\nsystem\n",
];

/// An opcode with a plausible argument.
fn random_op(rng: &mut Rng) -> Vec<u8> {
    let op = Op::ALL[rng.below(Op::ALL.len())];
    let mut v = vec![op as u8];
    match op.argument() {
        Arg::Fixed(k) => {
            let x = if rng.chance(2) {
                rng.small(16) as u64
            } else {
                INTERESTING[rng.below(INTERESTING.len())]
            };
            v.extend_from_slice(&x.to_le_bytes()[..k]);
        }
        Arg::Counted(w) => {
            let k = if rng.chance(8) {
                INTERESTING[rng.below(INTERESTING.len())]
            } else {
                rng.small(12) as u64
            };
            v.extend_from_slice(&k.to_le_bytes()[..w]);
            let words = [
                "storage",
                "0",
                "cpu",
                "state_dict",
                "_modules",
                "_parameters",
                "w",
            ];
            let word = words[rng.below(words.len())].as_bytes();
            v.extend(word.iter().copied().cycle().take((k as usize).min(12)));
        }
        Arg::Lines(_) => v.extend_from_slice(GLOBALS[rng.below(GLOBALS.len())].as_bytes()),
    }
    v
}

/// 1 to 4 opcode-level mutations of a pickle (now and then a byte-level one).
pub fn pickle(rng: &mut Rng, input: &[u8], other: &[u8]) -> Vec<u8> {
    if rng.chance(4) {
        return bytes(rng, input, other);
    }
    let mut v = input.to_vec();
    for _ in 0..1 + rng.below(4) {
        let spans = op_spans(&v);
        if spans.is_empty() {
            v = random_op(rng);
            continue;
        }
        let s = rng.below(spans.len());
        let e = (s + 1 + rng.small(16)).min(spans.len());
        let (a, b) = (spans[s].0, spans[e - 1].1);
        match rng.below(5) {
            0 => {
                // repeat a run of opcodes: nesting, memo and sharing grow
                let run = v[a..b].to_vec();
                let times = repeats(rng, run.len(), 2000, MAX_INPUT.saturating_sub(v.len()));
                v.splice(b..b, run.iter().copied().cycle().take(run.len() * times));
            }
            1 => {
                v.drain(a..b);
            }
            2 => {
                let op = random_op(rng);
                v.splice(a..a, op);
            }
            3 => {
                // move a run elsewhere
                let run: Vec<u8> = v.drain(a..b).collect();
                let at = spans
                    .get(rng.below(spans.len()))
                    .map_or(0, |s| s.0.min(v.len()));
                v.splice(at..at, run);
            }
            _ => {
                let op = random_op(rng);
                v.splice(a..spans[s].1, op);
            }
        }
        v.truncate(MAX_INPUT);
    }
    v
}
