//! Compiles the top-level `kernels/*.cu` to PTX with `$NVCC` (CUDA 13.0, `-arch=compute_90`), only
//! when the `cuda` feature is on; `src/nn/cuda_kernels.rs` embeds the PTX and the driver
//! JIT-compiles it at first use. CPU builds (CI) never run nvcc.
use std::{env, path::PathBuf, process::Command};

fn main() {
    let kernels = PathBuf::from(env::var("CARGO_MANIFEST_DIR").unwrap()).join("../../kernels");
    println!("cargo:rerun-if-changed={}", kernels.display());
    println!("cargo:rerun-if-env-changed=NVCC");
    println!("cargo:rerun-if-env-changed=WAMACHINE_PTX_ARCH");
    if env::var_os("CARGO_FEATURE_CUDA").is_none() {
        return;
    }
    let out = PathBuf::from(env::var("OUT_DIR").unwrap());
    let nvcc = env::var("NVCC").unwrap_or_else(|_| "nvcc".into());
    let arch = env::var("WAMACHINE_PTX_ARCH").unwrap_or_else(|_| "compute_90".into());
    let mut files: Vec<PathBuf> = std::fs::read_dir(&kernels)
        .unwrap_or_else(|e| panic!("reading {}: {e}", kernels.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().and_then(|e| e.to_str()) == Some("cu"))
        .collect();
    files.sort();
    for src in files {
        println!("cargo:rerun-if-changed={}", src.display());
        let stem = src.file_stem().unwrap().to_str().unwrap().to_string();
        let ptx = out.join(format!("{stem}.ptx"));
        let status = Command::new(&nvcc)
            .args(["--ptx", "-O3", "-std=c++17", "-lineinfo"])
            .arg(format!("-arch={arch}"))
            .arg("-o")
            .arg(&ptx)
            .arg(&src)
            .status()
            .unwrap_or_else(|e| panic!("running {nvcc} (source shared/gpu/env.sh first): {e}"));
        assert!(status.success(), "nvcc failed on {}", src.display());
    }
}
