//! Rendering map layers to PNG images for people to look at.
//!
//! Images are drawn north-up: the map's +y axis points up in the image, so row 0 of the grid is
//! the bottom image row. Unknown (NaN) cells are drawn in a neutral grey.

use std::io::BufWriter;
use std::path::Path;

/// Errors from writing images.
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    /// Creating or writing the file failed.
    #[error("cannot write image {path}: {source}")]
    Io {
        /// Destination.
        path: String,
        /// Cause.
        source: std::io::Error,
    },
    /// The PNG encoder failed.
    #[error("cannot encode image {path}: {source}")]
    Encode {
        /// Destination.
        path: String,
        /// Cause.
        source: png::EncodingError,
    },
    /// The layer does not hold `rows * cols` values.
    #[error("layer has {got} values, a {rows}x{cols} image needs {}", rows * cols)]
    Size {
        /// Rows.
        rows: usize,
        /// Columns.
        cols: usize,
        /// Values supplied.
        got: usize,
    },
}

/// Colour scale used to draw a layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Colormap {
    /// Perceptually ordered dark-blue → green → yellow, for elevation and other magnitudes.
    Terrain,
    /// Green (0, safe) → yellow → red (1, untraversable), for traversability risk.
    Risk,
    /// Black → white.
    Gray,
}

const UNKNOWN_RGB: [u8; 3] = [96, 96, 96];

fn lerp(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

fn piecewise(stops: &[[f32; 3]], t: f32) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0) * (stops.len() - 1) as f32;
    let i = (t.floor() as usize).min(stops.len() - 2);
    let c = lerp(stops[i], stops[i + 1], t - i as f32);
    [c[0] as u8, c[1] as u8, c[2] as u8]
}

impl Colormap {
    /// Colour of a value already normalised to [0, 1].
    pub fn rgb(self, t: f32) -> [u8; 3] {
        match self {
            Colormap::Terrain => piecewise(
                &[
                    [40.0, 30.0, 110.0],
                    [30.0, 110.0, 160.0],
                    [40.0, 170.0, 110.0],
                    [180.0, 210.0, 60.0],
                    [250.0, 240.0, 150.0],
                ],
                t,
            ),
            Colormap::Risk => piecewise(
                &[
                    [30.0, 150.0, 60.0],
                    [240.0, 220.0, 50.0],
                    [220.0, 40.0, 30.0],
                ],
                t,
            ),
            Colormap::Gray => {
                let v = (t.clamp(0.0, 1.0) * 255.0) as u8;
                [v, v, v]
            }
        }
    }
}

/// The finite minimum and maximum of a layer, or `None` when it has no known value.
pub fn value_range(data: &[f32]) -> Option<(f32, f32)> {
    let mut it = data.iter().copied().filter(|v| v.is_finite());
    let first = it.next()?;
    Some(it.fold((first, first), |(lo, hi), v| (lo.min(v), hi.max(v))))
}

/// Writes a `rows x cols` layer as an RGB PNG, north-up, values mapped linearly from `range`
/// (default: the layer's own finite range) through `colormap`.
pub fn write_layer_png(
    path: &Path,
    data: &[f32],
    rows: usize,
    cols: usize,
    range: Option<(f32, f32)>,
    colormap: Colormap,
) -> Result<(), ImageError> {
    if data.len() != rows * cols || rows == 0 || cols == 0 {
        return Err(ImageError::Size {
            rows,
            cols,
            got: data.len(),
        });
    }
    let (lo, hi) = range.or_else(|| value_range(data)).unwrap_or((0.0, 1.0));
    let span = if hi > lo { hi - lo } else { 1.0 };
    let mut rgb = Vec::with_capacity(rows * cols * 3);
    for r in (0..rows).rev() {
        for &v in &data[r * cols..(r + 1) * cols] {
            let px = if v.is_finite() {
                colormap.rgb((v - lo) / span)
            } else {
                UNKNOWN_RGB
            };
            rgb.extend_from_slice(&px);
        }
    }
    let name = path.display().to_string();
    let file = std::fs::File::create(path).map_err(|source| ImageError::Io {
        path: name.clone(),
        source,
    })?;
    let mut enc = png::Encoder::new(BufWriter::new(file), cols as u32, rows as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let encode_err = |source| ImageError::Encode {
        path: name.clone(),
        source,
    };
    let mut writer = enc.write_header().map_err(encode_err)?;
    writer.write_image_data(&rgb).map_err(encode_err)?;
    writer.finish().map_err(encode_err)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_a_decodable_north_up_png() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("layer.png");
        // Row 0 (bottom) is low, row 1 (top) high, one unknown cell.
        let data = [0.0, 0.0, 1.0, f32::NAN];
        write_layer_png(&path, &data, 2, 2, Some((0.0, 1.0)), Colormap::Gray).unwrap();
        let decoder =
            png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&path).unwrap()));
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (2, 2));
        // First image row is the map's top row: [1.0 → white, NaN → grey].
        assert_eq!(&buf[..6], &[255, 255, 255, 96, 96, 96]);
        assert_eq!(&buf[6..12], &[0, 0, 0, 0, 0, 0]);
    }

    #[test]
    fn size_mismatch_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let err = write_layer_png(
            &dir.path().join("x.png"),
            &[0.0; 3],
            2,
            2,
            None,
            Colormap::Risk,
        )
        .unwrap_err();
        assert!(err.to_string().contains("needs 4"));
        assert_eq!(value_range(&[f32::NAN, 2.0, -1.0]), Some((-1.0, 2.0)));
        assert_eq!(value_range(&[f32::NAN]), None);
    }
}
