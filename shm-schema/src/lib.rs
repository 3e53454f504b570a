//! Every message type and service name shared between the servo processes.
//!
//! All types are `#[repr(C)]`, contain no pointers or heap data, implement iceoryx2's
//! `ZeroCopySend`, and carry an explicit type name with a schema version: a peer built
//! with another layout is refused by iceoryx2 when it opens the service, instead of
//! reading garbage. Sizes and offsets are checked at compile time; the C layout is
//! written beside each type so that another language can map it.
//!
//! Units follow DESIGN.md §3: image pixels with the origin at the centre of the top-left
//! pixel, radians, `CLOCK_MONOTONIC` nanoseconds.

use iceoryx2::prelude::ZeroCopySend;

/// Schema version carried in every type name; bump it on any layout change.
pub const SCHEMA_VERSION: u32 = 2;

/// Default instance name: all services of one machine live under `servo/<instance>/`.
pub const DEFAULT_INSTANCE: &str = "line0";

/// Service suffixes (DESIGN.md §4); the full name is [`service_name`].
///
/// Every publish-subscribe service has an event service of the same name beside it: the
/// publisher notifies it after each send, and event-driven subscribers wait on it in a
/// WaitSet (with a deadline, so a silent publisher is noticed).
pub mod service {
    /// camera-proc → vision-proc(s), monitor, recorder: `[u8]` pixels + [`super::FrameHeader`].
    pub const FRAMES: &str = "camera/frames";
    /// vision-proc → control, print, monitor: [`super::CentreSet`].
    pub const CENTRES: &str = "vision/centres";
    /// every process → supervisor, monitor: [`super::Health`].
    pub const HEALTH: &str = "health";
    /// sim-proc → camera-proc (`sim` source), monitor, report: [`super::StageTruth`].
    pub const SIM_TRUTH: &str = "sim/truth";
    /// camera-proc's `sim` source → report, monitor: [`super::ViewTruth`], the truth of each
    /// rendered frame. Simulation only: no production process reads it.
    pub const FRAME_TRUTH: &str = "sim/frame-truth";
    /// gige-sim → camera-proc's `aravis` source: [`super::ViewTruth`] of each frame the
    /// simulated GigE camera sent, `seq` = its GVSP block id; camera-proc republishes it on
    /// [`FRAME_TRUTH`] with its own frame number. Simulation only.
    pub const GIGE_TRUTH: &str = "sim/gige-truth";
    /// control-proc → drive (sim-proc): [`super::MotorCommand`].
    pub const MOTOR_COMMAND: &str = "motor/command";
    /// control-proc → print-proc, monitor, supervisor: [`super::ControlState`].
    pub const CONTROL_STATE: &str = "control/state";
    /// print-proc → printhead (sim-proc): [`super::FireCommand`].
    pub const PRINT_FIRE: &str = "print/fire";
    /// sim-proc → report, monitor: [`super::DropReport`], each drop's aim and landing
    /// error against the true cup centre. Simulation only.
    pub const SIM_LANDED: &str = "sim/landed";
    /// supervisor → camera-proc: [`super::CameraCommand`].
    pub const CAMERA_CMD: &str = "camera/cmd";
    /// supervisor → vision-proc(s): [`super::VisionCommand`].
    pub const VISION_CMD: &str = "vision/cmd";
    /// supervisor → control, print, monitor: [`super::VisionActive`], whose centre sets
    /// count (the others stand by).
    pub const VISION_ACTIVE: &str = "vision/active";
    /// print-proc → control: [`super::PrintRequeue`], the rows to pass over again.
    pub const PRINT_REQUEUE: &str = "print/requeue";
    /// `servo swap-vision` (and other clients) → supervisor: [`super::ServoRequest`].
    pub const SERVO_REQUEST: &str = "servo/request";
    /// supervisor → clients: [`super::ServoReply`], the progress of each request.
    pub const SERVO_REPLY: &str = "servo/reply";
}

/// `servo/<instance>/<suffix>`.
pub fn service_name(instance: &str, suffix: &str) -> String {
    format!("servo/{instance}/{suffix}")
}

/// How a frame was taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum FrameMode {
    /// The 132 × 45 region of interest at 1 kHz (servoing).
    Roi = 0,
    /// Full frame (calibration and homing).
    Vga = 1,
}

/// User header of a frame on `camera/frames`; the payload is `width × height` bytes of
/// 8-bit grey, row-major, stride = width.
///
/// C layout (48 bytes, 8-byte aligned):
/// ```c
/// struct FrameHeader {          // offset
///     uint64_t seq;             //  0  frame sequence number, +1 per frame
///     uint64_t t_exposure_ns;   //  8  mid-exposure, CLOCK_MONOTONIC
///     uint64_t t_published_ns;  // 16  when camera-proc sent it
///     uint32_t width, height;   // 24, 28  px
///     int32_t  offset_x;        // 32  ROI origin on the sensor, px
///     int32_t  offset_y;        // 36
///     uint32_t mode;            // 40  FrameMode
///     uint32_t exposure_ns;     // 44
/// };                            // 48 bytes
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("servo.FrameHeader.v2")]
#[repr(C)]
pub struct FrameHeader {
    pub seq: u64,
    pub t_exposure_ns: u64,
    pub t_published_ns: u64,
    pub width: u32,
    pub height: u32,
    pub offset_x: i32,
    pub offset_y: i32,
    /// [`FrameMode`] as u32.
    pub mode: u32,
    pub exposure_ns: u32,
}

const _: () = assert!(size_of::<FrameHeader>() == 48);
const _: () = assert!(align_of::<FrameHeader>() == 8);
const _: () = assert!(std::mem::offset_of!(FrameHeader, width) == 24);
const _: () = assert!(std::mem::offset_of!(FrameHeader, mode) == 40);

/// What a cup position is (DESIGN.md §7: only measured cups may be printed).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum CupState {
    /// Measured by the centre method.
    Measured = 0,
    /// Completed from the grid; no drop may be fired here.
    Filled = 1,
    /// Seen but refused (defect, cut by the frame, ...).
    Rejected = 2,
}

impl CupState {
    pub fn from_u8(v: u8) -> Option<Self> {
        match v {
            0 => Some(Self::Measured),
            1 => Some(Self::Filled),
            2 => Some(Self::Rejected),
            _ => None,
        }
    }
}

/// No grid cell (the cup lies outside the 3 × 3 window).
pub const NO_CELL: u8 = 0xff;

/// One cup of a [`CentreSet`].
///
/// C layout (16 bytes):
/// ```c
/// struct CupCentre {
///     float   x_px, y_px;   //  0, 4  image coordinates of the centre (frame, not sensor)
///     float   residual_px;  //  8     edge-fit RMS residual (0 if not fitted)
///     uint8_t state;        // 12     CupState
///     uint8_t col, row;     // 13, 14 grid cell, 0xff = none
///     uint8_t reason;       // 15     rejection reason code (0 = none)
/// };
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("servo.CupCentre.v2")]
#[repr(C)]
pub struct CupCentre {
    pub x_px: f32,
    pub y_px: f32,
    pub residual_px: f32,
    /// [`CupState`] as u8.
    pub state: u8,
    pub col: u8,
    pub row: u8,
    pub reason: u8,
}

const _: () = assert!(size_of::<CupCentre>() == 16);

/// Most cups one centre set carries.
pub const MAX_CUPS: usize = 16;

/// The cups of one frame on `vision/centres`.
///
/// For a full (VGA) frame the cups are the measured ones nearest the upper-left cup, with
/// their cells counted from it (cell (0, 0) is the upper-left cup), and `upper_left_px` is
/// its position (measured or filled from the grid).
///
/// C layout (336 bytes, 8-byte aligned):
/// ```c
/// struct CentreSet {
///     uint64_t seq;                  //   0  the frame's sequence number
///     uint64_t t_exposure_ns;        //   8  the frame's mid-exposure time
///     uint64_t t_frame_published_ns; //  16  when camera-proc sent the frame
///     uint64_t t_frame_received_ns;  //  24  when vision-proc took it
///     uint64_t t_published_ns;       //  32  when vision-proc sent this set
///     uint32_t processing_ns;        //  40  detection time of this frame
///     uint32_t instance;             //  44  producing vision-proc instance
///     uint8_t  algorithm;            //  48  0 bbox, 1 ruler, 2 cog, 3 edgefit
///     uint8_t  polarity;             //  49  1 bright, 2 dark, 0 unknown
///     uint8_t  count;                //  50  valid entries of cups
///     uint8_t  flags;                //  51  centre_flags
///     uint8_t  mode;                 //  52  FrameMode of the frame
///     uint8_t  pad[3];               //  53
///     float    angle_rad;            //  56  grid angle: x axis (cos a, sin a)
///     int32_t  offset_x, offset_y;   //  60, 64  the frame's origin on the sensor, px
///     float    upper_left_px[2];     //  68  VGA: the upper-left cup, NaN if none
///     uint32_t calib;                //  76  VGA: calib_refusal (0: may servo)
///     CupCentre cups[16];            //  80
/// };                                 // 336
/// ```
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("servo.CentreSet.v2")]
#[repr(C)]
pub struct CentreSet {
    pub seq: u64,
    pub t_exposure_ns: u64,
    pub t_frame_published_ns: u64,
    pub t_frame_received_ns: u64,
    pub t_published_ns: u64,
    pub processing_ns: u32,
    pub instance: u32,
    pub algorithm: u8,
    pub polarity: u8,
    pub count: u8,
    pub flags: u8,
    pub mode: u8,
    pub pad: [u8; 3],
    pub angle_rad: f32,
    pub offset_x: i32,
    pub offset_y: i32,
    pub upper_left_px: [f32; 2],
    /// A full frame: why calibration refuses to let servoing start ([`calib_refusal`]).
    pub calib: u32,
    pub cups: [CupCentre; MAX_CUPS],
}

const _: () = assert!(size_of::<CentreSet>() == 336);
const _: () = assert!(align_of::<CentreSet>() == 8);
const _: () = assert!(std::mem::offset_of!(CentreSet, processing_ns) == 40);
const _: () = assert!(std::mem::offset_of!(CentreSet, angle_rad) == 56);
const _: () = assert!(std::mem::offset_of!(CentreSet, upper_left_px) == 68);
const _: () = assert!(std::mem::offset_of!(CentreSet, cups) == 80);

/// `CentreSet::flags` bits.
pub mod centre_flags {
    /// The grid angle was measured (at least one cup fitted).
    pub const ANGLE_MEASURED: u8 = 1;
    /// A work cap of the detector was hit: the frame was not fully searched.
    pub const WORK_CAP_HIT: u8 = 2;
    /// The frame missed vision's deadline (it came later than one period after the last).
    pub const LATE_INPUT: u8 = 4;
    /// The frame was refused as input (wrong size, blank, ...): no cups.
    pub const BAD_FRAME: u8 = 8;
}

/// `CentreSet::calib` of a full frame: what calibration (grid, focus, orientation) says.
pub mod calib_refusal {
    /// Servoing may start.
    pub const NONE: u32 = 0;
    /// No cup grid: the orientation cannot be measured.
    pub const NO_GRID: u32 = 1;
    /// Edges wider than the limit: out of focus.
    pub const OUT_OF_FOCUS: u32 = 2;
    /// The substrate is turned beyond the limit.
    pub const ANGLE_TOO_LARGE: u32 = 3;

    pub fn name(code: u32) -> &'static str {
        match code {
            NONE => "calibrated",
            NO_GRID => "no cup grid found: the orientation cannot be measured",
            OUT_OF_FOCUS => "out of focus: adjust the camera's height",
            ANGLE_TOO_LARGE => "the substrate is turned beyond the allowed angle: re-place it",
            _ => "unknown calibration refusal",
        }
    }
}

impl Default for CentreSet {
    fn default() -> Self {
        Self {
            seq: 0,
            t_exposure_ns: 0,
            t_frame_published_ns: 0,
            t_frame_received_ns: 0,
            t_published_ns: 0,
            processing_ns: 0,
            instance: 0,
            algorithm: 0,
            polarity: 0,
            count: 0,
            flags: 0,
            mode: 0,
            pad: [0; 3],
            angle_rad: 0.0,
            offset_x: 0,
            offset_y: 0,
            upper_left_px: [f32::NAN; 2],
            calib: 0,
            cups: [CupCentre::default(); MAX_CUPS],
        }
    }
}

impl CentreSet {
    /// The valid cups.
    pub fn cups(&self) -> &[CupCentre] {
        &self.cups[..(self.count as usize).min(MAX_CUPS)]
    }

    /// Appends a cup; returns false (and drops it) when full.
    pub fn push(&mut self, cup: CupCentre) -> bool {
        let n = self.count as usize;
        if n >= MAX_CUPS {
            return false;
        }
        self.cups[n] = cup;
        self.count += 1;
        true
    }

    /// A point of the frame (`x`, `y` px) on the sensor: the frame's origin added.
    pub fn sensor_px(&self, x: f32, y: f32) -> [f64; 2] {
        [
            f64::from(x) + f64::from(self.offset_x),
            f64::from(y) + f64::from(self.offset_y),
        ]
    }
}

/// The true state of the simulated stage on `sim/truth` (simulation only). Position is the
/// view position v of DESIGN.md §3: the substrate point under the image centre.
///
/// C layout (96 bytes, 8-byte aligned):
/// ```c
/// struct StageTruth {
///     uint64_t seq;               //  0  +1 per sample
///     uint64_t t_ns;              //  8  CLOCK_MONOTONIC time of the state
///     double   pos_um[2];         // 16  x, y
///     double   vel_um_s[2];       // 32
///     double   acc_um_s2[2];      // 48  over the last substep
///     double   force_n[2];        // 64  force applied by the drive
///     uint32_t flags;             // 80  stage_flags
///     uint32_t motion;            // 84  1 the drive's own profile, 2 motor commands
///     uint64_t last_command_seq;  // 88  last motor/command applied (0 = none)
/// };
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("servo.StageTruth.v2")]
#[repr(C)]
pub struct StageTruth {
    pub seq: u64,
    pub t_ns: u64,
    pub pos_um: [f64; 2],
    pub vel_um_s: [f64; 2],
    pub acc_um_s2: [f64; 2],
    pub force_n: [f64; 2],
    pub flags: u32,
    pub motion: u32,
    pub last_command_seq: u64,
}

const _: () = assert!(size_of::<StageTruth>() == 96);
const _: () = assert!(std::mem::offset_of!(StageTruth, flags) == 80);

/// `StageTruth::flags` bits (the simulated drive's, `sim::stage::flags`).
pub mod stage_flags {
    /// The drive's watchdog tripped (no motor command for `watchdog_ms`): braking or held.
    pub const WATCHDOG: u32 = 1 << 0;
    /// With `WATCHDOG`: stopped and held.
    pub const STOPPED: u32 = 1 << 1;
    /// The x / y force asked for exceeded the limit and was clipped.
    pub const SATURATED_X: u32 = 1 << 2;
    pub const SATURATED_Y: u32 = 1 << 3;
    /// The x / y axis hit its end stop.
    pub const END_STOP_X: u32 = 1 << 4;
    pub const END_STOP_Y: u32 = 1 << 5;
    /// The drive follows its own open-loop profile, not motor commands.
    pub const PROFILE: u32 = 1 << 6;
    /// The last command had a non-finite force (applied as 0 N).
    pub const BAD_COMMAND: u32 = 1 << 7;
}

/// One cup of a [`ViewTruth`].
///
/// C layout (16 bytes): `float x_px, y_px, margin_px; int16_t row, col;`
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("servo.TrueCup.v2")]
#[repr(C)]
pub struct TrueCup {
    /// Centre at mid-exposure in frame pixels.
    pub x_px: f32,
    pub y_px: f32,
    /// Distance from the cup's rectangle to the frame's edge, px (negative: cut).
    pub margin_px: f32,
    /// Substrate cell.
    pub row: i16,
    pub col: i16,
}

const _: () = assert!(size_of::<TrueCup>() == 16);

/// The truth of one rendered frame on `sim/frame-truth` (simulation only), for the report's
/// vision error.
///
/// C layout (312 bytes, 8-byte aligned):
/// ```c
/// struct ViewTruth {
///     uint64_t seq;              //   0  the frame's sequence number
///     uint64_t t_exposure_ns;    //   8  mid-exposure
///     double   view_um[2];       //  16  view position at mid-exposure
///     float    motion_px[2];     //  32  image motion during the exposure
///     float    angle_rad;        //  40  substrate rotation in the image
///     uint16_t defective;        //  44  bit i: cups[i] is defective (missing, broken, dirt)
///     uint8_t  count;            //  46  valid entries of cups
///     uint8_t  mode;             //  47  FrameMode
///     TrueCup  cups[16];         //  48  the cups nearest the frame centre
///     uint64_t reserved;         // 304
/// };
/// ```
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("servo.ViewTruth.v2")]
#[repr(C)]
pub struct ViewTruth {
    pub seq: u64,
    pub t_exposure_ns: u64,
    pub view_um: [f64; 2],
    pub motion_px: [f32; 2],
    pub angle_rad: f32,
    pub defective: u16,
    pub count: u8,
    pub mode: u8,
    pub cups: [TrueCup; MAX_CUPS],
    pub reserved: u64,
}

const _: () = assert!(size_of::<ViewTruth>() == 312);
const _: () = assert!(std::mem::offset_of!(ViewTruth, cups) == 48);

impl Default for ViewTruth {
    fn default() -> Self {
        Self {
            seq: 0,
            t_exposure_ns: 0,
            view_um: [0.0; 2],
            motion_px: [0.0; 2],
            angle_rad: 0.0,
            defective: 0,
            count: 0,
            mode: 0,
            cups: [TrueCup::default(); MAX_CUPS],
            reserved: 0,
        }
    }
}

impl ViewTruth {
    /// The valid cups.
    pub fn cups(&self) -> &[TrueCup] {
        &self.cups[..(self.count as usize).min(MAX_CUPS)]
    }
}

/// Force command to the drive on `motor/command`.
///
/// C layout (40 bytes): `uint64_t seq, t_ns; double force_n[2]; uint32_t flags, reserved;`
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("servo.MotorCommand.v2")]
#[repr(C)]
pub struct MotorCommand {
    pub seq: u64,
    /// When control computed it.
    pub t_ns: u64,
    /// Per-axis force, N.
    pub force_n: [f64; 2],
    /// Bit 0: brake (decelerate to a stop and hold).
    pub flags: u32,
    pub reserved: u32,
}

const _: () = assert!(size_of::<MotorCommand>() == 40);

/// Camera mode switch on `camera/cmd`: the mode and its window and rate.
///
/// C layout (32 bytes):
/// ```c
/// struct CameraCommand {
///     uint64_t seq;                 //  0  acknowledged in Health::last_command_seq
///     uint32_t mode;                //  8  FrameMode
///     uint32_t width, height;       // 12, 16  window, px (the whole sensor for VGA)
///     int32_t  offset_x, offset_y;  // 20, 24  window origin on the sensor, px
///     float    fps;                 // 28  frame rate, Hz (0 = the mode's configured rate)
/// };
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("servo.CameraCommand.v2")]
#[repr(C)]
pub struct CameraCommand {
    pub seq: u64,
    pub mode: u32,
    pub width: u32,
    pub height: u32,
    pub offset_x: i32,
    pub offset_y: i32,
    pub fps: f32,
}

const _: () = assert!(size_of::<CameraCommand>() == 32);

/// Algorithm switch on `vision/cmd`.
///
/// C layout (16 bytes): `uint64_t seq; uint32_t instance; uint8_t algorithm, pad[3];`
/// (`instance` u32::MAX = every instance; `algorithm` as in `CentreSet`).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("servo.VisionCommand.v2")]
#[repr(C)]
pub struct VisionCommand {
    pub seq: u64,
    pub instance: u32,
    pub algorithm: u8,
    pub pad: [u8; 3],
}

const _: () = assert!(size_of::<VisionCommand>() == 16);

/// Which vision instance's centre sets count, on `vision/active` (one sample of history):
/// frames before `from_frame` take `previous`'s, frames from it on `active`'s. The sets of
/// any other instance stand by: one is taken for its frame only when the active instance
/// has not delivered that frame's in time (see `servo_runtime::select`). Before the first
/// message instance 0 is active.
///
/// C layout (24 bytes): `uint64_t seq; uint64_t from_frame; uint32_t active, previous;`
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("servo.VisionActive.v2")]
#[repr(C)]
pub struct VisionActive {
    pub seq: u64,
    pub from_frame: u64,
    pub active: u32,
    pub previous: u32,
}

const _: () = assert!(size_of::<VisionActive>() == 24);

impl VisionActive {
    /// The instance whose set counts for frame `seq`.
    pub fn for_frame(&self, seq: u64) -> u32 {
        if seq >= self.from_frame {
            self.active
        } else {
            self.previous
        }
    }
}

/// Rows of a [`PrintRequeue`] from its `first_row` on.
pub const REQUEUE_ROWS: usize = 256;

/// print-proc → control on `print/requeue` (one sample of history): the job's rows with
/// cups the stage passed while print-proc could not plan them (it was down, or not yet
/// running). Control passes over each such row once more at the end of the job, and
/// print-proc prints the cups still open there (never one fired).
///
/// C layout (56 bytes): `uint64_t seq; uint64_t t_ns; int32_t first_row; uint32_t count;
/// uint64_t rows[4];` (bit k of `rows`: row `first_row + k`; `count` rows set; rows
/// beyond `first_row + 255` are not carried and stay skipped).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("servo.PrintRequeue.v2")]
#[repr(C)]
pub struct PrintRequeue {
    pub seq: u64,
    pub t_ns: u64,
    pub first_row: i32,
    pub count: u32,
    pub rows: [u64; REQUEUE_ROWS / 64],
}

const _: () = assert!(size_of::<PrintRequeue>() == 56);

impl PrintRequeue {
    /// The message of `rows` (sorted or not); the rows that do not fit are left out.
    pub fn of(seq: u64, t_ns: u64, rows: &[i32]) -> Self {
        let first_row = rows.iter().copied().min().unwrap_or(0);
        let mut m = Self {
            seq,
            t_ns,
            first_row,
            ..Self::default()
        };
        for &r in rows {
            let k = (r - first_row) as usize;
            if k < REQUEUE_ROWS && m.rows[k / 64] & (1 << (k % 64)) == 0 {
                m.rows[k / 64] |= 1 << (k % 64);
                m.count += 1;
            }
        }
        m
    }

    /// Its rows, ascending.
    pub fn row_list(&self) -> Vec<i32> {
        (0..REQUEUE_ROWS)
            .filter(|k| self.rows[k / 64] & (1 << (k % 64)) != 0)
            .map(|k| self.first_row + k as i32)
            .collect()
    }
}

/// Bytes of text in [`ServoRequest::binary`] and [`ServoReply::message`] (UTF-8, NUL padded).
pub const TEXT_LEN: usize = 256;

/// `ServoRequest::kind` codes.
pub mod request_kind {
    /// Swap the vision instances for new ones (algorithm, binary).
    pub const SWAP_VISION: u32 = 1;
}

/// A request to the running supervisor on `servo/request`.
///
/// C layout (288 bytes): `uint64_t id; uint64_t t_sent_ns; uint32_t kind;
/// uint8_t algorithm, pad[3]; uint32_t frames; float tolerance_px; char binary[256];`
/// (`algorithm` as in `CentreSet`, 0xff = the configured one; `frames`, `tolerance_px`
/// 0 = the configured ones (`vision.swap_frames`, `vision.swap_tolerance_px`); `binary`
/// empty = servo's own vision-proc).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("servo.ServoRequest.v2")]
#[repr(C)]
pub struct ServoRequest {
    pub id: u64,
    pub t_sent_ns: u64,
    pub kind: u32,
    pub algorithm: u8,
    pub pad: [u8; 3],
    pub frames: u32,
    pub tolerance_px: f32,
    pub binary: [u8; TEXT_LEN],
}

const _: () = assert!(size_of::<ServoRequest>() == 288);

impl Default for ServoRequest {
    fn default() -> Self {
        Self {
            id: 0,
            t_sent_ns: 0,
            kind: 0,
            algorithm: 0xff,
            pad: [0; 3],
            frames: 0,
            tolerance_px: 0.0,
            binary: [0; TEXT_LEN],
        }
    }
}

impl ServoRequest {
    pub fn binary(&self) -> &str {
        text_of(&self.binary)
    }

    /// Sets the binary's path; false (and nothing set) if it does not fit.
    pub fn set_binary(&mut self, path: &str) -> bool {
        if path.len() >= TEXT_LEN {
            return false;
        }
        self.binary = [0; TEXT_LEN];
        self.binary[..path.len()].copy_from_slice(path.as_bytes());
        true
    }
}

/// `ServoReply::state` codes: a request goes through some of the first four and ends on
/// one of the last three.
pub mod reply_state {
    /// Taken up: the new instances are starting.
    pub const ACCEPTED: u32 = 1;
    /// The new instances run; their sets are being compared with the active one's.
    pub const COMPARING: u32 = 2;
    /// They agree: control takes the new active instance's sets from `from_frame`.
    pub const SWITCHED: u32 = 3;
    /// Done: the old instances are stopped.
    pub const DONE: u32 = 4;
    /// Not taken up (another swap under way, homing, a bad request): nothing changed.
    pub const REFUSED: u32 = 5;
    /// Tried and given up (a new instance did not start, or disagreed): the old instances
    /// stay active, the new ones are stopped.
    pub const FAILED: u32 = 6;

    pub fn name(s: u32) -> &'static str {
        match s {
            ACCEPTED => "accepted",
            COMPARING => "comparing",
            SWITCHED => "switched",
            DONE => "done",
            REFUSED => "refused",
            FAILED => "failed",
            _ => "unknown",
        }
    }

    /// Whether the request is over.
    pub fn is_final(s: u32) -> bool {
        matches!(s, DONE | REFUSED | FAILED)
    }
}

/// The supervisor's progress on a request, on `servo/reply`.
///
/// C layout (304 bytes): `uint64_t request_id; uint64_t t_ns; uint64_t from_frame;
/// uint32_t state, active, compared, differing; float p99_px, max_px; char message[256];`
/// (`compared` frames whose sets were compared, `differing` of them with other cups
/// measured; `p99_px`, `max_px`: the distance between the two instances' centres of the
/// same cup).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("servo.ServoReply.v2")]
#[repr(C)]
pub struct ServoReply {
    pub request_id: u64,
    pub t_ns: u64,
    pub from_frame: u64,
    pub state: u32,
    pub active: u32,
    pub compared: u32,
    pub differing: u32,
    pub p99_px: f32,
    pub max_px: f32,
    pub message: [u8; TEXT_LEN],
}

const _: () = assert!(size_of::<ServoReply>() == 304);

impl Default for ServoReply {
    fn default() -> Self {
        Self {
            request_id: 0,
            t_ns: 0,
            from_frame: 0,
            state: 0,
            active: 0,
            compared: 0,
            differing: 0,
            p99_px: 0.0,
            max_px: 0.0,
            message: [0; TEXT_LEN],
        }
    }
}

impl ServoReply {
    pub fn message(&self) -> &str {
        text_of(&self.message)
    }

    /// Sets the message, cut at a char boundary to fit.
    pub fn set_message(&mut self, text: &str) {
        let mut n = text.len().min(TEXT_LEN - 1);
        while !text.is_char_boundary(n) {
            n -= 1;
        }
        self.message = [0; TEXT_LEN];
        self.message[..n].copy_from_slice(&text.as_bytes()[..n]);
    }
}

fn text_of(bytes: &[u8]) -> &str {
    let n = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
    std::str::from_utf8(&bytes[..n]).unwrap_or("")
}

/// control-proc's mode in [`ControlState::mode`].
pub mod control_mode {
    /// Not moving the stage (no job, or before the loop is closed).
    pub const IDLE: u8 = 0;
    /// Calibration (focus, shading, orientation).
    pub const CALIBRATE: u8 = 1;
    /// Homing: bringing the upper-left cup to the image centre.
    pub const HOME: u8 = 2;
    /// Servoing on vision along the job's trajectory.
    pub const SERVO: u8 = 3;
    /// No centres: predicting, printing inhibited.
    pub const BLIND: u8 = 4;
    /// Decelerating to a stop (job done, blind too long, or a limit).
    pub const STOPPING: u8 = 5;
    /// Stopped on an error; the job is abandoned.
    pub const FAULT: u8 = 6;
    /// The job's trajectory is complete and the stage is at rest.
    pub const DONE: u8 = 7;
    /// Stopped after a loss of centres (or taken over by a restarted control-proc),
    /// holding on the prediction until vision's centres lock again; then the job resumes
    /// from the pass it was on.
    pub const RECOVER: u8 = 8;

    pub fn name(mode: u8) -> &'static str {
        match mode {
            IDLE => "idle",
            CALIBRATE => "calibrate",
            HOME => "home",
            SERVO => "servo",
            BLIND => "blind",
            STOPPING => "stopping",
            FAULT => "fault",
            DONE => "done",
            RECOVER => "recover",
            _ => "unknown",
        }
    }
}

/// What control-proc estimates, on `control/state`, once per frame (after each centre set,
/// or each missed one). Positions are the stage position of `control_proc::geometry` (the
/// camera over the substrate, stage axes, µm; 0 = upper-left cup centred).
///
/// C layout (160 bytes, 8-byte aligned):
/// ```c
/// struct ControlState {
///     uint64_t seq;              //   0  +1 per state
///     uint64_t frame_seq;        //   8  the frame of the last measurement (0 = none)
///     uint64_t t_ns;             //  16  time of the estimate: that frame's mid-exposure
///     uint64_t t_published_ns;   //  24
///     double   pos_um[2];        //  32  estimated position at t_ns
///     double   vel_um_s[2];      //  48  estimated velocity
///     double   acc_um_s2[2];     //  64  the reference's acceleration at t_ns
///     double   setpoint_um[2];   //  80  reference at t_ns
///     double   tracking_um[2];   //  96  reference − estimate at t_ns
///     float    sigma_um[2];      // 112  1σ of the position estimate
///     float    angle_rad;        // 120  substrate rotation used
///     uint8_t  mode;             // 124  control_mode
///     uint8_t  locked;           // 125  1 = the cup count is locked
///     uint16_t blind_frames;     // 126  frames in a row without a measurement
///     int32_t  cup_row, cup_col; // 128  the cup nearest the image centre
///     uint32_t segment;          // 136  index of the trajectory segment at t_ns
///     uint32_t purpose;          // 140  0 approach, 1 pass, 2 turn, 3 move, 4 dwell, 5 end
///     int32_t  target_row;       // 144  pass: its row; move/dwell: the cup's row (−1 none)
///     int32_t  target_col;       // 148  move/dwell: the cup's column (−1 none)
///     uint64_t command_seq;      // 152  last motor/command sent
/// };
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("servo.ControlState.v2")]
#[repr(C)]
pub struct ControlState {
    pub seq: u64,
    pub frame_seq: u64,
    pub t_ns: u64,
    pub t_published_ns: u64,
    pub pos_um: [f64; 2],
    pub vel_um_s: [f64; 2],
    pub acc_um_s2: [f64; 2],
    pub setpoint_um: [f64; 2],
    pub tracking_um: [f64; 2],
    pub sigma_um: [f32; 2],
    pub angle_rad: f32,
    pub mode: u8,
    pub locked: u8,
    pub blind_frames: u16,
    pub cup_row: i32,
    pub cup_col: i32,
    pub segment: u32,
    pub purpose: u32,
    pub target_row: i32,
    pub target_col: i32,
    pub command_seq: u64,
}

const _: () = assert!(size_of::<ControlState>() == 160);
const _: () = assert!(std::mem::offset_of!(ControlState, sigma_um) == 112);
const _: () = assert!(std::mem::offset_of!(ControlState, cup_row) == 128);
const _: () = assert!(std::mem::offset_of!(ControlState, command_seq) == 152);

/// `ControlState::purpose` codes.
pub mod purpose {
    pub const APPROACH: u32 = 0;
    pub const PASS: u32 = 1;
    pub const TURN: u32 = 2;
    pub const MOVE: u32 = 3;
    pub const DWELL: u32 = 4;
    pub const END: u32 = 5;
}

/// A fire command on `print/fire`: fire the nozzle over cup (row, col) at `t_fire_ns`.
/// Re-sent with the same `fire_id` to correct the time before it; `flags` CANCEL withdraws
/// it. The printhead fires each id at most once.
///
/// C layout (48 bytes): `uint64_t fire_id, t_fire_ns, t_sent_ns; int32_t row, col;
/// uint32_t flags, revision; double reserved;`
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("servo.FireCommand.v2")]
#[repr(C)]
pub struct FireCommand {
    pub fire_id: u64,
    pub t_fire_ns: u64,
    pub t_sent_ns: u64,
    pub row: i32,
    pub col: i32,
    pub flags: u32,
    /// +1 per correction of this fire id.
    pub revision: u32,
    pub reserved: f64,
}

const _: () = assert!(size_of::<FireCommand>() == 48);

/// `FireCommand::flags` bits.
pub mod fire_flags {
    /// Withdraw the fire (not fired if its time has not come).
    pub const CANCEL: u32 = 1;
}

/// What one drop did, on `sim/landed` (simulation only). Errors are substrate µm: where the
/// nozzle pointed at the fire (the drop's flight included) minus the true cup centre
/// (deformation included), and where the drop landed (that plus the drop's own
/// direction error) minus the same centre.
///
/// C layout (72 bytes): `uint64_t fire_id, t_scheduled_ns, t_fired_ns; int32_t row, col;
/// double aim_error_um[2], landed_error_um[2]; uint32_t flags, reserved;`
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("servo.DropReport.v2")]
#[repr(C)]
pub struct DropReport {
    pub fire_id: u64,
    pub t_scheduled_ns: u64,
    pub t_fired_ns: u64,
    pub row: i32,
    pub col: i32,
    pub aim_error_um: [f64; 2],
    pub landed_error_um: [f64; 2],
    pub flags: u32,
    pub reserved: u32,
}

const _: () = assert!(size_of::<DropReport>() == 72);

/// `DropReport::flags` bits.
pub mod drop_flags {
    /// The command came after its time: fired when it arrived.
    pub const LATE: u32 = 1;
    /// A second fire of a cup already fired (the printhead fires it: the journal's job is
    /// to prevent it, this reports that it did not).
    pub const DOUBLE: u32 = 2;
}

/// Process kinds in [`Health::process`].
pub mod process_kind {
    pub const SIM: u8 = 0;
    pub const CAMERA: u8 = 1;
    pub const VISION: u8 = 2;
    pub const CONTROL: u8 = 3;
    pub const PRINT: u8 = 4;
    pub const SUPERVISOR: u8 = 5;
    /// The simulated GigE Vision camera (`servo run --camera gige-sim`).
    pub const GIGE_SIM: u8 = 6;

    /// The binary's name of a kind.
    pub fn name(kind: u8) -> &'static str {
        match kind {
            SIM => "sim-proc",
            CAMERA => "camera-proc",
            VISION => "vision-proc",
            CONTROL => "control-proc",
            PRINT => "print-proc",
            SUPERVISOR => "servo",
            GIGE_SIM => "gige-sim",
            _ => "unknown",
        }
    }
}

/// Process states in [`Health::state`].
pub mod process_state {
    pub const STARTING: u8 = 0;
    pub const RUNNING: u8 = 1;
    /// Running without its input (e.g. no frames within the deadline).
    pub const WAITING: u8 = 2;
    pub const STOPPING: u8 = 3;
    pub const FAULT: u8 = 4;

    pub fn name(state: u8) -> &'static str {
        match state {
            STARTING => "starting",
            RUNNING => "running",
            WAITING => "waiting",
            STOPPING => "stopping",
            FAULT => "fault",
            _ => "unknown",
        }
    }
}

/// Percentiles of a latency or processing-time distribution since the process started, ns
/// (0 when empty).
///
/// C layout (32 bytes): `uint64_t count; uint32_t p50_ns, p99_ns, p999_ns, max_ns; uint64_t reserved;`
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("servo.Percentiles.v2")]
#[repr(C)]
pub struct Percentiles {
    pub count: u64,
    pub p50_ns: u32,
    pub p99_ns: u32,
    pub p999_ns: u32,
    pub max_ns: u32,
    pub reserved: u64,
}

const _: () = assert!(size_of::<Percentiles>() == 32);

/// Length of [`Health::last_error`].
pub const ERROR_LEN: usize = 96;

/// A process's heartbeat on `health`, about every 100 ms.
///
/// Counters are totals since the process started. For camera-proc `items` is frames
/// published, `lost` frames never published (the source fell a period or more behind),
/// `late` frames published more than the late tolerance after their slot; `latency` is
/// exposure → published. For vision-proc `items` is centre sets published, `lost` frames
/// skipped (sequence gaps seen on input), `late` frames that arrived after the deadline;
/// `latency` is frame published → taken. `processing` is the per-item work time.
///
/// C layout (248 bytes, 8-byte aligned):
/// ```c
/// struct Health {
///     uint64_t t_ns;               //   0  when sent
///     uint32_t pid;                //   8
///     uint32_t instance;           //  12  instance number of the process (vision: 0, 1, ...)
///     uint8_t  process;            //  16  process_kind
///     uint8_t  state;              //  17  process_state
///     uint8_t  mode;               //  18  process-specific (camera: FrameMode; vision: algorithm)
///     uint8_t  source;             //  19  control: the vision instance of its last set
///     int32_t  core;               //  20  pinned core, −1 unpinned
///     uint64_t loops;              //  24  loop iterations
///     uint64_t items, lost, late;  //  32, 40, 48
///     uint64_t deadline_misses;    //  56
///     uint64_t errors;             //  64
///     uint64_t last_command_seq;   //  72
///     Percentiles processing;      //  80
///     Percentiles latency;         // 112
///     uint64_t cpu_ns;             // 144  CPU time of the process so far
///     uint8_t  last_error[96];     // 152  UTF-8, NUL-padded
/// };                               // 248
/// ```
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("servo.Health.v2")]
#[repr(C)]
pub struct Health {
    pub t_ns: u64,
    pub pid: u32,
    pub instance: u32,
    pub process: u8,
    pub state: u8,
    pub mode: u8,
    /// control-proc: the vision instance (mod 256) whose centre set it took last.
    pub source: u8,
    pub core: i32,
    pub loops: u64,
    pub items: u64,
    pub lost: u64,
    pub late: u64,
    pub deadline_misses: u64,
    pub errors: u64,
    pub last_command_seq: u64,
    pub processing: Percentiles,
    pub latency: Percentiles,
    pub cpu_ns: u64,
    pub last_error: [u8; ERROR_LEN],
}

const _: () = assert!(size_of::<Health>() == 248);
const _: () = assert!(std::mem::offset_of!(Health, processing) == 80);
const _: () = assert!(std::mem::offset_of!(Health, last_error) == 152);

impl Default for Health {
    fn default() -> Self {
        Self {
            t_ns: 0,
            pid: 0,
            instance: 0,
            process: 0,
            state: 0,
            mode: 0,
            source: 0,
            core: -1,
            loops: 0,
            items: 0,
            lost: 0,
            late: 0,
            deadline_misses: 0,
            errors: 0,
            last_command_seq: 0,
            processing: Percentiles::default(),
            latency: Percentiles::default(),
            cpu_ns: 0,
            last_error: [0; ERROR_LEN],
        }
    }
}

impl Health {
    /// Stores `msg`, cut at a character boundary to fit.
    pub fn set_error(&mut self, msg: &str) {
        self.last_error = [0; ERROR_LEN];
        let mut n = msg.len().min(ERROR_LEN);
        while !msg.is_char_boundary(n) {
            n -= 1;
        }
        self.last_error[..n].copy_from_slice(&msg.as_bytes()[..n]);
    }

    /// The last error, empty if none.
    pub fn error(&self) -> &str {
        let n = self.last_error.iter().position(|&b| b == 0).unwrap_or(ERROR_LEN);
        std::str::from_utf8(&self.last_error[..n]).unwrap_or("")
    }
}

/// A message as the bytes of its C layout, and back: how recordings store messages
/// (`servo_runtime::recording`), in the layouts written beside each type.
///
/// # Safety
///
/// Implemented only for this crate's `#[repr(C)]` messages whose every byte belongs to a
/// field (no implicit padding: `every_plain_type_is_its_fields` re-derives each size from
/// the fields in this file) and whose every bit pattern is a value (integers, floats and
/// arrays of them; no `bool`, enum or reference).
pub unsafe trait Plain: Copy + 'static {
    /// The value's bytes (native endianness: little-endian on the machines we build for).
    fn as_bytes(&self) -> &[u8] {
        // SAFETY: `Self` has no padding (the trait's contract), so all its bytes are
        // initialised, and the slice lives as long as the borrow of `self`.
        unsafe { std::slice::from_raw_parts((self as *const Self).cast::<u8>(), size_of::<Self>()) }
    }

    /// The value of `bytes`, `None` unless they are exactly its size.
    fn from_bytes(bytes: &[u8]) -> Option<Self> {
        // SAFETY: the length is checked, every bit pattern is a value (the trait's
        // contract), and the read does not need alignment.
        (bytes.len() == size_of::<Self>()).then(|| unsafe { std::ptr::read_unaligned(bytes.as_ptr().cast::<Self>()) })
    }
}

// SAFETY: each is `#[repr(C)]` of integers, floats and arrays of them without padding (the
// size asserts above, and the test that adds up the fields).
unsafe impl Plain for FrameHeader {}
unsafe impl Plain for CentreSet {}
unsafe impl Plain for StageTruth {}
unsafe impl Plain for ViewTruth {}
unsafe impl Plain for MotorCommand {}
unsafe impl Plain for CameraCommand {}
unsafe impl Plain for VisionCommand {}
unsafe impl Plain for VisionActive {}
unsafe impl Plain for PrintRequeue {}
unsafe impl Plain for ControlState {}
unsafe impl Plain for FireCommand {}
unsafe impl Plain for DropReport {}
unsafe impl Plain for Health {}

#[cfg(test)]
mod tests {
    use super::*;

    /// No `Plain` type has implicit padding: the fields of each struct in this file, summed
    /// by their declared types, make up its whole size.
    #[test]
    fn every_plain_type_is_its_fields() {
        fn scalar(t: &str) -> Option<usize> {
            Some(match t {
                "u8" | "i8" => 1,
                "u16" | "i16" => 2,
                "u32" | "i32" | "f32" => 4,
                "u64" | "i64" | "f64" => 8,
                "CupCentre" | "TrueCup" => 16,
                "Percentiles" => 32,
                _ => return None,
            })
        }
        fn size(t: &str) -> usize {
            let t = t.trim();
            if let Some(inner) = t.strip_prefix('[').and_then(|r| r.strip_suffix(']')) {
                let (elem, n) = inner.rsplit_once(';').expect("array type");
                let n = match n.trim() {
                    "MAX_CUPS" => MAX_CUPS,
                    "TEXT_LEN" => TEXT_LEN,
                    "ERROR_LEN" => ERROR_LEN,
                    "REQUEUE_ROWS / 64" => REQUEUE_ROWS / 64,
                    n => n.parse().expect("array length"),
                };
                return size(elem) * n;
            }
            scalar(t).unwrap_or_else(|| panic!("field type {t}"))
        }
        let src = include_str!("lib.rs");
        let fields = |name: &str| -> usize {
            let start = src.find(&format!("pub struct {name} {{")).expect("struct");
            let body = &src[start..start + src[start..].find("\n}").expect("end")];
            body.lines()
                .filter_map(|l| l.trim().strip_prefix("pub "))
                .filter_map(|l| l.split_once(": "))
                .map(|(_, t)| size(t.trim_end_matches(',')))
                .sum()
        };
        let plain = [
            ("FrameHeader", size_of::<FrameHeader>()),
            ("CentreSet", size_of::<CentreSet>()),
            ("StageTruth", size_of::<StageTruth>()),
            ("ViewTruth", size_of::<ViewTruth>()),
            ("MotorCommand", size_of::<MotorCommand>()),
            ("CameraCommand", size_of::<CameraCommand>()),
            ("VisionCommand", size_of::<VisionCommand>()),
            ("VisionActive", size_of::<VisionActive>()),
            ("PrintRequeue", size_of::<PrintRequeue>()),
            ("ControlState", size_of::<ControlState>()),
            ("FireCommand", size_of::<FireCommand>()),
            ("DropReport", size_of::<DropReport>()),
            ("Health", size_of::<Health>()),
            ("CupCentre", size_of::<CupCentre>()),
            ("TrueCup", size_of::<TrueCup>()),
            ("Percentiles", size_of::<Percentiles>()),
        ];
        for (name, bytes) in plain {
            assert_eq!(fields(name), bytes, "{name} has padding");
        }
    }

    #[test]
    fn a_plain_message_survives_its_bytes() {
        let mut s = CentreSet {
            seq: 77,
            angle_rad: 0.01,
            ..Default::default()
        };
        s.push(CupCentre {
            x_px: 12.25,
            y_px: -3.5,
            ..Default::default()
        });
        let back = CentreSet::from_bytes(s.as_bytes()).expect("size");
        // Bytes, not `==`: the default upper-left cup is NaN.
        assert_eq!(back.as_bytes(), s.as_bytes());
        assert_eq!((back.seq, back.cups[0].x_px), (77, 12.25));
        assert!(CentreSet::from_bytes(&s.as_bytes()[1..]).is_none());
    }

    #[test]
    fn names_carry_instance_and_version() {
        assert_eq!(service_name("line0", service::FRAMES), "servo/line0/camera/frames");
        // SAFETY: `type_name` only returns the name given by the derive attribute.
        let (centres, frames) = unsafe {
            (
                <CentreSet as ZeroCopySend>::type_name(),
                <FrameHeader as ZeroCopySend>::type_name(),
            )
        };
        assert_eq!(centres, "servo.CentreSet.v2");
        assert!(frames.ends_with(&format!(".v{SCHEMA_VERSION}")));
    }

    #[test]
    fn centre_set_caps_at_sixteen() {
        let mut s = CentreSet::default();
        for i in 0..MAX_CUPS {
            assert!(s.push(CupCentre {
                x_px: i as f32,
                ..Default::default()
            }));
        }
        assert!(!s.push(CupCentre::default()));
        assert_eq!(s.cups().len(), MAX_CUPS);
        assert_eq!(CupState::from_u8(s.cups()[3].state), Some(CupState::Measured));
    }

    #[test]
    fn every_type_name_carries_the_schema_version() {
        // SAFETY: `type_name` only returns the name given by the derive attribute.
        let names = unsafe {
            [
                <StageTruth as ZeroCopySend>::type_name(),
                <ViewTruth as ZeroCopySend>::type_name(),
                <Health as ZeroCopySend>::type_name(),
                <MotorCommand as ZeroCopySend>::type_name(),
                <CameraCommand as ZeroCopySend>::type_name(),
                <VisionCommand as ZeroCopySend>::type_name(),
                <VisionActive as ZeroCopySend>::type_name(),
                <PrintRequeue as ZeroCopySend>::type_name(),
                <ServoRequest as ZeroCopySend>::type_name(),
                <ServoReply as ZeroCopySend>::type_name(),
                <CupCentre as ZeroCopySend>::type_name(),
            ]
        };
        for n in names {
            assert!(
                n.starts_with("servo.") && n.ends_with(&format!(".v{SCHEMA_VERSION}")),
                "{n}"
            );
        }
    }

    #[test]
    fn a_requeue_carries_its_rows_once_each() {
        let m = PrintRequeue::of(1, 2, &[7, 3, 3, 300, 258]);
        assert_eq!(m.row_list(), vec![3, 7, 258]);
        assert_eq!(m.count, 3);
        assert!(PrintRequeue::of(1, 2, &[]).row_list().is_empty());
    }

    #[test]
    fn health_error_is_cut_at_a_char_boundary() {
        let mut h = Health::default();
        assert_eq!(h.error(), "");
        h.set_error("frame 640 × 480 refused");
        assert_eq!(h.error(), "frame 640 × 480 refused");
        let long = "é".repeat(60); // 120 bytes
        h.set_error(&long);
        assert_eq!(h.error().len(), 96);
        assert!(h.error().chars().all(|c| c == 'é'));
    }
}
