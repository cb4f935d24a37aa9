//! Layer-split contract on the golden model: segments run back to back are bit-identical to
//! one `blocks(0..L)` call and to the monolithic forward, for both branches; the runtime
//! prefill equals the cache collected block by block.

mod common;

use candle_core::{DType, Device};
use common::{bits, check_segments, GOLDEN};
use wamachine_core::golden::Golden;
use wamachine_core::nn::{RopeAxis, RopeFreqs, RopePairing, RopeTable};
use wamachine_core::{LayerSplit, SplitDit, Stream};
use wamachine_fastwam::{verify::checkpoint_file, Config, FastWam, StepInput};

#[test]
fn segments_are_bit_identical_on_the_golden_model() {
    let golden = Golden::open(GOLDEN).unwrap();
    let cfg = Config::from_golden_json(golden.config()).unwrap();
    let model = FastWam::load(&cfg, checkpoint_file(&golden), DType::F32, &Device::Cpu).unwrap();
    let context =
        model.context(golden.tensor("in.context_text").unwrap(), golden.tensor("in.proprio").unwrap()).unwrap();
    let split = LayerSplit::new(1, 2, 3, 4).unwrap();

    let x = golden.tensor("video.x").unwrap().clone();
    let vcond = model.video_condition(&context, (3, 4, 8)).unwrap();
    check_segments(model.video(), &StepInput { latent: x, t: 882.3529 }, &vcond, split, Stream::Video);

    // prefill: the runtime path (last block only up to its K/V) equals the cache of a full pass
    let px = golden.tensor("prefill.x").unwrap();
    let cache = model.prefill(px, &vcond).unwrap();
    let (h0, step) = model.video().embed(&StepInput { latent: px.clone(), t: 0.0 }, &vcond).unwrap();
    let (_, kv) = model.video().blocks_with_kv(h0, 0..4, &step, &vcond).unwrap();
    assert_eq!(cache.num_layers(), 4);
    for (a, b) in cache.layers().iter().zip(&kv) {
        assert_eq!(bits(&a.k), bits(&b.k));
        assert_eq!(bits(&a.v), bits(&b.v));
    }

    // the chunk's RoPE table fixes the horizon; a table of another head dim is refused by name
    let wrong = RopeTable::positions_1d(
        RopeAxis { pairs: 3, theta: 10000.0 },
        &[0.0, 1.0],
        RopeFreqs::F64,
        RopePairing::Interleaved,
        &Device::Cpu,
    )
    .unwrap();
    let err = model.action().condition(&context, cache.clone(), &wrong).unwrap_err().to_string();
    assert!(err.contains("RoPE table has 3 pairs"), "{err}");
    let five = model.action().condition(&context, cache.clone(), &model.action().rope(5, &Device::Cpu).unwrap());
    assert_eq!(five.unwrap().horizon(), 5);

    let acond = model.action_condition(&context, cache).unwrap();
    let a = golden.tensor("action.x").unwrap().clone();
    check_segments(model.action(), &StepInput { latent: a, t: 833.3333 }, &acond, split, Stream::Action);
}
