//! wamachine-core: checkpoint loading, the layer-split DiT contract and the DiT building blocks
//! shared by more than one model.
pub mod checkpoint;
