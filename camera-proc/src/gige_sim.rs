//! The simulated GigE Vision camera (`gige-sim`): aravis's `GvFakeCamera` on an address of
//! this host answers the control channel (discovery, registers, the controller's
//! privilege and heartbeat) over a GenICam description of our own; the sensor clock here
//! fills each buffer through the fake camera's fill-pattern callback with the simulated
//! substrate at the stage's true position, and sends it as GVSP packets.
//!
//! Why the stream is sent from here and not from the fake camera's own thread: in aravis
//! 0.8.26 that thread computes its poll timeout as `(guint64 next − now) / 1000`, so a
//! thread woken even 1 µs late wraps and sleeps 100 ms (the stream pauses, frame ids stay
//! continuous and nothing reports it), and with a period of 1 ms or less the timeout is 0
//! and it busy-polls a whole core. Our description's `AcquisitionStart` therefore writes a
//! register of its own ([`REG_ACQUISITION`]), which that thread does not watch: it never
//! streams, and sleeps in `poll` until a control packet comes. The sensor clock sleeps
//! with `clock_nanosleep` to absolute frame times.

use anyhow::{bail, Context, Result};
use aravis::glib::translate::ToGlibPtr;
use std::net::{Ipv4Addr, SocketAddrV4, UdpSocket};
use std::path::PathBuf;

/// The fake camera's image registers (its `fill_buffer` reads them).
pub const REG_WIDTH: u32 = 0x100;
pub const REG_HEIGHT: u32 = 0x104;
pub const REG_BINNING_H: u32 = 0x108;
pub const REG_BINNING_V: u32 = 0x10c;
pub const REG_SENSOR_HEIGHT: u32 = 0x118;
pub const REG_SENSOR_WIDTH: u32 = 0x11c;
pub const REG_EXPOSURE_US: u32 = 0x120;
pub const REG_PIXEL_FORMAT: u32 = 0x128;
pub const REG_ACQUISITION_MODE: u32 = 0x12c;
pub const REG_X_OFFSET: u32 = 0x130;
pub const REG_Y_OFFSET: u32 = 0x134;
pub const REG_FRAME_PERIOD_US: u32 = 0x138;
/// `AcquisitionStart` (1) and `AcquisitionStop` (0): ours, not the fake camera's 0x124.
pub const REG_ACQUISITION: u32 = 0x1000;
/// GigE Vision bootstrap registers.
pub const REG_CONTROL_CHANNEL_PRIVILEGE: u32 = 0x0a00;
pub const REG_SC0_PORT: u32 = 0x0d00;
pub const REG_SC0_PACKET_SIZE: u32 = 0x0d04;
pub const REG_SC0_DESTINATION: u32 = 0x0d18;

/// GVCP's port: one camera per address.
pub const GVCP_PORT: u16 = 3956;
/// Mono8 (PFNC).
pub const MONO8: u32 = 0x0108_0001;

/// The camera's GenICam description: the paper's 659 × 493 Mono8 sensor with ROI, frame
/// rate to 10 kHz and exposure, on the fake camera's image registers.
pub fn genicam_xml(sensor: [u32; 2]) -> String {
    let int_reg = |name: &str, addr: u32, access: &str| {
        format!(
            r#"  <IntReg Name="{name}">
    <Address>{addr:#x}</Address>
    <Length>4</Length>
    <AccessMode>{access}</AccessMode>
    <pPort>Device</pPort>
    <Sign>Unsigned</Sign>
    <Endianess>BigEndian</Endianess>
  </IntReg>
"#
        )
    };
    let string_reg = |name: &str, addr: u32, len: u32| {
        format!(
            r#"  <StringReg Name="{name}" NameSpace="Standard">
    <Address>{addr:#x}</Address>
    <Length>{len}</Length>
    <AccessMode>RO</AccessMode>
    <pPort>Device</pPort>
  </StringReg>
"#
        )
    };
    let integer = |name: &str, reg: &str, min: &str, max: &str, inc: u32| {
        format!(
            r#"  <Integer Name="{name}" NameSpace="Standard">
    <pValue>{reg}</pValue>
    {min}
    {max}
    <Inc>{inc}</Inc>
  </Integer>
"#
        )
    };
    let [sw, sh] = sensor;
    let mut x = String::new();
    x.push_str(
        r#"<?xml version="1.0" encoding="utf-8"?>
<RegisterDescription ModelName="servo-gige-sim" VendorName="servo"
  StandardNameSpace="None" SchemaMajorVersion="1" SchemaMinorVersion="0" SchemaSubMinorVersion="1"
  MajorVersion="1" MinorVersion="0" SubMinorVersion="0"
  ToolTip="The simulated substrate under a GigE Vision camera" ProductGuid="0" VersionGuid="0"
  xmlns="http://www.genicam.org/GenApi/Version_1_0"
  xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance"
  xsi:schemaLocation="http://www.genicam.org/GenApi/Version_1_0 GenApiSchema.xsd">
  <Category Name="Root" NameSpace="Standard">
    <pFeature>DeviceControl</pFeature>
    <pFeature>ImageFormatControl</pFeature>
    <pFeature>AcquisitionControl</pFeature>
    <pFeature>TransportLayerControl</pFeature>
  </Category>
  <Category Name="DeviceControl" NameSpace="Standard">
    <pFeature>DeviceVendorName</pFeature>
    <pFeature>DeviceModelName</pFeature>
    <pFeature>DeviceVersion</pFeature>
    <pFeature>DeviceID</pFeature>
  </Category>
"#,
    );
    x += &string_reg("DeviceVendorName", 0x48, 32);
    x += &string_reg("DeviceModelName", 0x68, 32);
    x += &string_reg("DeviceVersion", 0x88, 32);
    x += &string_reg("DeviceID", 0xd8, 16);
    x.push_str(
        r#"  <Category Name="ImageFormatControl" NameSpace="Standard">
    <pFeature>SensorWidth</pFeature>
    <pFeature>SensorHeight</pFeature>
    <pFeature>Width</pFeature>
    <pFeature>Height</pFeature>
    <pFeature>OffsetX</pFeature>
    <pFeature>OffsetY</pFeature>
    <pFeature>PixelFormat</pFeature>
  </Category>
"#,
    );
    // The image format: (feature, its register, its bounds, access).
    let (sw_min, sw_max) = (format!("<Min>{sw}</Min>"), format!("<Max>{sw}</Max>"));
    let (sh_min, sh_max) = (format!("<Min>{sh}</Min>"), format!("<Max>{sh}</Max>"));
    let image: [(&str, u32, &str, &str, &str); 6] = [
        ("SensorWidth", REG_SENSOR_WIDTH, &sw_min, &sw_max, "RO"),
        ("SensorHeight", REG_SENSOR_HEIGHT, &sh_min, &sh_max, "RO"),
        ("Width", REG_WIDTH, "<Min>1</Min>", "<pMax>SensorWidth</pMax>", "RW"),
        ("Height", REG_HEIGHT, "<Min>1</Min>", "<pMax>SensorHeight</pMax>", "RW"),
        (
            "OffsetX",
            REG_X_OFFSET,
            "<Min>0</Min>",
            "<pMax>SensorWidth</pMax>",
            "RW",
        ),
        (
            "OffsetY",
            REG_Y_OFFSET,
            "<Min>0</Min>",
            "<pMax>SensorHeight</pMax>",
            "RW",
        ),
    ];
    for (name, addr, min, max, access) in image {
        let reg = format!("{name}Register");
        x += &integer(name, &reg, min, max, 1);
        x += &int_reg(&reg, addr, access);
    }
    x.push_str(&format!(
        r#"  <Enumeration Name="PixelFormat" NameSpace="Standard">
    <EnumEntry Name="Mono8" NameSpace="Standard">
      <Value>{MONO8}</Value>
    </EnumEntry>
    <pValue>PixelFormatRegister</pValue>
  </Enumeration>
"#
    ));
    x += &int_reg("PixelFormatRegister", REG_PIXEL_FORMAT, "RW");
    x.push_str(
        r#"  <Category Name="AcquisitionControl" NameSpace="Standard">
    <pFeature>AcquisitionMode</pFeature>
    <pFeature>AcquisitionStart</pFeature>
    <pFeature>AcquisitionStop</pFeature>
    <pFeature>AcquisitionFrameRate</pFeature>
    <pFeature>ExposureTime</pFeature>
    <pFeature>TriggerSelector</pFeature>
    <pFeature>TriggerMode</pFeature>
  </Category>
  <Enumeration Name="AcquisitionMode" NameSpace="Standard">
    <EnumEntry Name="Continuous" NameSpace="Standard">
      <Value>1</Value>
    </EnumEntry>
    <pValue>AcquisitionModeRegister</pValue>
  </Enumeration>
"#,
    );
    x += &int_reg("AcquisitionModeRegister", REG_ACQUISITION_MODE, "RW");
    x.push_str(
        r#"  <Command Name="AcquisitionStart" NameSpace="Standard">
    <pValue>AcquisitionRegister</pValue>
    <CommandValue>1</CommandValue>
  </Command>
  <Command Name="AcquisitionStop" NameSpace="Standard">
    <pValue>AcquisitionRegister</pValue>
    <CommandValue>0</CommandValue>
  </Command>
"#,
    );
    x += &int_reg("AcquisitionRegister", REG_ACQUISITION, "RW");
    x.push_str(
        r#"  <Float Name="AcquisitionFrameRate" NameSpace="Standard">
    <pValue>AcquisitionFrameRateConverter</pValue>
    <Min>1.0</Min>
    <Max>10000.0</Max>
    <Unit>Hz</Unit>
  </Float>
  <Converter Name="AcquisitionFrameRateConverter">
    <FormulaTo>(1000000 / FROM)</FormulaTo>
    <FormulaFrom>(1000000 / TO)</FormulaFrom>
    <pValue>AcquisitionFramePeriod</pValue>
  </Converter>
  <Integer Name="AcquisitionFramePeriod">
    <pValue>AcquisitionFramePeriodRegister</pValue>
    <Min>100</Min>
    <Max>1000000</Max>
  </Integer>
"#,
    );
    x += &int_reg("AcquisitionFramePeriodRegister", REG_FRAME_PERIOD_US, "RW");
    x.push_str(
        r#"  <Float Name="ExposureTime" NameSpace="Standard">
    <pValue>ExposureTimeConverter</pValue>
    <Min>1.0</Min>
    <Max>1000000.0</Max>
    <Unit>us</Unit>
  </Float>
  <Converter Name="ExposureTimeConverter">
    <FormulaTo>FROM</FormulaTo>
    <FormulaFrom>TO</FormulaFrom>
    <pValue>ExposureTimeRegister</pValue>
  </Converter>
"#,
    );
    x += &int_reg("ExposureTimeRegister", REG_EXPOSURE_US, "RW");
    x.push_str(
        r#"  <Enumeration Name="TriggerSelector" NameSpace="Standard">
    <EnumEntry Name="FrameStart" NameSpace="Standard">
      <Value>0</Value>
    </EnumEntry>
    <Value>0</Value>
  </Enumeration>
  <Enumeration Name="TriggerMode" NameSpace="Standard">
    <EnumEntry Name="Off" NameSpace="Standard">
      <Value>0</Value>
    </EnumEntry>
    <Value>0</Value>
  </Enumeration>
  <Category Name="TransportLayerControl" NameSpace="Standard">
    <pFeature>PayloadSize</pFeature>
    <pFeature>GevSCPSPacketSize</pFeature>
    <pFeature>GevTimestampTickFrequency</pFeature>
  </Category>
  <IntSwissKnife Name="PayloadSize" NameSpace="Standard">
    <pVariable Name="WIDTH">Width</pVariable>
    <pVariable Name="HEIGHT">Height</pVariable>
    <Formula>WIDTH * HEIGHT</Formula>
  </IntSwissKnife>
  <Integer Name="GevSCPSPacketSize" NameSpace="Standard">
    <pValue>GevSCPSPacketSizeRegister</pValue>
    <Min>576</Min>
    <Max>9000</Max>
    <Inc>4</Inc>
  </Integer>
  <MaskedIntReg Name="GevSCPSPacketSizeRegister">
    <Address>0xd04</Address>
    <Length>4</Length>
    <AccessMode>RW</AccessMode>
    <pPort>Device</pPort>
    <LSB>31</LSB>
    <MSB>16</MSB>
    <Sign>Unsigned</Sign>
    <Endianess>BigEndian</Endianess>
  </MaskedIntReg>
  <IntReg Name="GevTimestampTickFrequency" NameSpace="Standard">
    <Address>0x93c</Address>
    <Length>8</Length>
    <AccessMode>RO</AccessMode>
    <pPort>Device</pPort>
    <Sign>Unsigned</Sign>
    <Endianess>BigEndian</Endianess>
  </IntReg>
  <Integer Name="TLParamsLocked">
    <Visibility>Invisible</Visibility>
    <Value>0</Value>
    <Min>0</Min>
    <Max>1</Max>
  </Integer>
  <Port Name="Device" NameSpace="Standard">
  </Port>
</RegisterDescription>
"#,
    );
    x
}

/// Where and how the controller asked for the stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamTarget {
    pub to: SocketAddrV4,
    /// GVSP packet size, IP and UDP headers included.
    pub packet_size: usize,
}

/// The hosted camera: the control channel (aravis's thread) and its registers.
#[derive(Debug)]
pub struct HostedCamera {
    gv: aravis::GvFakeCamera,
    pub fake: aravis::FakeCamera,
    pub address: Ipv4Addr,
    xml: PathBuf,
}

impl HostedCamera {
    /// Hosts a camera at `address` (one of this host's, e.g. 127.0.0.1) with serial
    /// number `serial`.
    pub fn host(address: Ipv4Addr, serial: &str, sensor: [u32; 2]) -> Result<Self> {
        // A second fake camera at an address fails silently (its GVCP socket does not
        // bind): find out first.
        match UdpSocket::bind(SocketAddrV4::new(address, GVCP_PORT)) {
            Ok(probe) => drop(probe),
            Err(e) => bail!(
                "{address}:{GVCP_PORT} is taken ({e}): another GigE Vision camera (a gige-sim or \
                 arv-fake-gv-camera) is on this address; one camera per address"
            ),
        }
        let xml = std::env::temp_dir().join(format!("servo-gige-sim-{}.xml", std::process::id()));
        std::fs::write(&xml, genicam_xml(sensor)).with_context(|| format!("writing {}", xml.display()))?;
        let xml_s = xml.to_str().context("temporary path is not UTF-8")?;
        let gv = aravis::GvFakeCamera::new_full(Some(&address.to_string()), Some(serial), Some(xml_s));
        let fake = gv.fake_camera().context("GvFakeCamera without its FakeCamera")?;
        let cam = Self { gv, fake, address, xml };
        cam.set(REG_SENSOR_WIDTH, sensor[0]);
        cam.set(REG_SENSOR_HEIGHT, sensor[1]);
        cam.set(REG_WIDTH, sensor[0]);
        cam.set(REG_HEIGHT, sensor[1]);
        cam.set(REG_X_OFFSET, 0);
        cam.set(REG_Y_OFFSET, 0);
        cam.set(REG_BINNING_H, 1);
        cam.set(REG_BINNING_V, 1);
        cam.set(REG_PIXEL_FORMAT, MONO8);
        cam.set(REG_ACQUISITION_MODE, 1);
        cam.set(REG_ACQUISITION, 0);
        cam.set(REG_FRAME_PERIOD_US, 10_000);
        cam.set(REG_EXPOSURE_US, 200);
        cam.set(REG_SC0_PACKET_SIZE, 1500);
        // The GVCP socket bound: the camera answers at the address.
        std::thread::sleep(std::time::Duration::from_millis(20));
        if !cam.gv.is_running() {
            bail!("aravis's fake camera did not start at {address}");
        }
        if UdpSocket::bind(SocketAddrV4::new(address, GVCP_PORT)).is_ok() {
            bail!("aravis's fake camera did not bind {address}:{GVCP_PORT} (is {address} an address of this host?)");
        }
        Ok(cam)
    }

    pub fn get(&self, reg: u32) -> u32 {
        self.fake.read_register(reg).unwrap_or(0)
    }

    pub fn set(&self, reg: u32, value: u32) {
        self.fake.write_register(reg, value);
    }

    /// The stream's destination, while a controller holds the camera and acquisition is
    /// on.
    pub fn streaming(&self) -> Option<StreamTarget> {
        if self.get(REG_ACQUISITION) == 0 || self.get(REG_CONTROL_CHANNEL_PRIVILEGE) == 0 {
            return None;
        }
        let ip = Ipv4Addr::from(self.get(REG_SC0_DESTINATION));
        let port = (self.get(REG_SC0_PORT) & 0xffff) as u16;
        if ip.is_unspecified() || port == 0 {
            return None;
        }
        let packet_size = match (self.get(REG_SC0_PACKET_SIZE) & 0xffff) as usize {
            0 => 1500,
            n => n.clamp(GVSP_OVERHEAD + 64, 65_000),
        };
        Some(StreamTarget {
            to: SocketAddrV4::new(ip, port),
            packet_size,
        })
    }

    pub fn frame_period_ns(&self) -> u64 {
        u64::from(self.get(REG_FRAME_PERIOD_US).max(100)) * 1000
    }

    /// Registers `callback` (with `data`) as the fake camera's fill pattern.
    ///
    /// # Safety
    /// `data` must stay valid, and be used by nothing else while the fake camera fills a
    /// buffer, for as long as the callback is registered.
    pub unsafe fn set_fill_pattern(&self, callback: aravis_sys::ArvFakeCameraFillPattern, data: *mut std::ffi::c_void) {
        let ptr: *mut aravis_sys::ArvFakeCamera = self.fake.to_glib_none().0;
        // SAFETY: `ptr` is the live fake camera; the caller answers for `data`.
        unsafe { aravis_sys::arv_fake_camera_set_fill_pattern(ptr, callback, data) };
    }
}

impl Drop for HostedCamera {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.xml);
    }
}

/// IP (20) + UDP (8) + GVSP (8) header bytes of each packet.
pub const GVSP_OVERHEAD: usize = 36;

/// GVSP 1.x content types.
const LEADER: u32 = 1;
const TRAILER: u32 = 2;
const PAYLOAD: u32 = 3;
/// GVSP payload type "image".
const PAYLOAD_IMAGE: u16 = 1;

/// One frame as GVSP packets: a leader (id 0), the data (ids 1..=n, each but the last
/// `packet_size − 36` bytes) and a trailer (id n + 1), big-endian throughout.
#[derive(Debug, Clone, Copy)]
pub struct GvspFrame<'a> {
    /// The 16-bit block id (1..=65535).
    pub block_id: u16,
    /// The camera's timestamp, in ticks of 1 ns.
    pub timestamp: u64,
    pub region: [u32; 4],
    pub pixels: &'a [u8],
}

fn header(out: &mut Vec<u8>, block_id: u16, content: u32, packet_id: u32) {
    out.clear();
    out.extend_from_slice(&0u16.to_be_bytes()); // status: OK
    out.extend_from_slice(&block_id.to_be_bytes());
    out.extend_from_slice(&((content << 24) | (packet_id & 0x00ff_ffff)).to_be_bytes());
}

/// Calls `send` with each packet of `frame` in order.
pub fn packets(
    frame: &GvspFrame,
    packet_size: usize,
    mut send: impl FnMut(&[u8]) -> std::io::Result<()>,
) -> std::io::Result<u32> {
    let mut p = Vec::with_capacity(packet_size);
    header(&mut p, frame.block_id, LEADER, 0);
    p.extend_from_slice(&0u16.to_be_bytes()); // flags
    p.extend_from_slice(&PAYLOAD_IMAGE.to_be_bytes());
    p.extend_from_slice(&((frame.timestamp >> 32) as u32).to_be_bytes());
    p.extend_from_slice(&(frame.timestamp as u32).to_be_bytes());
    p.extend_from_slice(&MONO8.to_be_bytes());
    let [x, y, w, h] = frame.region;
    for v in [w, h, x, y] {
        p.extend_from_slice(&v.to_be_bytes());
    }
    p.extend_from_slice(&[0; 4]); // x and y padding
    send(&p)?;
    let chunk = packet_size - GVSP_OVERHEAD;
    let mut id = 1u32;
    for data in frame.pixels.chunks(chunk) {
        header(&mut p, frame.block_id, PAYLOAD, id);
        p.extend_from_slice(data);
        send(&p)?;
        id += 1;
    }
    header(&mut p, frame.block_id, TRAILER, id);
    p.extend_from_slice(&u32::from(PAYLOAD_IMAGE).to_be_bytes());
    p.extend_from_slice(&h.to_be_bytes());
    send(&p)?;
    Ok(id + 1)
}

/// The next 16-bit block id: 65535 wraps to 1 (0 is not a frame id in GVSP 1.x).
pub fn next_block_id(id: u16) -> u16 {
    if id == u16::MAX {
        1
    } else {
        id + 1
    }
}

/// FNV-1a, 64 bits: the pixels' fingerprint in the hash log.
pub fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frame_is_leader_data_trailer() {
        let pixels: Vec<u8> = (0..5940u32).map(|i| i as u8).collect();
        let frame = GvspFrame {
            block_id: 65535,
            timestamp: 0x0123_4567_89ab_cdef,
            region: [263, 224, 132, 45],
            pixels: &pixels,
        };
        let mut sent: Vec<Vec<u8>> = Vec::new();
        let n = packets(&frame, 1500, |p| {
            sent.push(p.to_vec());
            Ok(())
        })
        .expect("packets");
        // 5940 bytes in 1464-byte packets: 5 data packets.
        assert_eq!(n, 7);
        assert_eq!(sent.len(), 7);
        let be32 = |p: &[u8], at: usize| u32::from_be_bytes([p[at], p[at + 1], p[at + 2], p[at + 3]]);
        for (i, p) in sent.iter().enumerate() {
            assert_eq!(&p[2..4], &[0xff, 0xff], "block id");
            assert_eq!(be32(p, 4) & 0xffffff, i as u32, "packet id");
            assert!(p.len() <= 1500 - 28, "{} bytes", p.len());
        }
        let leader = &sent[0];
        assert_eq!(be32(leader, 4) >> 24, 1);
        assert_eq!(leader.len(), 8 + 36);
        assert_eq!(be32(leader, 12), 0x0123_4567);
        assert_eq!(be32(leader, 16), 0x89ab_cdef);
        assert_eq!(be32(leader, 20), MONO8);
        assert_eq!(
            [be32(leader, 24), be32(leader, 28), be32(leader, 32), be32(leader, 36)],
            [132, 45, 263, 224]
        );
        let data: Vec<u8> = sent[1..6].iter().flat_map(|p| p[8..].to_vec()).collect();
        assert_eq!(data, pixels);
        assert_eq!(be32(&sent[6], 4) >> 24, 2);
        assert_eq!(be32(&sent[6], 12), 45);
        assert_eq!(next_block_id(65535), 1);
        assert_eq!(next_block_id(7), 8);
    }

    #[test]
    fn the_description_is_one_document_with_our_registers() {
        let x = genicam_xml([659, 493]);
        assert!(x.starts_with("<?xml"));
        assert!(x.trim_end().ends_with("</RegisterDescription>"));
        assert_eq!(x.matches("<IntReg ").count(), x.matches("</IntReg>").count());
        assert!(
            x.contains("<Address>0x1000</Address>"),
            "AcquisitionStart on our own register"
        );
        assert!(
            !x.contains("<Address>0x124</Address>"),
            "never the fake camera's streaming register"
        );
        for feature in [
            "Width",
            "Height",
            "OffsetX",
            "OffsetY",
            "PixelFormat",
            "AcquisitionFrameRate",
            "ExposureTime",
            "PayloadSize",
        ] {
            assert!(x.contains(&format!("Name=\"{feature}\"")), "{feature}");
        }
        assert!(x.contains("<Min>659</Min>") && x.contains("<Max>493</Max>"));
    }
}
