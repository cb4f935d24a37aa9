//! Writes a PNG filmstrip of one expert episode (primary camera on top, wrist camera below,
//! one column per chunk): `cargo run -p wamachine-sim --example filmstrip -- OUT.png [INDEX]`.

use wamachine_sim::render::encode_png;
use wamachine_sim::{EpisodeSpec, Expert, Frame, Split, TaskConfig, World};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out = std::env::args().nth(1).ok_or("usage: filmstrip OUT.png [INDEX]")?;
    let index: u64 = std::env::args().nth(2).map(|s| s.parse()).transpose()?.unwrap_or(0);
    let cfg = TaskConfig::reacher();
    let spec = EpisodeSpec::of(Split::Heldout, index);
    let mut world = World::new(&cfg, spec)?;
    let expert = Expert::default();
    let (mut primary, mut wrist) = (Vec::new(), Vec::new());
    loop {
        let obs = world.observe();
        primary.push(obs.image);
        wrist.push(obs.wrist);
        if world.done() {
            break;
        }
        let chunk = expert.plan(&cfg, world.agent_position(), world.agent_velocity(), world.target_position(spec.goal));
        for a in chunk {
            if world.step(a).done {
                break;
            }
        }
    }
    let (w, h, top) = Frame::hstack(&primary.iter().collect::<Vec<_>>(), 2);
    let (_, _, bottom) = Frame::hstack(&wrist.iter().collect::<Vec<_>>(), 2);
    let mut rgb = top;
    rgb.extend(std::iter::repeat_n(255u8, 3 * w * 2));
    rgb.extend(bottom);
    let height = 2 * h + 2;
    let scale = 4;
    let mut big = Vec::with_capacity(rgb.len() * scale * scale);
    for row in rgb.chunks(3 * w) {
        let wide: Vec<u8> = row.chunks(3).flat_map(|p| std::iter::repeat_n(p, scale).flatten().copied()).collect();
        for _ in 0..scale {
            big.extend(&wide);
        }
    }
    std::fs::write(&out, encode_png(w * scale, height * scale, &big))?;
    println!(
        "{:?}: success {} at step {:?}, {} observations -> {out}",
        spec.goal,
        world.success(),
        world.success_step(),
        primary.len()
    );
    Ok(())
}
