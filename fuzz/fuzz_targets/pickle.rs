//! Arbitrary bytes as the `data.pkl` of a torch.save archive that has storage records `0`..`3`
//! (64 bytes each), so the pickle VM, the dict walker and the tensor views are reached directly.
#![no_main]

use std::io::{Cursor, Write};

use zip::write::SimpleFileOptions;
use zip::{CompressionMethod, ZipWriter};

mod common;

fn archive(pickle: &[u8]) -> Vec<u8> {
    let mut zip = ZipWriter::new(Cursor::new(Vec::new()));
    let options = SimpleFileOptions::default().compression_method(CompressionMethod::Stored);
    let mut add = |name: &str, bytes: &[u8]| {
        zip.start_file(name, options).expect("in-memory zip");
        zip.write_all(bytes).expect("in-memory zip");
    };
    add("archive/data.pkl", pickle);
    add("archive/byteorder", b"little");
    let storage: Vec<u8> = (0..64u8).collect();
    for key in ["0", "1", "2", "3"] {
        add(&format!("archive/data/{key}"), &storage);
    }
    zip.finish().expect("in-memory zip").into_inner()
}

libfuzzer_sys::fuzz_target!(|data: &[u8]| common::exercise(&archive(data)));
