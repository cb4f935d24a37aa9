//! Helpers shared by the integration tests.
#![allow(dead_code)]

use candle_core::Tensor;
use wamachine_core::{Hidden, LayerSplit, Segment, SplitDit, Stream};

pub const GOLDEN: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/golden/fastwam");

pub fn bits(t: &Tensor) -> Vec<u32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap().into_iter().map(f32::to_bits).collect()
}

/// Runs `model` over every segment of `split` and checks each boundary against the layer-by-layer
/// run, and the end against one `blocks(0..L)` call and `forward`.
pub fn check_segments<M>(model: &M, input: &M::Input, cond: &M::Condition, split: LayerSplit, stream: Stream)
where
    M: SplitDit<Output = Tensor>,
{
    let (h0, ctx) = model.embed(input, cond).unwrap();
    let l = model.num_layers();
    let whole = model.blocks(h0.clone(), 0..l, &ctx, cond).unwrap();
    let mut per_layer = vec![h0.clone()];
    for i in 0..l {
        let next = model.blocks(per_layer[i].clone(), i..i + 1, &ctx, cond).unwrap();
        per_layer.push(next);
    }
    let mut h: Hidden = h0;
    for seg in Segment::ALL {
        let r = split.range(seg);
        h = model.blocks(h, r.clone(), &ctx, cond).unwrap();
        assert_eq!(
            bits(h.get(stream).unwrap()),
            bits(per_layer[r.end].get(stream).unwrap()),
            "{seg:?} ends at h_{}",
            r.end
        );
    }
    assert_eq!(bits(h.get(stream).unwrap()), bits(whole.get(stream).unwrap()));
    let out = model.output(h, &ctx, cond).unwrap();
    assert_eq!(bits(&out), bits(&model.forward(input, cond).unwrap()));
    // an empty range is the identity; a range past L is an error
    let same = model.blocks(whole.clone(), l..l, &ctx, cond).unwrap();
    assert_eq!(bits(same.get(stream).unwrap()), bits(whole.get(stream).unwrap()));
    assert!(model.blocks(whole, 1..l + 1, &ctx, cond).is_err());
}
