//! Sensor inputs: the odometry pose history, point-cloud decoding with layout checks, camera
//! calibrations and semantic label images.

use std::collections::VecDeque;

use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion, Vector3};
use rayon::prelude::*;
use rr_proto::foxglove::{self, packed_element_field::NumericType};

use crate::XRacerError;

/// Odometry poses (base in the odometry frame) over a sliding time window, interpolated for the
/// per-point time of each LiDAR return and the exposure time of each image.
#[derive(Debug, Clone)]
pub struct PoseHistory {
    poses: VecDeque<(u64, Isometry3<f64>)>,
    keep_ns: u64,
    /// How far past the newest pose a query may reach (the pose is held constant), ns.
    extrapolate_ns: u64,
}

impl PoseHistory {
    /// An empty history keeping `keep_s` seconds of poses and answering up to `extrapolate_s`
    /// past the newest one.
    pub fn new(keep_s: f64, extrapolate_s: f64) -> Self {
        Self {
            poses: VecDeque::new(),
            keep_ns: (keep_s.max(0.0) * 1e9) as u64,
            extrapolate_ns: (extrapolate_s.max(0.0) * 1e9) as u64,
        }
    }

    /// Appends a pose; a timestamp not after the newest one is rejected (the caller counts it).
    pub fn push(&mut self, stamp_ns: u64, pose: Isometry3<f64>) -> Result<(), XRacerError> {
        if let Some(&(last, _)) = self.poses.back()
            && stamp_ns <= last
        {
            return Err(XRacerError::OutOfOrder {
                what: "odometry".into(),
                stamp_ns,
                last_ns: last,
            });
        }
        if !(pose.translation.vector.iter().all(|v| v.is_finite())
            && pose.rotation.coords.iter().all(|v| v.is_finite()))
        {
            return Err(XRacerError::Invalid {
                what: "odometry".into(),
                reason: "pose has a NaN or infinite component".into(),
            });
        }
        self.poses.push_back((stamp_ns, pose));
        while let Some(&(first, _)) = self.poses.front() {
            if stamp_ns.saturating_sub(first) > self.keep_ns && self.poses.len() > 2 {
                self.poses.pop_front();
            } else {
                break;
            }
        }
        Ok(())
    }

    /// Newest stamp, if any.
    pub fn latest_stamp(&self) -> Option<u64> {
        self.poses.back().map(|p| p.0)
    }

    /// The pose at `stamp_ns`: interpolated between neighbours (linear position, spherical
    /// rotation), held constant for up to the extrapolation limit past the newest pose.
    pub fn at(&self, stamp_ns: u64) -> Option<Isometry3<f64>> {
        let (first, _) = *self.poses.front()?;
        let (last, last_pose) = *self.poses.back()?;
        if stamp_ns >= last {
            return (stamp_ns - last <= self.extrapolate_ns).then_some(last_pose);
        }
        if stamp_ns < first {
            return None;
        }
        let i = self.poses.partition_point(|p| p.0 <= stamp_ns);
        let (t0, p0) = self.poses[i - 1];
        let (t1, p1) = self.poses[i];
        let w = (stamp_ns - t0) as f64 / (t1 - t0) as f64;
        Some(p0.lerp_slerp(&p1, w))
    }
}

/// An isometry from a Foxglove translation and rotation, checking for a usable quaternion.
pub fn isometry_from_parts(
    translation: Option<&foxglove::Vector3>,
    rotation: Option<&foxglove::Quaternion>,
    what: &str,
) -> Result<Isometry3<f64>, XRacerError> {
    let t = translation.copied().unwrap_or_default();
    let q = rotation.copied().unwrap_or(foxglove::Quaternion {
        x: 0.0,
        y: 0.0,
        z: 0.0,
        w: 1.0,
    });
    let quat = Quaternion::new(q.w, q.x, q.y, q.z);
    let norm = quat.norm();
    if !(norm.is_finite() && norm > 1e-6 && [t.x, t.y, t.z].iter().all(|v| v.is_finite())) {
        return Err(XRacerError::Invalid {
            what: what.to_string(),
            reason: format!(
                "transform has translation ({}, {}, {}) and quaternion ({}, {}, {}, {}); both must be finite and the quaternion non-zero",
                t.x, t.y, t.z, q.x, q.y, q.z, q.w
            ),
        });
    }
    Ok(Isometry3::from_parts(
        Translation3::new(t.x, t.y, t.z),
        UnitQuaternion::from_quaternion(quat),
    ))
}

/// One decoded LiDAR return in the sensor frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RawPoint {
    /// Position in the LiDAR frame, metres.
    pub position: Point3<f32>,
    /// Return intensity (0–255 on the VLP-32C).
    pub intensity: f32,
    /// Seconds after the cloud's timestamp at which the point was measured.
    pub time: f32,
}

/// A decoded point cloud.
#[derive(Debug, Clone)]
pub struct DecodedCloud {
    /// Sensor frame.
    pub frame_id: String,
    /// Cloud timestamp (the sweep start), ns since the Unix epoch.
    pub stamp_ns: u64,
    /// The points.
    pub points: Vec<RawPoint>,
}

/// Where a field lies within a point and how to read it.
#[derive(Debug, Clone, Copy)]
struct FieldReader {
    offset: usize,
    kind: NumericType,
}

impl FieldReader {
    fn size(self) -> usize {
        match self.kind {
            NumericType::Uint8 | NumericType::Int8 => 1,
            NumericType::Uint16 | NumericType::Int16 => 2,
            NumericType::Uint32 | NumericType::Int32 | NumericType::Float32 => 4,
            NumericType::Float64 => 8,
            NumericType::Unknown => 0,
        }
    }

    #[inline]
    fn read(self, p: &[u8]) -> f32 {
        let b = &p[self.offset..self.offset + self.size()];
        match self.kind {
            NumericType::Uint8 => f32::from(b[0]),
            NumericType::Int8 => f32::from(b[0] as i8),
            NumericType::Uint16 => f32::from(u16::from_le_bytes([b[0], b[1]])),
            NumericType::Int16 => f32::from(i16::from_le_bytes([b[0], b[1]])),
            NumericType::Uint32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f32,
            NumericType::Int32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f32,
            NumericType::Float32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
            NumericType::Float64 => {
                f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f32
            }
            NumericType::Unknown => f32::NAN,
        }
    }
}

/// Decodes x, y, z (required), intensity and time (optional: 0 when absent) by field name,
/// checking that every field lies inside the declared stride and that the data holds a whole
/// number of points; a cloud that does not match its declared layout is an error.
pub fn decode_point_cloud(cloud: &foxglove::PointCloud) -> Result<DecodedCloud, XRacerError> {
    let bad = |reason: String| XRacerError::BadPointCloud {
        frame: cloud.frame_id.clone(),
        reason,
    };
    let stride = cloud.point_stride as usize;
    if stride == 0 {
        return Err(bad("point_stride is 0".into()));
    }
    if cloud.data.len() % stride != 0 {
        return Err(bad(format!(
            "data holds {} bytes, not a multiple of the {stride}-byte point stride",
            cloud.data.len()
        )));
    }
    let find = |name: &str, required: bool| -> Result<Option<FieldReader>, XRacerError> {
        let Some(f) = cloud.fields.iter().find(|f| f.name == name) else {
            return if required {
                Err(bad(format!(
                    "no `{name}` field (fields: {})",
                    cloud
                        .fields
                        .iter()
                        .map(|f| f.name.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                )))
            } else {
                Ok(None)
            };
        };
        let kind = NumericType::try_from(f.r#type).unwrap_or(NumericType::Unknown);
        let reader = FieldReader {
            offset: f.offset as usize,
            kind,
        };
        if kind == NumericType::Unknown {
            return Err(bad(format!("field `{name}` has unknown type {}", f.r#type)));
        }
        if reader.offset + reader.size() > stride {
            return Err(bad(format!(
                "field `{name}` at offset {} with {} bytes runs past the {stride}-byte stride",
                reader.offset,
                reader.size()
            )));
        }
        Ok(Some(reader))
    };
    let (Some(fx), Some(fy), Some(fz)) = (find("x", true)?, find("y", true)?, find("z", true)?)
    else {
        return Err(bad("x, y and z are required".into()));
    };
    let fi = find("intensity", false)?;
    let ft = find("time", false)?;
    let stamp_ns = cloud
        .timestamp
        .as_ref()
        .and_then(rr_proto::timestamp_to_nanos)
        .ok_or_else(|| bad("missing or out-of-range timestamp".into()))?;
    // Chunks of points in parallel, collected in order: a sweep is a few MB, and reading it on
    // one core while the other waited was a sizeable part of the points stage.
    let points = cloud
        .data
        .par_chunks_exact(stride)
        .with_min_len(4096)
        .map(|p| RawPoint {
            position: Point3::new(fx.read(p), fy.read(p), fz.read(p)),
            intensity: fi.map_or(0.0, |f| f.read(p)),
            time: ft.map_or(0.0, |f| f.read(p)),
        })
        .collect();
    Ok(DecodedCloud {
        frame_id: cloud.frame_id.clone(),
        stamp_ns,
        points,
    })
}

/// A pinhole camera: intrinsics from its calibration, optical frame +x right, +y down, +z
/// forward.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PinholeCamera {
    /// Focal lengths and principal point, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
}

impl PinholeCamera {
    /// Intrinsics from a Foxglove calibration (distortion is ignored: the cameras are pinhole).
    pub fn from_calibration(cal: &foxglove::CameraCalibration) -> Result<Self, XRacerError> {
        let bad = |reason: String| XRacerError::Invalid {
            what: format!("camera calibration `{}`", cal.frame_id),
            reason,
        };
        if cal.k.len() != 9 {
            return Err(bad(format!("K has {} values, expected 9", cal.k.len())));
        }
        let cam = Self {
            fx: cal.k[0],
            fy: cal.k[4],
            cx: cal.k[2],
            cy: cal.k[5],
            width: cal.width,
            height: cal.height,
        };
        if !(cam.fx > 0.0 && cam.fy > 0.0 && cam.cx.is_finite() && cam.cy.is_finite())
            || cam.width == 0
            || cam.height == 0
        {
            return Err(bad(format!(
                "fx {}, fy {}, image {}x{}: focal lengths and size must be positive",
                cam.fx, cam.fy, cam.width, cam.height
            )));
        }
        Ok(cam)
    }

    /// Pixel `(column, row)` of an optical-frame point, if in front and inside the image.
    pub fn project(&self, p: &Vector3<f64>) -> Option<(u32, u32)> {
        if p.z <= 0.05 {
            return None;
        }
        let u = self.fx * p.x / p.z + self.cx;
        let v = self.fy * p.y / p.z + self.cy;
        (u >= 0.0 && v >= 0.0 && u < f64::from(self.width) && v < f64::from(self.height))
            .then_some((u as u32, v as u32))
    }
}

/// One semantic label image (values are `SemanticClass` labels).
#[derive(Debug, Clone)]
pub struct LabelImage {
    /// Exposure time, ns since the Unix epoch.
    pub stamp_ns: u64,
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Row-major labels.
    pub labels: Vec<u8>,
}

impl LabelImage {
    /// Decodes a `CompressedImage` holding an 8-bit grey PNG of labels.
    pub fn from_compressed(img: &foxglove::CompressedImage) -> Result<Self, XRacerError> {
        let bad = |reason: String| XRacerError::Invalid {
            what: format!("semantic image `{}`", img.frame_id),
            reason,
        };
        if img.format != "png" {
            return Err(bad(format!("format `{}`, expected png", img.format)));
        }
        let stamp_ns = img
            .timestamp
            .as_ref()
            .and_then(rr_proto::timestamp_to_nanos)
            .ok_or_else(|| bad("missing or out-of-range timestamp".into()))?;
        let decoder = png::Decoder::new(std::io::Cursor::new(&img.data));
        let mut reader = decoder
            .read_info()
            .map_err(|e| bad(format!("PNG header: {e}")))?;
        let size = reader
            .output_buffer_size()
            .ok_or_else(|| bad("PNG too large".into()))?;
        let mut buf = vec![0u8; size];
        let info = reader
            .next_frame(&mut buf)
            .map_err(|e| bad(format!("PNG data: {e}")))?;
        if info.color_type != png::ColorType::Grayscale || info.bit_depth != png::BitDepth::Eight {
            return Err(bad(format!(
                "PNG is {:?} {:?}, expected 8-bit greyscale labels",
                info.color_type, info.bit_depth
            )));
        }
        buf.truncate(info.buffer_size());
        Ok(Self {
            stamp_ns,
            width: info.width,
            height: info.height,
            labels: buf,
        })
    }

    /// The label at pixel `(u, v)`.
    pub fn at(&self, u: u32, v: u32) -> Option<u8> {
        (u < self.width && v < self.height).then(|| self.labels[(v * self.width + u) as usize])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud(
        fields: Vec<(&str, u32, NumericType)>,
        stride: u32,
        data: Vec<u8>,
    ) -> foxglove::PointCloud {
        foxglove::PointCloud {
            timestamp: Some(rr_proto::timestamp_from_nanos(5)),
            frame_id: "lidar_front".into(),
            pose: None,
            point_stride: stride,
            fields: fields
                .into_iter()
                .map(|(n, o, t)| foxglove::PackedElementField {
                    name: n.into(),
                    offset: o,
                    r#type: t as i32,
                })
                .collect(),
            data,
        }
    }

    fn xyz_fields() -> Vec<(&'static str, u32, NumericType)> {
        vec![
            ("x", 0, NumericType::Float32),
            ("y", 4, NumericType::Float32),
            ("z", 8, NumericType::Float32),
            ("intensity", 12, NumericType::Uint8),
        ]
    }

    #[test]
    fn decodes_by_field_name_and_type() {
        let mut data = Vec::new();
        for v in [1.0f32, 2.0, 3.0] {
            data.extend_from_slice(&v.to_le_bytes());
        }
        data.extend_from_slice(&[200, 0, 0, 0]);
        let c = decode_point_cloud(&cloud(xyz_fields(), 16, data)).unwrap();
        assert_eq!(c.points.len(), 1);
        assert_eq!(c.points[0].position, Point3::new(1.0, 2.0, 3.0));
        assert_eq!(c.points[0].intensity, 200.0);
        assert_eq!(c.points[0].time, 0.0);
        assert_eq!(c.stamp_ns, 5);
    }

    #[test]
    fn layout_mismatches_are_errors() {
        // Data is not a whole number of points.
        let e = decode_point_cloud(&cloud(xyz_fields(), 16, vec![0; 20])).unwrap_err();
        assert!(e.to_string().contains("not a multiple"), "{e}");
        // A field runs past the stride.
        let e = decode_point_cloud(&cloud(xyz_fields(), 12, vec![0; 24])).unwrap_err();
        assert!(e.to_string().contains("runs past"), "{e}");
        // z missing.
        let mut f = xyz_fields();
        f.remove(2);
        let e = decode_point_cloud(&cloud(f, 16, vec![0; 16])).unwrap_err();
        assert!(e.to_string().contains("no `z` field"), "{e}");
        // Zero stride.
        let e = decode_point_cloud(&cloud(xyz_fields(), 0, vec![])).unwrap_err();
        assert!(e.to_string().contains("stride is 0"), "{e}");
    }

    #[test]
    fn pose_history_interpolates_and_rejects_old_stamps() {
        let mut h = PoseHistory::new(10.0, 0.2);
        h.push(1_000_000_000, Isometry3::translation(0.0, 0.0, 0.0))
            .unwrap();
        h.push(2_000_000_000, Isometry3::translation(10.0, 0.0, 0.0))
            .unwrap();
        let p = h.at(1_250_000_000).unwrap();
        assert!((p.translation.x - 2.5).abs() < 1e-9);
        assert!(h.at(999_999_999).is_none());
        assert!(h.at(2_150_000_000).is_some());
        assert!(h.at(2_300_000_000).is_none());
        assert!(matches!(
            h.push(2_000_000_000, Isometry3::identity()),
            Err(XRacerError::OutOfOrder { .. })
        ));
        assert!(h.push(1_500_000_000, Isometry3::identity()).is_err());
    }
}
