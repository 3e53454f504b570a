//! `gige-sim`: a GigE Vision camera over the simulated substrate. aravis's `GvFakeCamera`
//! answers the control channel at `--address`; each frame is rendered at the stage's true
//! position (`sim/truth`) through the fake camera's fill-pattern callback and sent as
//! GVSP packets from a sensor clock of our own (`camera_proc::gige_sim` says why). Each
//! frame's truth goes out on `sim/gige-truth` under its block id.
//!
//! `servo run --camera gige-sim` starts it; camera-proc's `aravis` source takes its frames
//! through aravis as from any GigE Vision camera.

use anyhow::{Context, Result};
use aravis::glib::translate::ToGlibPtr;
use aravis_sys::{ArvBuffer, ArvPixelFormat};
use camera_proc::gige_sim::{self, GvspFrame, HostedCamera};
use camera_proc::grab::monotonic_minus_realtime_ns;
use camera_proc::source::{Exposure, FrameSource, SimSource, Window};
use camera_proc::truth;
use clap::Parser;
use servo_runtime::clock::next_on_grid_ns;
use servo_runtime::config::Config;
use servo_runtime::health::Reporter;
use servo_runtime::ipc::{self, Inlet, Outlet};
use servo_runtime::{now_ns, rt, sleep_until_ns};
use shm_schema::{process_kind, process_state, service, FrameMode, StageTruth, ViewTruth, DEFAULT_INSTANCE};
use sim::{VGA_HEIGHT, VGA_WIDTH};
use std::ffi::c_void;
use std::io::Write;
use std::net::{Ipv4Addr, UdpSocket};
use std::os::fd::AsRawFd;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

#[derive(Parser, Debug)]
#[command(
    name = "gige-sim",
    version,
    about = "A GigE Vision camera over the simulated substrate"
)]
struct Cli {
    #[arg(long, default_value = DEFAULT_INSTANCE)]
    instance: String,
    /// Configuration (TOML), merged over the embedded default.
    #[arg(long)]
    config: Option<PathBuf>,
    /// The address to host the camera on (overrides camera.gige.sim_address); one camera
    /// per address.
    #[arg(long)]
    address: Option<Ipv4Addr>,
    /// The camera's serial number.
    #[arg(long, default_value = "SERVO-SIM-0")]
    serial: String,
    /// The first frame's block id (aravis's fake cameras start near the top, so that the
    /// 16-bit wrap comes within a second).
    #[arg(long, default_value_t = 65000)]
    first_id: u16,
    /// Write `<block id> <FNV-1a of the pixels>` for each frame sent (for tests).
    #[arg(long, value_name = "FILE")]
    hash_log: Option<PathBuf>,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(&cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("gige-sim: {e:#}");
            ExitCode::from(2)
        }
    }
}

/// What the fill-pattern callback renders with; set by the sensor clock before each
/// `fill_buffer`.
struct Render {
    source: SimSource,
    t_end_ns: u64,
    truth: Option<ViewTruth>,
    hash: Option<u64>,
    want_hash: bool,
    error: Option<String>,
    /// The bytes of the buffer being filled.
    capacity: usize,
}

impl Render {
    /// # Safety
    /// `buffer` is the buffer the fake camera is filling.
    unsafe fn fill(&mut self, buffer: *mut ArvBuffer, exposure_us: u32) {
        let (mut x, mut y, mut w, mut h) = (0, 0, 0, 0);
        // The size aravis reports is the one received, set after the fill: the buffer is
        // the sensor clock's, of `capacity` bytes.
        let size = self.capacity;
        // SAFETY: `buffer` is live for the call (the caller's contract).
        let data = unsafe {
            aravis_sys::arv_buffer_get_image_region(buffer, &mut x, &mut y, &mut w, &mut h);
            aravis_sys::arv_buffer_get_data(buffer, std::ptr::null_mut())
        };
        let bytes = w.max(0) as usize * h.max(0) as usize;
        if data.is_null() || bytes == 0 || bytes > size {
            self.error = Some(format!("a {w}×{h} frame in a buffer of {size} bytes"));
            return;
        }
        // SAFETY: `data` holds `size` ≥ `bytes` bytes, ours until the callback returns.
        let out = unsafe { std::slice::from_raw_parts_mut(data, bytes) };
        let full = w as usize == VGA_WIDTH && h as usize == VGA_HEIGHT;
        let window = Window {
            mode: if full { FrameMode::Vga } else { FrameMode::Roi },
            width: w as u32,
            height: h as u32,
            offset_x: x,
            offset_y: y,
        };
        let exposure_ns = u64::from(exposure_us.max(1)) * 1000;
        let exposure = Exposure {
            seq: 0,
            t_start_ns: self.t_end_ns - exposure_ns,
            t_mid_ns: self.t_end_ns - exposure_ns / 2,
            t_end_ns: self.t_end_ns,
        };
        match self.source.capture(&window, &exposure, out) {
            Ok(t) => {
                self.truth = t;
                self.hash = self.want_hash.then(|| gige_sim::fnv1a(out));
            }
            Err(e) => self.error = Some(e.to_string()),
        }
    }
}

/// The fill pattern's data: the render state and the one thread that may touch it. The
/// fake camera's own thread never fills a buffer with our description (it never streams),
/// unless a client writes its streaming register (0x124) by hand: then it calls the
/// pattern too, and is left to send its buffer as it is.
struct Pattern {
    sensor: std::thread::ThreadId,
    render: std::cell::UnsafeCell<Render>,
}

/// The fake camera's fill pattern: renders the frame (see [`Render::fill`]) when the
/// sensor clock fills it.
///
/// # Safety
/// `data` is the sensor clock's [`Pattern`], alive while the pattern is registered.
unsafe extern "C" fn fill_pattern(
    buffer: *mut ArvBuffer,
    data: *mut c_void,
    exposure_us: u32,
    _gain: u32,
    _format: ArvPixelFormat,
) {
    // SAFETY: registered with the sensor clock's `Pattern`, which outlives the
    // registration; only its `sensor` is read before the thread is checked.
    let pattern = unsafe { &*(data as *const Pattern) };
    if std::thread::current().id() != pattern.sensor {
        return;
    }
    // SAFETY: on the sensor clock's thread, inside its `fill_buffer`: nothing else holds
    // the render state now.
    let render = unsafe { &mut *pattern.render.get() };
    // No unwinding into C.
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        // SAFETY: the fake camera passes the buffer it is filling.
        unsafe { render.fill(buffer, exposure_us) }
    }));
    if r.is_err() {
        render.error = Some("the renderer panicked".into());
    }
}

fn run(cli: &Cli) -> Result<()> {
    let config = Config::load(cli.config.as_deref())?;
    let address = match cli.address {
        Some(a) => a,
        None => config
            .camera
            .gige
            .sim_address
            .parse()
            .with_context(|| format!("camera.gige.sim_address {:?}", config.camera.gige.sim_address))?,
    };
    let rt = rt::apply_configured(&config, config.cores.camera.first().copied(), "gige-sim");
    let instance = &cli.instance;
    let node = ipc::node_of::<ipc::Svc>(instance, "gige-sim")?;
    let truth_in: Inlet<StageTruth> = Inlet::new(&node, instance, service::SIM_TRUTH)?;
    let truth_out: Outlet<ViewTruth> = Outlet::new(&node, instance, service::GIGE_TRUTH)?;
    let mut health = Reporter::new(&node, instance, process_kind::GIGE_SIM, 0, rt.core_i32())?;
    health.set_state(now_ns(), process_state::STARTING);

    let camera = HostedCamera::host(address, &cli.serial, [VGA_WIDTH as u32, VGA_HEIGHT as u32])?;
    camera.set(gige_sim::REG_EXPOSURE_US, config.camera.exposure_us.round() as u32);
    camera.set(
        gige_sim::REG_FRAME_PERIOD_US,
        (1e6 / config.camera.vga_fps).round() as u32,
    );
    eprintln!(
        "gige-sim: camera {} at {address} (GigE Vision, {}×{} Mono8)",
        cli.serial, VGA_WIDTH, VGA_HEIGHT
    );
    let scene = config.sim.world_scene();
    let pattern = Box::new(Pattern {
        sensor: std::thread::current().id(),
        render: std::cell::UnsafeCell::new(Render {
            source: SimSource::new(scene, config.sim.rotation_rad(), config.sim.seed ^ 0x6e5e_0000),
            t_end_ns: 0,
            truth: None,
            hash: None,
            want_hash: cli.hash_log.is_some(),
            error: None,
            capacity: VGA_WIDTH * VGA_HEIGHT,
        }),
    });
    let render_ptr: *mut Render = pattern.render.get();
    let pattern_ptr: *const Pattern = &*pattern;
    // SAFETY: `pattern` lives until the pattern is unregistered below; its render state is
    // touched only by this thread (the sensor clock), between fills and inside them.
    unsafe { camera.set_fill_pattern(Some(fill_pattern), pattern_ptr.cast_mut().cast()) };
    let result = sensor(
        cli,
        &config,
        &node,
        &camera,
        render_ptr,
        &truth_in,
        &truth_out,
        &mut health,
    );
    // SAFETY: unregistering; nothing fills a buffer any more.
    unsafe { camera.set_fill_pattern(None, std::ptr::null_mut()) };
    drop(pattern);
    health.health.state = process_state::STOPPING;
    health.publish(now_ns());
    result
}

/// The sensor clock: while a controller streams, one frame per period, on the grid of the
/// monotonic clock (`camera.phase_us` past multiples of the period, as camera-proc's).
#[allow(clippy::too_many_arguments)]
fn sensor(
    cli: &Cli,
    config: &Config,
    node: &iceoryx2::node::Node<ipc::Svc>,
    camera: &HostedCamera,
    render: *mut Render,
    truth_in: &Inlet<StageTruth>,
    truth_out: &Outlet<ViewTruth>,
    health: &mut Reporter,
) -> Result<()> {
    let socket = UdpSocket::bind((camera.address, 0)).context("the stream's socket")?;
    set_send_buffer(&socket, 4 << 20);
    let buffer = aravis::Buffer::new_allocate(VGA_WIDTH * VGA_HEIGHT);
    let mut hash_log = match &cli.hash_log {
        Some(p) => Some(std::io::BufWriter::new(
            std::fs::File::create(p).with_context(|| format!("creating {}", p.display()))?,
        )),
        None => None,
    };
    let phase_ns = (config.camera.phase_us.max(0.0) * 1e3).round() as u64;
    let mut mono_minus_real = monotonic_minus_realtime_ns();
    let mut offset_read_ns = now_ns();
    let mut block_id = cli.first_id.max(1);
    let (mut sent, mut lost) = (0u64, 0u64);
    // The running grid: (period, next exposure's end).
    let mut grid: Option<(u64, u64)> = None;
    let mut streaming_to = None;
    let take_truth = |render: *mut Render| {
        truth_in.drain(|s| {
            // SAFETY: between fills only this thread touches the render state.
            unsafe { &mut *render }.source.truth.take(s);
        })
    };
    loop {
        if node.wait(Duration::ZERO).is_err() {
            break;
        }
        let now = now_ns();
        health.tick(now);
        take_truth(render)?;
        if now - offset_read_ns > 1_000_000_000 {
            mono_minus_real = monotonic_minus_realtime_ns();
            offset_read_ns = now;
        }
        let target = camera.streaming();
        if target != streaming_to {
            match target {
                Some(t) => eprintln!("gige-sim: streaming to {} in packets of {} bytes", t.to, t.packet_size),
                None if streaming_to.is_some() => {
                    eprintln!("gige-sim: stream stopped after {sent} frames ({lost} not taken)")
                }
                None => {}
            }
            streaming_to = target;
        }
        let Some(target) = target else {
            grid = None;
            health.set_state(now, process_state::WAITING);
            sleep_until_ns(now + 1_000_000);
            continue;
        };
        let period = camera.frame_period_ns();
        let next_end = match grid {
            Some((p, t)) if p == period => t,
            _ => next_on_grid_ns(now, period, phase_ns),
        };
        sleep_until_ns(next_end);
        // The world's truth for the exposure first (waited for, never extrapolated).
        let fresh = |render: *mut Render| {
            // SAFETY: as above.
            unsafe { &*render }.source.truth.reaches(next_end, truth::FRESH_NS)
        };
        while !fresh(render) && now_ns() < next_end + truth::WAIT_NS {
            if node.wait(Duration::from_micros(100)).is_err() {
                return Ok(());
            }
            take_truth(render)?;
        }
        let mut following = next_end + period;
        if !fresh(render) {
            lost += 1;
            if health.health.state != process_state::WAITING {
                health.error(
                    now_ns(),
                    "no stage truth for the exposure within 20 ms: frames are not taken",
                );
            }
            health.set_state(now_ns(), process_state::WAITING);
        } else {
            let t_fill = now_ns();
            {
                // SAFETY: between fills only this thread touches the render state.
                let r = unsafe { &mut *render };
                r.t_end_ns = next_end;
                r.truth = None;
                r.hash = None;
            }
            // The fake camera stamps the buffer and fills it through `fill_pattern` (the
            // safe wrapper reads the packet size aravis leaves unwritten when it refuses
            // the buffer; the status says whether it did).
            let mut packet_size = 0u32;
            // SAFETY: live fake camera and buffer; `packet_size` is initialised.
            unsafe {
                aravis_sys::arv_fake_camera_fill_buffer(
                    camera.fake.to_glib_none().0,
                    buffer.to_glib_none().0,
                    &mut packet_size,
                )
            };
            if buffer.status() != aravis::BufferStatus::Success {
                lost += 1;
                health.error(
                    now_ns(),
                    &format!("the fake camera refused the frame ({:?})", buffer.status()),
                );
            }
            // SAFETY: the fill is over.
            let r = unsafe { &mut *render };
            if let Some(e) = r.error.take() {
                eprintln!("gige-sim: {e}");
                health.error(now_ns(), &e);
            }
            if let Some(mut truth) = r.truth.take() {
                let (x, y, w, h) = buffer.image_region();
                // (aravis's received size is the fill pattern's to set, which a callback
                // outside aravis cannot: the frame is the region's bytes, which the
                // callback checked against the buffer's capacity.)
                let (ptr, _) = buffer.data();
                let bytes = (w.max(0) as usize * h.max(0) as usize).min(r.capacity);
                // SAFETY: the buffer holds `capacity` bytes; nothing else writes it now.
                let pixels = unsafe { std::slice::from_raw_parts(ptr, bytes) };
                truth.seq = u64::from(block_id);
                truth_out.send(truth)?;
                let frame = GvspFrame {
                    block_id,
                    timestamp: (next_end as i64 - mono_minus_real) as u64,
                    region: [x as u32, y as u32, w as u32, h as u32],
                    pixels,
                };
                health.processing.record(now_ns() - t_fill);
                gige_sim::packets(&frame, target.packet_size, |p| socket.send_to(p, target.to).map(|_| ()))
                    .context("sending a frame")?;
                if let (Some(log), Some(hash)) = (hash_log.as_mut(), r.hash) {
                    writeln!(log, "{block_id} {hash:016x}")?;
                }
                block_id = gige_sim::next_block_id(block_id);
                sent += 1;
                health.latency.record_between(next_end, now_ns());
                health.set_state(now_ns(), process_state::RUNNING);
            }
        }
        // A sensor held off past the next exposure loses those (as camera-proc's clock).
        let after = now_ns();
        if following <= after {
            let skipped = (after - following) / period + 1;
            lost += skipped;
            following += skipped * period;
        }
        grid = Some((period, following));
        let h = &mut health.health;
        h.loops += 1;
        h.items = sent;
        h.lost = lost;
        h.mode = if camera.get(gige_sim::REG_WIDTH) as usize == VGA_WIDTH {
            FrameMode::Vga as u8
        } else {
            FrameMode::Roi as u8
        };
    }
    if let Some(mut log) = hash_log {
        log.flush()?;
    }
    eprintln!("gige-sim: sent {sent} frames, {lost} not taken");
    Ok(())
}

fn set_send_buffer(socket: &UdpSocket, bytes: i32) {
    // SAFETY: a valid socket and a c_int option value.
    let r = unsafe {
        libc::setsockopt(
            socket.as_raw_fd(),
            libc::SOL_SOCKET,
            libc::SO_SNDBUF,
            (&bytes as *const i32).cast(),
            size_of::<i32>() as libc::socklen_t,
        )
    };
    if r != 0 {
        eprintln!("gige-sim: SO_SNDBUF {bytes}: {}", std::io::Error::last_os_error());
    }
}
