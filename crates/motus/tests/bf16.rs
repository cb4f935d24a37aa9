//! The bf16 speed path (spec §7.1) on the golden model: stream dtypes as in the official bf16 run
//! and outputs close to the f32 goldens.

mod common;

use candle_core::DType;
use common::{golden, golden_call, golden_model, rel_l2};
use wamachine_core::{SplitDit, Stream};

#[test]
fn bf16_path_keeps_f32_streams_and_tracks_the_goldens() {
    let model = golden_model(DType::BF16);
    assert_eq!(model.dtype(), DType::BF16);
    let (cond, input) = golden_call(&model);
    assert_eq!(cond.und().dtype(), DType::BF16);
    let (h, ctx) = model.embed(&input, &cond).unwrap();
    assert_eq!(ctx.video().projection().dtype(), DType::F32);
    let h = model.blocks(h, 0..model.num_layers(), &ctx, &cond).unwrap();
    let dtypes: Vec<DType> =
        [Stream::Video, Stream::Action, Stream::Und].iter().map(|s| h.get(*s).unwrap().dtype()).collect();
    assert_eq!(dtypes, [DType::F32, DType::F32, DType::BF16]);
    let out = model.output(h, &ctx, &cond).unwrap();
    assert_eq!((out.video.dtype(), out.action.dtype()), (DType::F32, DType::BF16));
    let g = golden();
    let video = rel_l2(&out.video, g.tensor("out.video_velocity").unwrap());
    let action = rel_l2(&out.action, g.tensor("out.action_velocity").unwrap());
    println!("bf16 vs f32 goldens: video velocity {video:.3e}, action velocity {action:.3e}");
    assert!(video < 3e-2 && action < 3e-2, "video {video:.3e}, action {action:.3e}");
}
