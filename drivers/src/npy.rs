//! NumPy `.npy` and `.npz` (uncompressed, as `np.savez` writes), through
//! `npyz`: reading returns every element as f64; writing takes f32 or f64.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

use npyz::WriterBuilder;

/// A file that could not be read as `.npy` / `.npz`: its path and why.
#[derive(Debug, thiserror::Error)]
pub enum NpyError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Format {
        path: String,
        #[source]
        source: FormatError,
    },
}

/// Why bytes are not an array this reader takes.
#[derive(Debug, thiserror::Error)]
pub enum FormatError {
    #[error("not a .npy file: {0}")]
    NotNpy(String),
    #[error("not a .npy file: {0}")]
    Parse(#[source] std::io::Error),
    #[error("the .npy header {0}")]
    Header(String),
    #[error("Fortran-order arrays are not supported")]
    FortranOrder,
    #[error("dimension {0} does not fit")]
    Dimension(u64),
    #[error("dtype {0} is not supported")]
    Dtype(String),
    #[error("shape {0} has more elements than memory holds")]
    TooLarge(String),
    #[error(
        "shape {shape:?} needs {need} bytes of data, the file has {present} after its header (truncated?)"
    )]
    Truncated {
        shape: Vec<usize>,
        need: usize,
        present: usize,
    },
    #[error("the data: {0}")]
    Data(#[source] std::io::Error),
    #[error("{got} values for shape {shape:?}")]
    Count { got: usize, shape: Vec<usize> },
    #[error("not an .npz (zip) archive: {0}")]
    NotZip(#[source] zip::result::ZipError),
    #[error("member {index}: {source} (compressed .npz files are not supported)")]
    Member {
        index: usize,
        #[source]
        source: zip::result::ZipError,
    },
    #[error("member {name} declares {size} bytes, the archive has {have}")]
    MemberSize {
        name: String,
        size: u64,
        have: usize,
    },
    #[error("no `{0}` array")]
    Missing(&'static str),
    #[error("`{name}` has shape {shape:?}, expected {expected}")]
    Shape {
        name: &'static str,
        shape: Vec<usize>,
        expected: &'static str,
    },
    #[error("member {name}: {source}")]
    InMember {
        name: String,
        #[source]
        source: Box<FormatError>,
    },
}

impl NpyError {
    fn io(path: &Path, source: std::io::Error) -> NpyError {
        NpyError::Io {
            path: path.display().to_string(),
            source,
        }
    }
    pub fn format(path: &Path, source: FormatError) -> NpyError {
        NpyError::Format {
            path: path.display().to_string(),
            source,
        }
    }
}

/// A numeric array: C-order data and its shape.
#[derive(Clone, Debug, PartialEq)]
pub struct Array {
    pub shape: Vec<usize>,
    pub data: Vec<f64>,
}

/// Parses `.npy` bytes (float32/64, int32/64, uint8, bool).
pub fn parse_npy(bytes: &[u8]) -> Result<Array, FormatError> {
    let data_at = check_npy_header(bytes)?;
    let f = npyz::NpyFile::new(bytes).map_err(FormatError::Parse)?;
    if f.order() != npyz::Order::C {
        return Err(FormatError::FortranOrder);
    }
    let shape: Vec<usize> = f
        .shape()
        .iter()
        .map(|&d| usize::try_from(d).map_err(|_| FormatError::Dimension(d)))
        .collect::<Result<_, _>>()?;
    let dtype = f.dtype();
    let descr = dtype.descr();
    // the header's shape must be backed by data before anything is read
    let elem = match descr.as_str() {
        "'<f8'" | "'<i8'" => 8,
        "'<f4'" | "'<i4'" => 4,
        "'|u1'" | "'|b1'" => 1,
        other => return Err(FormatError::Dtype(clip(other))),
    };
    let need = shape
        .iter()
        .try_fold(elem, |n: usize, &d| n.checked_mul(d))
        .ok_or_else(|| FormatError::TooLarge(format!("{shape:?}")))?;
    let present = bytes.len() - data_at;
    if need > present {
        return Err(FormatError::Truncated {
            shape,
            need,
            present,
        });
    }
    let data: Vec<f64> = match descr.as_str() {
        "'<f8'" => f.into_vec::<f64>().map_err(FormatError::Data)?,
        "'<f4'" => f
            .into_vec::<f32>()
            .map_err(FormatError::Data)?
            .into_iter()
            .map(f64::from)
            .collect(),
        "'<i8'" => f
            .into_vec::<i64>()
            .map_err(FormatError::Data)?
            .into_iter()
            .map(|v| v as f64)
            .collect(),
        "'<i4'" => f
            .into_vec::<i32>()
            .map_err(FormatError::Data)?
            .into_iter()
            .map(f64::from)
            .collect(),
        "'|u1'" => f
            .into_vec::<u8>()
            .map_err(FormatError::Data)?
            .into_iter()
            .map(f64::from)
            .collect(),
        "'|b1'" => f
            .into_vec::<bool>()
            .map_err(FormatError::Data)?
            .into_iter()
            .map(|b| b as u8 as f64)
            .collect(),
        _ => unreachable!("dtypes checked above"),
    };
    if data.len() != shape.iter().product::<usize>() {
        return Err(FormatError::Count {
            got: data.len(),
            shape,
        });
    }
    Ok(Array { shape, data })
}

/// The fixed part of an `.npy` header, checked before the parser sees it:
/// it would allocate a header of whatever length the file declares.
/// Returns where the data start.
fn check_npy_header(b: &[u8]) -> Result<usize, FormatError> {
    if !b.starts_with(b"\x93NUMPY") || b.len() < 10 {
        return Err(FormatError::NotNpy("no \\x93NUMPY magic".into()));
    }
    let (len, at) = match b[6] {
        1 => (u16::from_le_bytes([b[8], b[9]]) as usize, 10),
        2 | 3 if b.len() >= 12 => (u32::from_le_bytes([b[8], b[9], b[10], b[11]]) as usize, 12),
        v => return Err(FormatError::NotNpy(format!("format version {v}"))),
    };
    if len > b.len() - at {
        return Err(FormatError::NotNpy(format!(
            "its header declares {len} bytes, {} follow",
            b.len() - at
        )));
    }
    // numpy's own limit (np.load's max_header_size); and a header is a
    // flat dict with one shape tuple: deeper nesting sent the parser into
    // exponential backtracking (a fuzz finding)
    if len > MAX_HEADER {
        return Err(FormatError::Header(format!(
            "has {len} bytes, more than numpy reads ({MAX_HEADER})"
        )));
    }
    let (mut depth, mut quote) = (0usize, None);
    for &c in &b[at..at + len] {
        match (quote, c) {
            (Some(q), _) if c == q => quote = None,
            (Some(_), _) => {}
            (None, b'\'' | b'"') => quote = Some(c),
            (None, b'{' | b'(' | b'[') => {
                depth += 1;
                if depth > 2 {
                    return Err(FormatError::Header(
                        "nests deeper than a dict holding a shape".into(),
                    ));
                }
            }
            (None, b'}' | b')' | b']') => depth = depth.saturating_sub(1),
            _ => {}
        }
    }
    check_shape_text(&b[at..at + len])?;
    Ok(at + len)
}

/// The header's `'shape': (a, b, ...)`, multiplied out in order with
/// checks: the parser multiplies it unchecked (a debug build panics, a
/// release build wraps around to a small count).
fn check_shape_text(header: &[u8]) -> Result<(), FormatError> {
    let text = String::from_utf8_lossy(header);
    let Some(at) = text.find("'shape'") else {
        return Ok(()); // the parser reports the missing key
    };
    let rest = &text[at + "'shape'".len()..];
    let (Some(open), Some(close)) = (rest.find('('), rest.find(')')) else {
        return Ok(());
    };
    if close < open {
        return Ok(());
    }
    let mut n = 1u64;
    for d in rest[open + 1..close]
        .split(',')
        .map(str::trim)
        .filter(|d| !d.is_empty())
    {
        let d: u64 = d
            .parse()
            .map_err(|_| FormatError::Header(format!("shape entry {} is not a size", clip(d))))?;
        n = n
            .checked_mul(d)
            .filter(|&n| n <= u64::MAX >> 4)
            .ok_or_else(|| FormatError::TooLarge(clip(&rest[open..=close])))?;
    }
    Ok(())
}

/// The longest `.npy` header numpy reads by default.
const MAX_HEADER: usize = 10_000;

pub fn read_npy(path: impl AsRef<Path>) -> Result<Array, NpyError> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| NpyError::io(path, e))?;
    parse_npy(&bytes).map_err(|e| NpyError::format(path, e))
}

/// Every array of an `.npz` archive, by key (the member name without `.npy`).
pub fn read_npz(path: impl AsRef<Path>) -> Result<BTreeMap<String, Array>, NpyError> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| NpyError::io(path, e))?;
    parse_npz(&bytes).map_err(|e| NpyError::format(path, e))
}

/// Parses `.npz` bytes: every member as an array. Members are stored, as
/// `np.savez` writes them; a member is read only as far as its declared
/// size, which must fit in the archive.
pub fn parse_npz(bytes: &[u8]) -> Result<BTreeMap<String, Array>, FormatError> {
    let mut z = zip::ZipArchive::new(std::io::Cursor::new(bytes)).map_err(FormatError::NotZip)?;
    let mut out = BTreeMap::new();
    for i in 0..z.len() {
        let m = z
            .by_index(i)
            .map_err(|source| FormatError::Member { index: i, source })?;
        let name = m
            .name()
            .map_err(|source| FormatError::Member { index: i, source })?
            .trim_end_matches(".npy")
            .to_string();
        let name = clip(&name);
        if m.size() > bytes.len() as u64 {
            return Err(FormatError::MemberSize {
                name,
                size: m.size(),
                have: bytes.len(),
            });
        }
        let in_member = |name: &str, e: FormatError| FormatError::InMember {
            name: name.to_string(),
            source: Box::new(e),
        };
        let mut data = Vec::new();
        let size = m.size();
        m.take(size)
            .read_to_end(&mut data)
            .map_err(|e| in_member(&name, FormatError::Data(e)))?;
        let a = parse_npy(&data).map_err(|e| in_member(&name, e))?;
        out.insert(name, a);
    }
    Ok(out)
}

/// A name or value from a file as a message may show it: 60 characters.
fn clip(s: &str) -> String {
    if s.chars().count() <= 60 {
        s.to_string()
    } else {
        format!("{}...", s.chars().take(60).collect::<String>())
    }
}

/// `.npy` bytes (format 1.0) of f32 or f64 data.
pub fn npy<T: npyz::AutoSerialize + Copy>(data: &[T], shape: &[u64]) -> Vec<u8> {
    let mut buf = Vec::new();
    let mut w = npyz::WriteOptions::<T>::new()
        .default_dtype()
        .shape(shape)
        .writer(&mut buf)
        .begin_nd()
        .expect("in-memory write");
    w.extend(data.iter().copied()).expect("in-memory write");
    w.finish().expect("in-memory write");
    buf
}

pub fn npy_f32(data: &[f32], shape: &[u64]) -> Vec<u8> {
    npy(data, shape)
}

pub fn npy_f64(data: &[f64], shape: &[u64]) -> Vec<u8> {
    npy(data, shape)
}

/// `np.savez` bytes: an uncompressed zip of `.npy` members, by key.
pub fn npz_bytes(members: &[(&str, Vec<u8>)]) -> Vec<u8> {
    use std::io::Write;
    let mut z = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for (name, bytes) in members {
        z.start_file(format!("{name}.npy"), opts)
            .expect("in-memory zip");
        z.write_all(bytes).expect("in-memory zip");
    }
    z.finish().expect("in-memory zip").into_inner()
}
