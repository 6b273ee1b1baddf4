//! `tools record`: synchronised capture of camera, F/T, robot state and
//! Sensel into the reference's recording layout (docs/data.md). The F/T
//! offset (`ft_calibration.npy`) is the first reading, taken after the
//! gripper is levelled (with a robot) and refused when the sensor does not
//! answer; every file is
//! written atomically, the camera image last, so a killed run leaves
//! complete frames plus at most the one in flight, which
//! [`drivers::recording::repair`] trims.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use drivers::netft::ForceTorqueSensor;
use drivers::recording::{CamParams, FrameRecord, RecordingWriter};
use drivers::source::{CameraSource, Frame, SenselSource, now_ms};
use drivers::stretch::PosDict;

pub struct Recorder<'a> {
    pub camera: &'a mut dyn CameraSource,
    pub ft: &'a mut dyn ForceTorqueSensor,
    /// the robot's newest fresh status, or `None` without a robot
    pub robot: Option<&'a dyn Fn() -> Result<PosDict>>,
    /// levels the gripper (wrist and gripper to zero, checked), before the
    /// F/T offset is taken; `None` without a robot
    pub level: Option<&'a dyn Fn() -> Result<()>>,
    pub sensel: &'a mut dyn SenselSource,
    /// the board pose of a frame (`None` without registration: placeholders,
    /// as for weakly labelled data)
    pub registration: Option<Registration<'a>>,
}

/// A frame's board pose, as `cam_params/` saves it.
pub type Registration<'a> = &'a dyn Fn(&Frame) -> Result<Option<CamParams>>;
pub type BoxedRegistration = Box<dyn Fn(&Frame) -> Result<Option<CamParams>>>;

/// The capture tool's registration (feature `opencv`): the board of
/// `recording/aruco.py` detected with the reference's settings, its pose and
/// the pad homography, saved per frame in `cam_params/`.
#[cfg(feature = "opencv")]
pub fn board_registration(calibration: &Path) -> Result<BoxedRegistration> {
    let cal = drivers::camera::CameraCalibration::from_npz(calibration)?;
    let det = drivers::vision::BoardDetector::new(
        &drivers::board::Board::angled_6x2(),
        &cal,
        drivers::vision::CornerRefinement::Reference,
    )?;
    Ok(Box::new(move |f: &Frame| -> Result<Option<CamParams>> {
        Ok(det
            .register(&f.bgr, f.width, f.height)?
            .map(|(pose, (homography, c))| CamParams {
                homography,
                rvec: pose.rvec,
                tvec: pose.tvec,
                imgpts: [
                    c[0].0, c[0].1, c[1].0, c[1].1, c[2].0, c[2].1, c[3].0, c[3].1,
                ],
                ids: pose.ids,
            }))
    }))
}

#[cfg(not(feature = "opencv"))]
pub fn board_registration(calibration: &Path) -> Result<BoxedRegistration> {
    anyhow::bail!(
        "--calibration {}: registering the board needs the `opencv` feature \
         (`cargo build --release -p tools --features opencv`)",
        calibration.display()
    )
}

/// Records `frames` frames (0: until the process is stopped) at most at
/// `rate_hz` into `<stage_dir>/<folder>_<k>`; returns the folder.
pub fn record(
    r: &mut Recorder,
    stage_dir: &Path,
    folder: &str,
    frames: u64,
    rate_hz: f64,
    progress: &dyn Fn(u64),
) -> Result<PathBuf> {
    if let Some(level) = r.level {
        level().context("cannot level the gripper before taking the F/T offset; not recording")?;
    }
    let first = r.ft.read().context(
        "the F/T sensor does not answer (its first reading is the offset); not recording",
    )?;
    let offset = first.wrench.map(|v| v as f32);
    check_offset(&first.wrench)?;
    let mut w = RecordingWriter::create(stage_dir, folder, offset)?;
    let period = Duration::from_secs_f64(1.0 / rate_hz.max(1e-3));
    let mut k = 0u64;
    while frames == 0 || k < frames {
        let t0 = Instant::now();
        let img = r.camera.grab()?;
        let ft = r.ft.read().context("F/T reading")?;
        let t_ft = ft
            .t_wall
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_millis() as u64)
            .unwrap_or_else(|_| now_ms());
        let state = match r.robot {
            None => Some(None),
            Some(f) => {
                let p = f().context("robot status")?;
                let m: BTreeMap<String, f64> = p
                    .entries()
                    .iter()
                    .map(|(k, v)| (k.to_string(), *v))
                    .collect();
                Some(Some(m))
            }
        };
        let sensel = r.sensel.frame()?;
        let t_sensel = now_ms();
        let pose = match r.registration {
            Some(reg) => reg(&img).context("board registration")?,
            None => None,
        };
        w.write(&FrameRecord {
            bgr: &img.bgr,
            width: img.width,
            height: img.height,
            t_cam_ms: img.t_ms,
            ft: ft.wrench.map(|v| v as f32),
            t_ft_ms: t_ft,
            state,
            sensel: &sensel,
            t_sensel_ms: t_sensel,
            cam_params: pose.as_ref(),
            t_cam_params_ms: now_ms(),
        })?;
        k += 1;
        progress(k);
        if let Some(rest) = period.checked_sub(t0.elapsed()) {
            std::thread::sleep(rest);
        }
    }
    Ok(w.dir)
}

/// Refuses an offset that reads as no sensor at all: the capture tool of the
/// reference stops when the first reading's mean is below 1e-3 in magnitude
/// (a box without its transducer reads all zeros).
fn check_offset(w: &[f64; 6]) -> Result<()> {
    let mean = w.iter().sum::<f64>() / 6.0;
    if !w.iter().all(|v| v.is_finite()) || mean.abs() < 1e-3 {
        anyhow::bail!(
            "the F/T sensor's first reading is {w:?} (mean {mean:.1e}): no transducer answers behind the box; not recording"
        );
    }
    Ok(())
}

/// The `--sensel` argument: none (no pad: zero frames), `device` (the live
/// pad, feature `sensel-ffi`) or a recording's `sensel/` folder to replay.
pub fn open_sensel(spec: Option<&Path>) -> anyhow::Result<Box<dyn SenselSource>> {
    match spec {
        None => Ok(Box::new(drivers::source::NoSensel)),
        Some(p) if p == Path::new("device") => {
            #[cfg(feature = "sensel-ffi")]
            return Ok(Box::new(drivers::sensel_ffi::SenselDevice::open(None)?));
            #[cfg(not(feature = "sensel-ffi"))]
            anyhow::bail!(
                "--sensel device: this `tools` was built without the `sensel-ffi` feature \
                 (rebuild with `cargo build --release -p tools --features sensel-ffi`)"
            );
        }
        Some(p) => Ok(Box::new(drivers::source::ReplaySensel::open(p)?)),
    }
}

/// The options of `tools record`.
#[derive(clap::Args)]
pub struct RecordArgs {
    /// stage folder (e.g. data/weak_train); the recording is <out>/<folder>_<k>
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value = "rec")]
    pub folder: String,
    /// `synthetic`, a folder of images or a video file (feature `opencv`) to replay, or a V4L2 device such as /dev/video0 (feature `v4l`)
    #[arg(long, default_value = "synthetic")]
    pub camera: String,
    /// the Net F/T box (host:port)
    #[arg(long)]
    pub netft: String,
    /// the robot's status publisher (ViPER: tcp://<robot>:5557); none: no robot state
    #[arg(long)]
    pub robot: Option<String>,
    /// where to bind the command publisher the robot subscribes to
    #[arg(long, default_value = "tcp://127.0.0.1:0")]
    pub robot_cmd_bind: String,
    /// a recording's sensel/ folder to replay, or `device` for the live pad (feature `sensel-ffi`); none: zero frames (no pad)
    #[arg(long)]
    pub sensel: Option<PathBuf>,
    /// the camera's calibration_data.npz: register the ChArUco board in
    /// every frame and save its pose (feature `opencv`); without it no
    /// pose is saved (weakly labelled data)
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// frames to record (0: until stopped)
    #[arg(long, default_value_t = 0)]
    pub frames: u64,
    #[arg(long, default_value_t = 25.0)]
    pub rate: f64,
}

/// `tools record`: opens the devices the options name, levels the robot's
/// gripper, and records; returns the recording's folder.
pub fn from_args(a: RecordArgs) -> Result<PathBuf> {
    let RecordArgs {
        out,
        folder,
        camera,
        netft,
        robot,
        robot_cmd_bind,
        sensel,
        calibration,
        frames,
        rate,
    } = a;
    let reg = match &calibration {
        Some(c) => Some(board_registration(c)?),
        None => None,
    };
    let mut cam = drivers::source::open::open_camera(&camera)?;
    let mut ft = drivers::netft::NetFtClient::connect(netft.as_str())
        .map_err(|e| anyhow::anyhow!("Net F/T at {netft}: {e}"))?;
    let mut pad = open_sensel(sensel.as_deref())?;
    let link = match &robot {
        Some(ep) => {
            let mut c = drivers::stretch_link::PubSubClient::bind(
                &robot_cmd_bind,
                std::time::Duration::from_millis(200),
            )?;
            c.connect_status(ep)?;
            c.wait_status(std::time::Duration::from_secs(5))
                .map_err(|e| anyhow::anyhow!("robot at {ep}: {e}"))?;
            Some(std::cell::RefCell::new(c))
        }
        None => {
            eprintln!(
                "tools record: no --robot, so the F/T offset is taken without levelling the gripper"
            );
            None
        }
    };
    let status = || -> anyhow::Result<drivers::stretch::PosDict> {
        Ok(link
            .as_ref()
            .expect("only called with a robot")
            .borrow()
            .status()?)
    };
    // as the capture tool: wrist and gripper to zero, checked
    let level = || -> anyhow::Result<()> {
        let mut l = link
            .as_ref()
            .expect("only called with a robot")
            .borrow_mut();
        Ok(l.level(0.1, 0.5).map(|_| ())?)
    };
    let bar = if frames > 0 {
        indicatif::ProgressBar::new(frames)
    } else {
        indicatif::ProgressBar::new_spinner()
    };
    let mut rec = Recorder {
        camera: cam.as_mut(),
        ft: &mut ft,
        robot: link
            .as_ref()
            .map(|_| &status as &dyn Fn() -> anyhow::Result<_>),
        level: link
            .as_ref()
            .map(|_| &level as &dyn Fn() -> anyhow::Result<()>),
        sensel: pad.as_mut(),
        registration: reg.as_deref(),
    };
    let dir = record(&mut rec, &out, &folder, frames, rate, &|k| {
        bar.set_position(k)
    })?;
    bar.finish_and_clear();
    Ok(dir)
}
