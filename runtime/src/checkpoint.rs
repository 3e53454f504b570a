//! A process's last state in a memory-mapped file, for the process that takes over after
//! it dies: iceoryx2 cannot hand it over (a dead publisher's history goes with it).
//!
//! The file holds two slots, written in turn; each is `[seq: u64][check: u64][value]`,
//! the check a hash of the value's bytes and the seq. A write is a copy into the page
//! cache (no system call): a process killed in the middle of one leaves that slot with a
//! wrong check, and the reader takes the other. The value must be plain data (`#[repr(C)]`,
//! `Copy`, no pointers), like the `shm_schema` messages.

use anyhow::{anyhow, Context, Result};
use std::fs::OpenOptions;
use std::marker::PhantomData;
use std::os::fd::AsRawFd;
use std::path::Path;
use std::sync::atomic::{fence, Ordering};

const HEADER: usize = 16;

/// Plain data: `#[repr(C)]`, no padding, no pointers, and every bit pattern a valid value
/// (what a checkpoint may hold: its bytes are read back from a file).
///
/// # Safety
/// The implementer guarantees the above for the type.
pub unsafe trait Plain: Copy {}

// SAFETY: `ControlState` is `#[repr(C)]` of integers and floats, 160 bytes with no padding
// (asserted in shm-schema), and any bits are a valid value.
unsafe impl Plain for shm_schema::ControlState {}

/// The checkpoint file, mapped.
#[derive(Debug)]
pub struct Checkpoint<T: Plain> {
    base: *mut u8,
    len: usize,
    seq: u64,
    _t: PhantomData<T>,
}

// SAFETY: the mapping is owned by the value and only touched through `&mut self` (writes)
// or `&self` reads of plain bytes.
unsafe impl<T: Plain> Send for Checkpoint<T> {}

fn slot_len<T>() -> usize {
    (HEADER + size_of::<T>()).next_multiple_of(8)
}

fn check(seq: u64, bytes: &[u8]) -> u64 {
    // FNV-1a over the seq and the value.
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in seq.to_le_bytes().iter().chain(bytes) {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

impl<T: Plain> Checkpoint<T> {
    /// Opens (creating it if absent) the checkpoint at `path`.
    pub fn open(path: &Path) -> Result<Self> {
        let len = 2 * slot_len::<T>();
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(path)
            .with_context(|| format!("opening the checkpoint {}", path.display()))?;
        file.set_len(len as u64)
            .with_context(|| format!("sizing the checkpoint {}", path.display()))?;
        // SAFETY: a shared read-write mapping of a file we opened read-write and sized to
        // `len`; the mapping outlives the descriptor (closed when `file` drops).
        let p = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                len,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED,
                file.as_raw_fd(),
                0,
            )
        };
        if p == libc::MAP_FAILED {
            return Err(anyhow!(
                "mapping the checkpoint {}: {}",
                path.display(),
                std::io::Error::last_os_error()
            ));
        }
        let mut c = Self {
            base: p.cast::<u8>(),
            len,
            seq: 0,
            _t: PhantomData,
        };
        c.seq = c.read_slots().map_or(0, |(s, _)| s);
        Ok(c)
    }

    fn slot(&self, i: usize) -> *mut u8 {
        // SAFETY: i < 2, within the mapping.
        unsafe { self.base.add(i * slot_len::<T>()) }
    }

    /// The newest intact value and its seq.
    fn read_slots(&self) -> Option<(u64, T)> {
        let mut best: Option<(u64, T)> = None;
        for i in 0..2 {
            let s = self.slot(i);
            // SAFETY: the slot lies within the mapping; unaligned-safe reads of plain
            // bytes; a value is only returned when its check matches, i.e. its bytes are
            // the ones a `write` of a `T` left.
            let (seq, chk, value) = unsafe {
                let seq = std::ptr::read_unaligned(s.cast::<u64>());
                let chk = std::ptr::read_unaligned(s.add(8).cast::<u64>());
                let bytes = std::slice::from_raw_parts(s.add(HEADER), size_of::<T>());
                if seq == 0 || check(seq, bytes) != chk {
                    continue;
                }
                (seq, chk, std::ptr::read_unaligned(s.add(HEADER).cast::<T>()))
            };
            let _ = chk;
            if best.as_ref().is_none_or(|(b, _)| seq > *b) {
                best = Some((seq, value));
            }
        }
        best
    }

    /// The last value written (by this process or one before it), if any.
    pub fn last(&self) -> Option<T> {
        self.read_slots().map(|(_, v)| v)
    }

    /// Records `value` (the older slot is overwritten).
    pub fn write(&mut self, value: &T) {
        self.seq += 1;
        let s = self.slot((self.seq & 1) as usize);
        // SAFETY: `T` is plain data of `size_of::<T>()` bytes; the slot has room for it.
        unsafe {
            let bytes = std::slice::from_raw_parts((value as *const T).cast::<u8>(), size_of::<T>());
            // Invalidate first: a kill in the middle leaves a slot that fails its check.
            // The slots are 8-byte aligned (the mapping is page aligned, slots a multiple
            // of 8 long): the header words are written as volatile u64s, in this order.
            std::ptr::write_volatile(s.cast::<u64>(), 0);
            fence(Ordering::Release);
            std::ptr::copy_nonoverlapping(bytes.as_ptr(), s.add(HEADER), bytes.len());
            std::ptr::write_volatile(s.add(8).cast::<u64>(), check(self.seq, bytes));
            fence(Ordering::Release);
            std::ptr::write_volatile(s.cast::<u64>(), self.seq);
        }
    }
}

impl<T: Plain> Drop for Checkpoint<T> {
    fn drop(&mut self) {
        // SAFETY: the mapping made in `open`, unmapped once.
        unsafe {
            libc::munmap(self.base.cast(), self.len);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Clone, Copy, PartialEq)]
    #[repr(C)]
    struct S {
        a: u64,
        b: [f64; 3],
    }

    // SAFETY: repr(C), four 8-byte fields, no padding, any bits valid.
    unsafe impl Plain for S {}

    #[test]
    fn the_last_write_survives_the_writer_and_a_torn_slot_is_passed_over() {
        let dir = std::env::temp_dir().join(format!("ckpt-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("test dir");
        let path = dir.join("x.ckpt");
        let _ = std::fs::remove_file(&path);
        {
            let c = Checkpoint::<S>::open(&path).expect("checkpoint");
            assert_eq!(c.last(), None);
        }
        {
            let mut c = Checkpoint::<S>::open(&path).expect("checkpoint");
            for k in 1..=5 {
                c.write(&S { a: k, b: [k as f64; 3] });
            }
        }
        let c = Checkpoint::<S>::open(&path).expect("checkpoint");
        assert_eq!(c.last().map(|s| s.a), Some(5));
        // Tear the newest slot (seq 5: slot 1): the one before is taken.
        drop(c);
        let mut bytes = std::fs::read(&path).expect("read");
        let off = slot_len::<S>() + HEADER + 3;
        bytes[off] ^= 0xff;
        std::fs::write(&path, &bytes).expect("write");
        let mut c = Checkpoint::<S>::open(&path).expect("checkpoint");
        assert_eq!(c.last().map(|s| s.a), Some(4));
        // Writing on goes past both.
        c.write(&S { a: 9, b: [0.0; 3] });
        assert_eq!(c.last().map(|s| s.a), Some(9));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
