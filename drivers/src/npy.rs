//! NumPy `.npy` and `.npz` (uncompressed, as `np.savez` writes), through
//! `npyz`: reading returns every element as f64; writing takes f32 or f64.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

use npyz::WriterBuilder;

#[derive(Debug, thiserror::Error)]
#[error("{path}: {msg}")]
pub struct NpyError {
    pub path: String,
    pub msg: String,
}

fn err(path: &Path, msg: impl Into<String>) -> NpyError {
    NpyError {
        path: path.display().to_string(),
        msg: msg.into(),
    }
}

/// A numeric array: C-order data and its shape.
#[derive(Clone, Debug, PartialEq)]
pub struct Array {
    pub shape: Vec<usize>,
    pub data: Vec<f64>,
}

/// Parses `.npy` bytes (float32/64, int32/64, uint8, bool).
pub fn parse_npy(bytes: &[u8]) -> Result<Array, String> {
    let f = npyz::NpyFile::new(bytes).map_err(|e| format!("not a .npy file: {e}"))?;
    if f.order() != npyz::Order::C {
        return Err("Fortran-order arrays are not supported".into());
    }
    let shape: Vec<usize> = f.shape().iter().map(|&d| d as usize).collect();
    let dtype = f.dtype();
    let descr = dtype.descr();
    let data: Vec<f64> = match descr.as_str() {
        "'<f8'" => f.into_vec::<f64>().map_err(|e| e.to_string())?,
        "'<f4'" => f
            .into_vec::<f32>()
            .map_err(|e| e.to_string())?
            .into_iter()
            .map(f64::from)
            .collect(),
        "'<i8'" => f
            .into_vec::<i64>()
            .map_err(|e| e.to_string())?
            .into_iter()
            .map(|v| v as f64)
            .collect(),
        "'<i4'" => f
            .into_vec::<i32>()
            .map_err(|e| e.to_string())?
            .into_iter()
            .map(f64::from)
            .collect(),
        "'|u1'" => f
            .into_vec::<u8>()
            .map_err(|e| e.to_string())?
            .into_iter()
            .map(f64::from)
            .collect(),
        "'|b1'" => f
            .into_vec::<bool>()
            .map_err(|e| e.to_string())?
            .into_iter()
            .map(|b| b as u8 as f64)
            .collect(),
        other => return Err(format!("dtype {other} is not supported")),
    };
    if data.len() != shape.iter().product::<usize>() {
        return Err(format!("{} values for shape {shape:?}", data.len()));
    }
    Ok(Array { shape, data })
}

pub fn read_npy(path: impl AsRef<Path>) -> Result<Array, NpyError> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| err(path, e.to_string()))?;
    parse_npy(&bytes).map_err(|m| err(path, m))
}

/// Every array of an `.npz` archive, by key (the member name without `.npy`).
pub fn read_npz(path: impl AsRef<Path>) -> Result<BTreeMap<String, Array>, NpyError> {
    let path = path.as_ref();
    let file = std::fs::File::open(path).map_err(|e| err(path, e.to_string()))?;
    let mut z = zip::ZipArchive::new(file)
        .map_err(|e| err(path, format!("not an .npz (zip) archive: {e}")))?;
    let mut out = BTreeMap::new();
    for i in 0..z.len() {
        let mut m = z.by_index(i).map_err(|e| {
            err(
                path,
                format!("member {i}: {e} (compressed .npz files are not supported)"),
            )
        })?;
        let name = m
            .name()
            .map_err(|e| err(path, format!("member {i}: bad name: {e}")))?
            .trim_end_matches(".npy")
            .to_string();
        let mut bytes = Vec::new();
        m.read_to_end(&mut bytes)
            .map_err(|e| err(path, format!("member {name}: {e}")))?;
        out.insert(
            name.clone(),
            parse_npy(&bytes).map_err(|e| err(path, format!("member {name}: {e}")))?,
        );
    }
    Ok(out)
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
