//! Recordings: the frames and every message of a running instance in one file, with the
//! time each was taken, for `servo replay`, `servo compare` and `vision-proc detect`.
//!
//! The format (version 1, little-endian, every record 8-byte aligned) is documented in
//! `docs/recording.md`:
//!
//! ```text
//! header   b"SERVOREC" | u32 format (1) | u32 schema (shm_schema::SCHEMA_VERSION)
//!          | u32 meta_len | u32 0 | meta_len bytes of JSON (Meta) | 0-7 zero bytes
//! record*  u16 kind | u16 0 | u32 len | u64 t_ns | len bytes | 0-7 zero bytes
//! ```
//!
//! `t_ns` is when the recorder took the message (CLOCK_MONOTONIC of the recorded
//! machine); a message's own stamps are inside it. A record's bytes are the message's C
//! layout (`shm_schema::Plain`); a frame is its `FrameHeader` followed by its pixels. A
//! reader skips kinds it does not know, and a file cut short (the recorder killed) reads up
//! to its last whole record.

use serde::{Deserialize, Serialize};
use shm_schema::{FrameHeader, Plain};
use std::fs::File;
use std::io::{BufReader, BufWriter, Read, Write};
use std::path::{Path, PathBuf};

/// The file's first bytes.
pub const MAGIC: &[u8; 8] = b"SERVOREC";
/// This build's format version.
pub const FORMAT_VERSION: u32 = 1;
/// Size of a record's head.
pub const RECORD_HEAD: usize = 16;

/// What a record holds (its `kind`), with the service it came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u16)]
pub enum Kind {
    /// `camera/frames`: `FrameHeader` + `width × height` pixels.
    Frame = 1,
    /// `vision/centres`: `CentreSet`.
    Centres = 2,
    /// `control/state`: `ControlState`.
    ControlState = 3,
    /// `health`: `Health`.
    Health = 4,
    /// `sim/frame-truth`: `ViewTruth`.
    FrameTruth = 5,
    /// `sim/truth`: `StageTruth`.
    StageTruth = 6,
    /// `motor/command`: `MotorCommand`.
    MotorCommand = 7,
    /// `print/fire`: `FireCommand`.
    Fire = 8,
    /// `sim/landed`: `DropReport`.
    Landed = 9,
    /// `camera/cmd`: `CameraCommand`.
    CameraCommand = 10,
    /// `vision/active`: `VisionActive`.
    VisionActive = 11,
    /// `vision/cmd`: `VisionCommand`.
    VisionCommand = 12,
    /// `print/requeue`: `PrintRequeue`.
    PrintRequeue = 13,
}

impl Kind {
    pub const ALL: [Kind; 13] = [
        Kind::Frame,
        Kind::Centres,
        Kind::ControlState,
        Kind::Health,
        Kind::FrameTruth,
        Kind::StageTruth,
        Kind::MotorCommand,
        Kind::Fire,
        Kind::Landed,
        Kind::CameraCommand,
        Kind::VisionActive,
        Kind::VisionCommand,
        Kind::PrintRequeue,
    ];

    pub fn from_u16(v: u16) -> Option<Self> {
        Self::ALL.into_iter().find(|k| *k as u16 == v)
    }

    /// The service suffix it was recorded from.
    pub fn service(self) -> &'static str {
        use shm_schema::service as s;
        match self {
            Kind::Frame => s::FRAMES,
            Kind::Centres => s::CENTRES,
            Kind::ControlState => s::CONTROL_STATE,
            Kind::Health => s::HEALTH,
            Kind::FrameTruth => s::FRAME_TRUTH,
            Kind::StageTruth => s::SIM_TRUTH,
            Kind::MotorCommand => s::MOTOR_COMMAND,
            Kind::Fire => s::PRINT_FIRE,
            Kind::Landed => s::SIM_LANDED,
            Kind::CameraCommand => s::CAMERA_CMD,
            Kind::VisionActive => s::VISION_ACTIVE,
            Kind::VisionCommand => s::VISION_CMD,
            Kind::PrintRequeue => s::PRINT_REQUEUE,
        }
    }
}

/// The header's JSON: what was recorded, from where.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Meta {
    /// The recorded instance.
    pub instance: String,
    /// When the recording started: CLOCK_MONOTONIC and Unix time, ns.
    pub started_ns: u64,
    pub started_unix_ns: u64,
    /// The instance's effective configuration (TOML) when it was found in its run
    /// directory: a replay renders nothing, but vision's settings come from it.
    #[serde(default)]
    pub config: Option<String>,
    /// The services recorded, with the record kind of each (informative).
    #[serde(default)]
    pub services: Vec<(u16, String)>,
    /// The size bound the recorder was given, bytes.
    #[serde(default)]
    pub max_bytes: u64,
}

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{0}: not a servo recording (no SERVOREC magic)")]
    NotARecording(PathBuf),
    #[error("{path}: recording format {found}, this build reads {FORMAT_VERSION}")]
    Format { path: PathBuf, found: u32 },
    #[error("{path}: recorded with schema v{found}, this build speaks v{ours}")]
    Schema { path: PathBuf, found: u32, ours: u32 },
    #[error("{path}: bad header: {why}")]
    Header { path: PathBuf, why: String },
    #[error("{path}: record at byte {at}: {why}")]
    Record { path: PathBuf, at: u64, why: String },
}

fn pad8(n: usize) -> usize {
    (8 - n % 8) % 8
}

/// Appends records to a recording, within a size bound.
#[derive(Debug)]
pub struct Writer {
    out: BufWriter<File>,
    path: PathBuf,
    written: u64,
    max_bytes: u64,
    /// Records per kind.
    pub counts: [u64; 14],
}

/// A record did not fit the size bound: the recording ends there.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("the recording reached its size bound")]
pub struct Full;

impl Writer {
    /// Creates `path` (truncating it) and writes the header.
    pub fn create(path: &Path, meta: &Meta) -> Result<Self, Error> {
        let io = |source| Error::Io {
            path: path.to_path_buf(),
            source,
        };
        let file = File::create(path).map_err(io)?;
        let mut out = BufWriter::with_capacity(1 << 20, file);
        let json = serde_json::to_vec(meta).map_err(|e| Error::Header {
            path: path.to_path_buf(),
            why: e.to_string(),
        })?;
        let mut head = Vec::with_capacity(24 + json.len() + 8);
        head.extend_from_slice(MAGIC);
        head.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        head.extend_from_slice(&shm_schema::SCHEMA_VERSION.to_le_bytes());
        head.extend_from_slice(&(json.len() as u32).to_le_bytes());
        head.extend_from_slice(&0u32.to_le_bytes());
        head.extend_from_slice(&json);
        head.resize(head.len() + pad8(head.len()), 0);
        out.write_all(&head).map_err(io)?;
        Ok(Self {
            out,
            path: path.to_path_buf(),
            written: head.len() as u64,
            max_bytes: meta.max_bytes.max(head.len() as u64),
            counts: [0; 14],
        })
    }

    /// Bytes written so far (the header included).
    pub fn written(&self) -> u64 {
        self.written
    }

    /// Appends a record of `parts` (concatenated); `Ok(Err(Full))` when it would pass the
    /// bound (nothing is written then).
    pub fn append(&mut self, kind: Kind, t_ns: u64, parts: &[&[u8]]) -> Result<Result<(), Full>, Error> {
        let len: usize = parts.iter().map(|p| p.len()).sum();
        let total = (RECORD_HEAD + len + pad8(len)) as u64;
        if self.written + total > self.max_bytes {
            return Ok(Err(Full));
        }
        let io = |source| Error::Io {
            path: self.path.clone(),
            source,
        };
        let mut head = [0u8; RECORD_HEAD];
        head[0..2].copy_from_slice(&(kind as u16).to_le_bytes());
        head[4..8].copy_from_slice(&(len as u32).to_le_bytes());
        head[8..16].copy_from_slice(&t_ns.to_le_bytes());
        self.out.write_all(&head).map_err(io)?;
        for p in parts {
            self.out.write_all(p).map_err(io)?;
        }
        self.out.write_all(&[0u8; 8][..pad8(len)]).map_err(io)?;
        self.written += total;
        self.counts[kind as usize] += 1;
        Ok(Ok(()))
    }

    /// Appends a message.
    pub fn message<T: Plain>(&mut self, kind: Kind, t_ns: u64, m: &T) -> Result<Result<(), Full>, Error> {
        self.append(kind, t_ns, &[m.as_bytes()])
    }

    /// Appends a frame: its header and pixels.
    pub fn frame(&mut self, t_ns: u64, header: &FrameHeader, pixels: &[u8]) -> Result<Result<(), Full>, Error> {
        self.append(Kind::Frame, t_ns, &[header.as_bytes(), pixels])
    }

    /// Flushes to the file.
    pub fn finish(mut self) -> Result<u64, Error> {
        self.out.flush().map_err(|source| Error::Io {
            path: self.path.clone(),
            source,
        })?;
        Ok(self.written)
    }
}

/// One record read back.
#[derive(Debug, Clone, PartialEq)]
pub struct Record {
    pub kind: Kind,
    pub t_ns: u64,
    pub bytes: Vec<u8>,
}

impl Record {
    /// The message, `None` if the bytes are not one `T`.
    pub fn message<T: Plain>(&self) -> Option<T> {
        T::from_bytes(&self.bytes)
    }

    /// A frame's header and pixels, `None` unless it is a whole frame.
    pub fn frame(&self) -> Option<(FrameHeader, &[u8])> {
        let n = size_of::<FrameHeader>();
        if self.kind != Kind::Frame || self.bytes.len() < n {
            return None;
        }
        let h = FrameHeader::from_bytes(&self.bytes[..n])?;
        let pixels = &self.bytes[n..];
        (pixels.len() == h.width as usize * h.height as usize).then_some((h, pixels))
    }
}

/// Reads a recording record by record.
#[derive(Debug)]
pub struct Reader {
    input: BufReader<File>,
    path: PathBuf,
    at: u64,
    pub meta: Meta,
    /// The file ended inside a record (the recorder was killed): the records before it
    /// were read.
    pub truncated: bool,
}

impl Reader {
    pub fn open(path: &Path) -> Result<Self, Error> {
        let io = |source| Error::Io {
            path: path.to_path_buf(),
            source,
        };
        let mut input = BufReader::with_capacity(1 << 20, File::open(path).map_err(io)?);
        let mut head = [0u8; 24];
        if input.read_exact(&mut head).is_err() || &head[..8] != MAGIC {
            return Err(Error::NotARecording(path.to_path_buf()));
        }
        let word = |i: usize| u32::from_le_bytes([head[i], head[i + 1], head[i + 2], head[i + 3]]);
        let (format, schema, meta_len) = (word(8), word(12), word(16) as usize);
        if format != FORMAT_VERSION {
            return Err(Error::Format {
                path: path.to_path_buf(),
                found: format,
            });
        }
        if schema != shm_schema::SCHEMA_VERSION {
            return Err(Error::Schema {
                path: path.to_path_buf(),
                found: schema,
                ours: shm_schema::SCHEMA_VERSION,
            });
        }
        let header = |why: String| Error::Header {
            path: path.to_path_buf(),
            why,
        };
        if meta_len > 64 << 20 {
            return Err(header(format!("metadata of {meta_len} bytes")));
        }
        let mut json = vec![0u8; meta_len + pad8(24 + meta_len)];
        input
            .read_exact(&mut json)
            .map_err(|e| header(format!("metadata: {e}")))?;
        json.truncate(meta_len);
        let meta: Meta = serde_json::from_slice(&json).map_err(|e| header(format!("metadata: {e}")))?;
        let at = (24 + meta_len + pad8(24 + meta_len)) as u64;
        Ok(Self {
            input,
            path: path.to_path_buf(),
            at,
            meta,
            truncated: false,
        })
    }

    /// The next record of a known kind, `Ok(None)` at the end (or at a cut-off record).
    pub fn next_record(&mut self) -> Result<Option<Record>, Error> {
        loop {
            let mut head = [0u8; RECORD_HEAD];
            match read_full(&mut self.input, &mut head) {
                Ok(0) => return Ok(None),
                Ok(n) if n < RECORD_HEAD => {
                    self.truncated = true;
                    return Ok(None);
                }
                Ok(_) => {}
                Err(source) => {
                    return Err(Error::Io {
                        path: self.path.clone(),
                        source,
                    })
                }
            }
            let kind = u16::from_le_bytes([head[0], head[1]]);
            let len = u32::from_le_bytes([head[4], head[5], head[6], head[7]]) as usize;
            let t_ns = u64::from_le_bytes(head[8..16].try_into().unwrap_or([0; 8]));
            if len > 64 << 20 {
                return Err(Error::Record {
                    path: self.path.clone(),
                    at: self.at,
                    why: format!("length {len}"),
                });
            }
            let mut bytes = vec![0u8; len + pad8(len)];
            let got = read_full(&mut self.input, &mut bytes).map_err(|source| Error::Io {
                path: self.path.clone(),
                source,
            })?;
            if got < len {
                self.truncated = true;
                return Ok(None);
            }
            self.at += (RECORD_HEAD + bytes.len()) as u64;
            bytes.truncate(len);
            if let Some(kind) = Kind::from_u16(kind) {
                return Ok(Some(Record { kind, t_ns, bytes }));
            }
        }
    }
}

impl Iterator for Reader {
    type Item = Result<Record, Error>;
    fn next(&mut self) -> Option<Self::Item> {
        self.next_record().transpose()
    }
}

/// Reads until `buf` is full or the input ends; returns the bytes read.
fn read_full(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_schema::{CentreSet, ControlState, FrameHeader};

    fn meta(max_bytes: u64) -> Meta {
        Meta {
            instance: "t".into(),
            started_ns: 5,
            started_unix_ns: 6,
            config: Some("[camera]\n".into()),
            services: vec![(1, "camera/frames".into())],
            max_bytes,
        }
    }

    fn tmp(name: &str) -> PathBuf {
        std::env::temp_dir().join(format!("servo-rec-{}-{name}", std::process::id()))
    }

    #[test]
    fn records_come_back_in_order_with_their_bytes() {
        let path = tmp("order");
        let mut w = Writer::create(&path, &meta(1 << 20)).expect("create");
        let header = FrameHeader {
            seq: 9,
            width: 3,
            height: 2,
            ..Default::default()
        };
        w.frame(100, &header, &[1, 2, 3, 4, 5, 6]).expect("io").expect("room");
        let set = CentreSet {
            seq: 9,
            count: 0,
            ..Default::default()
        };
        w.message(Kind::Centres, 101, &set).expect("io").expect("room");
        let state = ControlState {
            seq: 4,
            ..Default::default()
        };
        w.message(Kind::ControlState, 102, &state).expect("io").expect("room");
        w.finish().expect("flush");

        let mut r = Reader::open(&path).expect("open");
        assert_eq!(r.meta, meta(1 << 20));
        let f = r.next_record().expect("io").expect("frame");
        let (h, px) = f.frame().expect("a whole frame");
        assert_eq!((f.t_ns, h.seq, px), (100, 9, &[1u8, 2, 3, 4, 5, 6][..]));
        let c = r.next_record().expect("io").expect("centres");
        assert_eq!(c.message::<CentreSet>().map(|s| s.seq), Some(9));
        assert!(c.message::<ControlState>().is_none(), "another type's size");
        let s = r.next_record().expect("io").expect("state");
        assert_eq!(
            (s.kind, s.message::<ControlState>().map(|s| s.seq)),
            (Kind::ControlState, Some(4))
        );
        assert!(r.next_record().expect("io").is_none());
        assert!(!r.truncated);
        let _ = std::fs::remove_file(&path);
    }

    #[test]
    fn the_bound_stops_the_recording_and_a_cut_file_reads_to_its_last_whole_record() {
        let path = tmp("bound");
        // The header's length with a six-digit bound; the bound below has fewer digits, so
        // its header is at most 8 bytes shorter: two records fit, not a third.
        let start = Writer::create(&path, &meta(100_000)).expect("create").written();
        let mut w = Writer::create(&path, &meta(start + 2 * (RECORD_HEAD as u64 + 336))).expect("create");
        let set = CentreSet::default();
        assert_eq!(w.message(Kind::Centres, 1, &set).expect("io"), Ok(()));
        assert_eq!(w.message(Kind::Centres, 2, &set).expect("io"), Ok(()));
        assert_eq!(w.message(Kind::Centres, 3, &set).expect("io"), Err(Full));
        let n = w.finish().expect("flush");
        assert_eq!(std::fs::metadata(&path).expect("file").len(), n);

        // Cut inside the second record: the first is read, then the end.
        let bytes = std::fs::read(&path).expect("read");
        std::fs::write(&path, &bytes[..bytes.len() - 100]).expect("write");
        let mut r = Reader::open(&path).expect("open");
        assert!(r.next_record().expect("io").is_some());
        assert!(r.next_record().expect("io").is_none());
        assert!(r.truncated);
        let _ = std::fs::remove_file(&path);
    }

    #[test]
    fn another_file_or_schema_is_refused_by_name() {
        let path = tmp("bad");
        std::fs::write(&path, b"PNG\x89 not a recording at all").expect("write");
        assert!(matches!(Reader::open(&path), Err(Error::NotARecording(_))));
        let w = Writer::create(&path, &meta(1 << 20)).expect("create");
        w.finish().expect("flush");
        let mut bytes = std::fs::read(&path).expect("read");
        bytes[12] = 99; // schema
        std::fs::write(&path, &bytes).expect("write");
        let e = Reader::open(&path).expect_err("schema 99");
        assert!(e.to_string().contains("schema v99"), "{e}");
        let _ = std::fs::remove_file(&path);
    }
}
