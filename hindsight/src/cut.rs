//! Cutting the fused yaw-fixed square into the sample's robot-centric label grid.
//!
//! For nearest-neighbour cutting this is `GridMap::resample` with `Interpolation::Nearest`
//! re-done in parallel over output rows and straight from the fused buffers: the single-threaded
//! resampler took about 8 ms of a label's ~27 ms at the paper's grid. The cell choice, the
//! arithmetic (including where the incremental walk restarts) and the height shift are gridmap's,
//! and a test checks bit equality with it, so the two cannot drift apart silently.

use gridmap::{GridGeometry, LayerKind};
use rayon::prelude::*;

/// gridmap's resampling tile width: its incremental walk along a row restarts at every tile.
const TILE: usize = 32;
const OUTSIDE: u32 = u32::MAX;

/// The layers (values on `src`, with their kind) cut onto `dst` by nearest neighbour; height
/// layers are shifted by the frames' origin height difference, cells without a source are NaN.
pub(crate) fn cut_nearest<const N: usize>(
    src: &GridGeometry,
    layers: [(&[f32], LayerKind); N],
    dst: &GridGeometry,
) -> [Vec<f32>; N] {
    // The affine from target cells to continuous source cell coordinates, as gridmap builds it.
    let rel = src.center().relative(&dst.center());
    let p00 = rel.to_parent(dst.cell_center_local(0, 0));
    let (s, c) = rel.yaw.sin_cos();
    let step = dst.resolution() / src.resolution();
    let origin = src.local_to_cell_coords(p00);
    let dc = (c * step, s * step);
    let dr = (-s * step, c * step);
    let dz = (src.center().z - dst.center().z) as f32;
    let shifts = layers.map(|(_, kind)| if kind == LayerKind::Height { dz } else { 0.0 });
    let (sc, sr, scols) = (src.cols() as f64, src.rows() as f64, src.cols());
    let (rows, cols) = (dst.rows(), dst.cols());
    let mut out: [Vec<f32>; N] = std::array::from_fn(|_| vec![0.0; rows * cols]);
    let mut row_slices: Vec<Vec<&mut [f32]>> = (0..rows).map(|_| Vec::with_capacity(N)).collect();
    for layer in out.iter_mut() {
        for (r, chunk) in layer.chunks_mut(cols).enumerate() {
            row_slices[r].push(chunk);
        }
    }
    row_slices.par_iter_mut().enumerate().for_each_init(
        || vec![OUTSIDE; cols],
        |taps, (r, outs)| {
            let rf = r as f64;
            for tc in (0..cols).step_by(TILE) {
                let w = TILE.min(cols - tc);
                let cf = tc as f64;
                let mut cs = origin.0 + cf * dc.0 + rf * dr.0;
                let mut rs = origin.1 + cf * dc.1 + rf * dr.1;
                for tap in &mut taps[tc..tc + w] {
                    let inside = cs >= 0.0 && rs >= 0.0 && cs < sc && rs < sr;
                    *tap = if inside {
                        (rs as usize * scols + cs as usize) as u32
                    } else {
                        OUTSIDE
                    };
                    cs += dc.0;
                    rs += dc.1;
                }
            }
            for ((out, (data, _)), shift) in outs.iter_mut().zip(&layers).zip(&shifts) {
                for (o, &j) in out.iter_mut().zip(taps.iter()) {
                    *o = if j == OUTSIDE {
                        f32::NAN
                    } else {
                        data[j as usize] + shift
                    };
                }
            }
        },
    );
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use gridmap::{GridMap, Interpolation, MapFrame, PlanarPose};

    #[test]
    fn nearest_cut_equals_gridmap_resample_bit_for_bit() {
        let src = GridGeometry::new(
            71,
            83,
            0.2,
            PlanarPose::new(3.4, -1.2, 0.0, 0.0),
            MapFrame::YawFixed,
        )
        .unwrap();
        let mut m = GridMap::new(src, 7);
        let e: Vec<f32> = (0..src.len())
            .map(|k| {
                if k % 17 == 0 {
                    f32::NAN
                } else {
                    (k % 29) as f32 * 0.37 - 4.0
                }
            })
            .collect();
        let t: Vec<f32> = (0..src.len())
            .map(|k| ((k * 7) % 11) as f32 * 0.1)
            .collect();
        m.add_layer_data("elevation", LayerKind::Height, e.clone())
            .unwrap();
        m.add_layer_data("traversability", LayerKind::Scalar, t.clone())
            .unwrap();
        for (k, yaw) in [0.0, 0.3, 1.0, -2.2, 3.1, std::f64::consts::FRAC_PI_4]
            .into_iter()
            .enumerate()
        {
            let dst = GridGeometry::new(
                50 + k,
                45,
                0.2 + 0.05 * (k % 2) as f64,
                PlanarPose::new(3.5 + 0.03 * k as f64, -1.1, 0.7, yaw),
                MapFrame::RobotCentric,
            )
            .unwrap();
            let reference = m.resample(&dst, Interpolation::Nearest);
            let [ce, ct] = cut_nearest(
                &src,
                [(&e, LayerKind::Height), (&t, LayerKind::Scalar)],
                &dst,
            );
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(
                bits(&ce),
                bits(reference.layer("elevation").unwrap()),
                "yaw {yaw}"
            );
            assert_eq!(
                bits(&ct),
                bits(reference.layer("traversability").unwrap()),
                "yaw {yaw}"
            );
            assert!(ce.iter().any(|v| v.is_nan()) && ce.iter().any(|v| !v.is_nan()));
        }
    }
}
