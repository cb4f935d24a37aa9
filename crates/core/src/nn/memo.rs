//! Values a model builds once per key and keeps (RoPE tables per patch grid, time rows per
//! timestep vector): on a GPU each build is a host upload, and a captured CUDA graph may read
//! only what was built before the capture.

use std::collections::HashMap;
use std::hash::Hash;
use std::sync::{Arc, Mutex};

use candle_core::Result;

/// Kept values by key, at most `limit` of them (then the store starts over); clones share the
/// store.
#[derive(Clone, Debug)]
pub struct Memo<K, V> {
    kept: Arc<Mutex<HashMap<K, V>>>,
    limit: usize,
}

impl<K: Eq + Hash, V: Clone> Memo<K, V> {
    pub fn new(limit: usize) -> Self {
        Self { kept: Arc::default(), limit }
    }

    /// The kept value of `key`, or `build()` kept for the next call.
    pub fn get_or_build(&self, key: K, build: impl FnOnce() -> Result<V>) -> Result<V> {
        let mut kept = self.kept.lock().map_err(|_| candle_core::Error::Msg("memo: poisoned".into()))?;
        if let Some(v) = kept.get(&key) {
            return Ok(v.clone());
        }
        let v = build()?;
        if kept.len() >= self.limit {
            kept.clear();
        }
        kept.insert(key, v.clone());
        Ok(v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builds_once_per_key_and_starts_over_at_the_limit() {
        let memo = Memo::new(2);
        let builds = std::cell::Cell::new(0);
        let get = |k: u32| {
            memo.get_or_build(k, || {
                builds.set(builds.get() + 1);
                Ok(k * 10)
            })
            .unwrap()
        };
        assert_eq!((get(1), get(1), get(2)), (10, 10, 20));
        assert_eq!(get(3), 30); // the store was full: it starts over with 3
        assert_eq!(get(1), 10);
        assert_eq!(builds.get(), 4);
        assert_eq!(memo.clone().get_or_build(3, || Ok(0)).unwrap(), 30, "clones share the store");
    }
}
