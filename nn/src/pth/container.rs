//! The two containers torch writes around its pickle: the zip archive
//! (`archive/data.pkl` + one stored entry per storage) and the legacy
//! stream (five pickles, then every storage as a count and raw bytes).

use std::borrow::Cow;
use std::collections::HashMap;
use std::io::Read;

use super::Weights;
use super::error::PthError;
use super::pickle::{self, Heap, Value};
use super::torch::{self, Storage, clip};

fn layout(msg: String) -> PthError {
    PthError::Layout(msg)
}

pub fn read_zip(bytes: &[u8]) -> Result<Weights, PthError> {
    let mut z = zip::ZipArchive::new(std::io::Cursor::new(bytes)).map_err(PthError::Zip)?;
    let pkl = (0..z.len())
        .filter_map(|i| {
            z.name_for_index(i)
                .and_then(|r| r.ok())
                .map(|s| s.to_string())
        })
        .find(|n| n.ends_with("data.pkl"))
        .ok_or_else(|| {
            layout("zip archive without a data.pkl entry: not a torch.save file".into())
        })?;
    let prefix = pkl[..pkl.len() - "data.pkl".len()].to_string();
    let total = bytes.len() as u64;
    // an entry is read only as far as its declared size, which must fit
    // in the archive: entries are stored (this build reads no compression)
    let mut entry = |name: &str| -> Result<Vec<u8>, PthError> {
        let f = z.by_name(name).map_err(|source| PthError::Entry {
            name: clip(name),
            source,
        })?;
        let size = f.size();
        if size > total {
            return Err(layout(format!(
                "zip entry {} declares {size} bytes, the archive has {total}",
                clip(name)
            )));
        }
        let mut v = Vec::new();
        f.take(size)
            .read_to_end(&mut v)
            .map_err(|source| PthError::EntryRead {
                name: clip(name),
                source,
            })?;
        Ok(v)
    };
    if let Ok(order) = entry(&format!("{prefix}byteorder"))
        && order != b"little"
    {
        return Err(layout(format!(
            "byte order {:?} is not supported",
            clip(&String::from_utf8_lossy(&order))
        )));
    }
    let data = entry(&pkl)?;
    let mut heap = Heap::default();
    let (top, _) = pickle::run(&data, 0, &mut heap)?;
    let found = torch::collect(&heap, &top, heap.len()).map_err(PthError::Torch)?;
    torch::materialise(found, &mut |s: &Storage| {
        entry(&format!("{prefix}data/{}", s.key)).map(Cow::Owned)
    })
}

/// torch's legacy magic number 0x1950a86a20f9469cfc6c, little-endian.
const LEGACY_MAGIC: [u8; 10] = [0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19];

/// The pre-1.6 format: magic, protocol, sys info, the object, the storage
/// keys, then each storage as `numel (u64)` + raw little-endian data.
pub fn read_legacy(bytes: &[u8]) -> Result<Weights, PthError> {
    let mut heap = Heap::default();
    let (magic, pos) = pickle::run(bytes, 0, &mut heap)
        .map_err(|e| layout(format!("not a PyTorch file ({e})")))?;
    if !matches!(&magic, Value::BigInt(b) if b[..] == LEGACY_MAGIC) {
        return Err(layout(
            "not a PyTorch file: the legacy magic number is missing".into(),
        ));
    }
    let (_proto, pos) = pickle::run(bytes, pos, &mut heap)?;
    let (_sys, pos) = pickle::run(bytes, pos, &mut heap)?;
    let (top, pos) = pickle::run(bytes, pos, &mut heap)?;
    let (keys, mut pos) = pickle::run(bytes, pos, &mut heap)?;
    let keys: Vec<String> = match heap.node(&keys) {
        Some(pickle::Node::List(l)) => l
            .iter()
            .map(|k| match k {
                Value::Str(s) => Ok(s.to_string()),
                other => Err(layout(format!(
                    "legacy .pth: a storage key is {}",
                    pickle::kind(other)
                ))),
            })
            .collect::<Result<_, _>>()?,
        _ => {
            return Err(layout(format!(
                "legacy .pth: a list of storage keys expected, found {}",
                pickle::kind(&keys)
            )));
        }
    };
    let elems = torch::storages(&heap).map_err(PthError::Torch)?;
    let found = torch::collect(&heap, &top, heap.len()).map_err(PthError::Torch)?;
    // where each storage's bytes lie (not copied)
    let mut spans: HashMap<String, (usize, usize)> = HashMap::new();
    for k in keys {
        let head = bytes.get(pos..pos.saturating_add(8)).ok_or_else(|| {
            layout(format!(
                "legacy .pth: truncated in the size of storage {}",
                clip(&k)
            ))
        })?;
        let n = u64::from_le_bytes(head.try_into().expect("8 bytes"));
        pos += 8;
        let elem = elems.get(&k).ok_or_else(|| {
            layout(format!(
                "legacy .pth: storage {} has no type in the pickle",
                clip(&k)
            ))
        })?;
        let len = usize::try_from(n)
            .ok()
            .and_then(|n| n.checked_mul(elem.size()))
            .filter(|&l| l <= bytes.len() - pos)
            .ok_or_else(|| {
                layout(format!(
                    "legacy .pth: storage {} declares {n} elements, {} bytes are left",
                    clip(&k),
                    bytes.len() - pos
                ))
            })?;
        spans.insert(k, (pos, len));
        pos += len;
    }
    torch::materialise(found, &mut |s: &Storage| {
        let &(at, len) = spans
            .get(&s.key)
            .ok_or_else(|| layout(format!("storage {} missing from legacy .pth", clip(&s.key))))?;
        Ok(Cow::Borrowed(&bytes[at..at + len]))
    })
}
