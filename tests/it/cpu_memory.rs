//! What the CPU backend holds in memory: one copy of each weight (the model's constants are
//! the loaded weights' own values wherever a layer uses them unchanged), and transformed
//! weights prepared per run giving the bits of preparing them at compile time.

use bicmp::graph::{Backend, CompileOptions, TensorKind};
use bicmp::model::{Inputs, Model, ModelOptions, Runner};
use bicmp::ops::Rng;
use bicmp::weights::Weights;
use bicmp::Tensor;

/// Every constant of the model that holds a loaded weight's values unchanged (same key,
/// same bits) is that weight's allocation, not a copy; only the folded, stacked and scaled
/// layers make new values.
#[test]
fn model_constants_are_the_loaded_weights_not_copies() {
    let w = Weights::seeded();
    let m = Model::build(&w, 64, 96, &ModelOptions::default()).unwrap();
    let (mut shared, mut same_bits_copied, mut made) = (0u64, Vec::new(), 0u64);
    for t in &m.graph.tensors {
        let TensorKind::Constant(c) = &t.kind else {
            continue;
        };
        let bytes = c.data.len() as u64 * 4;
        match w.get(&t.name) {
            Ok(l) if std::ptr::eq(l.data.as_ptr(), c.data.as_ptr()) => shared += bytes,
            Ok(l)
                if l.shape == c.shape
                    && l.data
                        .iter()
                        .zip(&c.data)
                        .all(|(a, b)| a.to_bits() == b.to_bits()) =>
            {
                same_bits_copied.push(t.name.clone())
            }
            _ => made += bytes,
        }
    }
    assert!(same_bits_copied.is_empty(), "copied: {same_bits_copied:?}");
    // At any size: 180.0 MiB shared, 28 MiB made (BatchNorm folds, the stacked GRU gates,
    // the 0.25-scaled mask head) of the 208 MiB of constants.
    let total = m.graph.constant_bytes();
    assert_eq!(shared + made, total);
    assert!(shared as f64 > 0.85 * total as f64, "{shared} of {total}");
}

/// The network on the CPU with its Winograd weights prepared per run (the default) and at
/// compile time: the same bits, twice in a row, and the per-run program holds a fraction of
/// what the compiled one keeps.
#[test]
fn per_run_preparation_gives_the_model_the_same_bits() {
    let (h, w) = (64, 96);
    let weights = Weights::seeded();
    let mut rng = Rng::new(5);
    let inputs = Inputs {
        image: rng.tensor(&[1, 3, h, w], 1.0),
        event_stack: Tensor {
            shape: vec![1, 1, h, w, 1, 10],
            data: (0..h * w * 10).map(|_| rng.below(3) as f32 - 1.0).collect(),
        },
        event_voxel: rng.tensor(&[1, 5, h, w], 1.0),
    };
    let run = |per_run: bool| {
        let model = Model::build(&weights, h, w, &ModelOptions::default()).unwrap();
        let opts = CompileOptions {
            cpu_prepare_per_run: per_run,
            ..Default::default()
        };
        let mut r = Runner::with_options(&Backend::Cpu, model, opts).unwrap();
        let a = r.run(&inputs).unwrap().disparity;
        let b = r.run(&inputs).unwrap().disparity;
        assert_eq!(a.data, b.data);
        (a, r.program.stats())
    };
    let (kept, ks) = run(false);
    let (per, ps) = run(true);
    let bits = |t: &Tensor| t.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&kept), bits(&per));
    assert!(ps.prepared_bytes > 0, "per run: something was prepared");
    assert!(
        ps.prepared_bytes * 10 < ks.prepared_bytes,
        "per run holds {} at most, compiled keeps {}",
        ps.prepared_bytes,
        ks.prepared_bytes
    );
    assert!(ks.prepared_raw_bytes > 0 && ps.prepared_raw_bytes == 0);
}
