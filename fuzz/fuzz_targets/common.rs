//! Shared by the fuzz targets: everything a loaded checkpoint offers must work or fail cleanly.

use candle_core::Device;
use wamachine_core::checkpoint::{Checkpoint, KeyMap};

/// Opens `bytes` and, when that succeeds, reads every tensor and applies every ready-made key map.
pub fn exercise(bytes: &[u8]) {
    let Ok(ckpt) = Checkpoint::from_bytes("fuzz", bytes.to_vec()) else { return };
    let keys: Vec<String> = ckpt.keys().map(str::to_string).collect();
    for key in &keys {
        let _ = ckpt.info(key);
        let _ = ckpt.raw_bytes(key);
        let _ = ckpt.get(key, &Device::Cpu);
    }
    for map in [KeyMap::cosmos_policy(), KeyMap::motus(), KeyMap::new().alias("a", "b").alias("b.", "")] {
        let Ok(ckpt) = Checkpoint::from_bytes("fuzz", bytes.to_vec()) else { return };
        if let Ok(mapped) = ckpt.map(&map) {
            let _ = mapped.keys().map(|k| mapped.get(k, &Device::Cpu)).count();
        }
    }
}
