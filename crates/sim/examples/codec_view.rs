//! Writes a PNG comparing observations with their tiny-model latent reconstructions (top:
//! cameras, bottom: decoded codes): `cargo run -p wamachine-sim --example codec_view -- OUT.png`.

use wamachine_policy::dct::{DctCodec, LatentStats};
use wamachine_policy::Image;
use wamachine_sim::render::encode_png;
use wamachine_sim::tiny::TinySpec;
use wamachine_sim::{EpisodeSpec, Frame, Split, TaskConfig, World};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out = std::env::args().nth(1).ok_or("usage: codec_view OUT.png")?;
    let task = TaskConfig::reacher();
    let spec = TinySpec::shipped();
    let cfg = spec.cosmos_config(&task);
    let obs: Vec<_> = (0..4)
        .map(|i| World::new(&task, EpisodeSpec::of(Split::Heldout, i)).map(|w| w.observe()))
        .collect::<Result<_, _>>()?;
    let frames: Vec<&Frame> = obs.iter().flat_map(|o| [&o.image, &o.wrist]).collect();
    let images: Vec<Image> = frames.iter().map(|f| f.to_image()).collect();
    let stats = LatentStats::fit(spec.block, spec.dct_max_order, task.image_size, &images);
    let codec = DctCodec::new(&cfg, spec.block, spec.dct_max_order, task.image_size, stats)?;
    let decoded: Vec<Frame> =
        images.iter().map(|i| Frame::from_image(&codec.decode_image(&codec.encode_image(i)))).collect();
    let (w, h, top) = Frame::hstack(&frames, 2);
    let (_, _, bottom) = Frame::hstack(&decoded.iter().collect::<Vec<_>>(), 2);
    let mut rgb = top;
    rgb.extend(std::iter::repeat_n(255u8, 3 * w * 2));
    rgb.extend(bottom);
    let scale = 4;
    let mut big = Vec::new();
    for row in rgb.chunks(3 * w) {
        let wide: Vec<u8> = row.chunks(3).flat_map(|p| std::iter::repeat_n(p, scale).flatten().copied()).collect();
        for _ in 0..scale {
            big.extend(&wide);
        }
    }
    std::fs::write(&out, encode_png(w * scale, (2 * h + 2) * scale, &big))?;
    Ok(())
}
