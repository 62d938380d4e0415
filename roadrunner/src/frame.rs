//! One frame of network input as the vehicle (or a dataset sample) provides it: the cameras'
//! images with calibration, the merged LiDAR scan and the prior elevation.

/// An 8-bit RGB image, row-major, interleaved.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// `width · height · 3` bytes.
    pub data: Vec<u8>,
}

/// One camera of a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraInput {
    /// The camera's frame id (`camera_front`, …), matched against the model's camera list.
    pub name: String,
    /// The image; `None` when the camera delivered none (the model runs on the rest).
    pub image: Option<RgbImage>,
    /// Intrinsics K (row-major) for the image as given.
    pub intrinsics: [[f64; 3]; 3],
    /// The camera optical frame (+x right, +y down, +z forward) in the gravity-aligned base
    /// frame at the image's time, row-major 4x4.
    pub camera_to_base: [[f64; 4]; 4],
}

/// One frame: what the network sees at one camera time.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Camera time, ns since the Unix epoch.
    pub stamp_ns: u64,
    /// The cameras, in any order (matched by name).
    pub cameras: Vec<CameraInput>,
    /// The merged, motion-compensated LiDAR points in the base frame: x, y, z (m), intensity.
    pub points: Vec<[f32; 4]>,
    /// The prior elevation, normalised (`clip(scale · e, −1, 1)`, 0 where unknown), on the
    /// model's grid (row-major, rows along +y), or `None` for no prior (all 0).
    pub prior_elevation: Option<Vec<f32>>,
}

/// ImageNet channel means (RGB, 0–1 scale), the normalisation the pretrained trunk expects.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations (RGB, 0–1 scale).
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Why an image could not be turned into network input.
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    /// The buffer does not hold `width · height · 3` bytes.
    #[error("image: {width} x {height} RGB needs {expected} bytes, got {got}")]
    Size {
        /// Width, pixels.
        width: u32,
        /// Height, pixels.
        height: u32,
        /// Bytes expected.
        expected: usize,
        /// Bytes given.
        got: usize,
    },
    /// libtorch reported an error.
    #[error("image: libtorch: {0}")]
    Torch(#[from] tch::TchError),
}

/// The image as a normalised float tensor 3 x H x W (CPU): (x / 255 − mean) / std per channel.
pub fn image_tensor(image: &RgbImage) -> Result<tch::Tensor, ImageError> {
    let (w, h) = (image.width as usize, image.height as usize);
    let expected = w * h * 3;
    if image.data.len() != expected {
        return Err(ImageError::Size {
            width: image.width,
            height: image.height,
            expected,
            got: image.data.len(),
        });
    }
    let hwc = tch::Tensor::f_from_slice(&image.data)?.f_view([h as i64, w as i64, 3])?;
    let chw = hwc.f_permute([2, 0, 1])?.f_to_kind(tch::Kind::Float)? / 255.0;
    let mean = tch::Tensor::f_from_slice(&IMAGENET_MEAN)?.f_view([3, 1, 1])?;
    let std = tch::Tensor::f_from_slice(&IMAGENET_STD)?.f_view([3, 1, 1])?;
    Ok(((chw - mean) / std).f_contiguous()?)
}

/// Why a camera's JPEG gave no network image.
#[derive(Debug, thiserror::Error)]
pub enum JpegError {
    /// The decoder failed (damaged or truncated data).
    #[error("the JPEG does not decode ({0})")]
    Decode(#[from] jpeg_decoder::Error),
    /// It decodes, but not to an image the network takes.
    #[error("{0}")]
    Unsupported(String),
}

impl RgbImage {
    /// Decodes a JPEG into interleaved RGB8 (grayscale spread to three channels). With
    /// `expected`, the header's size is checked before decoding, so a damaged header cannot make
    /// the decoder allocate a huge image.
    pub fn from_jpeg(bytes: &[u8], expected: Option<[u32; 2]>) -> Result<Self, JpegError> {
        let mut decoder = jpeg_decoder::Decoder::new(bytes);
        decoder.read_info()?;
        let info = decoder
            .info()
            .ok_or_else(|| JpegError::Unsupported("the JPEG has no frame header".into()))?;
        let (w, h) = (u32::from(info.width), u32::from(info.height));
        if let Some([ew, eh]) = expected
            && [w, h] != [ew, eh]
        {
            return Err(JpegError::Unsupported(format!(
                "the JPEG is {w} x {h} but {ew} x {eh} is expected"
            )));
        }
        let pixels = decoder.decode()?;
        let n = w as usize * h as usize;
        let data = match info.pixel_format {
            jpeg_decoder::PixelFormat::RGB24 => pixels,
            // A grayscale camera still feeds the RGB trunk: the same value in every channel.
            jpeg_decoder::PixelFormat::L8 => pixels.iter().flat_map(|&v| [v, v, v]).collect(),
            jpeg_decoder::PixelFormat::L16 => {
                return Err(JpegError::Unsupported(
                    "the JPEG has more than 8 bits per sample (lossless grayscale); record the cameras as 8-bit JPEGs".into(),
                ));
            }
            jpeg_decoder::PixelFormat::CMYK32 => {
                return Err(JpegError::Unsupported(
                    "the JPEG is CMYK, which has no single RGB reading; record the cameras as RGB (or grayscale) JPEGs".into(),
                ));
            }
        };
        if data.len() != n * 3 {
            return Err(JpegError::Unsupported(format!(
                "the JPEG decoded to {} bytes, {w} x {h} RGB needs {}",
                data.len(),
                n * 3
            )));
        }
        Ok(Self {
            width: w,
            height: h,
            data,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn image_tensor_normalises_per_channel() {
        let img = RgbImage {
            width: 2,
            height: 1,
            data: vec![255, 0, 128, 0, 255, 0],
        };
        let t = image_tensor(&img).unwrap();
        assert_eq!(t.size(), [3, 1, 2]);
        let r0 = t.double_value(&[0, 0, 0]);
        assert!((r0 - (1.0 - 0.485) / 0.229).abs() < 1e-5);
        let b0 = t.double_value(&[2, 0, 0]);
        assert!((b0 - (128.0 / 255.0 - 0.406) / 0.225).abs() < 1e-5);
        let g1 = t.double_value(&[1, 0, 1]);
        assert!((g1 - (1.0 - 0.456) / 0.224).abs() < 1e-5);
        let bad = RgbImage {
            width: 3,
            height: 1,
            data: vec![0; 6],
        };
        assert!(matches!(image_tensor(&bad), Err(ImageError::Size { .. })));
    }
}
