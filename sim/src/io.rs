//! Writing frames as 8-bit greyscale PNG with a JSON ground-truth file beside them.

use crate::render::FrameTruth;
use std::path::Path;

#[derive(Debug, thiserror::Error)]
pub enum FrameWriteError {
    #[error("cannot write {path}: {source}")]
    Png { path: String, source: image::ImageError },
    #[error("cannot write {path}: {source}")]
    Json { path: String, source: std::io::Error },
}

/// Writes `pixels` to `png` and `truth` to `png` with the extension `.json`.
pub fn write_frame(
    png: &Path,
    width: usize,
    height: usize,
    pixels: &[u8],
    truth: &FrameTruth,
) -> Result<(), FrameWriteError> {
    image::save_buffer(png, pixels, width as u32, height as u32, image::ExtendedColorType::L8).map_err(|source| {
        FrameWriteError::Png {
            path: png.display().to_string(),
            source,
        }
    })?;
    let json = png.with_extension("json");
    let text = serde_json::to_string_pretty(truth).map_err(|e| FrameWriteError::Json {
        path: json.display().to_string(),
        source: e.into(),
    })?;
    std::fs::write(&json, text).map_err(|source| FrameWriteError::Json {
        path: json.display().to_string(),
        source,
    })
}
