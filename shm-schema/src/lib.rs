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
pub const SCHEMA_VERSION: u32 = 1;

/// Default instance name: all services of one machine live under `servo/<instance>/`.
pub const DEFAULT_INSTANCE: &str = "line0";

/// Service suffixes (DESIGN.md §4); the full name is [`service_name`].
pub mod service {
    /// camera-proc → vision-proc(s), monitor, recorder: `[u8]` pixels + [`super::FrameHeader`].
    pub const FRAMES: &str = "camera/frames";
    /// vision-proc → control, print, monitor: [`super::CentreSet`].
    pub const CENTRES: &str = "vision/centres";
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
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("servo.FrameHeader.v1")]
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
///     float   x_px, y_px;   //  0, 4  image coordinates of the centre
///     float   residual_px;  //  8     edge-fit RMS residual (0 if not fitted)
///     uint8_t state;        // 12     CupState
///     uint8_t col, row;     // 13, 14 grid cell, 0xff = none
///     uint8_t reason;       // 15     rejection reason code (0 = none)
/// };
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("servo.CupCentre.v1")]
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
/// C layout (304 bytes, 8-byte aligned):
/// ```c
/// struct CentreSet {
///     uint64_t seq;              //   0  the frame's sequence number
///     uint64_t t_exposure_ns;    //   8  the frame's mid-exposure time
///     uint64_t t_published_ns;   //  16  when vision-proc sent it
///     uint32_t processing_ns;    //  24  detection time of this frame
///     uint32_t instance;         //  28  producing vision-proc instance
///     uint8_t  algorithm;        //  32  0 bbox, 1 ruler, 2 cog, 3 edgefit
///     uint8_t  polarity;         //  33  1 bright, 2 dark, 0 unknown
///     uint8_t  count;            //  34  valid entries of cups
///     uint8_t  flags;            //  35  bit 0: angle measured, bit 1: work cap hit
///     float    angle_rad;        //  36  grid angle: x axis (cos a, sin a)
///     CupCentre cups[16];        //  40
///     uint64_t reserved;         // 296
/// };
/// ```
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("servo.CentreSet.v1")]
#[repr(C)]
pub struct CentreSet {
    pub seq: u64,
    pub t_exposure_ns: u64,
    pub t_published_ns: u64,
    pub processing_ns: u32,
    pub instance: u32,
    pub algorithm: u8,
    pub polarity: u8,
    pub count: u8,
    pub flags: u8,
    pub angle_rad: f32,
    pub cups: [CupCentre; MAX_CUPS],
    pub reserved: u64,
}

const _: () = assert!(size_of::<CentreSet>() == 304);
const _: () = assert!(std::mem::offset_of!(CentreSet, cups) == 40);

/// `CentreSet::flags` bits.
pub mod centre_flags {
    pub const ANGLE_MEASURED: u8 = 1;
    pub const WORK_CAP_HIT: u8 = 2;
}

impl Default for CentreSet {
    fn default() -> Self {
        Self {
            seq: 0,
            t_exposure_ns: 0,
            t_published_ns: 0,
            processing_ns: 0,
            instance: 0,
            algorithm: 0,
            polarity: 0,
            count: 0,
            flags: 0,
            angle_rad: 0.0,
            cups: [CupCentre::default(); MAX_CUPS],
            reserved: 0,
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
}

#[cfg(test)]
mod tests {
    use super::*;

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
        assert_eq!(centres, "servo.CentreSet.v1");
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
}
