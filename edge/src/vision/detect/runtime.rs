//! Loading ONNX Runtime once per process from the library `scripts/setup` installs.
//!
//! ort is built with `load-dynamic`: nothing is linked at build time, and a missing
//! library must be a clear error, never the panic `ort::init().build()` gives.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use ort::environment::Environment;

/// Where `scripts/setup` puts the library, relative to the repository root; used
/// when `ORT_DYLIB_PATH` is unset.
pub const DEFAULT_DYLIB: &str = ".deps/onnxruntime/libonnxruntime.so";

/// Why ONNX Runtime could not be started.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    #[error(
        "onnx runtime library not found at {path} (from {origin}); run scripts/setup to install it \
         into .deps/onnxruntime, or point ORT_DYLIB_PATH at a libonnxruntime.so >= 1.31"
    )]
    Missing { path: PathBuf, origin: &'static str },
    #[error("onnx runtime library at {path} could not be loaded: {source}; rerun scripts/setup")]
    Load {
        path: PathBuf,
        source: ort::LoadDynamicError,
    },
    #[error("onnx runtime environment could not be created: {0}")]
    Environment(#[from] ort::Error),
}

static ENVIRONMENT: Mutex<Option<Environment>> = Mutex::new(None);

/// The library path: `ORT_DYLIB_PATH` if set (cargo sets it from .cargo/config.toml
/// for `cargo run` and tests), else the checkout's library the binary was built with
/// (the same setting, recorded at build time) when it is still there, so
/// `target/release/seatrack` runs from any directory, else [`DEFAULT_DYLIB`] under
/// the working directory.
pub fn dylib_path() -> (PathBuf, &'static str) {
    match std::env::var_os("ORT_DYLIB_PATH") {
        Some(p) if !p.is_empty() => (PathBuf::from(p), "ORT_DYLIB_PATH"),
        _ => match option_env!("ORT_DYLIB_PATH")
            .map(PathBuf::from)
            .filter(|p| p.is_file())
        {
            Some(built_with) => (built_with, "the checkout seatrack was built in"),
            None => (PathBuf::from(DEFAULT_DYLIB), "the default path"),
        },
    }
}

/// The process-wide ONNX Runtime environment, loading the library from
/// [`dylib_path`] on first use.
pub fn environment() -> Result<Environment, RuntimeError> {
    let (path, origin) = dylib_path();
    environment_from(&path, origin)
}

/// As [`environment`], from an explicit library path. Once a library is loaded the
/// process keeps it; later calls reuse the environment whatever path they name, but
/// still refuse a path that does not exist.
pub fn environment_from(path: &Path, origin: &'static str) -> Result<Environment, RuntimeError> {
    if !path.is_file() {
        return Err(RuntimeError::Missing {
            path: path.to_path_buf(),
            origin,
        });
    }
    // A poisoned lock only means another thread panicked mid-initialisation; the
    // Option inside is still either None or a whole environment.
    let mut slot = ENVIRONMENT
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    if let Some(env) = slot.as_ref() {
        return Ok(env.clone());
    }
    let builder = ort::init_from(path).map_err(|source| RuntimeError::Load {
        path: path.to_path_buf(),
        source,
    })?;
    let env = builder.with_name("seatrack").build()?;
    *slot = Some(env.clone());
    Ok(env)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_library_is_a_clear_error_naming_setup() {
        let err =
            environment_from(Path::new("/nonexistent/libonnxruntime.so"), "a test").unwrap_err();
        let message = err.to_string();
        assert!(matches!(err, RuntimeError::Missing { .. }));
        assert!(
            message.contains("scripts/setup") && message.contains("/nonexistent/libonnxruntime.so"),
            "{message}"
        );
    }

    #[test]
    fn installed_library_loads() {
        let env = environment();
        assert!(
            env.is_ok(),
            "{}",
            env.err().map(|e| e.to_string()).unwrap_or_default()
        );
    }
}
