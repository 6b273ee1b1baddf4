//! The live Sensel Morph through Sensel's own LibSensel (feature
//! `sensel-ffi`). The pad's pressure decompression exists only inside the
//! vendor's binary library (docs/devices.md), so this loads `libsensel.so` at
//! run time with `libloading`: builds and CI never need it, and these
//! machines do not have it (Sensel ships it as `senselliblinux0.8.2.deb`).
//!
//! The open sequence is the reference's (`recording/sensel_wrapper.py`):
//! device list, open the first device, sensor info, pressure-only frame
//! content, allocate the frame, start scanning. A reader thread then loops
//! `senselReadSensor` + `senselGetFrame` and keeps the newest frame, as the
//! reference's daemon thread does; lost frames are counted, not ignored.

use std::ffi::{c_int, c_uint, c_void};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::source::{SenselSource, SourceError};

/// `SENSEL_MAX_DEVICES` in `sensel.h`.
pub const MAX_DEVICES: usize = 16;
/// `FRAME_CONTENT_PRESSURE_MASK`
pub const FRAME_CONTENT_PRESSURE_MASK: u8 = 0x01;

// The C declarations of `sensel.h`, field for field.

#[repr(C)]
#[derive(Clone, Copy, Debug, Default)]
pub struct SenselSensorInfo {
    pub max_contacts: u8,
    pub num_rows: u16,
    pub num_cols: u16,
    /// mm
    pub width: f32,
    pub height: f32,
}

#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct SenselContact {
    pub content_bit_mask: u8,
    pub id: u8,
    pub state: c_uint,
    pub x_pos: f32,
    pub y_pos: f32,
    pub total_force: f32,
    pub area: f32,
    pub orientation: f32,
    pub major_axis: f32,
    pub minor_axis: f32,
    pub delta_x: f32,
    pub delta_y: f32,
    pub delta_force: f32,
    pub delta_area: f32,
    pub min_x: f32,
    pub min_y: f32,
    pub max_x: f32,
    pub max_y: f32,
    pub peak_x: f32,
    pub peak_y: f32,
    pub peak_force: f32,
}

#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct SenselAccelData {
    pub x: c_int,
    pub y: c_int,
    pub z: c_int,
}

#[repr(C)]
#[derive(Debug)]
pub struct SenselFrameData {
    pub content_bit_mask: u8,
    pub lost_frame_count: c_int,
    pub n_contacts: u8,
    pub contacts: *mut SenselContact,
    /// rows x cols, row-major (`force_array[x + y * num_cols]`)
    pub force_array: *mut f32,
    pub labels_array: *mut u8,
    pub accel_data: *mut SenselAccelData,
}

#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct SenselDeviceId {
    pub idx: u8,
    pub serial_num: [u8; 64],
    pub com_port: [u8; 64],
}

#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct SenselDeviceList {
    pub num_devices: u8,
    pub devices: [SenselDeviceId; MAX_DEVICES],
}

type Handle = *mut c_void;
type Status = c_int;
const SENSEL_OK: Status = 0;

/// The library's entry points, copied out of their symbols; valid while
/// `_lib` is loaded, which this struct guarantees by owning it.
struct Api {
    get_device_list: unsafe extern "C" fn(*mut SenselDeviceList) -> Status,
    open_device_by_id: unsafe extern "C" fn(*mut Handle, u8) -> Status,
    get_sensor_info: unsafe extern "C" fn(Handle, *mut SenselSensorInfo) -> Status,
    set_frame_content: unsafe extern "C" fn(Handle, u8) -> Status,
    allocate_frame_data: unsafe extern "C" fn(Handle, *mut *mut SenselFrameData) -> Status,
    start_scanning: unsafe extern "C" fn(Handle) -> Status,
    stop_scanning: unsafe extern "C" fn(Handle) -> Status,
    read_sensor: unsafe extern "C" fn(Handle) -> Status,
    get_num_available_frames: unsafe extern "C" fn(Handle, *mut c_uint) -> Status,
    get_frame: unsafe extern "C" fn(Handle, *mut SenselFrameData) -> Status,
    free_frame_data: unsafe extern "C" fn(Handle, *mut SenselFrameData) -> Status,
    close: unsafe extern "C" fn(Handle) -> Status,
    _lib: libloading::Library,
}

fn dev_err(device: &str, msg: impl Into<String>) -> SourceError {
    SourceError::Device {
        device: device.to_string(),
        msg: msg.into(),
    }
}

impl Api {
    fn load(path: &Path) -> Result<Api, SourceError> {
        let name = path.display().to_string();
        // SAFETY: loading runs the library's initialisers; LibSensel's only
        // set up its own state. The path is the caller's choice of library.
        let lib = unsafe { libloading::Library::new(path) }.map_err(|e| {
            dev_err(
                &name,
                format!("cannot load Sensel's library ({e}); install Sensel's senselliblinux deb or name the library's path"),
            )
        })?;
        macro_rules! sym {
            ($name:literal) => {
                // SAFETY: the type written at the use site is the function's
                // prototype in sensel.h; the pointer is used only while `lib`
                // lives (it moves into the same `Api`).
                *unsafe { lib.get(concat!($name, "\0").as_bytes()) }
                    .map_err(|e| dev_err(&name, format!("no symbol {}: {e}", $name)))?
            };
        }
        Ok(Api {
            get_device_list: sym!("senselGetDeviceList"),
            open_device_by_id: sym!("senselOpenDeviceByID"),
            get_sensor_info: sym!("senselGetSensorInfo"),
            set_frame_content: sym!("senselSetFrameContent"),
            allocate_frame_data: sym!("senselAllocateFrameData"),
            start_scanning: sym!("senselStartScanning"),
            stop_scanning: sym!("senselStopScanning"),
            read_sensor: sym!("senselReadSensor"),
            get_num_available_frames: sym!("senselGetNumAvailableFrames"),
            get_frame: sym!("senselGetFrame"),
            free_frame_data: sym!("senselFreeFrameData"),
            close: sym!("senselClose"),
            _lib: lib,
        })
    }
}

/// An open device: the library, its handle and the frame it fills.
struct Session {
    api: Api,
    handle: Handle,
    frame: *mut SenselFrameData,
    rows: usize,
    cols: usize,
}

// SAFETY: LibSensel's handle and frame buffer are plain heap state with no
// thread affinity; a `Session` is used by one thread at a time (opened on the
// caller's thread, then moved into the reader thread, which closes it).
unsafe impl Send for Session {}

impl Drop for Session {
    fn drop(&mut self) {
        // SAFETY: handle and frame came from this library's open/allocate
        // calls and are released exactly once, here.
        unsafe {
            (self.api.stop_scanning)(self.handle);
            (self.api.free_frame_data)(self.handle, self.frame);
            (self.api.close)(self.handle);
        }
    }
}

/// The newest frame and the reader's state, shared with the reader thread.
#[derive(Default)]
struct Latest {
    seq: u64,
    counts: Vec<f64>,
    at: Option<Instant>,
    error: Option<String>,
}

/// The live pad, implementing [`SenselSource`] (counts, 105 x 185 on the Morph).
pub struct SenselDevice {
    shared: Arc<(Mutex<Latest>, Condvar)>,
    stop: Arc<AtomicBool>,
    lost: Arc<AtomicU64>,
    reader: Option<JoinHandle<()>>,
    pub info: SenselSensorInfo,
    pub library: PathBuf,
}

/// Where LibSensel's installer puts the library.
pub const DEFAULT_LIBRARY: &str = "/usr/lib/libsensel.so";

impl SenselDevice {
    /// Opens the first pad through the library at `library` (default
    /// [`DEFAULT_LIBRARY`]). No library or no device is an error saying so.
    pub fn open(library: Option<&Path>) -> Result<Self, SourceError> {
        let library = library.map_or_else(|| PathBuf::from(DEFAULT_LIBRARY), Path::to_path_buf);
        let api = Api::load(&library)?;
        let name = library.display().to_string();
        let check = |what: &str, st: Status| -> Result<(), SourceError> {
            if st == SENSEL_OK {
                Ok(())
            } else {
                Err(dev_err(&name, format!("{what} failed (status {st})")))
            }
        };
        // SAFETY: an all-zero SenselDeviceList is a valid value of the C
        // struct (integers and byte arrays); the library fills it.
        let mut list: SenselDeviceList = unsafe { std::mem::zeroed() };
        // SAFETY: `list` is a live, writable SenselDeviceList.
        check("senselGetDeviceList", unsafe {
            (api.get_device_list)(&mut list)
        })?;
        if list.num_devices == 0 || list.num_devices as usize > MAX_DEVICES {
            return Err(dev_err(
                &name,
                format!(
                    "no Sensel device found ({} listed; is the pad plugged in and /dev/ttyACM* readable?)",
                    list.num_devices
                ),
            ));
        }
        let mut handle: Handle = std::ptr::null_mut();
        // SAFETY: `handle` is a writable pointer slot; idx comes from the list.
        check("senselOpenDeviceByID", unsafe {
            (api.open_device_by_id)(&mut handle, list.devices[0].idx)
        })?;
        if handle.is_null() {
            return Err(dev_err(&name, "senselOpenDeviceByID returned no handle"));
        }
        let mut info = SenselSensorInfo::default();
        let mut frame: *mut SenselFrameData = std::ptr::null_mut();
        // SAFETY: `handle` is open; `info` and `frame` are writable slots.
        let st = unsafe {
            let mut st = (api.get_sensor_info)(handle, &mut info);
            if st == SENSEL_OK {
                st = (api.set_frame_content)(handle, FRAME_CONTENT_PRESSURE_MASK);
            }
            if st == SENSEL_OK {
                st = (api.allocate_frame_data)(handle, &mut frame);
            }
            if st != SENSEL_OK || frame.is_null() {
                (api.close)(handle);
            }
            st
        };
        check(
            "opening the device (info, frame content, frame allocation)",
            st,
        )?;
        if frame.is_null() {
            return Err(dev_err(&name, "senselAllocateFrameData returned no frame"));
        }
        let (rows, cols) = (info.num_rows as usize, info.num_cols as usize);
        let session = Session {
            api,
            handle,
            frame,
            rows,
            cols,
        };
        // SAFETY: the session's handle is open.
        check("senselStartScanning", unsafe {
            (session.api.start_scanning)(session.handle)
        })?;
        let shared = Arc::new((Mutex::new(Latest::default()), Condvar::new()));
        let stop = Arc::new(AtomicBool::new(false));
        let lost = Arc::new(AtomicU64::new(0));
        let reader = {
            let (shared, stop, lost) = (shared.clone(), stop.clone(), lost.clone());
            std::thread::Builder::new()
                .name("sensel-reader".into())
                .spawn(move || read_loop(session, &shared, &stop, &lost))
                .map_err(|e| dev_err(&name, format!("cannot start the reader thread: {e}")))?
        };
        Ok(SenselDevice {
            shared,
            stop,
            lost,
            reader: Some(reader),
            info,
            library,
        })
    }

    /// Frames the device reported lost since opening.
    pub fn lost_frames(&self) -> u64 {
        self.lost.load(Ordering::Relaxed)
    }

    /// The newest frame's sequence number and age (`None` before the first).
    pub fn latest_age(&self) -> Option<(u64, Duration)> {
        let l = self.shared.0.lock().unwrap_or_else(|e| e.into_inner());
        l.at.map(|t| (l.seq, t.elapsed()))
    }
}

fn read_loop(s: Session, shared: &(Mutex<Latest>, Condvar), stop: &AtomicBool, lost: &AtomicU64) {
    let fail = |msg: String| {
        shared.0.lock().unwrap_or_else(|e| e.into_inner()).error = Some(msg);
        shared.1.notify_all();
    };
    let n = s.rows * s.cols;
    while !stop.load(Ordering::Relaxed) {
        let mut avail: c_uint = 0;
        // SAFETY: the session's handle is open and `avail` is writable.
        let st = unsafe {
            let st = (s.api.read_sensor)(s.handle);
            if st == SENSEL_OK {
                (s.api.get_num_available_frames)(s.handle, &mut avail)
            } else {
                st
            }
        };
        if st != SENSEL_OK {
            return fail(format!("senselReadSensor failed (status {st})"));
        }
        for _ in 0..avail {
            // SAFETY: `frame` was allocated by this library for this handle;
            // after a successful call its force_array holds rows x cols floats.
            let counts = unsafe {
                if (s.api.get_frame)(s.handle, s.frame) != SENSEL_OK {
                    continue;
                }
                let f = &*s.frame;
                lost.fetch_add(f.lost_frame_count.max(0) as u64, Ordering::Relaxed);
                if f.force_array.is_null() {
                    return fail(
                        "a frame without a force array (pressure content not set?)".into(),
                    );
                }
                std::slice::from_raw_parts(f.force_array, n)
                    .iter()
                    .map(|&v| v as f64)
                    .collect::<Vec<f64>>()
            };
            let mut l = shared.0.lock().unwrap_or_else(|e| e.into_inner());
            l.seq += 1;
            l.counts = counts;
            l.at = Some(Instant::now());
            drop(l);
            shared.1.notify_all();
        }
        // the reference waits 5 ms between reads
        std::thread::sleep(Duration::from_millis(5));
    }
}

impl SenselSource for SenselDevice {
    /// The newest frame (the reference's overwrite-latest behaviour); waits
    /// up to 1 s for the first one.
    fn frame(&mut self) -> Result<Vec<f64>, SourceError> {
        let name = self.library.display().to_string();
        let (m, cv) = &*self.shared;
        let guard = m.lock().unwrap_or_else(|e| e.into_inner());
        let (l, _) = cv
            .wait_timeout_while(guard, Duration::from_secs(1), |l| {
                l.at.is_none() && l.error.is_none()
            })
            .unwrap_or_else(|e| e.into_inner());
        if let Some(e) = &l.error {
            return Err(dev_err(&name, e.clone()));
        }
        if l.at.is_none() {
            return Err(dev_err(&name, "no frame from the pad within 1 s"));
        }
        Ok(l.counts.clone())
    }
}

impl Drop for SenselDevice {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.reader.take() {
            let _ = t.join();
        }
    }
}
