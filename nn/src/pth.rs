//! PyTorch `.pth` import without executing anything: the zip container (or
//! the legacy stream), and a pickle reader that knows a short allow-list of
//! reconstruction calls (tensors, parameters, ordered dicts, module
//! reconstruction); every other global becomes an inert object whose
//! arguments and state are kept as data. Reads both a saved `state_dict()`
//! and a whole pickled module (`torch.save(model)`, the authors' checkpoint
//! format), from any device (the location tag is ignored).

use std::cell::RefCell;
use std::collections::HashMap;
use std::io::Read;
use std::rc::Rc;

use tensor::Tensor;

use crate::module::StateDict;

type R<T> = std::result::Result<T, String>;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Elem {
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
    fn from_storage(name: &str) -> R<Elem> {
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
            other => return Err(format!("unsupported storage type torch.{other}")),
        })
    }
    fn size(self) -> usize {
        match self {
            Elem::F64 | Elem::I64 => 8,
            Elem::F32 | Elem::I32 => 4,
            Elem::F16 | Elem::BF16 | Elem::I16 => 2,
            Elem::I8 | Elem::U8 | Elem::Bool => 1,
        }
    }
    /// Element `i` of a little-endian buffer, as f64.
    fn read(self, b: &[u8], i: usize) -> f64 {
        let s = self.size();
        let c = &b[i * s..(i + 1) * s];
        match self {
            Elem::F32 => f32::from_le_bytes(c.try_into().expect("4")) as f64,
            Elem::F64 => f64::from_le_bytes(c.try_into().expect("8")),
            Elem::F16 => f16_to_f32(u16::from_le_bytes(c.try_into().expect("2"))) as f64,
            Elem::BF16 => {
                f32::from_bits((u16::from_le_bytes(c.try_into().expect("2")) as u32) << 16) as f64
            }
            Elem::I64 => i64::from_le_bytes(c.try_into().expect("8")) as f64,
            Elem::I32 => i32::from_le_bytes(c.try_into().expect("4")) as f64,
            Elem::I16 => i16::from_le_bytes(c.try_into().expect("2")) as f64,
            Elem::I8 => c[0] as i8 as f64,
            Elem::U8 | Elem::Bool => c[0] as f64,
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

/// A value on the pickle stack. Some payloads are only kept as inert data
/// (they show in error messages through `Debug`).
#[derive(Clone, Debug)]
#[allow(dead_code)]
enum V {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    Tuple(Vec<V>),
    List(Rc<RefCell<Vec<V>>>),
    Dict(Rc<RefCell<Vec<(V, V)>>>),
    Global(String, String),
    Storage {
        key: String,
        elem: Elem,
    },
    Tensor(Rc<TensorRef>),
    /// an instance of a class outside the allow-list: kept as inert data
    Object(Rc<RefCell<Obj>>),
    Mark,
}

#[derive(Debug)]
struct TensorRef {
    key: String,
    elem: Elem,
    offset: usize,
    size: Vec<usize>,
    stride: Vec<usize>,
}

#[derive(Debug)]
#[allow(dead_code)]
struct Obj {
    module: String,
    name: String,
    args: Vec<V>,
    state: Option<V>,
}

fn int(v: &V) -> R<i64> {
    match v {
        V::Int(i) => Ok(*i),
        V::Bool(b) => Ok(*b as i64),
        other => Err(format!("expected an integer, found {other:?}")),
    }
}

fn ints(v: &V) -> R<Vec<usize>> {
    match v {
        V::Tuple(t) => t.iter().map(|x| int(x).map(|i| i as usize)).collect(),
        V::List(l) => l
            .borrow()
            .iter()
            .map(|x| int(x).map(|i| i as usize))
            .collect(),
        other => Err(format!("expected a tuple of integers, found {other:?}")),
    }
}

fn new_obj(module: &str, name: &str, args: Vec<V>) -> V {
    V::Object(Rc::new(RefCell::new(Obj {
        module: module.into(),
        name: name.into(),
        args,
        state: None,
    })))
}

/// `cls.__new__(cls, *args)`: an ordered dict, or an inert object.
fn new_instance(cls: &V, args: V) -> V {
    let args = if let V::Tuple(t) = args {
        t
    } else {
        vec![args]
    };
    match cls {
        V::Global(m, n) if m == "collections" && n == "OrderedDict" => {
            V::Dict(Rc::new(RefCell::new(vec![])))
        }
        V::Global(m, n) => new_obj(m, n, args),
        _ => new_obj("?", "?", args),
    }
}

/// Applies an allow-listed callable; anything else becomes an inert object.
fn call(f: &V, args: Vec<V>) -> R<V> {
    let V::Global(m, n) = f else {
        return Ok(new_obj("?", "?", args));
    };
    Ok(match (m.as_str(), n.as_str()) {
        ("torch._utils", "_rebuild_tensor_v2") | ("torch._utils", "_rebuild_tensor") => {
            let V::Storage { key, elem } = &args[0] else {
                return Err(format!(
                    "_rebuild_tensor: first argument is not a storage: {:?}",
                    args[0]
                ));
            };
            V::Tensor(Rc::new(TensorRef {
                key: key.clone(),
                elem: *elem,
                offset: int(&args[1])? as usize,
                size: ints(&args[2])?,
                stride: ints(&args[3])?,
            }))
        }
        ("torch._utils", "_rebuild_parameter")
        | ("torch._utils", "_rebuild_parameter_with_state") => args
            .into_iter()
            .next()
            .ok_or("_rebuild_parameter without data")?,
        ("collections", "OrderedDict") => {
            let d = Rc::new(RefCell::new(Vec::new()));
            let items: Vec<V> = match args.first() {
                Some(V::List(l)) => l.borrow().clone(),
                Some(V::Tuple(t)) => t.clone(),
                _ => vec![],
            };
            for it in &items {
                if let V::Tuple(kv) = it
                    && kv.len() == 2
                {
                    d.borrow_mut().push((kv[0].clone(), kv[1].clone()));
                }
            }
            V::Dict(d)
        }
        ("copyreg", "_reconstructor") => match args.first() {
            Some(V::Global(cm, cn)) => new_obj(cm, cn, vec![]),
            _ => new_obj("copyreg", "_reconstructor", args),
        },
        ("builtins", "set") | ("__builtin__", "set") | ("builtins", "frozenset") => {
            V::List(Rc::new(RefCell::new(match args.into_iter().next() {
                Some(V::List(l)) => l.borrow().clone(),
                _ => vec![],
            })))
        }
        _ => new_obj(m, n, args),
    })
}

struct Machine<'a> {
    b: &'a [u8],
    pos: usize,
    stack: Vec<V>,
    memo: HashMap<u64, V>,
}

impl<'a> Machine<'a> {
    fn take(&mut self, n: usize) -> R<&'a [u8]> {
        let s = self
            .b
            .get(self.pos..self.pos + n)
            .ok_or("pickle ends in the middle of an opcode")?;
        self.pos += n;
        Ok(s)
    }
    fn u8(&mut self) -> R<u8> {
        Ok(self.take(1)?[0])
    }
    fn u32(&mut self) -> R<u32> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().expect("4")))
    }
    fn line(&mut self) -> R<String> {
        let rest = &self.b[self.pos..];
        let end = rest
            .iter()
            .position(|&c| c == b'\n')
            .ok_or("unterminated text line in pickle")?;
        self.pos += end + 1;
        Ok(String::from_utf8_lossy(&rest[..end]).into_owned())
    }
    fn pop(&mut self) -> R<V> {
        self.stack
            .pop()
            .ok_or_else(|| "pickle stack underflow".to_string())
    }
    fn pop_mark(&mut self) -> R<Vec<V>> {
        let i = self
            .stack
            .iter()
            .rposition(|v| matches!(v, V::Mark))
            .ok_or("MARK expected")?;
        let items = self.stack.split_off(i + 1);
        self.stack.pop();
        Ok(items)
    }
    fn top(&mut self) -> R<&mut V> {
        self.stack
            .last_mut()
            .ok_or_else(|| "empty pickle stack".to_string())
    }

    /// Runs to STOP; `persid` turns persistent ids into values.
    fn run(&mut self, persid: &dyn Fn(V) -> R<V>) -> R<V> {
        loop {
            let op = self.u8()?;
            match op {
                0x80 => {
                    self.u8()?; // PROTO
                }
                0x95 => {
                    self.take(8)?; // FRAME
                }
                b'.' => return self.pop(),
                b'c' => {
                    let m = self.line()?;
                    let n = self.line()?;
                    self.stack.push(V::Global(m, n));
                }
                0x93 => {
                    // STACK_GLOBAL
                    let n = self.pop()?;
                    let m = self.pop()?;
                    match (m, n) {
                        (V::Str(m), V::Str(n)) => self.stack.push(V::Global(m, n)),
                        _ => return Err("STACK_GLOBAL needs two strings".into()),
                    }
                }
                b'q' => {
                    let i = self.u8()? as u64;
                    let v = self.top()?.clone();
                    self.memo.insert(i, v);
                }
                b'r' => {
                    let i = self.u32()? as u64;
                    let v = self.top()?.clone();
                    self.memo.insert(i, v);
                }
                0x94 => {
                    let i = self.memo.len() as u64;
                    let v = self.top()?.clone();
                    self.memo.insert(i, v);
                }
                b'h' => {
                    let i = self.u8()? as u64;
                    self.stack.push(
                        self.memo
                            .get(&i)
                            .cloned()
                            .ok_or(format!("memo {i} missing"))?,
                    );
                }
                b'j' => {
                    let i = self.u32()? as u64;
                    self.stack.push(
                        self.memo
                            .get(&i)
                            .cloned()
                            .ok_or(format!("memo {i} missing"))?,
                    );
                }
                b'(' => self.stack.push(V::Mark),
                b')' => self.stack.push(V::Tuple(vec![])),
                b't' => {
                    let items = self.pop_mark()?;
                    self.stack.push(V::Tuple(items));
                }
                0x85 => {
                    let a = self.pop()?;
                    self.stack.push(V::Tuple(vec![a]));
                }
                0x86 => {
                    let b = self.pop()?;
                    let a = self.pop()?;
                    self.stack.push(V::Tuple(vec![a, b]));
                }
                0x87 => {
                    let c = self.pop()?;
                    let b = self.pop()?;
                    let a = self.pop()?;
                    self.stack.push(V::Tuple(vec![a, b, c]));
                }
                b']' => self.stack.push(V::List(Rc::new(RefCell::new(vec![])))),
                b'l' => {
                    let items = self.pop_mark()?;
                    self.stack.push(V::List(Rc::new(RefCell::new(items))));
                }
                b'a' => {
                    let v = self.pop()?;
                    match self.top()? {
                        V::List(l) => l.borrow_mut().push(v),
                        other => return Err(format!("APPEND to {other:?}")),
                    }
                }
                b'e' => {
                    let items = self.pop_mark()?;
                    match self.top()? {
                        V::List(l) => l.borrow_mut().extend(items),
                        V::Object(_) => {} // list subclass: contents ignored
                        other => return Err(format!("APPENDS to {other:?}")),
                    }
                }
                b'}' => self.stack.push(V::Dict(Rc::new(RefCell::new(vec![])))),
                b'd' => {
                    let items = self.pop_mark()?;
                    let d: Vec<(V, V)> = items
                        .chunks(2)
                        .map(|kv| (kv[0].clone(), kv[1].clone()))
                        .collect();
                    self.stack.push(V::Dict(Rc::new(RefCell::new(d))));
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    set_item(self.top()?, k, v)?;
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    let t = self.top()?;
                    for kv in items.chunks(2) {
                        if kv.len() == 2 {
                            set_item(t, kv[0].clone(), kv[1].clone())?;
                        }
                    }
                }
                0x8f => self.stack.push(V::List(Rc::new(RefCell::new(vec![])))), // EMPTY_SET
                0x90 => {
                    let items = self.pop_mark()?;
                    if let V::List(l) = self.top()? {
                        l.borrow_mut().extend(items);
                    }
                }
                0x91 => {
                    let items = self.pop_mark()?;
                    self.stack.push(V::List(Rc::new(RefCell::new(items))));
                }
                b'J' => {
                    let v = i32::from_le_bytes(self.take(4)?.try_into().expect("4"));
                    self.stack.push(V::Int(v as i64));
                }
                b'K' => {
                    let v = self.u8()?;
                    self.stack.push(V::Int(v as i64));
                }
                b'M' => {
                    let v = u16::from_le_bytes(self.take(2)?.try_into().expect("2"));
                    self.stack.push(V::Int(v as i64));
                }
                0x8a | 0x8b => {
                    let n = if op == 0x8a {
                        self.u8()? as usize
                    } else {
                        self.u32()? as usize
                    };
                    let b = self.take(n)?;
                    // integers wider than 64 bits stay opaque bytes
                    self.stack
                        .push(le_signed(b).map_or_else(|| V::Bytes(b.to_vec()), V::Int));
                }
                b'G' => {
                    let v = f64::from_be_bytes(self.take(8)?.try_into().expect("8"));
                    self.stack.push(V::Float(v));
                }
                b'X' => {
                    let n = self.u32()? as usize;
                    let s = String::from_utf8_lossy(self.take(n)?).into_owned();
                    self.stack.push(V::Str(s));
                }
                0x8c => {
                    let n = self.u8()? as usize;
                    let s = String::from_utf8_lossy(self.take(n)?).into_owned();
                    self.stack.push(V::Str(s));
                }
                0x8d => {
                    let n = u64::from_le_bytes(self.take(8)?.try_into().expect("8")) as usize;
                    let s = String::from_utf8_lossy(self.take(n)?).into_owned();
                    self.stack.push(V::Str(s));
                }
                b'U' => {
                    let n = self.u8()? as usize;
                    let s = String::from_utf8_lossy(self.take(n)?).into_owned();
                    self.stack.push(V::Str(s));
                }
                b'T' => {
                    let n = self.u32()? as usize;
                    let s = String::from_utf8_lossy(self.take(n)?).into_owned();
                    self.stack.push(V::Str(s));
                }
                b'C' => {
                    let n = self.u8()? as usize;
                    let v = self.take(n)?.to_vec();
                    self.stack.push(V::Bytes(v));
                }
                b'B' => {
                    let n = self.u32()? as usize;
                    let v = self.take(n)?.to_vec();
                    self.stack.push(V::Bytes(v));
                }
                b'N' => self.stack.push(V::None),
                0x88 => self.stack.push(V::Bool(true)),
                0x89 => self.stack.push(V::Bool(false)),
                b'R' => {
                    let args = self.pop()?;
                    let f = self.pop()?;
                    let args = match args {
                        V::Tuple(t) => t,
                        other => vec![other],
                    };
                    self.stack.push(call(&f, args)?);
                }
                // NEWOBJ and NEWOBJ_EX (whose keyword arguments are ignored)
                0x81 | 0x92 => {
                    if op == 0x92 {
                        self.pop()?;
                    }
                    let args = self.pop()?;
                    let cls = self.pop()?;
                    self.stack.push(new_instance(&cls, args));
                }
                b'b' => {
                    let state = self.pop()?;
                    if let V::Object(o) = self.top()? {
                        o.borrow_mut().state = Some(state);
                    }
                }
                b'Q' => {
                    let pid = self.pop()?;
                    let v = persid(pid)?;
                    self.stack.push(v);
                }
                b'0' => {
                    self.pop()?;
                }
                b'1' => {
                    self.pop_mark()?;
                }
                b'2' => {
                    let v = self.top()?.clone();
                    self.stack.push(v);
                }
                other => {
                    return Err(format!(
                        "unsupported pickle opcode 0x{other:02x} at byte {}",
                        self.pos - 1
                    ));
                }
            }
        }
    }
}

fn le_signed(b: &[u8]) -> Option<i64> {
    if b.len() > 8 {
        return None;
    }
    let mut v: i64 = 0;
    for (i, &x) in b.iter().enumerate() {
        v |= (x as i64) << (8 * i);
    }
    if !b.is_empty() && b.len() < 8 && b[b.len() - 1] & 0x80 != 0 {
        v -= 1i64 << (8 * b.len());
    }
    Some(v)
}

fn set_item(target: &mut V, k: V, v: V) -> R<()> {
    match target {
        V::Dict(d) => d.borrow_mut().push((k, v)),
        V::Object(_) => {} // dict subclass outside the allow-list: contents ignored
        other => return Err(format!("SETITEM on {other:?}")),
    }
    Ok(())
}

/// `('storage', storage_type, key, location, numel[, view])` -> a storage.
fn storage_from_pid(pid: V) -> R<V> {
    let V::Tuple(t) = pid else {
        return Err(format!("persistent id is not a tuple: {pid:?}"));
    };
    match (t.first(), t.get(1), t.get(2)) {
        (Some(V::Str(tag)), Some(V::Global(_, ty)), Some(key)) if tag == "storage" => {
            let key = match key {
                V::Str(s) => s.clone(),
                V::Int(i) => i.to_string(),
                other => return Err(format!("storage key {other:?}")),
            };
            Ok(V::Storage {
                key,
                elem: Elem::from_storage(ty)?,
            })
        }
        _ => Err(format!("unsupported persistent id {t:?}")),
    }
}

fn dict_get<'v>(d: &'v [(V, V)], key: &str) -> Option<&'v V> {
    d.iter()
        .find(|(k, _)| matches!(k, V::Str(s) if s == key))
        .map(|(_, v)| v)
}

/// Collects `name -> tensor` from a state dict, a pickled module, or a
/// checkpoint dict wrapping either.
fn collect(v: &V, prefix: &str, out: &mut Vec<(String, Rc<TensorRef>)>) -> R<()> {
    match v {
        V::Dict(d) => {
            let d = d.borrow();
            let all_tensors = !d.is_empty() && d.iter().all(|(_, x)| matches!(x, V::Tensor(_)));
            if all_tensors {
                for (k, x) in d.iter() {
                    if let (V::Str(k), V::Tensor(t)) = (k, x) {
                        out.push((format!("{prefix}{k}"), t.clone()));
                    }
                }
                return Ok(());
            }
            // a checkpoint wrapper: the first entry that holds weights
            for key in ["state_dict", "model_state_dict", "model", "net"] {
                if let Some(x) = dict_get(&d, key) {
                    return collect(x, prefix, out);
                }
            }
            Err("the pickle holds a dict without tensors, a state_dict or a model entry".into())
        }
        V::Object(o) => {
            let o = o.borrow();
            let Some(V::Dict(state)) = &o.state else {
                return Err(format!(
                    "object {}.{} has no module state",
                    o.module, o.name
                ));
            };
            let state = state.borrow();
            for part in ["_parameters", "_buffers"] {
                if let Some(V::Dict(p)) = dict_get(&state, part) {
                    for (k, x) in p.borrow().iter() {
                        if let (V::Str(k), V::Tensor(t)) = (k, x) {
                            out.push((format!("{prefix}{k}"), t.clone()));
                        }
                    }
                }
            }
            if let Some(V::Dict(mods)) = dict_get(&state, "_modules") {
                for (k, x) in mods.borrow().iter() {
                    if let (V::Str(k), V::Object(_)) = (k, x) {
                        collect(x, &format!("{prefix}{k}."), out)?;
                    }
                }
            }
            Ok(())
        }
        other => Err(format!("the pickle holds {other:?}, not weights")),
    }
}

/// Materialises tensors from their storages (`storage(key)` = raw bytes).
fn materialise(
    refs: Vec<(String, Rc<TensorRef>)>,
    storage: &mut dyn FnMut(&str) -> R<Vec<u8>>,
) -> R<StateDict> {
    let mut cache: HashMap<String, Vec<u8>> = HashMap::new();
    let mut out = StateDict::new();
    for (name, t) in refs {
        if !cache.contains_key(&t.key) {
            let bytes = storage(&t.key)?;
            cache.insert(t.key.clone(), bytes);
        }
        let bytes = &cache[&t.key];
        let n_store = bytes.len() / t.elem.size();
        let numel: usize = t.size.iter().product();
        let mut vals = Vec::with_capacity(numel);
        let mut idx = vec![0usize; t.size.len()];
        for _ in 0..numel {
            let off = t.offset + idx.iter().zip(&t.stride).map(|(i, s)| i * s).sum::<usize>();
            if off >= n_store {
                return Err(format!(
                    "tensor {name}: element {off} outside its storage of {n_store}"
                ));
            }
            vals.push(t.elem.read(bytes, off));
            for d in (0..idx.len()).rev() {
                idx[d] += 1;
                if idx[d] < t.size[d] {
                    break;
                }
                idx[d] = 0;
            }
        }
        let tensor = match t.elem {
            Elem::F64 => Tensor::from_vec(vals, &t.size),
            Elem::F32 | Elem::F16 | Elem::BF16 => Tensor::from_vec(
                vals.iter().map(|&v| v as f32).collect::<Vec<f32>>(),
                &t.size,
            ),
            // integer buffers (num_batches_tracked) become float counters
            _ => Tensor::from_vec(vals, &t.size),
        };
        out.insert(name, tensor);
    }
    Ok(out)
}

/// Reads the weights of a `.pth` file (zip or legacy format).
pub fn read(bytes: &[u8]) -> R<StateDict> {
    if bytes.starts_with(b"PK\x03\x04") {
        read_zip(bytes)
    } else {
        read_legacy(bytes)
    }
}

fn read_zip(bytes: &[u8]) -> R<StateDict> {
    let mut z = zip::ZipArchive::new(std::io::Cursor::new(bytes))
        .map_err(|e| format!("not a readable zip archive: {e}"))?;
    let pkl = (0..z.len())
        .filter_map(|i| {
            z.name_for_index(i)
                .and_then(|r| r.ok())
                .map(|s| s.to_string())
        })
        .find(|n| n.ends_with("data.pkl"))
        .ok_or("zip archive without a data.pkl entry: not a torch.save file")?;
    let prefix = pkl[..pkl.len() - "data.pkl".len()].to_string();
    let mut entry = |name: &str| -> R<Vec<u8>> {
        let mut f = z.by_name(name).map_err(|e| format!("entry {name}: {e}"))?;
        let mut v = Vec::new();
        f.read_to_end(&mut v)
            .map_err(|e| format!("entry {name}: {e}"))?;
        Ok(v)
    };
    if let Ok(order) = entry(&format!("{prefix}byteorder"))
        && order != b"little"
    {
        return Err(format!(
            "byte order {:?} is not supported",
            String::from_utf8_lossy(&order)
        ));
    }
    let data = entry(&pkl)?;
    let mut m = Machine {
        b: &data,
        pos: 0,
        stack: vec![],
        memo: HashMap::new(),
    };
    let top = m.run(&storage_from_pid)?;
    let mut refs = Vec::new();
    collect(&top, "", &mut refs)?;
    materialise(refs, &mut |key| entry(&format!("{prefix}data/{key}")))
}

/// The pre-1.6 format: magic, protocol, sys info, the object, the storage
/// keys, then each storage as `numel (u64)` + raw little-endian data.
fn read_legacy(bytes: &[u8]) -> R<StateDict> {
    let mut m = Machine {
        b: bytes,
        pos: 0,
        stack: vec![],
        memo: HashMap::new(),
    };
    let no_pid = |_: V| -> R<V> { Err("unexpected persistent id".into()) };
    let magic = m
        .run(&no_pid)
        .map_err(|e| format!("not a PyTorch file ({e})"))?;
    // torch's legacy magic number 0x1950a86a20f9469cfc6c, little-endian
    let want = [0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19];
    if !matches!(&magic, V::Bytes(b) if b[..] == want) {
        return Err("not a PyTorch file: the legacy magic number is missing".into());
    }
    m.memo.clear();
    let _proto = m.run(&no_pid)?;
    m.memo.clear();
    let _sys = m.run(&no_pid)?;
    m.memo.clear();
    let top = m.run(&|pid| {
        // legacy ids: ('storage', type, key, location, numel, view_metadata)
        storage_from_pid(pid)
    })?;
    m.memo.clear();
    let keys = m.run(&no_pid)?;
    let keys: Vec<String> = match keys {
        V::List(l) => l
            .borrow()
            .iter()
            .map(|k| {
                if let V::Str(s) = k {
                    s.clone()
                } else {
                    format!("{k:?}")
                }
            })
            .collect(),
        other => {
            return Err(format!(
                "legacy .pth: storage key list expected, found {other:?}"
            ));
        }
    };
    let mut refs = Vec::new();
    collect(&top, "", &mut refs)?;
    let elem_of: HashMap<String, Elem> =
        refs.iter().map(|(_, t)| (t.key.clone(), t.elem)).collect();
    let mut pos = m.pos;
    let mut raw: HashMap<String, Vec<u8>> = HashMap::new();
    for k in keys {
        let n = u64::from_le_bytes(
            bytes
                .get(pos..pos + 8)
                .ok_or("legacy .pth truncated in storage sizes")?
                .try_into()
                .expect("8"),
        ) as usize;
        pos += 8;
        let size = elem_of.get(&k).map_or(4, |e| e.size());
        let b = bytes
            .get(pos..pos + n * size)
            .ok_or(format!("legacy .pth: storage {k} truncated"))?;
        raw.insert(k, b.to_vec());
        pos += n * size;
    }
    materialise(refs, &mut |key| {
        raw.get(key)
            .cloned()
            .ok_or(format!("storage {key} missing from legacy .pth"))
    })
}
