//! Synthetic raw observations for the tiny policies: deterministic 8-bit camera frames that
//! change with the control step, and robot states inside the statistics' ranges.

#![allow(dead_code)]

use wamachine_policy::{Image, RawObservation};

/// An RGB frame `h × w` whose pattern moves with `step`.
pub fn frame(h: usize, w: usize, step: usize, salt: usize) -> Image {
    let data: Vec<u8> = (0..h * w * 3)
        .map(|i| {
            let (p, c) = (i / 3, i % 3);
            let (y, x) = (p / w, p % w);
            ((x * 7 + y * 13 + c * 50 + step * 9 + salt * 31) % 256) as u8
        })
        .collect();
    Image::from_u8(h, w, 3, &data).unwrap()
}

pub fn state(dims: usize, step: usize) -> Vec<f64> {
    (0..dims).map(|i| 0.3 * ((i + step) as f64 * 0.7).sin()).collect()
}

pub fn cosmos_obs(step: usize) -> RawObservation {
    RawObservation::new(state(9, step))
        .with_camera("primary", frame(40, 40, step, 0))
        .with_camera("wrist", frame(40, 40, step, 1))
}

pub fn fastwam_obs(step: usize) -> RawObservation {
    RawObservation::new(state(8, step))
        .with_camera("primary", frame(72, 72, step, 0))
        .with_camera("wrist", frame(72, 72, step, 1))
}

pub fn motus_obs(step: usize) -> RawObservation {
    RawObservation::new(state(14, step))
        .with_camera("head", frame(24, 32, step, 0))
        .with_camera("left_wrist", frame(24, 32, step, 1))
        .with_camera("right_wrist", frame(24, 32, step, 2))
}
