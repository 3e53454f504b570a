//! The print journal: an append-only file of JSON lines, one per decision, flushed before
//! the decision takes effect. A fire is written when it is first scheduled, so after a
//! crash every cup with a fire that was not cancelled counts as (possibly) fired and is
//! never fired again (a restarted print-proc may take such a fire over while it is still
//! ahead, and correct or cancel it in time: `Scheduler::new`): at most once, even across
//! restarts.

use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum Entry {
    /// A fire is scheduled (or corrected: same id, later revision).
    Scheduled {
        fire_id: u64,
        row: i32,
        col: i32,
        t_fire_ns: u64,
        /// The cup's measured place against its nominal one that the fire was timed for,
        /// µm (stage axes): what a restarted print-proc taking the fire over aims at
        /// until it has seen the cup itself (absent in journals from before it).
        #[serde(default, skip_serializing_if = "Option::is_none")]
        offset_um: Option<[f64; 2]>,
    },
    /// Withdrawn before its time.
    Cancelled { fire_id: u64, row: i32, col: i32 },
    /// Its time passed without a cancel: the printhead fired.
    Fired {
        fire_id: u64,
        row: i32,
        col: i32,
        t_fire_ns: u64,
    },
    /// The cup will not be printed.
    Skipped { row: i32, col: i32, reason: String },
    /// Its fire (on record as fired) was due after the drive's watchdog tripped: the
    /// drive's fault output disables the printhead, so it never went off; the cup is open
    /// again.
    Dropped { fire_id: u64, row: i32, col: i32 },
}

/// What the journal says about a cup.
#[derive(Debug, Clone, PartialEq)]
pub enum CupRecord {
    /// A fire was scheduled and not cancelled, but its firing is not on record (a crash
    /// between the two): treated as fired, unless it is still ahead of a restarted
    /// print-proc, which then takes it over where it was left (its last time and
    /// revision).
    Uncertain {
        fire_id: u64,
        /// The time it was last sent for.
        t_fire_ns: u64,
        /// Its last revision (0 when first scheduled, one more each correction).
        revision: u32,
        /// The cup's measured place it was timed for (see [`Entry::Scheduled`]).
        offset_um: Option<[f64; 2]>,
    },
    Fired {
        fire_id: u64,
        t_fire_ns: u64,
    },
    Skipped {
        reason: String,
    },
}

/// Every cup's last state on record.
pub type Records = HashMap<(i32, i32), CupRecord>;

/// Every cup's last state after `entries`, in the order they were written.
pub fn records_of(entries: impl IntoIterator<Item = Entry>) -> Records {
    let mut out = HashMap::new();
    for e in entries {
        match e {
            Entry::Scheduled {
                fire_id,
                row,
                col,
                t_fire_ns,
                offset_um,
            } => {
                let revision = match out.get(&(row, col)) {
                    Some(CupRecord::Fired { .. }) => continue,
                    // A correction of the fire on record.
                    Some(CupRecord::Uncertain {
                        fire_id: id, revision, ..
                    }) if *id == fire_id => revision + 1,
                    _ => 0,
                };
                out.insert(
                    (row, col),
                    CupRecord::Uncertain {
                        fire_id,
                        t_fire_ns,
                        revision,
                        offset_um,
                    },
                );
            }
            Entry::Cancelled { row, col, .. } => {
                if matches!(out.get(&(row, col)), Some(CupRecord::Uncertain { .. })) {
                    out.remove(&(row, col));
                }
            }
            Entry::Fired {
                fire_id,
                row,
                col,
                t_fire_ns,
            } => {
                out.insert((row, col), CupRecord::Fired { fire_id, t_fire_ns });
            }
            Entry::Dropped { row, col, .. } => {
                if matches!(out.get(&(row, col)), Some(CupRecord::Fired { .. })) {
                    out.remove(&(row, col));
                }
            }
            Entry::Skipped { row, col, reason } => {
                if !matches!(
                    out.get(&(row, col)),
                    Some(CupRecord::Fired { .. } | CupRecord::Uncertain { .. })
                ) {
                    out.insert((row, col), CupRecord::Skipped { reason });
                }
            }
        }
    }
    out
}

#[derive(Debug)]
pub struct Journal {
    path: PathBuf,
    file: File,
}

impl Journal {
    /// Opens (creating) the journal at `path` and reads what it already holds.
    pub fn open(path: &Path) -> std::io::Result<(Self, Records)> {
        let records = if path.exists() {
            Self::read(path)?
        } else {
            HashMap::new()
        };
        let file = OpenOptions::new().create(true).append(true).open(path)?;
        Ok((
            Self {
                path: path.to_path_buf(),
                file,
            },
            records,
        ))
    }

    /// Every cup's last state in the file at `path`. A torn last line (a crash while
    /// writing) is ignored.
    pub fn read(path: &Path) -> std::io::Result<Records> {
        let mut entries = Vec::new();
        for line in BufReader::new(File::open(path)?).lines() {
            if let Ok(e) = serde_json::from_str::<Entry>(&line?) {
                entries.push(e);
            }
        }
        Ok(records_of(entries))
    }

    /// Appends `entry` and flushes it to the file before returning.
    pub fn append(&mut self, entry: &Entry) -> std::io::Result<()> {
        let mut line = serde_json::to_string(entry).map_err(std::io::Error::other)?;
        line.push('\n');
        self.file.write_all(line.as_bytes())?;
        self.file.flush()
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_scheduled_fire_survives_a_crash_as_fired_and_a_cancel_frees_the_cup() {
        let path = std::env::temp_dir().join(format!("journal-test-{}.jsonl", std::process::id()));
        let _ = std::fs::remove_file(&path);
        {
            let (mut j, before) = Journal::open(&path).expect("open");
            assert!(before.is_empty());
            let s = |id, row, col| Entry::Scheduled {
                fire_id: id,
                row,
                col,
                t_fire_ns: 5,
                offset_um: None,
            };
            j.append(&s(1, 0, 0)).expect("append");
            j.append(&Entry::Fired {
                fire_id: 1,
                row: 0,
                col: 0,
                t_fire_ns: 5,
            })
            .expect("append");
            j.append(&s(2, 0, 1)).expect("append");
            // Corrected twice.
            j.append(&Entry::Scheduled {
                fire_id: 2,
                row: 0,
                col: 1,
                t_fire_ns: 6,
                offset_um: Some([0.5, -0.25]),
            })
            .expect("append");
            j.append(&Entry::Scheduled {
                fire_id: 2,
                row: 0,
                col: 1,
                t_fire_ns: 7,
                offset_um: Some([0.75, -0.25]),
            })
            .expect("append");
            j.append(&s(3, 0, 2)).expect("append");
            j.append(&Entry::Cancelled {
                fire_id: 3,
                row: 0,
                col: 2,
            })
            .expect("append");
            j.append(&Entry::Skipped {
                row: 0,
                col: 3,
                reason: "defective".into(),
            })
            .expect("append");
        }
        // A torn line at the end, as a crash mid-write leaves it.
        OpenOptions::new()
            .append(true)
            .open(&path)
            .and_then(|mut f| f.write_all(b"{\"event\":\"sched"))
            .expect("tear");
        let (_, after) = Journal::open(&path).expect("reopen");
        assert_eq!(
            after.get(&(0, 0)),
            Some(&CupRecord::Fired {
                fire_id: 1,
                t_fire_ns: 5
            })
        );
        assert_eq!(
            after.get(&(0, 1)),
            Some(&CupRecord::Uncertain {
                fire_id: 2,
                t_fire_ns: 7,
                revision: 2,
                offset_um: Some([0.75, -0.25]),
            })
        );
        assert_eq!(after.get(&(0, 2)), None, "cancelled: free to print");
        assert!(matches!(after.get(&(0, 3)), Some(CupRecord::Skipped { .. })));
        let _ = std::fs::remove_file(&path);
    }

    #[test]
    fn a_fire_dropped_by_the_drive_frees_its_cup_and_a_second_fire_is_on_record() {
        let fired = |t| Entry::Fired {
            fire_id: 7,
            row: 1,
            col: 2,
            t_fire_ns: t,
        };
        let dropped = Entry::Dropped {
            fire_id: 7,
            row: 1,
            col: 2,
        };
        assert_eq!(records_of([fired(5), dropped.clone()]).get(&(1, 2)), None);
        assert_eq!(
            records_of([fired(5), dropped.clone(), fired(9)]).get(&(1, 2)),
            Some(&CupRecord::Fired {
                fire_id: 7,
                t_fire_ns: 9
            })
        );
        // A drop for a cup not on record as fired changes nothing.
        let skipped = Entry::Skipped {
            row: 1,
            col: 2,
            reason: "defective".into(),
        };
        assert!(matches!(
            records_of([skipped, dropped]).get(&(1, 2)),
            Some(CupRecord::Skipped { .. })
        ));
    }
}
