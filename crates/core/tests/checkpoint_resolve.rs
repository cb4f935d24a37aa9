//! Checkpoint specs: local paths and the local Hugging Face cache (a fake cache in a temp dir).
//! One test function, because it sets process environment variables.

use std::fs;
use std::path::Path;

use wamachine_core::checkpoint::{hf_cache_dir, resolve, resolve_in, CheckpointError};

/// `models--{owner}--{name}/refs/main` → `snapshots/{hash}/` with the given files.
fn fake_repo(cache: &Path, repo: &str, files: &[&str]) {
    let dir = cache.join(format!("models--{}", repo.replace('/', "--")));
    let hash = "0123456789abcdef0123456789abcdef01234567";
    fs::create_dir_all(dir.join("refs")).unwrap();
    fs::write(dir.join("refs/main"), hash).unwrap();
    for file in files {
        let path = dir.join("snapshots").join(hash).join(file);
        fs::create_dir_all(path.parent().unwrap()).unwrap();
        fs::write(path, b"x").unwrap();
    }
}

#[test]
fn specs_resolve_to_paths_and_cached_files() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("hub");
    fake_repo(
        &cache,
        "nvidia/Cosmos-Policy-LIBERO-Predict2-2B",
        &["Cosmos-Policy-LIBERO-Predict2-2B.pt", "libero_dataset_statistics.json"],
    );
    fake_repo(&cache, "yuanty/fastwam", &["libero_uncond_2cam224.pt", "robotwin_uncond_3cam_384.pt"]);
    fake_repo(&cache, "motus-robotics/Motus_robotwin2", &["ckpt/mp_rank_00_model_states.pt", "config.json"]);

    // HF-ID:file, HF-ID with a single checkpoint (found in a sub-directory)
    let cosmos =
        resolve_in("nvidia/Cosmos-Policy-LIBERO-Predict2-2B:Cosmos-Policy-LIBERO-Predict2-2B.pt", &cache).unwrap();
    assert!(cosmos.ends_with("snapshots/0123456789abcdef0123456789abcdef01234567/Cosmos-Policy-LIBERO-Predict2-2B.pt"));
    assert_eq!(resolve_in("nvidia/Cosmos-Policy-LIBERO-Predict2-2B", &cache).unwrap(), cosmos);
    let motus = resolve_in("motus-robotics/Motus_robotwin2", &cache).unwrap();
    assert!(motus.ends_with("ckpt/mp_rank_00_model_states.pt"), "{}", motus.display());

    // a local file and a local directory with one checkpoint
    assert_eq!(resolve_in(cosmos.to_str().unwrap(), &cache).unwrap(), cosmos);
    assert_eq!(resolve_in(motus.parent().unwrap().to_str().unwrap(), &cache).unwrap(), motus);

    // ambiguity and absence are clear errors
    let err = resolve_in("yuanty/fastwam", &cache).unwrap_err();
    assert!(
        err.to_string()
            .contains("2 checkpoint files (libero_uncond_2cam224.pt, robotwin_uncond_3cam_384.pt); name one"),
        "{err}"
    );
    let err = resolve_in("yuanty/fastwam:missing.pt", &cache).unwrap_err();
    assert!(
        matches!(&err, CheckpointError::NotCached { why, .. } if why.contains("`missing.pt` is not in snapshot")),
        "{err}"
    );
    let err = resolve_in("nobody/nothing:x.pt", &cache).unwrap_err();
    assert!(
        matches!(&err, CheckpointError::NotCached { why, .. } if why.contains("no snapshot of `nobody/nothing`")),
        "{err}"
    );
    assert!(err.to_string().starts_with("`nobody/nothing:x.pt` is neither a file nor in the local Hugging Face cache"));
    let err = resolve_in("no/such/file.pt", &cache).unwrap_err();
    assert!(matches!(err, CheckpointError::Io { .. }), "{err}");

    // the environment picks the cache: HF_HUB_CACHE over HF_HOME/hub
    std::env::remove_var("HF_HUB_CACHE");
    std::env::set_var("HF_HOME", tmp.path());
    assert_eq!(hf_cache_dir().unwrap(), cache);
    assert_eq!(resolve("nvidia/Cosmos-Policy-LIBERO-Predict2-2B").unwrap(), cosmos);
    std::env::set_var("HF_HUB_CACHE", tmp.path().join("elsewhere"));
    assert_eq!(hf_cache_dir().unwrap(), tmp.path().join("elsewhere"));
    assert!(matches!(resolve("nvidia/Cosmos-Policy-LIBERO-Predict2-2B"), Err(CheckpointError::NotCached { .. })));
}
