//! Arbitrary bytes as a whole checkpoint file (seeded with torch.save zip archives).
#![no_main]

mod common;

libfuzzer_sys::fuzz_target!(|data: &[u8]| common::exercise(data));
