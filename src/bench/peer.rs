//! The Python peers every bench runs beside Gallop: where the checkout is, one Python with
//! each peer's packages (the bench venv, made on first use), one way to run a peer script,
//! and the median every bench reports.
use anyhow::{Context, Result, bail};
use gallop_sim::robot::LITE3_URDF;
use std::path::{Path, PathBuf};
use std::process::Command;

/// The checkout the benches read `bench/` and `configs/` from: where the binary was built,
/// or `GALLOP_ROOT` (a binary carried to another machine, e.g. a GPU one).
pub fn root() -> PathBuf {
    std::env::var_os("GALLOP_ROOT")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")))
}

/// Whether `py` imports `module`, asked quietly (a missing one is expected on a first run:
/// its traceback is not for the user).
fn imports(py: &Path, module: &str) -> bool {
    Command::new(py)
        .args(["-c", &format!("import {module}")])
        .output()
        .is_ok_and(|o| o.status.success())
}

/// The `packages` that `py` cannot import.
fn missing<'a>(py: &Path, packages: &[&'a str]) -> Vec<&'a str> {
    packages.iter().copied().filter(|p| !imports(py, p)).collect()
}

/// The peers' Python with `packages` (PyPI names that are also their module names)
/// importable: `GALLOP_BENCH_PYTHON` when set (one with the packages already, e.g. a CUDA
/// torch), else the bench venv (`target/bench-venv`), created on first use, with the
/// packages it lacks installed from PyPI and named before they are.
pub fn python(root: &Path, packages: &[&str]) -> Result<PathBuf> {
    if let Some(py) = std::env::var_os("GALLOP_BENCH_PYTHON") {
        let py = PathBuf::from(py);
        let missing = missing(&py, packages);
        if !missing.is_empty() {
            bail!("GALLOP_BENCH_PYTHON={}: cannot import {}", py.display(), missing.join(", "));
        }
        return Ok(py);
    }
    let venv = root.join("target/bench-venv");
    let py = venv.join("bin/python");
    if !py.exists() {
        eprintln!("bench: creating {} for the peers (first run only)...", venv.display());
        if !Command::new("python3").args(["-m", "venv"]).arg(&venv).status()?.success() {
            bail!("could not create {}", venv.display());
        }
    }
    let missing = missing(&py, packages);
    if !missing.is_empty() {
        let big = if missing.contains(&"torch") { " (torch is ~5 GB)" } else { "" };
        eprintln!(
            "bench: installing {} from PyPI into {} (first run only){big}...",
            missing.join(", "),
            venv.display()
        );
        if !Command::new(venv.join("bin/pip"))
            .args(["install", "-q"])
            .args(&missing)
            .status()?
            .success()
        {
            bail!("could not install {} into {}", missing.join(", "), venv.display());
        }
    }
    Ok(py)
}

/// Runs `bench/<script>` from the venv with `args` (as a JSON file) and parses the JSON
/// line it prints. The packages the scripts need: mujoco, and onnxruntime for the
/// fidelity peer's policies.
pub fn run_peer(root: &Path, script: &str, args: &serde_json::Value) -> Result<serde_json::Value> {
    let py = python(root, &["mujoco", "onnxruntime"])?;
    let file = tempfile::Builder::new().prefix("gallop-peer-").suffix(".json").tempfile()?;
    std::fs::write(file.path(), args.to_string())?;
    let out = Command::new(py)
        .arg(root.join("bench").join(script))
        .arg(format!("@{}", file.path().display()))
        .output()
        .with_context(|| format!("run bench/{script}"))?;
    if !out.status.success() {
        bail!("bench/{script} failed: {}", String::from_utf8_lossy(&out.stderr));
    }
    serde_json::from_slice(&out.stdout).with_context(|| format!("bench/{script}: its output"))
}

/// Gallop's URDF in a temporary file, for the peers.
pub fn urdf_file() -> Result<tempfile::NamedTempFile> {
    let f = tempfile::Builder::new().prefix("gallop-lite3-").suffix(".urdf").tempfile()?;
    std::fs::write(f.path(), LITE3_URDF)?;
    Ok(f)
}

/// The median of `v` (the upper one for an even count); every bench reports these.
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}
