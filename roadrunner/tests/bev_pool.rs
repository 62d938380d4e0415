//! The BEV pooling splat against FACTS.md's test vector and a plain scatter-add reference.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

mod common;

use roadrunner::bev_pool::{BevGrid, BevPoolPlan, PoolError, scatter_add_reference};
use tch::{Device, Kind, Tensor};

fn ints(t: &Tensor) -> Vec<i64> {
    Vec::<i64>::try_from(t).unwrap()
}

#[test]
fn facts_test_vector() {
    // Values [1, 2, 3, 4, 5] with sorted ranks [3, 3, 7, 9, 9] → cell sums [3, 3, 9], interval
    // starts [0, 2, 3], lengths [2, 1, 2].
    let ranks = Tensor::from_slice(&[3i64, 3, 7, 9, 9]);
    let plan = BevPoolPlan::from_ranks(&ranks, 1, 10).unwrap();
    assert_eq!(ints(plan.starts()), [0, 2, 3]);
    assert_eq!(ints(plan.lengths()), [2, 1, 2]);
    assert_eq!(ints(plan.cells()), [3, 7, 9]);
    let values = Tensor::from_slice(&[1f32, 2., 3., 4., 5.]).view([1, 5, 1]);
    let out = plan.pool(&values).unwrap();
    assert_eq!(out.size(), [1, 1, 1, 10]);
    let out = Vec::<f32>::try_from(out.view([-1])).unwrap();
    assert_eq!(out, [0., 0., 0., 3., 0., 0., 0., 3., 0., 9.]);
}

#[test]
fn unsorted_ranks_and_dropped_points() {
    // The plan sorts: [9, 3, -1, 7, 3, 10] (−1 and 10 are outside a 10-cell grid).
    let ranks = Tensor::from_slice(&[9i64, 3, -1, 7, 3, 10]);
    let plan = BevPoolPlan::from_ranks(&ranks, 2, 5).unwrap();
    assert_eq!(plan.kept_points(), 4);
    assert_eq!(ints(plan.order()), [1, 4, 3, 0]);
    let v = Tensor::from_slice(&[1f32, 2., 100., 3., 4., 200.]).view([1, 6, 1]);
    let out = Vec::<f32>::try_from(plan.pool(&v).unwrap().view([-1])).unwrap();
    assert_eq!(out, [0., 0., 0., 6., 0., 0., 0., 3., 0., 1.]);
}

/// Random features B x N x C and ranks N with about 10 % outside the grid.
#[test]
fn a_plan_rebuilds_exactly_from_its_cell_ranks() {
    let ranks = Tensor::from_slice(&[9i64, 3, -1, 7, 3, 10]);
    let plan = BevPoolPlan::from_ranks(&ranks, 2, 5).unwrap();
    // Out-of-grid points come back as −1, kept ones with their rank.
    assert_eq!(ints(&plan.cell_ranks().unwrap()), [9, 3, -1, 7, 3, -1]);
    let (rows, cols) = (40, 30);
    let ranks = Tensor::randint_low(-50, rows * cols + 50, [5000], (Kind::Int64, Device::Cpu));
    let plan = BevPoolPlan::from_ranks(&ranks, rows, cols).unwrap();
    let back = BevPoolPlan::from_ranks(&plan.cell_ranks().unwrap(), rows, cols).unwrap();
    assert_eq!(back.points(), 5000);
    for (a, b) in [
        (plan.order(), back.order()),
        (plan.starts(), back.starts()),
        (plan.lengths(), back.lengths()),
        (plan.cells(), back.cells()),
    ] {
        assert_eq!(ints(a), ints(b));
    }
    let empty = BevPoolPlan::from_ranks(&Tensor::from_slice(&[-1i64, 99]), 2, 5).unwrap();
    assert_eq!(ints(&empty.cell_ranks().unwrap()), [-1, -1]);
}

fn random_case(device: Device, n: i64, rows: i64, cols: i64) -> (Tensor, Tensor) {
    let ranks = Tensor::randint_low(-(rows * cols) / 10, rows * cols, [n], (Kind::Int64, device));
    let feats = Tensor::randn([2, n, 16], (Kind::Float, device));
    (feats, ranks)
}

fn check_against_reference(device: Device) -> (f64, f64) {
    tch::manual_seed(3);
    let (rows, cols, n) = (40, 50, 20_000);
    let (feats, ranks) = random_case(device, n, rows, cols);
    let plan = BevPoolPlan::from_ranks(&ranks, rows, cols).unwrap();
    let f1 = feats.detach().set_requires_grad(true);
    let f2 = feats.detach().set_requires_grad(true);
    let a = plan.pool(&f1).unwrap();
    let b = scatter_add_reference(&f2, &ranks, rows, cols).unwrap();
    assert_eq!(a.size(), [2, 16, rows, cols]);
    let d_out = common::max_abs_diff(&a, &b);
    // Gradients of the same weighted sum through both.
    let g = Tensor::randn_like(&a);
    (&a * &g).sum(Kind::Float).backward();
    (&b * &g).sum(Kind::Float).backward();
    let d_grad = common::max_abs_diff(&f1.grad(), &f2.grad());
    // Dropped points get no gradient.
    let dropped = ranks
        .lt(0)
        .logical_or(&ranks.ge(rows * cols))
        .nonzero()
        .view([-1]);
    assert!(dropped.size()[0] > 0);
    assert_eq!(
        f1.grad()
            .index_select(1, &dropped)
            .abs()
            .max()
            .double_value(&[]),
        0.0
    );
    (d_out, d_grad)
}

#[test]
fn equals_scatter_add_with_matching_gradients() {
    let (d_out, d_grad) = check_against_reference(Device::Cpu);
    eprintln!("splat vs scatter-add (CPU): max |diff| output {d_out:.3e}, gradient {d_grad:.3e}");
    assert!(d_out < 1e-5, "{d_out}");
    assert!(d_grad < 1e-5, "{d_grad}");
}

#[test]
fn cuda_matches_cpu_when_present() {
    if !tch::Cuda::is_available() {
        eprintln!("no CUDA device: skipped");
        return;
    }
    let (d_out, d_grad) = check_against_reference(Device::Cuda(0));
    eprintln!("splat vs scatter-add (CUDA): max |diff| output {d_out:.3e}, gradient {d_grad:.3e}");
    assert!(d_out < 1e-5 && d_grad < 1e-5);
    tch::manual_seed(5);
    let (feats, ranks) = random_case(Device::Cpu, 5_000, 20, 30);
    let cpu = BevPoolPlan::from_ranks(&ranks, 20, 30).unwrap();
    let gpu = cpu.to_device(Device::Cuda(0)).unwrap();
    let a = cpu.pool(&feats).unwrap();
    let b = gpu
        .pool(&feats.to_device(Device::Cuda(0)))
        .unwrap()
        .to_device(Device::Cpu);
    let d = common::max_abs_diff(&a, &b);
    eprintln!("splat CPU vs CUDA: max |diff| {d:.3e}");
    assert!(d < 1e-5);
}

#[test]
fn points_outside_the_grid_are_dropped() {
    // A 4 x 4 grid at 1 m: x, y in [-2, 2), z in [-1, 1).
    let grid = BevGrid {
        rows: 4,
        cols: 4,
        resolution: 1.0,
        z_min: -1.0,
        z_max: 1.0,
    };
    let pts = Tensor::from_slice(&[
        -2.0f32,
        -2.0,
        0.0, // cell (0, 0), the lower corner is inside
        1.99,
        1.99,
        0.0, // cell (3, 3)
        -0.2,
        0.5,
        0.9, // floor: col 1 (x in [-1, 0)), row 2
        2.0,
        0.0,
        0.0, // x at the upper edge: outside
        -2.01,
        0.0,
        0.0, // just below the lower edge: outside (truncation would keep it)
        0.0,
        -2.5,
        0.0, // y outside
        0.0,
        0.0,
        1.0, // z at the upper bound: outside
        0.0,
        0.0,
        -1.5, // z below
        f32::NAN,
        0.0,
        0.0, // NaN: outside
    ])
    .view([9, 3]);
    let ranks = grid.cell_ranks(&pts).unwrap();
    assert_eq!(ints(&ranks), [0, 15, 9, -1, -1, -1, -1, -1, -1]);
    let plan = BevPoolPlan::from_points(&pts, &grid).unwrap();
    assert_eq!(plan.kept_points(), 3);
    let out = plan
        .pool(&Tensor::ones([1, 9, 2], (Kind::Float, Device::Cpu)))
        .unwrap();
    assert_eq!(out.sum(Kind::Float).double_value(&[]), 6.0);
}

#[test]
fn empty_plan_and_bad_arguments() {
    let plan = BevPoolPlan::from_ranks(&Tensor::from_slice(&[-1i64, 99]), 3, 3).unwrap();
    assert_eq!(plan.occupied_cells(), 0);
    let out = plan
        .pool(&Tensor::ones([2, 2, 4], (Kind::Float, Device::Cpu)))
        .unwrap();
    assert_eq!(out.size(), [2, 4, 3, 3]);
    assert_eq!(out.abs().sum(Kind::Float).double_value(&[]), 0.0);

    let plan = BevPoolPlan::from_ranks(&Tensor::from_slice(&[0i64, 1, 2]), 3, 3).unwrap();
    let e = plan
        .pool(&Tensor::ones([1, 4, 2], (Kind::Float, Device::Cpu)))
        .unwrap_err();
    assert!(
        matches!(
            e,
            PoolError::PointCount {
                expected: 3,
                got: 4
            }
        ),
        "{e}"
    );
    let e = plan
        .pool(&Tensor::ones([3, 2], (Kind::Float, Device::Cpu)))
        .unwrap_err();
    assert!(matches!(e, PoolError::Shape { .. }), "{e}");
    let e = BevPoolPlan::from_ranks(&Tensor::from_slice(&[0f32]), 3, 3).unwrap_err();
    assert!(matches!(e, PoolError::Shape { .. }), "{e}");
    let bad = BevGrid {
        rows: 0,
        cols: 3,
        resolution: 1.0,
        z_min: 0.0,
        z_max: 1.0,
    };
    assert!(matches!(
        bad.cell_ranks(&Tensor::zeros([1, 3], (Kind::Float, Device::Cpu))),
        Err(PoolError::Grid(_))
    ));
}
