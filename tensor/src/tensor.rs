//! The `Tensor` handle's methods: construction, accessors, the handles
//! autograd needs (detach, grad); the type itself is in `node.rs`.

use std::sync::{Arc, RwLock};

use crate::dtype::{DType, Element, Float, Storage};
use crate::layout::{Layout, walk};
use crate::node::{Backward, GradNode, Node, Remake, Tensor};
use crate::rng::Rng;
use crate::{with_dtype, with_element};

impl std::fmt::Debug for Tensor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Tensor[{:?}, {:?}", self.shape(), self.dtype())?;
        if self.requires_grad() {
            write!(f, ", grad")?;
        }
        if self.numel() <= 16 {
            write!(f, ", {:?}", self.to_vec_f64())?;
        }
        write!(f, "]")
    }
}

impl Tensor {
    pub(crate) fn make(storage: Arc<Storage>, layout: Layout, autograd: Arc<GradNode>) -> Tensor {
        Tensor(Arc::new(Node {
            dtype: storage.dtype(),
            storage: RwLock::new(storage),
            layout,
            autograd,
            remake: None,
        }))
    }

    /// Marks a just-made recorded result as cheap to remake by `f` (from
    /// values its own rule keeps): rules that read it keep `f`, not the
    /// values, and the activation is freed with the forward's handle.
    pub(crate) fn remade_by(mut self, f: Remake) -> Tensor {
        if self.requires_grad()
            && let Some(node) = Arc::get_mut(&mut self.0)
        {
            node.remake = Some(f);
        }
        self
    }

    /// A new result tensor from freshly computed contiguous data; records
    /// the gradient rule made by `rule` when grad mode is on and an input
    /// requires grad. `rule` gets a handle on the output's values (see
    /// [`crate::node::saved`]) for rules that read them.
    pub(crate) fn from_result<R: Backward + 'static>(
        storage: Storage,
        shape: &[usize],
        inputs: &[&Tensor],
        rule: impl FnOnce(&Tensor) -> R,
    ) -> Tensor {
        assert_eq!(
            storage.len(),
            shape.iter().product::<usize>(),
            "internal: result size mismatch"
        );
        let (storage, layout) = (Arc::new(storage), Layout::contiguous(shape));
        let autograd = GradNode::result(inputs, || {
            let out = Tensor::make(storage.clone(), layout.clone(), GradNode::leaf(false));
            Box::new(rule(&out))
        });
        Tensor::make(storage, layout, autograd)
    }

    /// A contiguous result that records nothing (gradient kernels, constants).
    pub(crate) fn new_contig(storage: Storage, shape: &[usize]) -> Tensor {
        assert_eq!(
            storage.len(),
            shape.iter().product::<usize>(),
            "internal: result size mismatch"
        );
        Tensor::make(
            Arc::new(storage),
            Layout::contiguous(shape),
            GradNode::leaf(false),
        )
    }

    /// The whole buffer of a contiguous result, without a copy when this is
    /// the only handle on it.
    pub(crate) fn into_storage(self) -> Storage {
        let arc = match Arc::try_unwrap(self.0) {
            Ok(node) => node.storage.into_inner().expect("storage lock poisoned"),
            Err(node) => node.storage.read().expect("storage lock poisoned").clone(),
        };
        Arc::try_unwrap(arc).unwrap_or_else(|a| (*a).clone())
    }

    /// A view of this tensor's storage with another layout.
    pub(crate) fn view<R: Backward + 'static>(
        &self,
        layout: Layout,
        rule: impl FnOnce() -> R,
    ) -> Tensor {
        let autograd = GradNode::result(&[self], || Box::new(rule()));
        Tensor::make(self.storage(), layout, autograd)
    }

    // ---- construction ----

    pub fn from_vec<T: Float>(data: Vec<T>, shape: &[usize]) -> Tensor {
        let n: usize = shape.iter().product();
        assert_eq!(
            data.len(),
            n,
            "from_vec: {} values do not fill shape {:?} ({} elements)",
            data.len(),
            shape,
            n
        );
        Tensor::make(
            Arc::new(T::wrap(data)),
            Layout::contiguous(shape),
            GradNode::leaf(false),
        )
    }
    pub fn from_slice<T: Float>(data: &[T], shape: &[usize]) -> Tensor {
        Tensor::from_vec(data.to_vec(), shape)
    }
    /// From f64 values, stored in `dtype`.
    pub fn from_f64s(data: &[f64], shape: &[usize], dtype: DType) -> Tensor {
        with_dtype!(
            dtype,
            T,
            Tensor::from_vec(
                data.iter().map(|&v| T::from_f64(v)).collect::<Vec<T>>(),
                shape
            )
        )
    }
    pub fn full(shape: &[usize], value: f64, dtype: DType) -> Tensor {
        let n = shape.iter().product();
        with_dtype!(
            dtype,
            T,
            Tensor::from_vec(vec![T::from_f64(value); n], shape)
        )
    }
    pub fn zeros(shape: &[usize], dtype: DType) -> Tensor {
        Tensor::full(shape, 0.0, dtype)
    }
    pub fn ones(shape: &[usize], dtype: DType) -> Tensor {
        Tensor::full(shape, 1.0, dtype)
    }
    pub fn scalar(value: f64, dtype: DType) -> Tensor {
        Tensor::full(&[], value, dtype)
    }
    pub fn zeros_like(&self) -> Tensor {
        Tensor::zeros(self.shape(), self.dtype())
    }
    pub fn ones_like(&self) -> Tensor {
        Tensor::ones(self.shape(), self.dtype())
    }
    /// 0, 1, .., n-1.
    pub fn arange(n: usize, dtype: DType) -> Tensor {
        let v: Vec<f64> = (0..n).map(|i| i as f64).collect();
        Tensor::from_f64s(&v, &[n], dtype)
    }
    /// Standard normal values from a seeded generator.
    pub fn randn(shape: &[usize], dtype: DType, seed: u64) -> Tensor {
        let mut rng = Rng::new(seed);
        let n: usize = shape.iter().product();
        let v: Vec<f64> = (0..n).map(|_| rng.normal()).collect();
        Tensor::from_f64s(&v, shape, dtype)
    }
    /// Uniform values in `[lo, hi)` from a seeded generator.
    pub fn rand_uniform(shape: &[usize], lo: f64, hi: f64, dtype: DType, seed: u64) -> Tensor {
        let mut rng = Rng::new(seed);
        let n: usize = shape.iter().product();
        let v: Vec<f64> = (0..n).map(|_| lo + (hi - lo) * rng.uniform()).collect();
        Tensor::from_f64s(&v, shape, dtype)
    }

    // ---- accessors ----

    pub fn id(&self) -> usize {
        self.0.autograd.id()
    }
    pub fn shape(&self) -> &[usize] {
        &self.0.layout.shape
    }
    pub fn dims(&self) -> &[usize] {
        self.shape()
    }
    pub fn dim(&self, d: usize) -> usize {
        self.shape()[d]
    }
    pub fn rank(&self) -> usize {
        self.shape().len()
    }
    pub fn numel(&self) -> usize {
        self.0.layout.numel()
    }
    pub fn dtype(&self) -> DType {
        self.0.dtype
    }
    pub fn layout(&self) -> &Layout {
        &self.0.layout
    }
    pub fn strides(&self) -> &[usize] {
        &self.0.layout.strides
    }
    pub fn is_contiguous(&self) -> bool {
        self.0.layout.is_contiguous()
    }
    pub fn requires_grad(&self) -> bool {
        self.0.autograd.requires_grad()
    }
    /// Turns gradient tracking of a leaf on or off in place (freezing a
    /// parameter). Results of recorded ops always require grad.
    pub fn set_requires_grad(&self, on: bool) {
        assert!(self.is_leaf(), "set_requires_grad on a non-leaf tensor");
        self.0.autograd.set_requires_grad(on);
    }
    pub fn is_leaf(&self) -> bool {
        self.0.autograd.is_leaf()
    }
    /// The shared storage (all of it, not only this view's part).
    pub fn storage(&self) -> Arc<Storage> {
        self.0
            .storage
            .read()
            .expect("storage lock poisoned")
            .clone()
    }
    /// True when both tensors read the same storage buffer.
    pub fn shares_storage(&self, other: &Tensor) -> bool {
        Arc::ptr_eq(&self.storage(), &other.storage())
    }

    /// Runs `f` on this view's elements in row-major order as one slice,
    /// copying only when the view is not contiguous.
    pub fn with_contig<T: Element, R>(&self, f: impl FnOnce(&[T]) -> R) -> R {
        self.check_dtype::<T>();
        let s = self.storage();
        let data = T::slice(&s);
        match self.0.layout.contiguous_range() {
            Some(r) => f(&data[r]),
            None => f(&gather(data, &self.0.layout)),
        }
    }
    /// The elements in row-major order as a slice-like view: borrowed from
    /// the storage when the view is contiguous, copied otherwise.
    pub fn contig<T: Element>(&self) -> Contig<T> {
        self.check_dtype::<T>();
        let storage = self.storage();
        match self.0.layout.contiguous_range() {
            Some(r) => Contig {
                storage,
                range: Some(r),
                owned: Vec::new(),
            },
            None => {
                let owned = gather(T::slice(&storage), &self.0.layout);
                Contig {
                    storage,
                    range: None,
                    owned,
                }
            }
        }
    }
    /// The elements in row-major order (a copy).
    pub fn to_vec<T: Element>(&self) -> Vec<T> {
        self.with_contig(|s: &[T]| s.to_vec())
    }
    /// The elements converted to f64, whatever the dtype.
    pub fn to_vec_f64(&self) -> Vec<f64> {
        match self.dtype() {
            DType::BF16 => {
                self.with_contig(|s: &[crate::Bf16]| s.iter().map(|v| v.to_f32() as f64).collect())
            }
            dt => with_dtype!(
                dt,
                T,
                self.with_contig(|s: &[T]| s.iter().map(|v| v.to_f64()).collect())
            ),
        }
    }
    /// The value of a one-element tensor.
    pub fn item(&self) -> f64 {
        assert_eq!(
            self.numel(),
            1,
            "item() needs exactly one element, tensor has shape {:?}",
            self.shape()
        );
        self.to_vec_f64()[0]
    }
    pub(crate) fn check_dtype<T: Element>(&self) {
        assert_eq!(
            self.dtype(),
            T::DTYPE,
            "tensor is {:?}, accessed as {:?}",
            self.dtype(),
            T::DTYPE
        );
    }

    // ---- autograd handles ----

    /// A leaf sharing this storage that does (or does not) require grad.
    pub fn requires_grad_(&self, on: bool) -> Tensor {
        Tensor::make(self.storage(), self.0.layout.clone(), GradNode::leaf(on))
    }
    /// A leaf sharing storage, cut from the graph.
    pub fn detach(&self) -> Tensor {
        Tensor::make(self.storage(), self.0.layout.clone(), GradNode::leaf(false))
    }
    /// The gradient accumulated by `backward` (leaves only).
    pub fn grad(&self) -> Option<Tensor> {
        self.0.autograd.grad()
    }
    pub fn set_grad(&self, g: Option<Tensor>) {
        self.0.autograd.set_grad(g);
    }
    pub fn zero_grad(&self) {
        self.set_grad(None);
    }
    /// Rewrites the values of a leaf through `f`, with what `set_data` of
    /// the result would do: every handle on this tensor sees the new values,
    /// other tensors sharing its buffer (views, detached copies) keep the
    /// old ones (the buffer is copied first then). Without a copy when the
    /// buffer is this tensor's alone: an optimizer step writes its state in
    /// place instead of through three new buffers.
    pub fn update_data<T: Float, R>(&self, f: impl FnOnce(&mut [T]) -> R) -> R {
        assert!(self.is_leaf(), "update_data on a non-leaf tensor");
        self.check_dtype::<T>();
        let l = &self.0.layout;
        if !(l.offset == 0 && l.is_contiguous() && self.storage().len() == l.numel()) {
            let mut v = self.to_vec::<T>();
            let r = f(&mut v);
            self.set_data(&Tensor::from_vec(v, self.shape()));
            return r;
        }
        let mut guard = self.0.storage.write().expect("storage lock poisoned");
        f(T::slice_mut(Arc::make_mut(&mut guard)))
    }
    /// Replaces the values of a leaf in place (optimizer steps, running
    /// statistics). `src` must have this tensor's shape and dtype.
    pub fn set_data(&self, src: &Tensor) {
        assert!(self.is_leaf(), "set_data on a non-leaf tensor");
        assert_eq!(self.shape(), src.shape(), "set_data: shape mismatch");
        assert_eq!(self.dtype(), src.dtype(), "set_data: dtype mismatch");
        let l = &self.0.layout;
        let whole = l.offset == 0 && l.is_contiguous() && self.storage().len() == l.numel();
        // a contiguous source that owns exactly its elements is shared, not copied
        let src_whole =
            src.layout().offset == 0 && src.is_contiguous() && src.storage().len() == src.numel();
        if whole && src_whole {
            *self.0.storage.write().expect("storage lock poisoned") = src.storage();
            return;
        }
        let fresh = if whole {
            with_element!(self.dtype(), T, T::wrap(src.to_vec::<T>()))
        } else {
            // a strided leaf (a view made leaf by detach): write through its layout
            with_element!(self.dtype(), T, {
                let mut buf = T::slice(&self.storage()).to_vec();
                let vals = src.to_vec::<T>();
                let mut i = 0;
                l.for_each_offset(|o| {
                    buf[o] = vals[i];
                    i += 1;
                });
                T::wrap(buf)
            })
        };
        *self.0.storage.write().expect("storage lock poisoned") = Arc::new(fresh);
    }
}

/// Copies a strided view into a new contiguous buffer.
pub(crate) fn gather<T: Copy>(data: &[T], layout: &Layout) -> Vec<T> {
    let mut out = Vec::with_capacity(layout.numel());
    walk(
        &layout.shape,
        &[&layout.strides],
        &[layout.offset],
        |o, n, s| {
            if s[0] == 1 {
                out.extend_from_slice(&data[o[0]..o[0] + n]);
            } else {
                out.extend((0..n).map(|i| data[o[0] + i * s[0]]));
            }
        },
    );
    out
}

/// A tensor's elements in row-major order, borrowed when possible (see
/// [`Tensor::contig`]).
pub struct Contig<T: Element> {
    storage: Arc<Storage>,
    range: Option<std::ops::Range<usize>>,
    owned: Vec<T>,
}

impl<T: Element> std::ops::Deref for Contig<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        match &self.range {
            Some(r) => &T::slice(&self.storage)[r.clone()],
            None => &self.owned,
        }
    }
}
