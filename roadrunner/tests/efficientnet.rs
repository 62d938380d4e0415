//! The image trunk: parameter counts against FACTS.md, endpoint shapes, freezing, the weight
//! format's checks, and numerical equality with an independent PyTorch forward.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

mod common;

use roadrunner::efficientnet::{
    ImageTrunk, TrunkError, Variant, WeightsError, default_weights_path,
};
use tch::{Device, Kind, Tensor};

#[test]
fn b0_parameter_counts_match_the_reference() {
    // FACTS.md: B0 stem + blocks 3,595,388; full B0 (head and classifier) 5,288,548, the paper's
    // "5.3 M EfficientNet-B0" (Section III-E).
    assert_eq!(
        ImageTrunk::new(Variant::B0, false, Device::Cpu).parameter_count(),
        3_595_388
    );
    assert_eq!(
        ImageTrunk::new(Variant::B0, true, Device::Cpu).parameter_count(),
        5_288_548
    );
}

#[test]
fn lite0_counts_match_the_checkpoint() {
    let full = ImageTrunk::new(Variant::Lite0, true, Device::Cpu);
    // Learnable parameters (PyTorch's parameters()).
    assert_eq!(full.parameter_count(), 4_652_008);
    // FACTS.md's 4,694,073 is every value the checkpoint's 296 tensors hold: parameters,
    // batch-norm running statistics and one num_batches_tracked per batch-norm layer.
    assert_eq!(full.batch_norm_count(), 49);
    assert_eq!(
        full.parameter_count() + full.statistic_count() + full.batch_norm_count(),
        4_694_073
    );
    let trunk = ImageTrunk::new(Variant::Lite0, false, Device::Cpu);
    assert_eq!(trunk.parameter_count(), 2_958_848);
}

#[test]
fn endpoints_have_the_lss_shapes() {
    let trunk = ImageTrunk::new(Variant::Lite0, false, Device::Cpu);
    // The paper's 512 x 384 input gives 32 x 24 features at 1/16 (Section III-D).
    let f = trunk
        .forward(&Tensor::zeros([1, 3, 384, 512], (Kind::Float, Device::Cpu)))
        .unwrap();
    assert_eq!(f.reduction_4.size(), [1, 112, 24, 32]);
    assert_eq!(f.reduction_5.size(), [1, 320, 12, 16]);
    // Odd sizes round up ("SAME" padding).
    let b0 = ImageTrunk::new(Variant::B0, false, Device::Cpu);
    let f = b0
        .forward(&Tensor::zeros([1, 3, 45, 61], (Kind::Float, Device::Cpu)))
        .unwrap();
    assert_eq!(f.reduction_4.size(), [1, 112, 3, 4]);
    assert_eq!(f.reduction_5.size(), [1, 320, 2, 2]);
}

#[test]
fn frozen_trunk_gets_no_gradients() {
    let mut trunk = ImageTrunk::new(Variant::B0, false, Device::Cpu);
    assert!(trunk.is_frozen());
    assert!(
        trunk
            .var_store()
            .variables()
            .values()
            .all(|t| !t.requires_grad())
    );
    assert!(
        trunk
            .var_store()
            .trainable_variables()
            .iter()
            .all(|t| !t.requires_grad())
    );
    let x = Tensor::randn([1, 3, 32, 32], (Kind::Float, Device::Cpu)).set_requires_grad(true);
    let f = trunk.forward(&x).unwrap();
    assert!(!f.reduction_4.requires_grad() && !f.reduction_5.requires_grad());

    // The "not frozen" ablation: gradients reach every learnable variable.
    trunk.set_frozen(false);
    let f = trunk.forward(&x).unwrap();
    (f.reduction_5.sum(Kind::Float) + f.reduction_4.sum(Kind::Float)).backward();
    let vars = trunk.var_store().trainable_variables();
    assert_eq!(
        vars.len(),
        trunk.var_store().variables().len() - 2 * trunk.batch_norm_count() as usize
    );
    assert!(vars.iter().all(|t| t.requires_grad() && t.grad().defined()));
    trunk.set_frozen(true);
    assert!(
        trunk
            .var_store()
            .variables()
            .values()
            .all(|t| !t.requires_grad())
    );
}

#[test]
fn bad_images_are_refused() {
    let trunk = ImageTrunk::new(Variant::Lite0, false, Device::Cpu);
    let e = trunk
        .forward(&Tensor::zeros([1, 4, 32, 32], (Kind::Float, Device::Cpu)))
        .unwrap_err();
    assert!(matches!(e, TrunkError::BadInput { .. }), "{e}");
    let e = trunk
        .forward(&Tensor::zeros([3, 32, 32], (Kind::Float, Device::Cpu)))
        .unwrap_err();
    assert!(matches!(e, TrunkError::BadInput { .. }), "{e}");
    let e = trunk
        .forward(&Tensor::zeros([1, 3, 32, 32], (Kind::Uint8, Device::Cpu)))
        .unwrap_err();
    assert!(matches!(e, TrunkError::BadInput { .. }), "{e}");
    assert!(matches!(
        trunk.classify(&Tensor::zeros([1, 3, 32, 32], (Kind::Float, Device::Cpu))),
        Err(TrunkError::NoHead)
    ));
}

/// A B0 with every variable random, batch-norm statistics included (positive variances).
fn random_b0(include_head: bool) -> ImageTrunk {
    tch::manual_seed(7);
    let mut trunk = ImageTrunk::new(Variant::B0, include_head, Device::Cpu);
    tch::no_grad(|| {
        for (name, mut t) in trunk.var_store_mut().variables() {
            let r = if name.ends_with("running_var") || name.ends_with("bn.weight") {
                t.rand_like() * 0.5 + 0.75
            } else if name.contains(".bn.") {
                t.randn_like() * 0.1
            } else {
                t.randn_like() * (2.0 / (t.numel() as f64 / t.size()[0] as f64)).sqrt()
            };
            t.copy_(&r);
        }
    });
    trunk
}

#[test]
fn b0_checkpoint_round_trips_and_matches_pytorch() {
    let dir = tempfile::tempdir().unwrap();
    let weights = dir.path().join("b0.safetensors");
    let trunk = random_b0(true);
    trunk.save(&weights).unwrap();

    // The loader accepts a B0 checkpoint of the same layout, with or without its head.
    let loaded = ImageTrunk::load(&weights, Some(Variant::B0), true, Device::Cpu).unwrap();
    let headless = ImageTrunk::load(&weights, None, false, Device::Cpu).unwrap();
    assert_eq!(headless.net().variant(), Variant::B0);
    assert!(!headless.net().has_head());

    let out = dir.path().join("ref.safetensors");
    // Odd sizes at every level (45 → 23 → 12 → 6 → 3 → 2) exercise the asymmetric padding.
    common::run_reference(&[
        "--shape",
        "1,45,61",
        "--arch",
        "b0",
        "--safetensors",
        weights.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let r = common::read(&out);
    let f = headless.forward(&r["input"]).unwrap();
    let d4 = common::max_abs_diff(&f.reduction_4, &r["reduction_4"]);
    let d5 = common::max_abs_diff(&f.reduction_5, &r["reduction_5"]);
    eprintln!("B0 vs PyTorch reference: max |diff| reduction_4 {d4:.3e}, reduction_5 {d5:.3e}");
    assert!(
        d4 < 1e-4 && d5 < 1e-4,
        "B0 differs from the PyTorch reference: {d4:e} / {d5:e}"
    );
    let g = loaded.forward(&r["input"]).unwrap();
    assert_eq!(common::max_abs_diff(&f.reduction_5, &g.reduction_5), 0.0);
}

#[test]
fn lite0_pretrained_matches_pytorch() {
    let weights = default_weights_path();
    let trunk = ImageTrunk::load(&weights, Some(Variant::Lite0), false, Device::Cpu)
        .unwrap_or_else(|e| panic!("{e}"));
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ref.safetensors");
    // The reference reads the package's original checkpoint, so this also checks the conversion.
    let out_s = out.to_str().unwrap();
    common::run_reference(&[
        "--shape", "1,97,131", "--arch", "lite0", "--pth", "package", "--out", out_s,
    ]);
    let r = common::read(&out);
    let f = trunk.forward(&r["input"]).unwrap();
    let d4 = common::max_abs_diff(&f.reduction_4, &r["reduction_4"]);
    let d5 = common::max_abs_diff(&f.reduction_5, &r["reduction_5"]);
    let scale = r["reduction_5"].abs().max().double_value(&[]);
    eprintln!(
        "Lite0 vs PyTorch reference: max |diff| reduction_4 {d4:.3e}, reduction_5 {d5:.3e} (max |ref| {scale:.2})"
    );
    assert!(
        d4 < 1e-4 && d5 < 1e-4,
        "Lite0 differs from the PyTorch reference: {d4:e} / {d5:e}"
    );
    // The checkpoint's classifier loads too.
    let full = ImageTrunk::load(&weights, Some(Variant::Lite0), true, Device::Cpu).unwrap();
    assert_eq!(full.classify(&r["input"]).unwrap().size(), [1, 1000]);
}

/// Writes the variables of `trunk` except those `skip` rejects, replacing one with `replace`.
fn write_modified(
    trunk: &ImageTrunk,
    path: &std::path::Path,
    skip: &str,
    replace: Option<(&str, Tensor)>,
) {
    let vars = trunk.var_store().variables();
    let mut tensors: Vec<(String, Tensor)> = vars.into_iter().filter(|(n, _)| n != skip).collect();
    if let Some((name, t)) = replace {
        tensors.retain(|(n, _)| n != name);
        tensors.push((name.to_string(), t));
    }
    // tch writes no metadata, so splice in the format tag with the safetensors crate.
    let tmp = path.with_extension("raw");
    Tensor::write_safetensors(&tensors, &tmp).unwrap();
    let bytes = std::fs::read(&tmp).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let meta = std::collections::HashMap::from([
        ("format".to_string(), "rr-efficientnet/1".to_string()),
        ("arch".to_string(), "b0".to_string()),
    ]);
    let views: Vec<(String, safetensors::tensor::TensorView)> = st.tensors().into_iter().collect();
    safetensors::tensor::serialize_to_file(views, Some(meta), path).unwrap();
}

#[test]
fn loader_names_missing_mismatched_and_unknown_tensors() {
    let dir = tempfile::tempdir().unwrap();
    let trunk = ImageTrunk::new(Variant::B0, false, Device::Cpu);

    let p = dir.path().join("missing.safetensors");
    write_modified(&trunk, &p, "blocks.7.se.reduce.bias", None);
    let e = ImageTrunk::load(&p, None, false, Device::Cpu).unwrap_err();
    assert!(
        matches!(&e, WeightsError::Missing { key, .. } if key == "blocks.7.se.reduce.bias"),
        "{e}"
    );
    assert!(e.to_string().contains("blocks.7.se.reduce.bias"));

    let p = dir.path().join("shape.safetensors");
    let bad = Tensor::zeros([24, 96, 1, 2], (Kind::Float, Device::Cpu));
    write_modified(&trunk, &p, "", Some(("blocks.1.project.conv.weight", bad)));
    let e = ImageTrunk::load(&p, None, false, Device::Cpu).unwrap_err();
    assert!(
        matches!(&e, WeightsError::Mismatch { key, .. } if key == "blocks.1.project.conv.weight"),
        "{e}"
    );

    let p = dir.path().join("unknown.safetensors");
    let extra = Tensor::zeros([3], (Kind::Float, Device::Cpu));
    write_modified(&trunk, &p, "", Some(("blocks.1._bn0.weight", extra)));
    let e = ImageTrunk::load(&p, None, false, Device::Cpu).unwrap_err();
    assert!(
        matches!(&e, WeightsError::Unexpected { key, .. } if key == "blocks.1._bn0.weight"),
        "{e}"
    );

    // A B0 file asked for as Lite0, a file without the format tag, and a missing file.
    let p = dir.path().join("b0.safetensors");
    trunk.save(&p).unwrap();
    let e = ImageTrunk::load(&p, Some(Variant::Lite0), false, Device::Cpu).unwrap_err();
    assert!(matches!(e, WeightsError::Variant { .. }), "{e}");
    let p = dir.path().join("untagged.safetensors");
    Tensor::write_safetensors(&[("x", Tensor::zeros([1], (Kind::Float, Device::Cpu)))], &p)
        .unwrap();
    let e = ImageTrunk::load(&p, None, false, Device::Cpu).unwrap_err();
    assert!(matches!(e, WeightsError::Format { .. }), "{e}");
    let e = ImageTrunk::load(&dir.path().join("nope"), None, false, Device::Cpu).unwrap_err();
    assert!(matches!(e, WeightsError::Io { .. }), "{e}");
}
