//! What torch's pickled objects mean, read from the inert heap the pickle
//! reader built: storages (persistent ids), tensors (`_rebuild_tensor_v2`),
//! parameters, ordered dicts, and the module tree of a whole pickled model.
//! Nothing outside this short list is interpreted; every argument count,
//! size and offset is checked before anything is allocated.

use std::collections::{BTreeMap, HashMap};

use tensor::Tensor;

use super::Weights;
use super::error::PthError;
use super::pickle::{Heap, Node, Value, kind};

type Res<T> = Result<T, String>;

/// A storage's raw bytes, borrowed from the file where they lie in it.
pub type Bytes<'b> = std::borrow::Cow<'b, [u8]>;

/// The element types of torch storages.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Elem {
    F32,
    F64,
    F16,
    BF16,
    I64,
    I32,
    I16,
    I8,
    U8,
    Bool,
}

impl Elem {
    fn from_storage(name: &str) -> Res<Elem> {
        Ok(match name {
            "FloatStorage" => Elem::F32,
            "DoubleStorage" => Elem::F64,
            "HalfStorage" => Elem::F16,
            "BFloat16Storage" => Elem::BF16,
            "LongStorage" => Elem::I64,
            "IntStorage" => Elem::I32,
            "ShortStorage" => Elem::I16,
            "CharStorage" => Elem::I8,
            "ByteStorage" => Elem::U8,
            "BoolStorage" => Elem::Bool,
            other => return Err(format!("unsupported storage type torch.{}", clip(other))),
        })
    }
    pub fn size(self) -> usize {
        match self {
            Elem::F64 | Elem::I64 => 8,
            Elem::F32 | Elem::I32 => 4,
            Elem::F16 | Elem::BF16 | Elem::I16 => 2,
            Elem::I8 | Elem::U8 | Elem::Bool => 1,
        }
    }
    /// Doubles and the wide integers load as f64 (exact for counters like
    /// `num_batches_tracked`); the rest as f32, which holds them exactly.
    fn wide(self) -> bool {
        matches!(self, Elem::F64 | Elem::I64 | Elem::I32)
    }
    /// Element `i` of a little-endian buffer (in bounds: checked by the caller).
    fn read(self, b: &[u8], i: usize) -> f64 {
        let s = self.size();
        let c = &b[i * s..(i + 1) * s];
        let mut w = [0u8; 8];
        w[..s].copy_from_slice(c);
        match self {
            Elem::F32 => f32::from_le_bytes([w[0], w[1], w[2], w[3]]) as f64,
            Elem::F64 => f64::from_le_bytes(w),
            Elem::F16 => f16_to_f32(u16::from_le_bytes([w[0], w[1]])) as f64,
            Elem::BF16 => f32::from_bits((u16::from_le_bytes([w[0], w[1]]) as u32) << 16) as f64,
            Elem::I64 => i64::from_le_bytes(w) as f64,
            Elem::I32 => i32::from_le_bytes([w[0], w[1], w[2], w[3]]) as f64,
            Elem::I16 => i16::from_le_bytes([w[0], w[1]]) as f64,
            Elem::I8 => w[0] as i8 as f64,
            Elem::U8 | Elem::Bool => w[0] as f64,
        }
    }
}

fn f16_to_f32(h: u16) -> f32 {
    let sign = ((h >> 15) as u32) << 31;
    let exp = ((h >> 10) & 0x1f) as u32;
    let man = (h & 0x3ff) as u32;
    let bits = match (exp, man) {
        (0, 0) => sign,
        (0, m) => {
            // subnormal: normalise
            let mut e = 127 - 15 + 1;
            let mut m = m;
            while m & 0x400 == 0 {
                m <<= 1;
                e -= 1;
            }
            sign | ((e as u32) << 23) | ((m & 0x3ff) << 13)
        }
        (0x1f, m) => sign | 0x7f80_0000 | (m << 13),
        (e, m) => sign | ((e + 127 - 15) << 23) | (m << 13),
    };
    f32::from_bits(bits)
}

/// A name as it may appear in a message: at most 60 characters.
pub fn clip(s: &str) -> String {
    if s.chars().count() <= 60 {
        s.to_string()
    } else {
        format!("{}...", s.chars().take(60).collect::<String>())
    }
}

/// A storage a persistent id names.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Storage {
    pub key: String,
    pub elem: Elem,
}

/// A tensor as `_rebuild_tensor_v2` describes it: a view of a storage.
#[derive(Clone, Debug)]
pub struct View {
    pub storage: Storage,
    pub offset: usize,
    pub size: Vec<usize>,
    pub stride: Vec<usize>,
}

/// `('storage', torch.XStorage, key, location, numel[, view])`.
pub fn storage_of(heap: &Heap, pid: &Value) -> Res<Storage> {
    let Some(Node::Tuple(t)) = heap.node(pid) else {
        return Err(format!("a persistent id is {}, not a tuple", kind(pid)));
    };
    match (t.first(), t.get(1), t.get(2)) {
        (Some(Value::Str(tag)), Some(Value::Global(_, ty)), Some(key)) if &**tag == "storage" => {
            let key = match key {
                Value::Str(s) => s.to_string(),
                Value::Int(i) => i.to_string(),
                other => return Err(format!("a storage key is {}", kind(other))),
            };
            Ok(Storage {
                key,
                elem: Elem::from_storage(ty)?,
            })
        }
        _ => Err("a persistent id is not a ('storage', type, key, ...) tuple".into()),
    }
}

/// Every storage the heap's persistent ids name, by key.
pub fn storages(heap: &Heap) -> Res<HashMap<String, Elem>> {
    let mut out = HashMap::new();
    for id in 0..heap.len() {
        if let Node::Persistent(pid) = heap.get(id) {
            let s = storage_of(heap, pid)?;
            out.insert(s.key, s.elem);
        }
    }
    Ok(out)
}

fn class_of(class: &Value) -> (&str, &str) {
    match class {
        Value::Global(m, n) => (m, n),
        _ => ("", ""),
    }
}

fn tuple<'h>(heap: &'h Heap, v: &Value) -> Res<&'h [Value]> {
    match heap.node(v) {
        Some(Node::Tuple(t)) | Some(Node::List(t)) => Ok(t),
        _ => Err(format!("expected a tuple, found {}", kind(v))),
    }
}

fn index(v: &Value, what: &str) -> Res<usize> {
    match v {
        Value::Int(i) => usize::try_from(*i).map_err(|_| format!("{what} {i} is negative")),
        other => Err(format!("{what} is {}, not an integer", kind(other))),
    }
}

fn indices(heap: &Heap, v: &Value, what: &str) -> Res<Vec<usize>> {
    tuple(heap, v)?.iter().map(|x| index(x, what)).collect()
}

/// The tensor a value stands for, if it is one (a parameter unwraps).
pub fn view_of(heap: &Heap, v: &Value) -> Res<Option<View>> {
    let Some(Node::Object(o)) = heap.node(v) else {
        return Ok(None);
    };
    let (class, args) = (&o.class, &o.args);
    let args = tuple(heap, args)?;
    match class_of(class) {
        ("torch._utils", n @ ("_rebuild_tensor_v2" | "_rebuild_tensor")) => {
            if args.len() < 4 {
                return Err(format!(
                    "{n} takes at least 4 arguments, the file gives {}",
                    args.len()
                ));
            }
            let Some(Node::Persistent(pid)) = heap.node(&args[0]) else {
                return Err(format!(
                    "{n}: the first argument is {}, not a storage",
                    kind(&args[0])
                ));
            };
            let view = View {
                storage: storage_of(heap, pid)?,
                offset: index(&args[1], "a storage offset")?,
                size: indices(heap, &args[2], "a size")?,
                stride: indices(heap, &args[3], "a stride")?,
            };
            if view.size.len() != view.stride.len() {
                return Err(format!(
                    "{n}: {} sizes but {} strides",
                    view.size.len(),
                    view.stride.len()
                ));
            }
            Ok(Some(view))
        }
        ("torch._utils", n @ ("_rebuild_parameter" | "_rebuild_parameter_with_state")) => {
            let data = args
                .first()
                .ok_or(format!("{n} without its data argument"))?;
            // one level only: a parameter's data is a tensor, never a parameter
            match heap.node(data) {
                Some(Node::Object(o)) if class_of(&o.class).1.starts_with("_rebuild_tensor") => {
                    view_of(heap, data)
                }
                _ => Err(format!("{n}: its data is not a tensor")),
            }
        }
        _ => Ok(None),
    }
}

/// The key-value pairs of a dict or an ordered dict (`OrderedDict(pairs)`
/// and then `SETITEMS`).
fn dict_items<'h>(heap: &'h Heap, v: &Value) -> Option<Vec<(&'h Value, &'h Value)>> {
    match heap.node(v)? {
        Node::Dict(d) => Some(d.iter().map(|(k, v)| (k, v)).collect()),
        Node::Object(o) if class_of(&o.class) == ("collections", "OrderedDict") => {
            let mut out = Vec::new();
            let pairs = tuple(heap, &o.args).ok().and_then(|a| a.first());
            if let Some(pairs) = pairs.and_then(|p| tuple(heap, p).ok()) {
                for p in pairs {
                    if let Ok([k, v]) = tuple(heap, p) {
                        out.push((k, v));
                    }
                }
            }
            out.extend(o.items.iter().map(|(k, v)| (k, v)));
            Some(out)
        }
        _ => None,
    }
}

/// Whether a value was made by one of torch's tensor rebuild calls.
fn is_tensor(heap: &Heap, v: &Value) -> bool {
    matches!(heap.node(v), Some(Node::Object(o))
        if class_of(&o.class).0 == "torch._utils" && class_of(&o.class).1.starts_with("_rebuild_"))
}

fn get<'h>(items: &[(&'h Value, &'h Value)], key: &str) -> Option<&'h Value> {
    items
        .iter()
        .find(|(k, _)| matches!(k, Value::Str(s) if &**s == key))
        .map(|(_, v)| *v)
}

fn name(k: &Value) -> Res<&str> {
    match k {
        Value::Str(s) => Ok(s),
        other => Err(format!("a weight's name is {}, not a string", kind(other))),
    }
}

/// Weights found in the pickle: name -> the tensor node's view.
pub struct Found {
    pub names: Vec<(String, usize)>,
    pub views: BTreeMap<usize, View>,
}

/// The deepest module tree read (real networks nest a dozen deep).
const MAX_DEPTH: usize = 64;

/// Finds the weights of a state dict, a whole pickled module, or a
/// checkpoint dict wrapping either.
pub fn collect(heap: &Heap, top: &Value, node_count: usize) -> Res<Found> {
    let mut w = Walk {
        heap,
        found: Found {
            names: vec![],
            views: BTreeMap::new(),
        },
        // shared submodules are read once per path; this bounds how much
        // sharing a file may ask for
        visits_left: 2 * node_count + 64,
        path: vec![],
    };
    w.value(top, "")?;
    Ok(w.found)
}

struct Walk<'h> {
    heap: &'h Heap,
    found: Found,
    visits_left: usize,
    /// the nodes from the top to here, to detect a module holding itself
    path: Vec<usize>,
}

impl Walk<'_> {
    fn enter(&mut self, v: &Value) -> Res<()> {
        let Value::Ref(id) = v else { return Ok(()) };
        if self.path.contains(id) {
            return Err("the module tree contains itself".into());
        }
        if self.path.len() >= MAX_DEPTH {
            return Err(format!("the module tree nests deeper than {MAX_DEPTH}"));
        }
        self.visits_left = self
            .visits_left
            .checked_sub(1)
            .ok_or("the module tree is shared more often than its file size allows")?;
        self.path.push(*id);
        Ok(())
    }

    fn tensor(&mut self, name: String, v: &Value) -> Res<bool> {
        let Value::Ref(id) = v else { return Ok(false) };
        if self.found.views.contains_key(id) {
            self.found.names.push((name, *id));
            return Ok(true);
        }
        match view_of(self.heap, v).map_err(|e| format!("{}: {e}", clip(&name)))? {
            Some(view) => {
                self.found.views.insert(*id, view);
                self.found.names.push((name, *id));
                Ok(true)
            }
            None => Ok(false),
        }
    }

    fn value(&mut self, v: &Value, prefix: &str) -> Res<()> {
        self.enter(v)?;
        let r = self.value_inner(v, prefix);
        self.path.pop();
        r
    }

    fn value_inner(&mut self, v: &Value, prefix: &str) -> Res<()> {
        let heap = self.heap;
        if let Some(items) = dict_items(heap, v) {
            let all_tensors = !items.is_empty() && items.iter().all(|(_, x)| is_tensor(heap, x));
            if all_tensors {
                for (k, x) in items {
                    self.tensor(format!("{prefix}{}", name(k)?), x)?;
                }
                return Ok(());
            }
            // a checkpoint wrapper: the first entry that holds weights
            for key in ["state_dict", "model_state_dict", "model", "net"] {
                if let Some(x) = get(&items, key) {
                    return self.value(x, prefix);
                }
            }
            return Err(
                "the pickle holds a dict without tensors, a state_dict or a model entry".into(),
            );
        }
        let Some(Node::Object(o)) = heap.node(v) else {
            return Err(format!("the pickle holds {}, not weights", kind(v)));
        };
        let state = o.state.as_ref().and_then(|s| dict_items(heap, s));
        let Some(state) = state else {
            let (m, n) = class_of(&o.class);
            return Err(format!(
                "object {}.{} has no module state",
                clip(m),
                clip(n)
            ));
        };
        for part in ["_parameters", "_buffers"] {
            if let Some(p) = get(&state, part).and_then(|p| dict_items(heap, p)) {
                for (k, x) in p {
                    // None entries (absent bias) are skipped
                    self.tensor(format!("{prefix}{}", name(k)?), x)?;
                }
            }
        }
        if let Some(mods) = get(&state, "_modules").and_then(|m| dict_items(heap, m)) {
            for (k, x) in mods {
                if matches!(heap.node(x), Some(Node::Object(_))) {
                    self.value(x, &format!("{prefix}{}.", name(k)?))?;
                }
            }
        }
        Ok(())
    }
}

/// Turns found views into tensors, one storage at a time (`read(storage)`
/// gives its raw bytes). A view is checked against its storage before
/// anything is allocated; together the tensors may hold at most twice the
/// elements of their storages (views may share, e.g. tied weights).
pub fn materialise<'b>(
    found: Found,
    read: &mut dyn FnMut(&Storage) -> Result<Bytes<'b>, PthError>,
) -> Result<Weights, PthError> {
    let mut by_storage: BTreeMap<String, Vec<(usize, &View)>> = BTreeMap::new();
    for (id, v) in &found.views {
        by_storage
            .entry(v.storage.key.clone())
            .or_default()
            .push((*id, v));
    }
    let mut tensors: HashMap<usize, Tensor> = HashMap::new();
    let mut stored = 0usize;
    let mut made = 0usize;
    for views in by_storage.values() {
        let storage = &views[0].1.storage;
        let bytes = read(storage)?;
        let n_store = bytes.len() / storage.elem.size();
        stored += n_store;
        for (id, v) in views {
            if v.storage.elem != storage.elem {
                return Err(torch(format!(
                    "storage {} is read as two element types",
                    clip(&storage.key)
                )));
            }
            let numel = check_view(v, n_store)
                .map_err(|e| torch(format!("a tensor of storage {}: {e}", clip(&storage.key))))?;
            made += numel;
            if made > 2 * stored + (1 << 20) {
                return Err(torch(
                    "the tensors hold more than twice the elements of their storages".into(),
                ));
            }
            tensors.insert(*id, gather(v, &bytes, numel));
        }
    }
    let mut out = Weights::new();
    for (name, id) in found.names {
        out.insert(name, tensors[&id].clone());
    }
    Ok(out)
}

fn torch(msg: String) -> PthError {
    PthError::Torch(msg)
}

/// The number of elements of a view, after checking every element lies
/// inside its storage of `n_store` elements.
fn check_view(v: &View, n_store: usize) -> Res<usize> {
    let mut numel = 1usize;
    let mut last = v.offset;
    for (&n, &s) in v.size.iter().zip(&v.stride) {
        numel = numel.checked_mul(n).ok_or(format!(
            "shape {:?} has more elements than a usize counts",
            v.size
        ))?;
        if n > 0 {
            last = (n - 1)
                .checked_mul(s)
                .and_then(|x| x.checked_add(last))
                .ok_or(format!("shape {:?} strides past any storage", v.size))?;
        }
    }
    if numel == 0 {
        return Ok(0);
    }
    if last >= n_store {
        return Err(format!(
            "shape {:?} with strides {:?} from offset {} reaches element {last}, the storage holds {n_store}",
            v.size, v.stride, v.offset
        ));
    }
    if numel > n_store {
        return Err(format!(
            "shape {:?} has {numel} elements, more than its storage's {n_store} (an expanded view)",
            v.size
        ));
    }
    Ok(numel)
}

/// Reads a checked view into a contiguous tensor.
fn gather(v: &View, bytes: &[u8], numel: usize) -> Tensor {
    let elem = v.storage.elem;
    if elem.wide() {
        let mut vals = Vec::with_capacity(numel);
        each_offset(v, numel, |o| vals.push(elem.read(bytes, o)));
        Tensor::from_vec(vals, &v.size)
    } else {
        let mut vals = Vec::with_capacity(numel);
        each_offset(v, numel, |o| vals.push(elem.read(bytes, o) as f32));
        Tensor::from_vec(vals, &v.size)
    }
}

/// The storage offsets of a view's elements in row-major order. Wrapping
/// arithmetic: a carry may step one stride past the (checked) last element
/// before it steps back.
fn each_offset(v: &View, numel: usize, mut f: impl FnMut(usize)) {
    let mut idx = vec![0usize; v.size.len()];
    let mut off = v.offset;
    for _ in 0..numel {
        f(off);
        // odometer: step the last axis, carry into earlier ones
        for d in (0..idx.len()).rev() {
            idx[d] += 1;
            off = off.wrapping_add(v.stride[d]);
            if idx[d] < v.size[d] {
                break;
            }
            off = off.wrapping_sub(v.stride[d].wrapping_mul(v.size[d]));
            idx[d] = 0;
        }
    }
}
