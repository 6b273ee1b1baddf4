//! A pickle reader that executes nothing. It runs the opcode stream into a
//! heap of inert nodes: a `REDUCE` (a call) or `NEWOBJ` becomes an
//! [`Node::Object`] that records its class and arguments, `BUILD` records
//! the state, `SETITEM`/`APPEND` on an object record its items. What the
//! objects mean is for the caller (the torch layer) to read.
//!
//! Limits no file can get past: values are small handles, so the memo and
//! `DUP` share a node instead of copying it; containers live in one flat
//! heap (no recursive drop, cycles cost nothing); the number of values one
//! pickle may create is bounded in proportion to its length and absolutely;
//! error messages name the opcode and its byte offset and never format a
//! value.

use std::collections::HashMap;
use std::rc::Rc;

/// At most this many values (stack pushes, heap nodes, memo entries) per
/// pickle: a weight file's pickle holds a few thousand; this bounds the
/// machine's memory to a few hundred MB whatever the input.
pub const MAX_VALUES: usize = 1 << 22;

/// A value on the stack or in a container. Cloning is O(1).
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    /// an integer wider than 64 bits: its little-endian bytes
    BigInt(Rc<[u8]>),
    Float(f64),
    Str(Rc<str>),
    Bytes(Rc<[u8]>),
    Global(Rc<str>, Rc<str>),
    /// a node of the heap
    Ref(usize),
    Mark,
}

/// What a `Ref` points to.
#[derive(Debug)]
pub enum Node {
    Tuple(Vec<Value>),
    /// a list, or a set (read as a list)
    List(Vec<Value>),
    Dict(Vec<(Value, Value)>),
    /// `class(*args)` as `REDUCE`/`NEWOBJ` left it: nothing was called.
    /// Boxed: objects are few, and every node is as large as the largest.
    Object(Box<Object>),
    /// a persistent id (`BINPERSID`), for the container to resolve
    Persistent(Value),
}

/// An object: its class, arguments and what the pickle set on it.
#[derive(Debug)]
pub struct Object {
    pub class: Value,
    /// the argument tuple (a `Ref`), shared, not copied
    pub args: Value,
    pub state: Option<Value>,
    /// `SETITEM(S)` on the object (a dict subclass, e.g. OrderedDict)
    pub items: Vec<(Value, Value)>,
    /// `APPEND(S)` on the object (a list subclass)
    pub list: Vec<Value>,
}

/// The opcodes this reader knows (protocols 0–5 less the text-mode
/// numbers and out-of-band buffers, which torch never writes).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Op {
    Proto = 0x80,
    Frame = 0x95,
    Stop = b'.',
    Global = b'c',
    StackGlobal = 0x93,
    BinPut = b'q',
    LongBinPut = b'r',
    Memoize = 0x94,
    BinGet = b'h',
    LongBinGet = b'j',
    Mark = b'(',
    EmptyTuple = b')',
    Tuple = b't',
    Tuple1 = 0x85,
    Tuple2 = 0x86,
    Tuple3 = 0x87,
    EmptyList = b']',
    List = b'l',
    Append = b'a',
    Appends = b'e',
    EmptyDict = b'}',
    Dict = b'd',
    SetItem = b's',
    SetItems = b'u',
    EmptySet = 0x8f,
    AddItems = 0x90,
    FrozenSet = 0x91,
    BinInt = b'J',
    BinInt1 = b'K',
    BinInt2 = b'M',
    Long1 = 0x8a,
    Long4 = 0x8b,
    BinFloat = b'G',
    BinUnicode = b'X',
    ShortBinUnicode = 0x8c,
    BinUnicode8 = 0x8d,
    ShortBinString = b'U',
    BinString = b'T',
    ShortBinBytes = b'C',
    BinBytes = b'B',
    BinBytes8 = 0x8e,
    None = b'N',
    NewTrue = 0x88,
    NewFalse = 0x89,
    Reduce = b'R',
    NewObj = 0x81,
    NewObjEx = 0x92,
    Build = b'b',
    BinPersId = b'Q',
    Pop = b'0',
    PopMark = b'1',
    Dup = b'2',
}

impl Op {
    /// Every opcode, for `from_byte` and for tools that generate pickles.
    pub const ALL: [Op; 52] = [
        Op::Proto,
        Op::Frame,
        Op::Stop,
        Op::Global,
        Op::StackGlobal,
        Op::BinPut,
        Op::LongBinPut,
        Op::Memoize,
        Op::BinGet,
        Op::LongBinGet,
        Op::Mark,
        Op::EmptyTuple,
        Op::Tuple,
        Op::Tuple1,
        Op::Tuple2,
        Op::Tuple3,
        Op::EmptyList,
        Op::List,
        Op::Append,
        Op::Appends,
        Op::EmptyDict,
        Op::Dict,
        Op::SetItem,
        Op::SetItems,
        Op::EmptySet,
        Op::AddItems,
        Op::FrozenSet,
        Op::BinInt,
        Op::BinInt1,
        Op::BinInt2,
        Op::Long1,
        Op::Long4,
        Op::BinFloat,
        Op::BinUnicode,
        Op::ShortBinUnicode,
        Op::BinUnicode8,
        Op::ShortBinString,
        Op::BinString,
        Op::ShortBinBytes,
        Op::BinBytes,
        Op::BinBytes8,
        Op::None,
        Op::NewTrue,
        Op::NewFalse,
        Op::Reduce,
        Op::NewObj,
        Op::NewObjEx,
        Op::Build,
        Op::BinPersId,
        Op::Pop,
        Op::PopMark,
        Op::Dup,
    ];

    pub fn from_byte(b: u8) -> Option<Op> {
        OP_OF_BYTE[b as usize]
    }

    /// Bytes of argument that follow the opcode: fixed, a length prefix of
    /// `n` bytes, or text lines (for `GLOBAL`).
    pub fn argument(self) -> Arg {
        match self {
            Op::Proto | Op::BinPut | Op::BinGet | Op::BinInt1 => Arg::Fixed(1),
            Op::BinInt2 => Arg::Fixed(2),
            Op::LongBinPut | Op::LongBinGet | Op::BinInt => Arg::Fixed(4),
            Op::Frame | Op::BinFloat => Arg::Fixed(8),
            Op::Long1 | Op::ShortBinUnicode | Op::ShortBinString | Op::ShortBinBytes => {
                Arg::Counted(1)
            }
            Op::Long4 | Op::BinUnicode | Op::BinString | Op::BinBytes => Arg::Counted(4),
            Op::BinUnicode8 | Op::BinBytes8 => Arg::Counted(8),
            Op::Global => Arg::Lines(2),
            _ => Arg::Fixed(0),
        }
    }
}

/// `Op::from_byte` as a table: the machine looks up every opcode byte.
const OP_OF_BYTE: [Option<Op>; 256] = {
    let mut t = [None; 256];
    let mut i = 0;
    while i < Op::ALL.len() {
        t[Op::ALL[i] as u8 as usize] = Some(Op::ALL[i]);
        i += 1;
    }
    t
};

/// How an opcode's argument is laid out in the stream.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Arg {
    Fixed(usize),
    /// a little-endian length of this many bytes, then that many bytes
    Counted(usize),
    /// newline-terminated lines
    Lines(usize),
}

/// Why a pickle could not be read: what, at which opcode and byte.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("pickle byte {offset} ({op}): {what}")]
pub struct PickleError {
    pub offset: usize,
    /// the opcode's name, or its byte when it is unknown
    pub op: String,
    pub what: String,
}

/// The heap of one or more pickles read from the same stream.
#[derive(Debug, Default)]
pub struct Heap {
    nodes: Vec<Node>,
}

impl Heap {
    pub fn len(&self) -> usize {
        self.nodes.len()
    }
    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }
    pub fn get(&self, id: usize) -> &Node {
        &self.nodes[id]
    }
    /// The node a value refers to, if it is a reference.
    pub fn node(&self, v: &Value) -> Option<&Node> {
        match v {
            Value::Ref(id) => self.nodes.get(*id),
            _ => None,
        }
    }
}

/// The values a pickle of `len` bytes may create: every opcode creates at
/// most one, so `len` would do; the margin keeps tiny pickles workable.
pub fn value_limit(len: usize) -> usize {
    MAX_VALUES.min(len.saturating_mul(2) + 64)
}

/// Runs one pickle (to its `STOP`) from `bytes[start..]` into `heap`.
/// Returns the pickled value and the offset after `STOP`.
pub fn run(bytes: &[u8], start: usize, heap: &mut Heap) -> Result<(Value, usize), PickleError> {
    let mut m = Machine {
        b: bytes,
        pos: start,
        op_at: start,
        op: Op::Stop,
        stack: Vec::new(),
        memo: HashMap::new(),
        heap,
        budget: value_limit(bytes.len().saturating_sub(start)),
    };
    let v = m.run()?;
    Ok((v, m.pos))
}

struct Machine<'a> {
    b: &'a [u8],
    pos: usize,
    /// where the current opcode starts, and which it is (for errors)
    op_at: usize,
    op: Op,
    stack: Vec<Value>,
    memo: HashMap<u32, Value>,
    heap: &'a mut Heap,
    /// values this pickle may still create
    budget: usize,
}

type Step<T> = Result<T, String>;

impl<'a> Machine<'a> {
    fn run(&mut self) -> Result<Value, PickleError> {
        loop {
            self.op_at = self.pos;
            let byte = *self.b.get(self.pos).ok_or_else(|| PickleError {
                offset: self.pos,
                op: "end".into(),
                what: "the pickle ends before its STOP opcode".into(),
            })?;
            self.pos += 1;
            let Some(op) = Op::from_byte(byte) else {
                return Err(PickleError {
                    offset: self.op_at,
                    op: format!("0x{byte:02x}"),
                    what: "unsupported opcode".into(),
                });
            };
            self.op = op;
            match self.step(op) {
                Ok(Some(v)) => return Ok(v),
                Ok(None) => {}
                Err(what) => {
                    return Err(PickleError {
                        offset: self.op_at,
                        op: format!("{op:?}"),
                        what,
                    });
                }
            }
        }
    }

    fn take(&mut self, n: usize) -> Step<&'a [u8]> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.b.len());
        let end = end.ok_or_else(|| {
            format!(
                "needs {n} bytes of argument, the stream has {}",
                self.b.len() - self.pos
            )
        })?;
        let s = &self.b[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn le(&mut self, n: usize) -> Step<u64> {
        let mut v = 0u64;
        for (i, &x) in self.take(n)?.iter().enumerate() {
            v |= (x as u64) << (8 * i);
        }
        Ok(v)
    }
    /// A length prefix of `n` bytes, then that many bytes.
    fn counted(&mut self, n: usize) -> Step<&'a [u8]> {
        let len = self.le(n)?;
        let len = usize::try_from(len).map_err(|_| format!("length {len} does not fit"))?;
        self.take(len)
    }
    fn line(&mut self) -> Step<Rc<str>> {
        let rest = &self.b[self.pos..];
        let end = rest
            .iter()
            .position(|&c| c == b'\n')
            .ok_or("unterminated text line")?;
        self.pos += end + 1;
        Ok(String::from_utf8_lossy(&rest[..end]).into())
    }

    fn spend(&mut self) -> Step<()> {
        if self.budget == 0 {
            return Err(format!(
                "more values than a pickle of {} bytes may create",
                self.b.len()
            ));
        }
        self.budget -= 1;
        Ok(())
    }
    fn push(&mut self, v: Value) -> Step<()> {
        self.spend()?;
        self.stack.push(v);
        Ok(())
    }
    fn push_node(&mut self, n: Node) -> Step<()> {
        self.spend()?;
        self.heap.nodes.push(n);
        let id = self.heap.nodes.len() - 1;
        self.push(Value::Ref(id))
    }
    fn pop(&mut self) -> Step<Value> {
        match self.stack.pop() {
            Some(Value::Mark) => Err("found a MARK where a value was expected".into()),
            Some(v) => Ok(v),
            None => Err("the stack is empty".into()),
        }
    }
    fn pop_mark(&mut self) -> Step<Vec<Value>> {
        let i = self
            .stack
            .iter()
            .rposition(|v| matches!(v, Value::Mark))
            .ok_or("no MARK on the stack")?;
        let items = self.stack.split_off(i + 1);
        self.stack.pop();
        Ok(items)
    }
    fn top(&self) -> Step<&Value> {
        match self.stack.last() {
            Some(Value::Mark) => Err("found a MARK where a value was expected".into()),
            Some(v) => Ok(v),
            None => Err("the stack is empty".into()),
        }
    }
    /// The node on top of the stack, to modify in place.
    fn top_node(&mut self) -> Step<&mut Node> {
        let top = self.top()?;
        let Value::Ref(id) = *top else {
            return Err(format!(
                "expects a container on the stack, found {}",
                kind(top)
            ));
        };
        Ok(&mut self.heap.nodes[id])
    }
    fn memo_put(&mut self, i: u32) -> Step<()> {
        let v = self.top()?.clone();
        self.spend()?;
        self.memo.insert(i, v);
        Ok(())
    }
    fn memo_get(&mut self, i: u32) -> Step<()> {
        let v = self
            .memo
            .get(&i)
            .cloned()
            .ok_or(format!("memo {i} is not set"))?;
        self.push(v)
    }
    fn string(&mut self, n: usize) -> Step<()> {
        let s = String::from_utf8_lossy(self.counted(n)?).into();
        self.push(Value::Str(s))
    }
    fn bytes(&mut self, n: usize) -> Step<()> {
        let b = self.counted(n)?.into();
        self.push(Value::Bytes(b))
    }
    fn pairs(items: Vec<Value>) -> Step<Vec<(Value, Value)>> {
        if !items.len().is_multiple_of(2) {
            return Err(format!("{} items do not make key-value pairs", items.len()));
        }
        let mut it = items.into_iter();
        let mut out = Vec::new();
        while let (Some(k), Some(v)) = (it.next(), it.next()) {
            out.push((k, v));
        }
        Ok(out)
    }
    fn set_items(&mut self, kv: Vec<(Value, Value)>) -> Step<()> {
        match self.top_node()? {
            Node::Dict(d) => d.extend(kv),
            Node::Object(o) => o.items.extend(kv),
            other => return Err(format!("sets items on {}", node_kind(other))),
        }
        Ok(())
    }
    fn append(&mut self, vs: Vec<Value>) -> Step<()> {
        match self.top_node()? {
            Node::List(l) => l.extend(vs),
            Node::Object(o) => o.list.extend(vs),
            other => return Err(format!("appends to {}", node_kind(other))),
        }
        Ok(())
    }
    fn object(&mut self, class: Value, args: Value) -> Step<()> {
        if !matches!(self.heap.node(&args), Some(Node::Tuple(_))) {
            return Err(format!("arguments are {}, not a tuple", kind(&args)));
        }
        self.push_node(Node::Object(Box::new(Object {
            class,
            args,
            state: None,
            items: vec![],
            list: vec![],
        })))
    }

    /// One opcode; `Some` at `STOP`. Long by nature: one short arm per
    /// opcode of [`Op`], the table of what each does, kept in one place.
    fn step(&mut self, op: Op) -> Step<Option<Value>> {
        match op {
            Op::Proto => {
                self.take(1)?;
            }
            Op::Frame => {
                self.take(8)?;
            }
            Op::Stop => return self.pop().map(Some),
            Op::Global => {
                let m = self.line()?;
                let n = self.line()?;
                self.push(Value::Global(m, n))?;
            }
            Op::StackGlobal => {
                let n = self.pop()?;
                let m = self.pop()?;
                let (Value::Str(m), Value::Str(n)) = (m, n) else {
                    return Err("needs two strings".into());
                };
                self.push(Value::Global(m, n))?;
            }
            Op::BinPut => {
                let i = self.le(1)? as u32;
                self.memo_put(i)?;
            }
            Op::LongBinPut => {
                let i = self.le(4)? as u32;
                self.memo_put(i)?;
            }
            Op::Memoize => {
                let i = u32::try_from(self.memo.len()).map_err(|_| "memo is full")?;
                self.memo_put(i)?;
            }
            Op::BinGet => {
                let i = self.le(1)? as u32;
                self.memo_get(i)?;
            }
            Op::LongBinGet => {
                let i = self.le(4)? as u32;
                self.memo_get(i)?;
            }
            Op::Mark => self.push(Value::Mark)?,
            Op::EmptyTuple => self.push_node(Node::Tuple(vec![]))?,
            Op::Tuple => {
                let items = self.pop_mark()?;
                self.push_node(Node::Tuple(items))?;
            }
            Op::Tuple1 | Op::Tuple2 | Op::Tuple3 => {
                let n = (op as u8 - Op::Tuple1 as u8 + 1) as usize;
                let mut items = (0..n).map(|_| self.pop()).collect::<Step<Vec<_>>>()?;
                items.reverse();
                self.push_node(Node::Tuple(items))?;
            }
            Op::EmptyList | Op::EmptySet => self.push_node(Node::List(vec![]))?,
            Op::List | Op::FrozenSet => {
                let items = self.pop_mark()?;
                self.push_node(Node::List(items))?;
            }
            Op::Append => {
                let v = self.pop()?;
                self.append(vec![v])?;
            }
            Op::Appends | Op::AddItems => {
                let items = self.pop_mark()?;
                self.append(items)?;
            }
            Op::EmptyDict => self.push_node(Node::Dict(vec![]))?,
            Op::Dict => {
                let items = Self::pairs(self.pop_mark()?)?;
                self.push_node(Node::Dict(items))?;
            }
            Op::SetItem => {
                let v = self.pop()?;
                let k = self.pop()?;
                self.set_items(vec![(k, v)])?;
            }
            Op::SetItems => {
                let items = Self::pairs(self.pop_mark()?)?;
                self.set_items(items)?;
            }
            Op::BinInt => {
                let v = self.le(4)? as u32 as i32;
                self.push(Value::Int(v as i64))?;
            }
            Op::BinInt1 => {
                let v = self.le(1)?;
                self.push(Value::Int(v as i64))?;
            }
            Op::BinInt2 => {
                let v = self.le(2)?;
                self.push(Value::Int(v as i64))?;
            }
            Op::Long1 | Op::Long4 => {
                let b = self.counted(if op == Op::Long1 { 1 } else { 4 })?;
                self.push(le_signed(b).map_or_else(|| Value::BigInt(b.into()), Value::Int))?;
            }
            Op::BinFloat => {
                let b: [u8; 8] = self.take(8)?.try_into().map_err(|_| "8 bytes")?;
                self.push(Value::Float(f64::from_be_bytes(b)))?;
            }
            Op::BinUnicode | Op::BinString => self.string(4)?,
            Op::ShortBinUnicode | Op::ShortBinString => self.string(1)?,
            Op::BinUnicode8 => self.string(8)?,
            Op::ShortBinBytes => self.bytes(1)?,
            Op::BinBytes => self.bytes(4)?,
            Op::BinBytes8 => self.bytes(8)?,
            Op::None => self.push(Value::None)?,
            Op::NewTrue => self.push(Value::Bool(true))?,
            Op::NewFalse => self.push(Value::Bool(false))?,
            Op::Reduce | Op::NewObj => {
                let args = self.pop()?;
                let class = self.pop()?;
                self.object(class, args)?;
            }
            Op::NewObjEx => {
                self.pop()?; // keyword arguments: not kept
                let args = self.pop()?;
                let class = self.pop()?;
                self.object(class, args)?;
            }
            Op::Build => {
                let s = self.pop()?;
                match self.top_node()? {
                    Node::Object(o) => o.state = Some(s),
                    other => return Err(format!("sets the state of {}", node_kind(other))),
                }
            }
            Op::BinPersId => {
                let pid = self.pop()?;
                self.push_node(Node::Persistent(pid))?;
            }
            Op::Pop => {
                self.pop()?;
            }
            Op::PopMark => {
                self.pop_mark()?;
            }
            Op::Dup => {
                let v = self.top()?.clone();
                self.push(v)?;
            }
        }
        Ok(None)
    }
}

/// A signed little-endian integer of up to 8 bytes (`LONG1`/`LONG4`).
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

/// What a value is, for messages (never its contents).
pub fn kind(v: &Value) -> &'static str {
    match v {
        Value::None => "None",
        Value::Bool(_) => "a bool",
        Value::Int(_) | Value::BigInt(_) => "an integer",
        Value::Float(_) => "a float",
        Value::Str(_) => "a string",
        Value::Bytes(_) => "bytes",
        Value::Global(..) => "a class",
        Value::Ref(_) => "a container",
        Value::Mark => "a MARK",
    }
}

/// What a node is, for messages.
pub fn node_kind(n: &Node) -> &'static str {
    match n {
        Node::Tuple(_) => "a tuple",
        Node::List(_) => "a list",
        Node::Dict(_) => "a dict",
        Node::Object(_) => "an object",
        Node::Persistent(_) => "a persistent id",
    }
}
