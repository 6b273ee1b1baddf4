//! Every reader of untrusted bytes, with its seeds: the repository's test
//! files where there are some, else files made by our own writers.

use std::io::Write;
use std::path::Path;

use drivers::netft::{RdtRecord, decode_records};

/// How inputs of a target are made from its seeds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mutation {
    Bytes,
    /// opcode-level mutation of a pickle, which is then wrapped in a zip
    /// `.pth` beside the seed file's storages
    Pickle,
}

pub struct Target {
    pub name: &'static str,
    pub what: &'static str,
    pub mutation: Mutation,
    pub seeds: Vec<Vec<u8>>,
    /// Reads one input; `Err` is a refusal (fine), a panic is a finding.
    pub read: fn(&[u8]) -> Result<(), String>,
    /// How many bytes a reader may allocate for an input of `len` bytes.
    pub allowance: fn(usize) -> usize,
}

const MIB: usize = 1 << 20;

fn proportional(len: usize) -> usize {
    16 * MIB + 64 * len
}

/// Pickles: each opcode byte may create one value (a heap node, a stack
/// slot, a memo entry: tens of bytes each, and vectors grow by doubling),
/// and no pickle more than `nn::pth::pickle::MAX_VALUES`.
fn pickle_allowance(len: usize) -> usize {
    16 * MIB + 256 * len
}

/// Images: the decoded picture (at most 2048 pixels per byte, the check
/// `decode_bgr` makes) in RGB and BGR.
fn image_allowance(len: usize) -> usize {
    16 * MIB + 2 * 3 * (2048 * len + MIB)
}

fn repo_file(rel: &str) -> Vec<u8> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(rel);
    std::fs::read(&p).unwrap_or_else(|e| panic!("fuzz seed {}: {e}", p.display()))
}

/// The pickle and the other entries of a zip `.pth`.
fn split_pth(zip_bytes: &[u8]) -> (Vec<u8>, Vec<(String, Vec<u8>)>) {
    let mut z = zip::ZipArchive::new(std::io::Cursor::new(zip_bytes)).expect("a seed .pth");
    let mut pkl = Vec::new();
    let mut rest = Vec::new();
    for i in 0..z.len() {
        let mut f = z.by_index(i).expect("an entry");
        let name = f.name().expect("a name").to_string();
        let mut b = Vec::new();
        std::io::Read::read_to_end(&mut f, &mut b).expect("readable");
        if name.ends_with("data.pkl") {
            pkl = b;
        } else {
            rest.push((name, b));
        }
    }
    (pkl, rest)
}

/// A zip `.pth` of this pickle beside the storages of `sd.pth` (stored,
/// as torch writes).
pub fn wrap_pickle(pkl: &[u8]) -> Vec<u8> {
    thread_local! {
        static REST: Vec<(String, Vec<u8>)> = split_pth(&repo_file("nn/tests/data/views.pth")).1
            .into_iter()
            .chain(split_pth(&repo_file("nn/tests/data/sd.pth")).1)
            .collect();
    }
    let mut z = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let o =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    z.start_file("archive/data.pkl", o).expect("in memory");
    z.write_all(pkl).expect("in memory");
    REST.with(|rest| {
        let mut seen = std::collections::HashSet::new();
        for (name, b) in rest {
            if seen.insert(name.clone()) {
                z.start_file(name.as_str(), o).expect("in memory");
                z.write_all(b).expect("in memory");
            }
        }
    });
    z.finish().expect("in memory").into_inner()
}

fn pth(b: &[u8]) -> Result<(), String> {
    nn::pth::read(b).map(drop).map_err(|e| e.to_string())
}

fn pth_pickle(b: &[u8]) -> Result<(), String> {
    pth(&wrap_pickle(b))
}

fn safetensors(b: &[u8]) -> Result<(), String> {
    nn::safetensors_io::parse(b)
        .map(drop)
        .map_err(|e| format!("{:#}", anyhow::Error::from(e)))
}

fn npy_file(b: &[u8]) -> Result<(), String> {
    drivers::npy::parse_npy(b)
        .map(drop)
        .map_err(|e| e.to_string())
}

fn cam_params(b: &[u8]) -> Result<(), String> {
    let a = drivers::npy::parse_npz(b).map_err(|e| e.to_string())?;
    // the readers of both npz files of a recording
    let _ = drivers::camera::CameraCalibration::from_arrays(&a);
    a.get("ids").map(|ids| ids.shape.first()).ok_or("no ids")?;
    Ok(())
}

fn image(b: &[u8]) -> Result<(), String> {
    drivers::source::decode_bgr(b).map(drop)
}

fn state(b: &[u8]) -> Result<(), String> {
    let text = std::str::from_utf8(b).map_err(|e| e.to_string())?;
    drivers::recording::parse_state(text).map(drop)
}

fn config(b: &[u8]) -> Result<(), String> {
    let text = std::str::from_utf8(b).map_err(|e| e.to_string())?;
    viper::config::Config::from_toml(text)
        .map(drop)
        .map_err(|e| format!("{e:#}"))
}

fn robot_status(b: &[u8]) -> Result<(), String> {
    let text = std::str::from_utf8(b).map_err(|e| e.to_string())?;
    let v = drivers::stretch::parse_python_json(text).map_err(|e| e.to_string())?;
    let _ = drivers::stretch::Command::from_json(text);
    let _ = drivers::stretch_link::RemoteMove::from_json(&v);
    drivers::stretch::PosDict::from_status(&v)
        .map(drop)
        .map_err(|e| e.to_string())
}

fn netft_xml(b: &[u8]) -> Result<(), String> {
    let text = std::str::from_utf8(b).map_err(|e| e.to_string())?;
    let cal = drivers::netft::parse_netftapi2_xml(text)?;
    let _ = cal.warnings();
    Ok(())
}

fn rdt(b: &[u8]) -> Result<(), String> {
    decode_records(b).map(drop).map_err(|e| e.to_string())
}

fn jpeg_seed(w: u32, h: u32, quality: u8) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x * 7) as u8, (y * 5) as u8, ((x + y) * 3) as u8])
    });
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality)
        .encode_image(&img)
        .expect("in memory");
    out
}

fn png_seed() -> Vec<u8> {
    let img =
        image::RgbImage::from_fn(16, 12, |x, y| image::Rgb([x as u8 * 16, y as u8 * 20, 128]));
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png)
        .expect("in memory");
    out.into_inner()
}

/// Every target, seeded. Long by nature: the table of targets, one entry
/// each with its seeds, in one place.
pub fn all() -> Vec<Target> {
    use drivers::npy::{npy, npy_f32, npy_f64, npz_bytes};
    let zips = ["sd.pth", "module.pth", "module_cuda.pth", "views.pth"]
        .map(|f| repo_file(&format!("nn/tests/data/{f}")));
    let pickles = zips.iter().map(|z| split_pth(z).0).collect();
    let cal = drivers::camera::CameraCalibration {
        fx: 600.0,
        fy: 601.0,
        cx: 320.0,
        cy: 240.0,
        dist: [0.1, -0.2, 0.001, 0.002, 0.05],
    };
    let sim = drivers::sim::stretch::SimStretch::default();
    let record = |k: u32| RdtRecord {
        rdt_sequence: k,
        ft_sequence: 1000 + k,
        status: 0,
        counts: [1, -2, 3, -40000, 50000, 1 << 20],
    };
    let t = |name, what, mutation, seeds, read, allowance| Target {
        name,
        what,
        mutation,
        seeds,
        read,
        allowance,
    };
    vec![
        t(
            "pth",
            ".pth files (zip and legacy) as a whole",
            Mutation::Bytes,
            zips.iter()
                .cloned()
                .chain([repo_file("nn/tests/data/sd_legacy.pth")])
                .collect(),
            pth,
            pickle_allowance,
        ),
        t(
            "pth-pickle",
            "the pickle inside a zip .pth, mutated by opcodes",
            Mutation::Pickle,
            pickles,
            pth_pickle,
            pickle_allowance,
        ),
        t(
            "safetensors",
            "safetensors weight files",
            Mutation::Bytes,
            vec![repo_file("nn/tests/data/expected.safetensors")],
            safetensors,
            proportional,
        ),
        t(
            "npy",
            "F/T, offset and Sensel frames (.npy)",
            Mutation::Bytes,
            vec![
                npy_f64(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], &[6]),
                npy_f32(&[0.5; 12], &[3, 4]),
                npy::<i64>(&[1, 2, 3], &[3]),
                npy::<u8>(&[0, 255], &[1, 2]),
            ],
            npy_file,
            proportional,
        ),
        t(
            "cam-params",
            "cam_params and calibration_data (.npz)",
            Mutation::Bytes,
            vec![
                cal.to_npz(),
                npz_bytes(&[
                    ("ids", npy::<i64>(&[1, 2, 3, 4, 5], &[5, 1])),
                    ("corners", npy_f32(&[1.0; 8], &[1, 4, 2])),
                ]),
            ],
            cam_params,
            proportional,
        ),
        t(
            "image",
            "camera images (JPEG, PNG)",
            Mutation::Bytes,
            vec![jpeg_seed(24, 16, 90), jpeg_seed(8, 8, 20), png_seed()],
            image,
            image_allowance,
        ),
        t(
            "state",
            "robot state files (Python's JSON)",
            Mutation::Bytes,
            vec![
                serde_json::to_vec(
                    &drivers::stretch::PosDict::from_status(&sim.status())
                        .expect("sim status")
                        .entries()
                        .iter()
                        .map(|(k, v)| (k.to_string(), *v))
                        .collect::<std::collections::BTreeMap<_, _>>(),
                )
                .expect("json"),
                b"{\"lift_effort\": NaN, \"x\": -Infinity}".to_vec(),
            ],
            state,
            proportional,
        ),
        t(
            "config",
            "training configs (TOML)",
            Mutation::Bytes,
            vec![viper::config::Config::default().to_toml().into_bytes()],
            config,
            proportional,
        ),
        t(
            "robot-status",
            "the robot's status and command messages (JSON)",
            Mutation::Bytes,
            vec![
                serde_json::to_vec(&sim.status()).expect("json"),
                serde_json::to_vec(&sim.compact_status()).expect("json"),
            ],
            robot_status,
            proportional,
        ),
        t(
            "netft-xml",
            "the Net F/T box's calibration page (netftapi2.xml)",
            Mutation::Bytes,
            vec![
                b"<netft><cfgcpf>1000000</cfgcpf><cfgcpt>1000000</cfgcpt><scfgfu>N</scfgfu><scfgtu>N-m</scfgtu></netft>".to_vec(),
                b"<netft><cfgcpf>1000000</cfgcpf><cfgcpt>1000000000</cfgcpt><scfgfu>lbf</scfgfu><scfgtu>N-mm</scfgtu></netft>".to_vec(),
            ],
            netft_xml,
            proportional,
        ),
        t(
            "rdt",
            "Net F/T RDT datagrams",
            Mutation::Bytes,
            vec![
                record(1).encode().to_vec(),
                [record(2).encode(), record(3).encode()].concat(),
            ],
            rdt,
            proportional,
        ),
    ]
}
