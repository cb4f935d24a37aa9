//! Index of a safetensors file: the JSON header is parsed (and validated) by the `safetensors`
//! crate; each tensor is a byte range of the memory-mapped file, read only when asked for.

use candle_core::DType;
use safetensors::{Dtype, SafeTensors};

use super::error::CheckpointError;
use super::file::{Entry, Location, RawIndex, StoredDtype, TensorInfo};

/// Indexes the safetensors file `data` (the whole file).
pub(crate) fn index(file: &str, data: &[u8]) -> Result<RawIndex, CheckpointError> {
    let (header_len, metadata) = SafeTensors::read_metadata(data)
        .map_err(|e| CheckpointError::Corrupt { file: file.to_string(), what: format!("safetensors header: {e}") })?;
    // `read_metadata` checked that the header fits and that the offsets tile the data section
    let base = 8 + header_len;
    let entries = metadata
        .tensors()
        .into_iter()
        .map(|(key, info)| {
            let (start, end) = info.data_offsets;
            Entry {
                file_key: key,
                info: TensorInfo { dtype: dtype(info.dtype), shape: info.shape.clone() },
                loc: Location::Bytes { start: base + start, end: base + end },
            }
        })
        .collect();
    Ok(RawIndex { entries, skipped: Vec::new() })
}

fn dtype(dtype: Dtype) -> StoredDtype {
    match dtype {
        // bools are single bytes holding 0 or 1
        Dtype::BOOL => StoredDtype::Candle(DType::U8),
        // candle holds these sub-byte / scale-only types as opaque bytes without arithmetic
        Dtype::F4 | Dtype::F6_E2M3 | Dtype::F6_E3M2 | Dtype::F8_E8M0 => StoredDtype::Unsupported(format!("{dtype:?}")),
        other => match DType::try_from(other) {
            Ok(dtype) => StoredDtype::Candle(dtype),
            Err(_) => StoredDtype::Unsupported(format!("{other:?}")),
        },
    }
}
