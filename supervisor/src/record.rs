//! `servo record`: the frames and every message of a running instance into one recording
//! (`servo_runtime::recording`, documented in docs/recording.md), through read-only
//! subscribers (`tap`): safe overflow, so it never holds a publisher up; it runs at nice
//! 10, but its own work (woken by every frame and set, copying and writing 7 MB a second)
//! shares the cores of a small machine.

use crate::rundir;
use crate::tap::{Msg, Scope, Tap};
use anyhow::{bail, Context, Result};
use servo_runtime::now_ns;
use servo_runtime::recording::{Full, Kind, Meta, Writer};
use shm_schema::{process_kind, Plain};
use std::path::PathBuf;
use std::time::Duration;

#[derive(Debug, Clone)]
pub struct RecordOptions {
    pub instance: String,
    pub out: PathBuf,
    /// Stop after this long (None: until Ctrl-C, the size bound or the instance's end), s.
    pub duration_s: Option<f64>,
    /// The file's size bound, bytes.
    pub max_bytes: u64,
}

/// What a recording took.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct RecordReport {
    pub path: String,
    pub seconds: f64,
    pub bytes: u64,
    /// Records per kind (by service).
    pub records: Vec<(String, u64)>,
    pub frames: u64,
    /// Frame numbers missing between consecutive recorded ROI frames: frames the camera
    /// did not take (its lost frames, a restart) or the recorder missed. (Full frames come
    /// every few numbers: the numbers count ROI periods.)
    pub frame_gaps: u64,
    /// Of the frames camera-proc published between its first and last heartbeat the
    /// recorder saw (its counter), those not recorded: the recorder's own misses (its
    /// buffer of 4 frames overflowed while it was held off). None unless one camera-proc
    /// ran throughout.
    pub missed_by_recorder: Option<i64>,
    /// Why it ended: "duration", "signal", "size bound", "instance stopped".
    pub ended: String,
}

pub fn record(o: &RecordOptions) -> Result<RecordReport> {
    if !rundir::is_running(&o.instance) {
        bail!(
            "instance {} is not running (start it with `servo run --instance {}`)",
            o.instance,
            o.instance
        );
    }
    let config = std::fs::read_to_string(rundir::config_path(&rundir::run_dir(&o.instance))).ok();
    // Below the machine's processes where it shares their cores (not idle priority: it
    // must keep up with every frame).
    // SAFETY: setpriority(2) on this process; no memory is touched.
    unsafe {
        libc::setpriority(libc::PRIO_PROCESS, 0, 10);
    }
    let mut tap = Tap::open(&o.instance, "recorder", Scope::Everything)?;
    let started_ns = now_ns();
    let meta = Meta {
        instance: o.instance.clone(),
        started_ns,
        started_unix_ns: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64),
        config,
        services: Kind::ALL.iter().map(|k| (*k as u16, k.service().to_string())).collect(),
        max_bytes: o.max_bytes,
    };
    let mut w = Writer::create(&o.out, &meta).with_context(|| "creating the recording")?;
    let end_ns = o.duration_s.map(|s| started_ns + (s.max(0.0) * 1e9) as u64);
    let mut ended = String::new();
    let mut error = None;
    let (mut last_roi, mut frame_gaps, mut frames) = (None::<u64>, 0u64, 0u64);
    // When each recorded frame was published, and camera-proc's published-frame counter
    // at the first and last of its heartbeats: (pid, sent, items).
    let mut published_ns: Vec<u64> = Vec::new();
    let (mut camera_first, mut camera_last) = (None::<(u32, u64, u64)>, None::<(u32, u64, u64)>);
    let mut next_check_ns = 0;
    while ended.is_empty() {
        if !tap.wait(Duration::from_millis(2))? {
            ended = "signal".into();
        }
        let mut full = false;
        tap.poll(|t, m| {
            if full || error.is_some() {
                return;
            }
            let r = match m {
                Msg::Frame(h, px) => {
                    if h.mode == shm_schema::FrameMode::Roi as u32 {
                        if let Some(l) = last_roi.filter(|&l| h.seq > l) {
                            frame_gaps += h.seq - l - 1;
                        }
                        last_roi = Some(h.seq);
                    }
                    frames += 1;
                    published_ns.push(h.t_published_ns);
                    w.frame(t, h, px)
                }
                other => {
                    if let Msg::Health(x) = other {
                        if x.process == process_kind::CAMERA {
                            let c = (x.pid, x.t_ns, x.items);
                            camera_first.get_or_insert(c);
                            camera_last = Some(c);
                        }
                    }
                    w.append(other.kind(), t, &[plain_bytes(&other)])
                }
            };
            match r {
                Ok(Ok(())) => {}
                Ok(Err(Full)) => full = true,
                Err(e) => error = Some(e),
            }
        })?;
        if let Some(e) = error.take() {
            return Err(e.into());
        }
        let now = now_ns();
        if full {
            ended = "size bound".into();
        } else if end_ns.is_some_and(|e| now >= e) {
            ended = "duration".into();
        } else if now >= next_check_ns {
            next_check_ns = now + 200_000_000;
            if !rundir::is_running(&o.instance) {
                ended = "instance stopped".into();
            }
        }
    }
    let seconds = (now_ns() - started_ns) as f64 / 1e9;
    let counts = w.counts;
    let bytes = w.finish()?;
    let records = Kind::ALL
        .iter()
        .filter(|k| counts[**k as usize] > 0)
        .map(|k| (k.service().to_string(), counts[*k as usize]))
        .collect();
    // Only when one camera-proc ran throughout (a restart starts its counter over): the
    // frames it published between the two heartbeats against those recorded of them.
    let missed_by_recorder = match (camera_first, camera_last) {
        (Some((p0, t0, a)), Some((p1, t1, b))) if p0 == p1 && t1 > t0 => {
            let recorded = published_ns.iter().filter(|&&t| t > t0 && t <= t1).count() as i64;
            Some(b as i64 - a as i64 - recorded)
        }
        _ => None,
    };
    Ok(RecordReport {
        path: o.out.display().to_string(),
        seconds,
        bytes,
        records,
        frames,
        frame_gaps,
        missed_by_recorder,
        ended,
    })
}

/// The bytes of a message that is not a frame.
fn plain_bytes<'a>(m: &'a Msg<'a>) -> &'a [u8] {
    match m {
        Msg::Frame(h, _) => h.as_bytes(),
        Msg::Centres(x) => x.as_bytes(),
        Msg::ControlState(x) => x.as_bytes(),
        Msg::Health(x) => x.as_bytes(),
        Msg::FrameTruth(x) => x.as_bytes(),
        Msg::StageTruth(x) => x.as_bytes(),
        Msg::Motor(x) => x.as_bytes(),
        Msg::Fire(x) => x.as_bytes(),
        Msg::Landed(x) => x.as_bytes(),
        Msg::CameraCommand(x) => x.as_bytes(),
        Msg::VisionActive(x) => x.as_bytes(),
        Msg::VisionCommand(x) => x.as_bytes(),
        Msg::Requeue(x) => x.as_bytes(),
    }
}

impl RecordReport {
    /// The lines `servo record` prints.
    pub fn text(&self) -> String {
        let mut s = format!(
            "recorded {} in {:.1} s: {:.1} MB, {} frames (ended: {})\n",
            self.path,
            self.seconds,
            self.bytes as f64 / 1e6,
            self.frames,
            self.ended
        );
        for (svc, n) in &self.records {
            s.push_str(&format!("  {svc:<18} {n}\n"));
        }
        s.push_str(&format!(
            "  frame numbers missing between recorded ROI frames: {}",
            self.frame_gaps
        ));
        match self.missed_by_recorder {
            Some(m) => s.push_str(&format!(
                "; of the frames camera-proc published between its first and last heartbeat, missed by the recorder: {m}\n"
            )),
            None => s.push('\n'),
        }
        s
    }
}
