//! The machine's configuration: one TOML document, shared by `servo` and the processes it
//! starts. An embedded default runs the simulated machine; a partial file is merged over it
//! key by key (tables merge, values replace), and the result is checked against the types
//! below (unknown keys are errors, naming the key).

use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The embedded default.
pub const DEFAULT_TOML: &str = include_str!("default.toml");

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub run: RunConfig,
    pub realtime: RealtimeConfig,
    pub cores: Cores,
    pub camera: CameraConfig,
    pub vision: VisionConfig,
    pub sim: SimConfig,
    /// `control_proc::ControlConfig`: the controller and its model of the machine.
    #[serde(default)]
    pub control: toml::Table,
    /// `control_proc::JobConfig`: the cups to print, the mode and the speed.
    #[serde(default)]
    pub job: toml::Table,
    /// `print_proc::PrintConfig`: when to fire.
    #[serde(default)]
    pub print: toml::Table,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// `servo run` stops after this long, s (0 = until Ctrl-C).
    pub duration_s: f64,
    /// How long a child has to start (its first health message), s.
    pub start_timeout_s: f64,
    /// Run the job: control-proc and print-proc close the loop and print `[job]`, and the
    /// run ends when the job is done (or after `duration_s`). Without, the drive follows
    /// `sim.motion` open loop and only the camera → vision chain runs.
    pub print: bool,
    /// Where `servo run` leaves the run folder (report.json, the journal), relative to the
    /// working directory.
    pub out_dir: String,
}

/// A core or a list of cores.
fn one_or_many<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Vec<usize>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum OneOrMany {
        One(usize),
        Many(Vec<usize>),
    }
    Ok(match OneOrMany::deserialize(d)? {
        OneOrMany::One(c) => vec![c],
        OneOrMany::Many(v) => v,
    })
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Wait {
    /// Event-driven waits in a WaitSet (the default: no core is burnt).
    Event,
    /// Busy polling; only for machines with a dedicated core per process.
    Spin,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RealtimeConfig {
    pub wait: Wait,
    /// Ask for SCHED_FIFO at `fifo_priority` (falls back with one warning).
    pub sched_fifo: bool,
    pub fifo_priority: i32,
    /// Lock all pages (falls back with one warning).
    pub mlockall: bool,
    /// While `servo` runs, idle CPUs stay in states that wake within this many µs (PM QoS,
    /// `/dev/cpu_dma_latency`; 0 = they poll); negative = leave them alone. Falls back
    /// with one warning.
    pub cpu_dma_latency_us: i64,
}

/// The core of each process; absent = unpinned.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Cores {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sim: Option<usize>,
    /// One frame clock per core (`camera = 1` or `camera = [0, 1]`): the first clock to
    /// wake for a slot takes its frame, so one core held off does not delay it.
    #[serde(default, deserialize_with = "one_or_many", skip_serializing_if = "Vec::is_empty")]
    pub camera: Vec<usize>,
    /// One core per vision instance, in order.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub vision: Vec<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub supervisor: Option<usize>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CameraMode {
    Roi,
    Vga,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// Frame source: "sim" (renders the simulated substrate at the stage's true position),
    /// "aravis" (a GigE Vision camera, `[camera.gige]`; camera-proc built with the `gige`
    /// feature) or "replay" (a recording; `servo replay`).
    pub source: String,
    /// Mode at start.
    pub mode: CameraMode,
    /// ROI frame rate, Hz.
    pub roi_fps: f64,
    /// Full-frame rate, Hz (the paper's camera: up to 197).
    pub vga_fps: f64,
    /// Exposure time, µs (motion blur integrates over it).
    pub exposure_us: f64,
    /// ROI window: width, height, and its origin on the 659 × 493 sensor, px.
    pub roi_size: [u32; 2],
    pub roi_offset: [i32; 2],
    /// A frame published later than this after its exposure ended counts as late, µs.
    pub late_after_us: f64,
    /// Exposures end this long after a multiple of the frame period on the monotonic
    /// clock, µs. sim-proc ticks on multiples of its tick, so with the default 50 µs the
    /// stage's truth for an exposure's end is out before the frame is rendered, and the
    /// simulator's own work stays out of the frame's way to the centres.
    pub phase_us: f64,
    /// The GigE Vision camera of the `aravis` source, and the simulated one (`gige-sim`).
    pub gige: GigeConfig,
}

/// Where a GigE Vision camera's timestamps come from, to place each exposure on the host's
/// monotonic clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GigeClock {
    /// The camera counts the host's CLOCK_REALTIME (aravis's fake cameras, on this host).
    HostRealtime,
    /// The camera's own clock: its offset to the host is the smallest (leader's arrival −
    /// timestamp) of the last two windows of 1000 frames, less `latency_us`.
    Camera,
}

/// Which moment of an exposure a camera's timestamp marks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GigeStamp {
    ExposureStart,
    ExposureEnd,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GigeConfig {
    /// The camera: its id (`vendor-model-serial`), serial number or IP address.
    pub device: String,
    /// GVSP packet size, bytes (IP and UDP headers included); 0 lets aravis negotiate it.
    pub packet_size: u32,
    /// The stream socket's receive buffer, KiB: at least 64 (aravis's automatic sizing fits
    /// one 5940-byte ROI frame, and frames fail).
    pub socket_buffer_kib: u32,
    /// Buffers in the stream's pool (each the size of a full frame).
    pub buffers: u32,
    /// Let aravis use a packet socket (root only). Off: as root it binds the wrong interface
    /// when opened by name, and by IP it batches frames every ~5 ms.
    pub packet_socket: bool,
    /// Where the camera's timestamps come from.
    pub clock: GigeClock,
    /// Which moment of the exposure the camera's timestamp marks.
    pub stamp: GigeStamp,
    /// With `clock = "camera"`: the shortest time from the timestamp to the arrival of the
    /// frame's first packet, µs.
    pub latency_us: f64,
    /// No frame for this long while acquiring: the camera is reopened, ms.
    pub frame_timeout_ms: u32,
    /// The address `gige-sim` hosts its camera on (one camera per address: GVCP's port
    /// 3956).
    pub sim_address: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VisionConfig {
    /// bbox, ruler, cog or edgefit.
    pub algorithm: String,
    /// Number of vision-proc instances on the frames.
    pub instances: u32,
    /// A frame not followed by another within this many frame periods is a missed deadline
    /// (the WaitSet's deadline on the frames).
    pub deadline_periods: f64,
    /// Centres published later than this after the frame count as late, µs.
    pub late_after_us: f64,
    /// A standby instance's set is taken for its frame when the active instance's has not
    /// come within this long of it, µs (`servo_runtime::select`).
    pub failover_us: f64,
    /// `servo swap-vision`: frames on which the new instance's sets are compared with the
    /// active one's before control is switched to it.
    pub swap_frames: u32,
    /// ... and the distance between their centres of the same cup that 99 % of the cups
    /// must be within, px.
    pub swap_tolerance_px: f64,
    /// ... and how long the new instances get to start and agree, s.
    pub swap_timeout_s: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SimConfig {
    /// Seeds the substrate, the lighting and the noise.
    pub seed: u64,
    /// The truth is published every tick, µs.
    pub tick_us: f64,
    /// The true moving mass over the controller's model (`sim.stage.mass_kg` is the
    /// model's, and the drive's own): 1.3 is a 30 % heavier carriage.
    pub mass_scale: f64,
    /// Floor vibration: amplitude of the base motion, µm (both axes), and its frequency, Hz.
    pub vibration_um: f64,
    pub vibration_hz: f64,
    /// The true cup pitch (and size) over the nominal: thermal expansion, 1.0005 = +0.05 %.
    pub pitch_scale: f64,
    /// Rotation of the substrate on the chuck, degrees (after orientation calibration a
    /// fraction of a degree remains).
    pub rotation_deg: f64,
    /// Share of defective cups (missing or broken, half each), on top of
    /// `sim.scene.p_missing` and `p_broken`.
    pub defect_fraction: f64,
    /// Where the stage is when the run starts, µm from the homed position (the
    /// substrate's corner cup at the image centre): where the loader left it. Homing
    /// finds the corner from there (`control.home`); without homing the stage starts at
    /// `control.start_um`.
    pub start_um: [f64; 2],
    pub scene: SceneConfig,
    /// `sim::printhead::PrintheadConfig`: timing jitter, flight, drop direction.
    #[serde(default)]
    pub printhead: sim::printhead::PrintheadConfig,
    /// `sim::stage::StageConfig` (dynamics, drive watchdog, limits).
    #[serde(default)]
    pub stage: toml::Table,
    /// `sim::stage::Motion`: the open-loop motion profile until control exists.
    #[serde(default)]
    pub motion: toml::Table,
}

/// The simulated substrate and optics (see `sim::render`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneConfig {
    pub rows: usize,
    pub cols: usize,
    /// PSF width, px (1σ).
    pub sigma_px: f64,
    pub bank_level: f64,
    pub cup_level: f64,
    /// Shading coefficients (see `sim::render::Lighting`).
    pub shading: [f64; 3],
    pub read_noise: f64,
    pub shot_noise: f64,
    pub position_jitter_um: f64,
    pub size_jitter_um: f64,
    pub nonuniformity: f64,
    pub p_missing: f64,
    pub p_broken: f64,
}

impl SimConfig {
    /// The true machine's stage: `sim.stage` (the data sheet's) with the true mass
    /// (`mass_scale` times) and the floor vibration (`vibration_um`, `vibration_hz`, unless
    /// `sim.stage.vibration` is given itself). sim-proc runs it; `servo lockstep` too.
    pub fn true_stage(&self) -> Result<sim::stage::StageConfig> {
        let mut stage = sim::stage::StageConfig::deserialize(toml::Value::Table(self.stage.clone()))
            .map_err(|e| anyhow!("sim.stage: {e}"))?;
        for m in stage.mass_kg.iter_mut() {
            *m *= self.mass_scale;
        }
        if !self.stage.contains_key("vibration") {
            stage.vibration.amplitude_um = [self.vibration_um; 2];
            stage.vibration.frequency_hz = self.vibration_hz;
        }
        stage.validate().map_err(|e| anyhow!("sim.stage: {e}"))?;
        Ok(stage)
    }

    /// The simulated world's substrate and optics: the scene with the true pitch and the
    /// defects.
    pub fn world_scene(&self) -> sim::Scene {
        let mut scene = self.scene.clone();
        scene.p_missing += 0.5 * self.defect_fraction;
        scene.p_broken += 0.5 * self.defect_fraction;
        scene.scene_scaled(self.seed, self.pitch_scale)
    }

    /// The substrate's rotation, rad.
    pub fn rotation_rad(&self) -> f64 {
        self.rotation_deg.to_radians()
    }
}

impl SceneConfig {
    /// The simulated scene for `seed` at the nominal pitch.
    pub fn scene(&self, seed: u64) -> sim::Scene {
        self.scene_scaled(seed, 1.0)
    }

    /// The scene for `seed` with every length of the substrate scaled by `scale`.
    pub fn scene_scaled(&self, seed: u64, scale: f64) -> sim::Scene {
        let g = sim::Geometry::default();
        let config = sim::SubstrateConfig {
            geometry: sim::Geometry {
                cup_w_um: g.cup_w_um * scale,
                cup_h_um: g.cup_h_um * scale,
                pitch_x_um: g.pitch_x_um * scale,
                pitch_y_um: g.pitch_y_um * scale,
                corner_radius_um: g.corner_radius_um * scale,
            },
            rows: self.rows,
            cols: self.cols,
            position_jitter_um: self.position_jitter_um,
            size_jitter_um: self.size_jitter_um,
            nonuniformity: self.nonuniformity,
            p_missing: self.p_missing,
            p_broken: self.p_broken,
        };
        sim::Scene {
            substrate: sim::Substrate::random(&config, seed),
            optics: sim::Optics {
                um_per_px: sim::Optics::default().um_per_px,
                sigma_px: self.sigma_px,
            },
            lighting: sim::Lighting {
                bank_level: self.bank_level,
                cup_level: self.cup_level,
                shading: self.shading,
            },
            noise: sim::Noise {
                read: self.read_noise,
                shot: self.shot_noise,
            },
        }
    }
}

/// Merges `over` into `base`: tables key by key, anything else replaced.
pub fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

impl Config {
    /// The embedded default.
    pub fn default_config() -> Self {
        #[allow(clippy::expect_used)] // checked by a test
        Self::from_toml(DEFAULT_TOML, "embedded default").expect("the embedded default parses")
    }

    /// Parses a complete document; `origin` names it in errors.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self> {
        let c: Config = toml::from_str(text).map_err(|e| anyhow!("{origin}: {e}"))?;
        c.check().with_context(|| origin.to_string())?;
        Ok(c)
    }

    /// The default with `path` merged over it.
    pub fn load(path: Option<&Path>) -> Result<Self> {
        let Some(path) = path else {
            return Ok(Self::default_config());
        };
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        Self::merged(&text, &path.display().to_string())
    }

    /// The default with the partial document `text` merged over it.
    pub fn merged(text: &str, origin: &str) -> Result<Self> {
        let over: toml::Table = toml::from_str(text).map_err(|e| anyhow!("{origin}: {e}"))?;
        #[allow(clippy::expect_used)] // checked by a test
        let mut base: toml::Table = toml::from_str(DEFAULT_TOML).expect("the embedded default parses");
        merge(&mut base, over);
        let merged = toml::to_string(&base)?;
        Self::from_toml(&merged, origin)
    }

    /// The effective configuration as TOML.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_default()
    }

    fn check(&self) -> Result<()> {
        let c = &self.camera;
        // "aravis" and "gige-sim" need camera-proc's gige feature, which camera-proc
        // checks (the configuration does not know how camera-proc was built).
        if !["sim", "aravis", "gige-sim"].contains(&c.source.as_str()) {
            bail!(
                "camera.source: \"{}\" is not a source (sim, aravis, gige-sim)",
                c.source
            );
        }
        let g = &c.gige;
        if g.socket_buffer_kib < 64 {
            bail!(
                "camera.gige.socket_buffer_kib: {} is below 64 (a buffer sized to one frame loses frames)",
                g.socket_buffer_kib
            );
        }
        if g.buffers < 2 {
            bail!("camera.gige.buffers: {} (at least 2)", g.buffers);
        }
        if g.packet_size != 0 && !(576..=65_000).contains(&g.packet_size) {
            bail!(
                "camera.gige.packet_size: {} outside 576..=65000 (0: negotiated)",
                g.packet_size
            );
        }
        if !(g.latency_us.is_finite() && g.latency_us >= 0.0) {
            bail!("camera.gige.latency_us: {} (a time ≥ 0)", g.latency_us);
        }
        if g.frame_timeout_ms < 50 {
            bail!("camera.gige.frame_timeout_ms: {} (at least 50)", g.frame_timeout_ms);
        }
        if g.sim_address.parse::<std::net::Ipv4Addr>().is_err() {
            bail!("camera.gige.sim_address: {:?} is not an IPv4 address", g.sim_address);
        }
        if !(c.roi_fps > 0.0 && c.roi_fps <= 20_000.0) {
            bail!("camera.roi_fps: {} outside (0, 20000]", c.roi_fps);
        }
        if !(c.vga_fps > 0.0 && c.vga_fps <= 200.0) {
            bail!("camera.vga_fps: {} outside (0, 200]", c.vga_fps);
        }
        if !(c.phase_us >= 0.0 && c.phase_us * c.roi_fps < 1e6) {
            bail!("camera.phase_us: {} outside [0, a frame period)", c.phase_us);
        }
        if !(c.exposure_us > 0.0 && c.exposure_us * c.roi_fps < 1e6) {
            bail!("camera.exposure_us: {} does not fit in a frame period", c.exposure_us);
        }
        let [w, h] = c.roi_size;
        let [ox, oy] = c.roi_offset;
        if w == 0 || h == 0 || ox < 0 || oy < 0 || ox as u32 + w > 659 || oy as u32 + h > 493 {
            bail!("camera.roi_size/roi_offset: {w}×{h} at ({ox}, {oy}) is not inside the 659 × 493 sensor");
        }
        if vision_algorithm(&self.vision.algorithm).is_none() {
            bail!(
                "vision.algorithm: \"{}\" is not one of bbox, ruler, cog, edgefit",
                self.vision.algorithm
            );
        }
        if !(1..=4).contains(&self.vision.instances) {
            bail!("vision.instances: {} outside 1..=4", self.vision.instances);
        }
        let v = &self.vision;
        if !(v.failover_us.is_finite() && (0.0..=10_000.0).contains(&v.failover_us)) {
            bail!("vision.failover_us: {} outside [0, 10000]", v.failover_us);
        }
        if !(1..=100_000).contains(&v.swap_frames) {
            bail!("vision.swap_frames: {} outside 1..=100000", v.swap_frames);
        }
        if !(v.swap_tolerance_px.is_finite() && v.swap_tolerance_px > 0.0 && v.swap_tolerance_px <= 10.0) {
            bail!("vision.swap_tolerance_px: {} outside (0, 10]", v.swap_tolerance_px);
        }
        if !(v.swap_timeout_s.is_finite() && v.swap_timeout_s > 0.0 && v.swap_timeout_s <= 600.0) {
            bail!("vision.swap_timeout_s: {} outside (0, 600]", v.swap_timeout_s);
        }
        let m = &self.sim;
        if !(m.tick_us >= 20.0 && m.tick_us <= 1000.0) {
            bail!("sim.tick_us: {} outside [20, 1000]", m.tick_us);
        }
        let within = |v: f64, lo: f64, hi: f64| v.is_finite() && v >= lo && v <= hi;
        if !within(m.mass_scale, 0.2, 5.0) {
            bail!("sim.mass_scale: {} outside [0.2, 5]", m.mass_scale);
        }
        if !within(m.vibration_um, 0.0, 100.0) || !within(m.vibration_hz, 0.0, 1000.0) {
            bail!(
                "sim.vibration_um / vibration_hz: {} µm at {} Hz outside [0, 100] µm, [0, 1000] Hz",
                m.vibration_um,
                m.vibration_hz
            );
        }
        if !within(m.pitch_scale, 0.99, 1.01) {
            bail!("sim.pitch_scale: {} outside [0.99, 1.01]", m.pitch_scale);
        }
        if !within(m.rotation_deg, -3.0, 3.0) {
            bail!("sim.rotation_deg: {} outside [-3, 3]", m.rotation_deg);
        }
        if !m.start_um.iter().all(|&v| within(v, -20_000.0, 20_000.0)) {
            bail!("sim.start_um: {:?} outside ±20 mm", m.start_um);
        }
        if !within(m.defect_fraction, 0.0, 0.5) {
            bail!("sim.defect_fraction: {} outside [0, 0.5]", m.defect_fraction);
        }
        m.printhead.validate().map_err(|e| anyhow!(e))?;
        Ok(())
    }

    /// Frame period of the configured start mode, ns.
    pub fn frame_period_ns(&self, mode: CameraMode) -> u64 {
        let fps = match mode {
            CameraMode::Roi => self.camera.roi_fps,
            CameraMode::Vga => self.camera.vga_fps,
        };
        (1e9 / fps).round() as u64
    }
}

/// The wire code of an algorithm name (as in `CentreSet::algorithm`).
pub fn vision_algorithm(name: &str) -> Option<u8> {
    match name {
        "bbox" => Some(0),
        "ruler" => Some(1),
        "cog" => Some(2),
        "edgefit" => Some(3),
        _ => None,
    }
}

/// The name of an algorithm wire code.
pub fn vision_algorithm_name(code: u8) -> &'static str {
    match code {
        0 => "bbox",
        1 => "ruler",
        2 => "cog",
        3 => "edgefit",
        _ => "unknown",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_parses_and_round_trips() {
        let c = Config::default_config();
        assert_eq!(c.camera.roi_fps, 1000.0);
        let again = Config::from_toml(&c.to_toml(), "printed").expect("round trip");
        assert_eq!(again, c);
    }

    #[test]
    fn the_gige_camera_is_configured_and_checked() {
        let c = Config::merged(
            "[camera]\nsource = \"aravis\"\n[camera.gige]\ndevice = \"10.0.0.7\"\nclock = \"camera\"\nstamp = \"exposure-start\"\n",
            "gige.toml",
        )
        .expect("merge");
        assert_eq!(c.camera.gige.device, "10.0.0.7");
        assert_eq!(
            (c.camera.gige.clock, c.camera.gige.stamp),
            (GigeClock::Camera, GigeStamp::ExposureStart)
        );
        assert_eq!(c.camera.gige.socket_buffer_kib, 1024, "the default's");
        for (text, key) in [
            ("[camera.gige]\nsocket_buffer_kib = 8\n", "socket_buffer_kib"),
            ("[camera.gige]\npacket_size = 100\n", "packet_size"),
            ("[camera.gige]\nclock = \"ptp\"\n", "clock"),
            ("[camera.gige]\nsim_address = \"localhost\"\n", "sim_address"),
            ("[camera]\nsource = \"usb\"\n", "camera.source"),
        ] {
            let e = format!("{:#}", Config::merged(text, "bad.toml").expect_err(text));
            assert!(e.contains(key), "{text}: {e}");
        }
    }

    #[test]
    fn a_partial_file_merges_over_the_default() {
        let c = Config::merged("[camera]\nroi_fps = 500.0\n[cores]\nvision = [1]\n", "part.toml").expect("merge");
        assert_eq!(c.camera.roi_fps, 500.0);
        assert_eq!(c.camera.exposure_us, Config::default_config().camera.exposure_us);
        assert_eq!(c.cores.vision, vec![1]);
        assert_eq!(c.cores.camera, vec![0, 1], "the default's two frame clocks");
    }

    #[test]
    fn the_camera_takes_one_core_or_a_list() {
        let one = Config::merged(
            "[cores]
camera = 3
",
            "p.toml",
        )
        .expect("one core");
        assert_eq!(one.cores.camera, vec![3]);
        let list = Config::merged(
            "[cores]
camera = [2, 3]
",
            "p.toml",
        )
        .expect("a list");
        assert_eq!(list.cores.camera, vec![2, 3]);
        let none = Config::merged(
            "[cores]
camera = []
",
            "p.toml",
        )
        .expect("unpinned");
        assert!(none.cores.camera.is_empty());
        assert!(Config::merged(
            "[cores]
camera = \"all\"
",
            "p.toml"
        )
        .is_err());
    }

    #[test]
    fn errors_name_the_file_and_the_key() {
        let e = format!(
            "{:#}",
            Config::merged("[camera]\nfps = 500.0\n", "part.toml").expect_err("refused")
        );
        assert!(e.contains("part.toml") && e.contains("fps"), "{e}");
        let e = format!(
            "{:#}",
            Config::merged("[vision]\nalgorithm = \"magic\"\n", "p.toml").expect_err("refused")
        );
        assert!(e.contains("vision.algorithm") && e.contains("magic"), "{e}");
        let e = format!(
            "{:#}",
            Config::merged("[camera]\nroi_offset = [600, 0]\n", "p.toml").expect_err("refused")
        );
        assert!(e.contains("sensor"), "{e}");
    }
}
