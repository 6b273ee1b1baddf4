//! Shape + strides + offset: how a view reads its shared storage.

/// Row-major strides of a contiguous tensor of `shape`.
pub fn contiguous_strides(shape: &[usize]) -> Vec<usize> {
    let mut s = vec![1; shape.len()];
    for i in (0..shape.len().saturating_sub(1)).rev() {
        s[i] = s[i + 1] * shape[i + 1];
    }
    s
}

/// NumPy/PyTorch broadcasting of two shapes.
pub fn broadcast_shape(a: &[usize], b: &[usize]) -> Option<Vec<usize>> {
    let n = a.len().max(b.len());
    let mut out = vec![0; n];
    for i in 0..n {
        let da = if i + a.len() >= n {
            a[i + a.len() - n]
        } else {
            1
        };
        let db = if i + b.len() >= n {
            b[i + b.len() - n]
        } else {
            1
        };
        out[i] = match (da, db) {
            (x, y) if x == y => x,
            (1, y) => y,
            (x, 1) => x,
            _ => return None,
        };
    }
    Some(out)
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Layout {
    pub shape: Vec<usize>,
    pub strides: Vec<usize>,
    pub offset: usize,
}

impl Layout {
    pub fn contiguous(shape: &[usize]) -> Self {
        Layout {
            shape: shape.to_vec(),
            strides: contiguous_strides(shape),
            offset: 0,
        }
    }
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
    pub fn rank(&self) -> usize {
        self.shape.len()
    }
    /// True when the view reads `numel` consecutive elements in order.
    pub fn is_contiguous(&self) -> bool {
        let mut expected = 1;
        for (&d, &s) in self.shape.iter().zip(&self.strides).rev() {
            if d != 1 && s != expected {
                return false;
            }
            expected *= d;
        }
        true
    }
    /// Whether the view's elements fill `0..numel` of its storage, each once,
    /// in some order of its dimensions (contiguous, or a permutation of it
    /// such as a transpose).
    pub fn is_dense(&self) -> bool {
        let mut dims: Vec<(usize, usize)> = self
            .shape
            .iter()
            .zip(&self.strides)
            .filter(|(d, _)| **d != 1)
            .map(|(&d, &s)| (s, d))
            .collect();
        dims.sort_unstable();
        let mut expected = 1;
        for (s, d) in dims {
            if s != expected {
                return false;
            }
            expected *= d;
        }
        self.offset == 0
    }
    /// The contiguous range of storage this view covers, when it is contiguous.
    pub fn contiguous_range(&self) -> Option<std::ops::Range<usize>> {
        self.is_contiguous()
            .then(|| self.offset..self.offset + self.numel())
    }
    /// This layout broadcast to `shape` (stride 0 on expanded dims).
    pub fn broadcast_to(&self, shape: &[usize]) -> Option<Layout> {
        if shape.len() < self.rank() {
            return None;
        }
        let lead = shape.len() - self.rank();
        let mut strides = vec![0; shape.len()];
        for i in 0..shape.len() {
            if i < lead {
                continue;
            }
            let (d, s) = (self.shape[i - lead], self.strides[i - lead]);
            if d == shape[i] {
                strides[i] = s;
            } else if d != 1 {
                return None;
            }
        }
        Some(Layout {
            shape: shape.to_vec(),
            strides,
            offset: self.offset,
        })
    }

    /// Calls `f(offset_a, offset_b, ..)` style walks: visits every element in
    /// row-major order, handing out the storage offset of each. The innermost
    /// dimension runs in a tight loop.
    pub fn for_each_offset(&self, mut f: impl FnMut(usize)) {
        walk(&self.shape, &[&self.strides], &[self.offset], |o, n, s| {
            let (mut a, sa) = (o[0], s[0]);
            for _ in 0..n {
                f(a);
                a += sa;
            }
        });
    }
}

/// Odometer over `shape` for `K` stride sets at once: calls
/// `f(start_offsets, inner_len, inner_strides)` once per innermost row.
pub fn walk<const K: usize>(
    shape: &[usize],
    strides: &[&[usize]; K],
    offsets: &[usize; K],
    mut f: impl FnMut([usize; K], usize, [usize; K]),
) {
    if shape.contains(&0) {
        return;
    }
    if shape.is_empty() {
        f(*offsets, 1, [0; K]);
        return;
    }
    let r = shape.len();
    let inner = shape[r - 1];
    let inner_s: [usize; K] = std::array::from_fn(|k| strides[k][r - 1]);
    let mut idx = vec![0usize; r - 1];
    let mut cur = *offsets;
    loop {
        f(cur, inner, inner_s);
        // advance the odometer over the outer dims
        let mut d = r - 1;
        loop {
            if d == 0 {
                return;
            }
            d -= 1;
            idx[d] += 1;
            for k in 0..K {
                cur[k] += strides[k][d];
            }
            if idx[d] < shape[d] {
                break;
            }
            for k in 0..K {
                cur[k] -= strides[k][d] * shape[d];
            }
            idx[d] = 0;
        }
    }
}
