//! ConcentrationNet (spec T2) end to end against the official code: conv2d + folded BatchNorm
//! + LeakyReLU + avg-pool + nearest upsampling + concat + softmax-weighted sum, with the seeded
//! weights, from `input.event_stack` to `stage.ev_branch.concentration` of the 80x144 case 2.
//!
//! Tolerance (reference/README.md, intermediates): rel_l2 <= 2e-5 and
//! max_abs <= 5e-5 * max(1, max|ref|).
//! Reads /work/shared/reference directly for now and SKIPS (with a message) when it is absent.

use bicmp::graph::{Backend, CompileOptions, Graph, Program};
use bicmp::model::concentration::{concentration_net, PREFIX};
use bicmp::ops::Permute;
use bicmp::tensor::{diff, get_f32, read_safetensors};
use bicmp::weights::{expected_keys, seeded::seeded_tensor, Weights};
use bicmp::Tensor;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

const CASE2: &str = "/work/shared/reference/case2_small.safetensors";

fn seeded_concentration_weights() -> Weights {
    let t: BTreeMap<String, Tensor> = expected_keys()
        .iter()
        .filter(|k| k.key.starts_with(PREFIX) && k.used)
        .map(|k| (k.key.to_string(), seeded_tensor(k.key, &k.shape)))
        .collect();
    Weights::from_tensors(t, "seeded")
}

#[test]
fn concentration_net_matches_official_case2() {
    if !Path::new(CASE2).exists() {
        eprintln!("SKIP: {CASE2} not found (golden ConcentrationNet test)");
        return;
    }
    let r = read_safetensors(Path::new(CASE2)).unwrap();
    let ev = get_f32(&r, "input.event_stack").unwrap();
    let want = get_f32(&r, "stage.ev_branch.concentration").unwrap();
    let w = seeded_concentration_weights();
    let mut g = Graph::new();
    let x = g.input("event", &ev.shape);
    // rearrange(event, 'b c h w t s -> b (c s t) h w')
    let s = ev.shape.clone();
    let rearrange =
        Permute::new(&[0, 1, 5, 4, 2, 3]).reshape(&[s[0], s[1] * s[5] * s[4], s[2], s[3]]);
    let ev10 = g.op1("rearrange", rearrange, &[x]).unwrap();
    let e = concentration_net(&mut g, &w, PREFIX, ev10).unwrap();
    g.mark_output(e);
    assert_eq!(g.shape(e), want.shape.as_slice());
    let g = Arc::new(g);
    let mut backends = vec![Backend::Cpu];
    if let Some(b) = bicmp::ops::harness::test_gpu() {
        backends.push(b);
    }
    for b in backends {
        let mut p = Program::compile(&b, g.clone(), CompileOptions::default()).unwrap();
        p.set_input(x, &ev).unwrap();
        p.run().unwrap();
        let got = p.read(e).unwrap();
        let d = diff(&got.data, &want.data);
        eprintln!("concentration ({}): {d}", b.describe());
        let bound = 5e-5 * d.max_abs_ref.max(1.0);
        assert!(
            d.non_finite == 0 && d.rel_l2 <= 2e-5 && d.max_abs <= bound,
            "{}: {d} (bounds rel_l2 2e-5, max_abs {bound:.2e})",
            b.describe()
        );
    }
}
