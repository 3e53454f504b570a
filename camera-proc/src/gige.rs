//! A GigE Vision camera through aravis: opened by id, serial number or IP address, set to
//! Mono8, a window, a frame rate and an exposure, and streamed into a pool of buffers.
//! Each completed buffer is handed to a callback on aravis's stream thread (its
//! `new-buffer` signal, emitted from that thread: no GLib main loop), then queued again.

use crate::source::Window;
use anyhow::{anyhow, bail, Result};
use aravis::glib::prelude::Cast;
use aravis::prelude::*;
use aravis::{Buffer, Camera, GvStream, GvStreamOption, GvStreamSocketBuffer, PixelFormat, Stream};
use servo_runtime::config::GigeConfig;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

/// The name aravis opens a camera by. aravis 0.8 finds a camera by its id
/// (`vendor-model-serial`), its physical (MAC) id or its IP address, not by its serial
/// number alone: a name that is none of those but a discovered camera's serial number is
/// turned into that camera's id.
fn resolve(device: &str) -> String {
    if device.parse::<std::net::Ipv4Addr>().is_ok() {
        return device.to_string();
    }
    let text = |p: *const std::ffi::c_char| {
        // SAFETY: aravis returns a NUL-terminated string it owns, or null.
        (!p.is_null()).then(|| unsafe { std::ffi::CStr::from_ptr(p) }.to_string_lossy().into_owned())
    };
    // SAFETY: aravis's device list, read on this thread right after it is updated.
    unsafe {
        aravis_sys::arv_update_device_list();
        for i in 0..aravis_sys::arv_get_n_devices() {
            let id = text(aravis_sys::arv_get_device_id(i));
            if id.as_deref() == Some(device) {
                return device.to_string();
            }
            if text(aravis_sys::arv_get_device_serial_nbr(i)).as_deref() == Some(device) {
                if let Some(id) = id {
                    return id;
                }
            }
        }
    }
    device.to_string()
}

/// How the camera is to run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mode {
    pub window: Window,
    pub fps: f64,
    pub exposure_us: f64,
}

/// An open camera, streaming or not.
pub struct Grabber {
    // The stream before the camera: it goes first.
    stream: Stream,
    camera: Camera,
    /// The buffer handler's calls begun and ended (see `Drop`).
    calls: Arc<(AtomicU64, AtomicU64)>,
    /// The device's own words for itself (vendor, model, serial).
    pub description: String,
    pub sensor: (u32, u32),
    /// Set by aravis when the camera stops answering (its heartbeat).
    pub control_lost: Arc<AtomicBool>,
    acquiring: bool,
}

impl std::fmt::Debug for Grabber {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Grabber")
            .field("description", &self.description)
            .field("acquiring", &self.acquiring)
            .finish()
    }
}

fn ctx<T>(r: Result<T, aravis::glib::Error>, what: &str) -> Result<T> {
    r.map_err(|e| anyhow!("{what}: {e}"))
}

impl Grabber {
    /// Opens `config.device` and sets it up for `mode`, with `on_buffer` called for every
    /// buffer the stream completes (whole or not), on aravis's stream thread. Not yet
    /// acquiring: [`Self::start`].
    pub fn open(config: &GigeConfig, mode: &Mode, on_buffer: impl Fn(&Buffer) + Send + 'static) -> Result<Self> {
        let device = resolve(&config.device);
        let camera = ctx(
            Camera::new(Some(&device)),
            &format!("opening camera {:?}", config.device),
        )?;
        let description = format!(
            "{} {} (serial {})",
            camera.vendor_name().map(|s| s.to_string()).unwrap_or_default(),
            camera.model_name().map(|s| s.to_string()).unwrap_or_default(),
            camera.device_serial_number().map(|s| s.to_string()).unwrap_or_default(),
        );
        if !camera.is_gv_device() {
            bail!("{description} is not a GigE Vision camera");
        }
        let (sw, sh) = ctx(camera.sensor_size(), "reading the sensor's size")?;
        // Whatever a previous owner left running.
        let _ = camera.stop_acquisition();
        ctx(camera.set_pixel_format(PixelFormat::MONO_8), "setting Mono8")?;
        ctx(
            camera.set_acquisition_mode(aravis::AcquisitionMode::Continuous),
            "continuous acquisition",
        )?;
        if config.packet_size > 0 {
            ctx(
                camera.gv_set_packet_size(config.packet_size as i32),
                "setting the packet size",
            )?;
        } else {
            ctx(camera.gv_auto_packet_size().map(|_| ()), "negotiating the packet size")?;
        }
        let grabber_mode = *mode;
        if !config.packet_socket {
            camera.gv_set_stream_options(GvStreamOption::PACKET_SOCKET_DISABLED);
        }
        let control_lost = Arc::new(AtomicBool::new(false));
        if let Some(device) = camera.device() {
            let flag = control_lost.clone();
            device.connect_control_lost(move |_| flag.store(true, Ordering::Release));
        }
        let stream = ctx(camera.create_stream(), "creating the stream")?;
        if let Some(gv) = stream.downcast_ref::<GvStream>() {
            gv.set_socket_buffer(GvStreamSocketBuffer::Fixed);
            gv.set_socket_buffer_size((config.socket_buffer_kib.max(64) * 1024) as i32);
        }
        let mut g = Self {
            stream,
            camera,
            calls: Arc::new((AtomicU64::new(0), AtomicU64::new(0))),
            description,
            sensor: (sw as u32, sh as u32),
            control_lost,
            acquiring: false,
        };
        g.set_mode(&grabber_mode)?;
        // The pool: each buffer holds a full frame of the windows camera-proc uses, or the
        // present payload if larger.
        let payload = ctx(g.camera.payload(), "reading the payload size")? as usize;
        let size = payload.max(Window::full().bytes());
        for _ in 0..config.buffers.max(2) {
            g.stream.push_buffer(Buffer::new_allocate(size));
        }
        let calls = g.calls.clone();
        g.stream.connect_new_buffer(move |s| {
            calls.0.fetch_add(1, Ordering::AcqRel);
            while let Some(b) = s.try_pop_buffer() {
                // A panic must not unwind into GLib (it would abort the process).
                let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| on_buffer(&b)));
                s.push_buffer(b);
            }
            calls.1.fetch_add(1, Ordering::AcqRel);
        });
        g.stream.set_emit_signals(true);
        Ok(g)
    }

    /// Window, frame rate and exposure; acquisition is stopped meanwhile if it runs.
    pub fn set_mode(&mut self, mode: &Mode) -> Result<()> {
        let was = self.acquiring;
        if was {
            self.stop()?;
        }
        let w = &mode.window;
        // Shrink before moving: a window that does not fit at the old offset is refused.
        ctx(
            self.camera.set_region(0, 0, w.width as i32, w.height as i32),
            "setting the window's size",
        )?;
        ctx(
            self.camera
                .set_region(w.offset_x, w.offset_y, w.width as i32, w.height as i32),
            &format!(
                "setting the window {}×{} at ({}, {})",
                w.width, w.height, w.offset_x, w.offset_y
            ),
        )?;
        // (aravis sets AcquisitionFrameRateEnable where the camera has it; libaravis
        // 0.8.26 does not export arv_camera_set_frame_rate_enable.)
        ctx(
            self.camera.set_frame_rate(mode.fps),
            &format!("setting {} fps", mode.fps),
        )?;
        // ExposureTime or ExposureTimeAbs, whichever the camera has (aravis picks).
        ctx(self.camera.set_exposure_time(mode.exposure_us), "setting the exposure")?;
        let (x, y, width, height) = ctx(self.camera.region(), "reading the window back")?;
        if (x, y, width as u32, height as u32) != (w.offset_x, w.offset_y, w.width, w.height) {
            bail!(
                "the camera took the window {width}×{height} at ({x}, {y}) for {}×{} at ({}, {})",
                w.width,
                w.height,
                w.offset_x,
                w.offset_y
            );
        }
        if was {
            self.start()?;
        }
        Ok(())
    }

    pub fn is_acquiring(&self) -> bool {
        self.acquiring
    }

    pub fn start(&mut self) -> Result<()> {
        ctx(self.camera.start_acquisition(), "starting acquisition")?;
        self.acquiring = true;
        Ok(())
    }

    pub fn stop(&mut self) -> Result<()> {
        self.acquiring = false;
        ctx(self.camera.stop_acquisition(), "stopping acquisition")
    }

    /// aravis's own counts: (completed, failures, underruns).
    pub fn statistics(&self) -> (u64, u64, u64) {
        self.stream.statistics()
    }

    /// The frame rate the camera says it runs at.
    pub fn frame_rate(&self) -> Option<f64> {
        self.camera.frame_rate().ok()
    }
}

impl Drop for Grabber {
    /// The stream (its thread, its buffers and the handler) goes with its last reference.
    /// GLib holds one on the stream while it runs the handler, so were ours dropped
    /// meanwhile, the stream would be finalized on its own thread, which its finalizer
    /// joins. So: no more frames (acquisition stopped, whatever we thought its state), no
    /// more signals, and then the handler's calls quiet for 50 ms before ours goes.
    fn drop(&mut self) {
        let _ = self.camera.stop_acquisition();
        self.stream.set_emit_signals(false);
        let (begun, ended) = (&self.calls.0, &self.calls.1);
        let mut quiet_since = std::time::Instant::now();
        let mut seen = begun.load(Ordering::Acquire);
        let t0 = std::time::Instant::now();
        while t0.elapsed() < std::time::Duration::from_secs(2) {
            std::thread::sleep(std::time::Duration::from_millis(5));
            let now = begun.load(Ordering::Acquire);
            if now != seen || ended.load(Ordering::Acquire) != now {
                seen = now;
                quiet_since = std::time::Instant::now();
            } else if quiet_since.elapsed() >= std::time::Duration::from_millis(50) {
                break;
            }
        }
    }
}
