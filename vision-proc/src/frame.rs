//! A frame borrowed for measurement.

use crate::edges::Profile;

/// A frame borrowed for measurement.
pub(crate) struct FrameRef<'a> {
    pub(crate) px: &'a [u8],
    pub(crate) width: usize,
    pub(crate) height: usize,
}

impl FrameRef<'_> {
    pub(crate) fn column(&self, x: usize) -> Profile<'_> {
        Profile {
            px: self.px,
            base: x,
            step: self.width,
            len: self.height,
        }
    }
    pub(crate) fn row(&self, y: usize) -> Profile<'_> {
        Profile {
            px: self.px,
            base: y * self.width,
            step: 1,
            len: self.width,
        }
    }
}
