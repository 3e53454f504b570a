//! The print job: which cups, in which order, how fast (`[job]` of the configuration).

use serde::{Deserialize, Serialize};
use thiserror::Error;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum JobMode {
    /// Constant velocity along each row, the nozzle fired as each cup passes under it.
    #[serde(rename = "on-the-fly")]
    OnTheFly,
    /// Move to each cup, settle within tolerance, fire, move on.
    #[serde(rename = "point-to-point")]
    PointToPoint,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct JobConfig {
    pub mode: JobMode,
    /// Speed along a row on the fly, mm/s (point to point: the moves' speed limit).
    pub speed_mm_s: f64,
    /// Inclusive ranges of cup indices: `rows = [0, 9]`, `cols = [0, 19]`.
    pub rows: [i32; 2],
    pub cols: [i32; 2],
    /// Cups of the region not to print, `[[row, col], ...]`.
    pub skip: Vec<[i32; 2]>,
    /// The substrate's cups (rows, cols): the product's layout; motion stays over it.
    pub substrate_cups: [i32; 2],
    /// Acceleration limit of the planned moves, m/s².
    pub accel_m_s2: f64,
    /// Speed limit of the approach to the first pass (also the way back to a pass after a
    /// stop), mm/s: a stop there for lost centres is driven on the prediction, whose error
    /// grows with the speed the stop starts from.
    pub approach_mm_s: f64,
    /// Time the stage has on a row before its first cup after a turnaround, ms.
    pub settle_ms: f64,
    /// Point to point: time at each cup, ms (settle, then the fire one frame ahead).
    pub dwell_ms: f64,
}

impl Default for JobConfig {
    fn default() -> Self {
        Self {
            mode: JobMode::OnTheFly,
            speed_mm_s: 20.0,
            rows: [0, 9],
            cols: [0, 19],
            skip: Vec::new(),
            substrate_cups: [64, 32],
            accel_m_s2: 15.0,
            approach_mm_s: 40.0,
            settle_ms: 15.0,
            dwell_ms: 12.0,
        }
    }
}

#[derive(Debug, Error, PartialEq)]
#[error("job.{field}: {reason}")]
pub struct JobError {
    pub field: &'static str,
    pub reason: String,
}

fn check(ok: bool, field: &'static str, reason: impl Into<String>) -> Result<(), JobError> {
    if ok {
        Ok(())
    } else {
        Err(JobError {
            field,
            reason: reason.into(),
        })
    }
}

impl JobConfig {
    pub fn validate(&self) -> Result<(), JobError> {
        check(
            self.speed_mm_s.is_finite() && self.speed_mm_s > 0.0 && self.speed_mm_s <= 200.0,
            "speed_mm_s",
            format!("{} outside (0, 200]", self.speed_mm_s),
        )?;
        let [sr, sc] = self.substrate_cups;
        check(sr > 0 && sc > 0, "substrate_cups", "must be positive")?;
        check(
            self.rows[0] >= 0 && self.rows[0] <= self.rows[1] && self.rows[1] < sr,
            "rows",
            format!(
                "{:?} is not an inclusive range inside the substrate's {sr} rows",
                self.rows
            ),
        )?;
        check(
            self.cols[0] >= 0 && self.cols[0] <= self.cols[1] && self.cols[1] < sc,
            "cols",
            format!(
                "{:?} is not an inclusive range inside the substrate's {sc} cols",
                self.cols
            ),
        )?;
        check(
            self.approach_mm_s.is_finite() && self.approach_mm_s > 0.0 && self.approach_mm_s <= 500.0,
            "approach_mm_s",
            format!("{} outside (0, 500]", self.approach_mm_s),
        )?;
        check(
            self.accel_m_s2.is_finite() && self.accel_m_s2 > 0.0 && self.accel_m_s2 <= 50.0,
            "accel_m_s2",
            format!("{} outside (0, 50]", self.accel_m_s2),
        )?;
        check(
            self.settle_ms.is_finite() && (0.0..=1000.0).contains(&self.settle_ms),
            "settle_ms",
            "outside [0, 1000]",
        )?;
        check(
            self.dwell_ms.is_finite() && (2.0..=1000.0).contains(&self.dwell_ms),
            "dwell_ms",
            "outside [2, 1000]",
        )?;
        Ok(())
    }

    /// The job's rows in print order, each with its cups in print order (boustrophedon:
    /// even passes left to right, odd ones right to left); skipped cups left out, rows
    /// left with no cup dropped.
    pub fn passes(&self) -> Vec<(i32, Vec<i32>)> {
        let mut out = Vec::new();
        for row in self.rows[0]..=self.rows[1] {
            let mut cols: Vec<i32> = (self.cols[0]..=self.cols[1])
                .filter(|c| !self.skip.contains(&[row, *c]))
                .collect();
            if cols.is_empty() {
                continue;
            }
            if out.len() % 2 == 1 {
                cols.reverse();
            }
            out.push((row, cols));
        }
        out
    }

    /// Every cup to print, in order.
    pub fn cups(&self) -> Vec<(i32, i32)> {
        self.passes()
            .into_iter()
            .flat_map(|(r, cols)| cols.into_iter().map(move |c| (r, c)))
            .collect()
    }

    /// Cups of the region the job leaves out on purpose.
    pub fn skipped(&self) -> Vec<(i32, i32)> {
        self.skip
            .iter()
            .filter(|[r, c]| (self.rows[0]..=self.rows[1]).contains(r) && (self.cols[0]..=self.cols[1]).contains(c))
            .map(|[r, c]| (*r, *c))
            .collect()
    }
}

/// `[job]` of the configuration, typed and checked.
pub fn config_of(table: &toml::Table) -> Result<JobConfig, String> {
    let j = JobConfig::deserialize(toml::Value::Table(table.clone())).map_err(|e| format!("job: {e}"))?;
    j.validate().map_err(|e| e.to_string())?;
    Ok(j)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_job_is_two_hundred_cups_in_boustrophedon_order() {
        let j = JobConfig::default();
        j.validate().expect("valid");
        let cups = j.cups();
        assert_eq!(cups.len(), 200);
        assert_eq!(cups[0], (0, 0));
        assert_eq!(cups[19], (0, 19));
        assert_eq!(cups[20], (1, 19));
        let mut sorted = cups.clone();
        sorted.sort();
        sorted.dedup();
        assert_eq!(sorted.len(), 200);
        let k = JobConfig {
            skip: vec![[0, 3], [5, 5]],
            ..JobConfig::default()
        };
        assert_eq!(k.cups().len(), 198);
        assert!(JobConfig {
            cols: [0, 40],
            ..JobConfig::default()
        }
        .validate()
        .is_err());
    }
}
