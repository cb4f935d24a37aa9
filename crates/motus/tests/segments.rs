//! The layer-split contract over coupled groups: segments run back to back are bit-identical to
//! one `blocks(0..L)` call, which is the monolithic forward.

mod common;

use candle_core::DType;
use common::{assert_bitwise, golden_call, golden_model};
use wamachine_core::{Hidden, SplitDit, Stream};

fn assert_same_hidden(a: &Hidden, b: &Hidden, what: &str) {
    for s in [Stream::Video, Stream::Action, Stream::Und] {
        assert_bitwise(a.get(s).unwrap(), b.get(s).unwrap(), &format!("{what} {s}"));
    }
}

#[test]
fn segments_equal_one_blocks_call_and_the_forward() {
    for dtype in [DType::F32, DType::BF16] {
        let model = golden_model(dtype);
        let (cond, input) = golden_call(&model);
        let (h0, ctx) = model.embed(&input, &cond).unwrap();
        let l = model.num_layers();
        let whole = model.blocks(h0.clone(), 0..l, &ctx, &cond).unwrap();
        // RR's head / probe / middle / tail at this depth, and every other 4-way split
        for (q, s, e) in [(1, 2, 3), (1, 3, 3), (0, 1, 4), (2, 2, 2)] {
            let mut h = h0.clone();
            for range in [0..q, q..s, s..e, e..l] {
                h = model.blocks(h, range, &ctx, &cond).unwrap();
            }
            assert_same_hidden(&h, &whole, &format!("{dtype:?} split [0,{q})[{q},{s})[{s},{e})[{e},{l})"));
        }
        let out = model.output(whole, &ctx, &cond).unwrap();
        let fwd = model.forward(&input, &cond).unwrap();
        assert_bitwise(&out.video, &fwd.video, "video velocity");
        assert_bitwise(&out.action_tokens, &fwd.action_tokens, "action tokens");
        // the condition is reusable: a second forward is bit-identical
        assert_bitwise(&model.forward(&input, &cond).unwrap().action, &fwd.action, "repeat forward");
    }
}

#[test]
fn layer_ranges_are_checked() {
    let model = golden_model(DType::F32);
    let (cond, input) = golden_call(&model);
    let (h0, ctx) = model.embed(&input, &cond).unwrap();
    let err = model.blocks(h0.clone(), 2..5, &ctx, &cond).unwrap_err();
    assert!(err.to_string().contains("outside 0..4"), "{err}");
    let only_video = Hidden::single(Stream::Video, h0.get(Stream::Video).unwrap().clone());
    let err = model.blocks(only_video, 0..1, &ctx, &cond).unwrap_err();
    assert!(err.to_string().contains("no action stream"), "{err}");
}
