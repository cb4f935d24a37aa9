//! [`KeyMap`]: the explicit list of operations that turns a file's keys into the model's keys.

use std::collections::btree_map::Entry as Slot;
use std::collections::{BTreeMap, BTreeSet};

use super::error::CheckpointError;
use super::file::{Alias, Checkpoint, Entry, Location, Skipped};

/// One key-mapping operation.
#[derive(Clone, Debug, PartialEq, Eq)]
enum Op {
    /// Keep only keys under `prefix.` and remove that prefix.
    Select(String),
    /// Prepend `prefix.`.
    AddPrefix(String),
    /// Drop keys matching a `*` glob, for a stated reason.
    Skip { pattern: String, reason: String },
    /// Rename an alias (a prefix ending in `.`, or one exact key) to its canonical name.
    Alias { from: String, to: String },
}

/// What happens to one key.
enum Route {
    Kept { key: String, via_alias: bool },
    Dropped { op: usize, key: String, reason: String },
}

/// An explicit, ordered list of key operations applied to every tensor key of a checkpoint.
///
/// The model sees one clean key tree mirroring its module tree; every entry of the file that is
/// not served is accounted for by a named rule ([`Checkpoint::skipped`]), never by leniency:
/// - [`select`](Self::select)`("net")` keeps the keys under `net.` (a flat prefix, or a sub-dict
///   of a nested pickle, which reads as the same dotted keys) and strips it; keys outside are
///   skipped, and selecting a prefix no key has is an error,
/// - [`add_prefix`](Self::add_prefix) prepends a prefix,
/// - [`skip`](Self::skip)`("*._extra_state", "TransformerEngine extra state")` drops keys matching
///   a glob (`*` matches any run of characters, dots included),
/// - [`alias`](Self::alias)`("video_module.video_model.", "video_model.")` renames keys under an
///   alias prefix (or one exact key, when `from` does not end in `.`) to the canonical name.
///   Entries that end up under one key must be the same tensor — sharing storage (same record,
///   offset, shape and strides) in a torch file, bitwise equal in a safetensors file — and are
///   served once; otherwise mapping fails with [`CheckpointError::AliasNotShared`].
///
/// Operations apply in order, each to the key as the previous ones left it.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct KeyMap {
    ops: Vec<Op>,
}

impl KeyMap {
    /// The identity mapping (keys as in the file).
    pub fn new() -> Self {
        Self::default()
    }

    /// Keeps only keys under `prefix.` (a trailing `.` may be given) and strips it.
    pub fn select(mut self, prefix: &str) -> Self {
        self.ops.push(Op::Select(prefix.trim_end_matches('.').to_string()));
        self
    }

    /// Prepends `prefix.` (a trailing `.` may be given) to every key.
    pub fn add_prefix(mut self, prefix: &str) -> Self {
        self.ops.push(Op::AddPrefix(prefix.trim_end_matches('.').to_string()));
        self
    }

    /// Drops keys matching the glob `pattern` (`*` = any characters), recording `reason`.
    pub fn skip(mut self, pattern: &str, reason: &str) -> Self {
        self.ops.push(Op::Skip { pattern: pattern.to_string(), reason: reason.to_string() });
        self
    }

    /// Serves keys under the alias prefix `from` (ending in `.`), or the one key `from`, as `to`.
    pub fn alias(mut self, from: &str, to: &str) -> Self {
        self.ops.push(Op::Alias { from: from.to_string(), to: to.to_string() });
        self
    }

    /// Cosmos Policy (spec cosmos-policy §7): the DiT under `net.`, served without the prefix;
    /// TransformerEngine `_extra_state`, the `accum_*` training counters and the recomputed RoPE
    /// buffers `pos_embedder.*` skipped. Keys outside `net.` (`net_ema.*`) are skipped.
    pub fn cosmos_policy() -> Self {
        Self::new()
            .select("net")
            .skip("*._extra_state", "TransformerEngine extra state")
            .skip("accum_*", "training counter")
            .skip("pos_embedder.*", "RoPE buffer, recomputed (spec §7)")
    }

    /// Fast-WAM (spec fast-wam-idm §7.1): the payload's `mot` and `proprio_encoder` dicts,
    /// flattened to `mot.mixtures.{video,action}.…` and `proprio_encoder.{weight,bias}`, are the
    /// model's names; `step` and `torch_dtype` are not tensors and are skipped by the reader.
    pub fn fastwam() -> Self {
        Self::new()
    }

    /// Motus (spec motus §8), for `mp_rank_00_model_states.pt`: the `module` dict, with the helper
    /// modules' alias prefixes and the tied `lm_head` collapsed onto the canonical keys
    /// (`video_model.wan_model.*`, `vlm_model.model.*`, `action_expert.*`, `und_expert.*`).
    pub fn motus() -> Self {
        Self::new()
            .select("module")
            .alias("video_module.video_model.", "video_model.")
            .alias("action_module.video_model.", "video_model.")
            .alias("und_module.vlm_model.", "vlm_model.")
            .alias("action_module.vlm_model.", "vlm_model.")
            .alias("und_module.und_expert.", "und_expert.")
            .alias("action_module.action_expert.", "action_expert.")
            .alias("vlm_model.lm_head.weight", "vlm_model.model.language_model.embed_tokens.weight")
    }

    /// The key `key` of a file is served under, or `None` when a rule drops it. Pure name
    /// mapping (no storage checks), e.g. to compare a spec's key list with a model's requests.
    pub fn map_key(&self, key: &str) -> Option<String> {
        match self.route(key) {
            Route::Kept { key, .. } => Some(key),
            Route::Dropped { .. } => None,
        }
    }

    fn route(&self, key: &str) -> Route {
        let mut key = key.to_string();
        let mut via_alias = false;
        for (op, rule) in self.ops.iter().enumerate() {
            match rule {
                Op::Select(prefix) => match key.strip_prefix(prefix.as_str()) {
                    Some(rest) if rest.starts_with('.') => key = rest[1..].to_string(),
                    _ => {
                        let reason = format!("outside `{prefix}.`");
                        return Route::Dropped { op, key, reason };
                    }
                },
                Op::AddPrefix(prefix) => key = format!("{prefix}.{key}"),
                Op::Skip { pattern, reason } => {
                    if glob(pattern, &key) {
                        let reason = format!("{reason} (`{pattern}`)");
                        return Route::Dropped { op, key, reason };
                    }
                }
                Op::Alias { from, to } => {
                    let renamed = if from.ends_with('.') {
                        key.strip_prefix(from.as_str()).map(|rest| format!("{to}{rest}"))
                    } else {
                        (key == *from).then(|| to.clone())
                    };
                    if let Some(renamed) = renamed {
                        key = renamed;
                        via_alias = true;
                    }
                }
            }
        }
        Route::Kept { key, via_alias }
    }

    /// Maps the tensors of `ckpt` (see the type docs for the rules and errors).
    pub(crate) fn apply(&self, mut ckpt: Checkpoint) -> Result<Checkpoint, CheckpointError> {
        let file = ckpt.file().to_string();
        let mut kept: BTreeMap<String, (Entry, bool)> = BTreeMap::new();
        let mut passed = vec![false; self.ops.len()];
        let mut dropped_at: BTreeMap<usize, BTreeSet<String>> = BTreeMap::new();
        for (_, entry) in std::mem::take(&mut ckpt.tensors) {
            match self.route(&entry.file_key) {
                Route::Dropped { op, key, reason } => {
                    passed[..op].iter_mut().for_each(|p| *p = true);
                    let top = key.split('.').next().unwrap_or_default().to_string();
                    dropped_at.entry(op).or_default().insert(top);
                    ckpt.skipped.push(Skipped { key: entry.file_key, reason });
                }
                Route::Kept { key, via_alias } => {
                    passed.iter_mut().for_each(|p| *p = true);
                    if via_alias {
                        ckpt.aliases.push(Alias { alias: entry.file_key.clone(), canonical: key.clone() });
                    }
                    match kept.entry(key) {
                        Slot::Vacant(slot) => {
                            slot.insert((entry, via_alias));
                        }
                        Slot::Occupied(mut slot) => {
                            // only alias rules make two keys meet (select, prefix and skip
                            // keep distinct keys distinct)
                            let (first, first_via_alias) = slot.get();
                            let (alias, canonical) = if via_alias { (&entry, first) } else { (first, &entry) };
                            if let Err(why) = same_tensor(&ckpt, alias, canonical) {
                                return Err(CheckpointError::AliasNotShared {
                                    file,
                                    alias: alias.file_key.clone(),
                                    canonical: canonical.file_key.clone(),
                                    why,
                                });
                            }
                            if *first_via_alias && !via_alias {
                                // keep the canonical entry's file key for messages
                                slot.insert((entry, false));
                            }
                        }
                    }
                }
            }
        }
        for (op, rule) in self.ops.iter().enumerate() {
            if let (Op::Select(prefix), false) = (rule, passed[op]) {
                return Err(CheckpointError::SubDictNotFound {
                    file,
                    prefix: prefix.clone(),
                    available: dropped_at.remove(&op).unwrap_or_default().into_iter().collect(),
                });
            }
        }
        ckpt.tensors = kept.into_iter().map(|(k, (e, _))| (k, e)).collect();
        Ok(ckpt)
    }
}

/// `Ok` when `a` and `b` are one tensor: the same storage view (torch) or equal bytes
/// (safetensors); otherwise how they differ.
fn same_tensor(ckpt: &Checkpoint, a: &Entry, b: &Entry) -> Result<(), String> {
    if a.info != b.info {
        return Err(format!("{:?} {:?} vs {:?} {:?}", a.info.dtype, a.info.shape, b.info.dtype, b.info.shape));
    }
    match (&a.loc, &b.loc) {
        (Location::View { .. }, Location::View { .. }) if a.loc == b.loc => Ok(()),
        (Location::View { storage: sa, start: oa, .. }, Location::View { storage: sb, start: ob, .. }) => {
            Err(format!("storage record `{sa}` at byte {oa} vs record `{sb}` at byte {ob}"))
        }
        (Location::Bytes { .. }, Location::Bytes { .. }) => {
            let bytes_a = ckpt.bytes_of(&a.file_key, a).map_err(|e| e.to_string())?;
            let bytes_b = ckpt.bytes_of(&b.file_key, b).map_err(|e| e.to_string())?;
            if bytes_a == bytes_b {
                Ok(())
            } else {
                Err("their bytes differ".into())
            }
        }
        _ => Err("stored differently".into()),
    }
}

/// Glob match where `*` matches any (possibly empty) run of characters.
fn glob(pattern: &str, text: &str) -> bool {
    let (p, t) = (pattern.as_bytes(), text.as_bytes());
    let (mut pi, mut ti) = (0, 0);
    let mut star: Option<(usize, usize)> = None;
    while ti < t.len() {
        if pi < p.len() && p[pi] == b'*' {
            star = Some((pi, ti));
            pi += 1;
        } else if pi < p.len() && p[pi] == t[ti] {
            pi += 1;
            ti += 1;
        } else if let Some((sp, st)) = star {
            pi = sp + 1;
            ti = st + 1;
            star = Some((sp, st + 1));
        } else {
            return false;
        }
    }
    p[pi..].iter().all(|&c| c == b'*')
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn glob_matches_like_shell_star() {
        assert!(glob("*._extra_state", "blocks.0.self_attn.q_norm._extra_state"));
        assert!(!glob("*._extra_state", "blocks.0._extra_state_x"));
        assert!(glob("accum_*", "accum_iteration"));
        assert!(!glob("accum_*", "net.accum_iteration"));
        assert!(glob("pos_embedder.*", "pos_embedder.seq"));
        assert!(glob("*", ""));
        assert!(glob("a*b*c", "a.x.b.y.c"));
        assert!(!glob("a*b*c", "a.x.b.y.d"));
        assert!(glob("exact", "exact"));
        assert!(!glob("exact", "exact."));
    }

    #[test]
    fn cosmos_names() {
        let map = KeyMap::cosmos_policy();
        assert_eq!(map.map_key("net.blocks.3.mlp.layer1.weight").as_deref(), Some("blocks.3.mlp.layer1.weight"));
        assert_eq!(map.map_key("net.blocks.3.self_attn.q_norm._extra_state"), None);
        assert_eq!(map.map_key("net.accum_iteration"), None);
        assert_eq!(map.map_key("net.pos_embedder.seq"), None);
        assert_eq!(map.map_key("net_ema.blocks.3.mlp.layer1.weight"), None);
        assert_eq!(map.map_key("net"), None);
    }

    #[test]
    fn motus_names() {
        let map = KeyMap::motus();
        let canonical = "vlm_model.model.language_model.embed_tokens.weight";
        for alias in [
            "module.vlm_model.model.language_model.embed_tokens.weight",
            "module.und_module.vlm_model.model.language_model.embed_tokens.weight",
            "module.action_module.vlm_model.model.language_model.embed_tokens.weight",
            "module.vlm_model.lm_head.weight",
            "module.und_module.vlm_model.lm_head.weight",
        ] {
            assert_eq!(map.map_key(alias).as_deref(), Some(canonical), "{alias}");
        }
        assert_eq!(
            map.map_key("module.action_module.video_model.wan_model.head.head.bias").as_deref(),
            Some("video_model.wan_model.head.head.bias")
        );
        assert_eq!(map.map_key("global_steps"), None);
        // an exact-key alias does not rename longer keys
        assert_eq!(
            map.map_key("module.vlm_model.lm_head.weight_scale").as_deref(),
            Some("vlm_model.lm_head.weight_scale")
        );
    }

    #[test]
    fn prefixes_and_trailing_dots() {
        let map = KeyMap::new().select("mot.").add_prefix("model.");
        assert_eq!(map.map_key("mot.a.b").as_deref(), Some("model.a.b"));
        assert_eq!(map.map_key("motx.a"), None);
    }
}
