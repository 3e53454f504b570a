//! The `replay` source: a recording's frames (`servo_runtime::recording`) published again
//! on the recorded schedule, so vision runs on the frames a run saw.
//!
//! Frame k goes out at `start + (e_k − e_0) / speed + d_k`, where e is the recorded
//! mid-exposure time and d_k the recorded exposure → publish delay (the camera's readout,
//! not scaled: the frame is as old as it was when vision got it); its header's
//! `t_exposure_ns` is `start + (e_k − e_0) / speed`, so every hop downstream is measured on
//! the replay's clock. The frame keeps its recorded sequence number, and the recorded truth
//! of each frame (`sim/frame-truth`) goes out with it under the same mapping, so servo
//! scores the vision of the replay against the truth of the run.

use servo_runtime::recording::{self, Kind, Reader};
use shm_schema::{FrameHeader, ViewTruth};
use std::collections::HashMap;
use std::path::Path;

/// One frame to publish.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayFrame {
    pub header: FrameHeader,
    pub pixels: Vec<u8>,
    pub truth: Option<ViewTruth>,
    /// When to publish it, ns from the replay's start.
    pub due_ns: u64,
}

/// A recording's frames, read in order, with their truth.
#[derive(Debug)]
pub struct Replay {
    reader: Reader,
    truth: HashMap<u64, ViewTruth>,
    speed: f64,
    first_exposure_ns: Option<u64>,
    /// Records that were not whole frames (skipped).
    pub bad_frames: u64,
}

impl Replay {
    /// Opens `path`; reads the frames' truth first (a pass over the file).
    pub fn open(path: &Path, speed: f64) -> Result<Self, recording::Error> {
        Self::open_with(path, speed, || {})
    }

    /// [`Replay::open`], calling `progress` every 4096 records of the first pass (the
    /// process's heartbeat goes on while a large file is read).
    pub fn open_with(path: &Path, speed: f64, mut progress: impl FnMut()) -> Result<Self, recording::Error> {
        let mut truth = HashMap::new();
        for (i, r) in Reader::open(path)?.enumerate() {
            if i % 4096 == 0 {
                progress();
            }
            let r = r?;
            if r.kind == Kind::FrameTruth {
                if let Some(t) = r.message::<ViewTruth>() {
                    truth.insert(t.seq, t);
                }
            }
        }
        Ok(Self {
            reader: Reader::open(path)?,
            truth,
            speed: if speed.is_finite() && speed > 0.0 { speed } else { 1.0 },
            first_exposure_ns: None,
            bad_frames: 0,
        })
    }

    /// The recorded instance's configuration, if the recording has it.
    pub fn config(&self) -> Option<&str> {
        self.reader.meta.config.as_deref()
    }

    /// Frames with their truth in the recording.
    pub fn frames_with_truth(&self) -> usize {
        self.truth.len()
    }

    /// The next frame, `None` at the recording's end.
    pub fn next_frame(&mut self) -> Result<Option<ReplayFrame>, recording::Error> {
        while let Some(r) = self.reader.next_record()? {
            if r.kind != Kind::Frame {
                continue;
            }
            let Some((header, pixels)) = r.frame() else {
                self.bad_frames += 1;
                continue;
            };
            let e0 = *self.first_exposure_ns.get_or_insert(header.t_exposure_ns);
            let exposure = (header.t_exposure_ns.saturating_sub(e0) as f64 / self.speed) as u64;
            let readout = header.t_published_ns.saturating_sub(header.t_exposure_ns);
            let mut h = header;
            h.t_exposure_ns = exposure;
            h.t_published_ns = exposure + readout;
            let truth = self.truth.get(&header.seq).map(|t| ViewTruth {
                t_exposure_ns: exposure,
                ..*t
            });
            return Ok(Some(ReplayFrame {
                header: h,
                pixels: pixels.to_vec(),
                truth,
                due_ns: exposure + readout,
            }));
        }
        Ok(None)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use servo_runtime::recording::{Meta, Writer};

    #[test]
    fn frames_come_on_the_recorded_schedule_scaled_with_their_truth() {
        let path = std::env::temp_dir().join(format!("servo-replay-{}", std::process::id()));
        let meta = Meta {
            instance: "t".into(),
            started_ns: 0,
            started_unix_ns: 0,
            config: None,
            services: vec![],
            max_bytes: 1 << 20,
        };
        let mut w = Writer::create(&path, &meta).expect("create");
        for (k, seq) in [100u64, 101, 103].into_iter().enumerate() {
            let e = 5_000_000 + 1_000_000 * (seq - 100);
            let h = FrameHeader {
                seq,
                t_exposure_ns: e,
                t_published_ns: e + 300_000,
                width: 2,
                height: 1,
                ..Default::default()
            };
            w.frame(e + 400_000, &h, &[k as u8, 7]).expect("io").expect("room");
            if seq != 101 {
                let t = ViewTruth {
                    seq,
                    t_exposure_ns: e,
                    count: 1,
                    ..Default::default()
                };
                w.message(Kind::FrameTruth, e + 500_000, &t).expect("io").expect("room");
            }
        }
        w.finish().expect("flush");
        let mut r = Replay::open(&path, 2.0).expect("open");
        assert_eq!(r.frames_with_truth(), 2);
        let mut got = Vec::new();
        while let Some(f) = r.next_frame().expect("io") {
            got.push(f);
        }
        let due: Vec<u64> = got.iter().map(|f| f.due_ns).collect();
        // Exposures 0, 1, 3 ms apart at half the time; the 300 µs readout unscaled.
        assert_eq!(due, vec![300_000, 800_000, 1_800_000]);
        assert_eq!(got[2].header.seq, 103);
        assert_eq!(got[2].header.t_exposure_ns, 1_500_000);
        assert_eq!(got[2].pixels, vec![2, 7]);
        assert_eq!(got[2].truth.map(|t| (t.seq, t.t_exposure_ns)), Some((103, 1_500_000)));
        assert!(got[1].truth.is_none());
        let _ = std::fs::remove_file(&path);
    }
}
