//! Where the ONNX Runtime shared library comes from.
//!
//! `ort` loads `libonnxruntime.so` at run time (its build-time download reaches a CDN this
//! network does not). The library is looked for, in order: a path given explicitly (the
//! service's `onnxruntime`, eval's `--onnxruntime`), `$ORT_DYLIB_PATH`, and the copy that
//! `scripts/setup-ort` (or [`fetch`]) keeps under `~/.cache/fleetrl/onnxruntime-<version>/`.
//! [`fetch`] installs that copy from the PyPI `onnxruntime` wheel with `pip`, the same steps as
//! `scripts/setup-ort`, so `fleetrl eval` on a fresh machine can show the learned policy without
//! a set-up step.

use std::path::{Path, PathBuf};
use std::process::Command;

/// Environment variable naming the ONNX Runtime shared library (`libonnxruntime.so`, >= 1.31).
pub const DYLIB_ENV: &str = "ORT_DYLIB_PATH";

/// The `onnxruntime` version pinned in `training/requirements.txt`: the library `scripts/setup-ort`
/// installs and [`fetch`] fetches.
pub fn pinned_version() -> &'static str {
    const REQUIREMENTS: &str = include_str!("../../training/requirements.txt");
    REQUIREMENTS
        .lines()
        .find_map(|l| l.trim().strip_prefix("onnxruntime=="))
        .map(|v| v.split_whitespace().next().unwrap_or(v))
        .expect("training/requirements.txt pins onnxruntime==VERSION")
}

/// `~/.cache/fleetrl` (`$HOME` unset: none).
pub fn cache_dir() -> Option<PathBuf> {
    let home = std::env::var_os("HOME").filter(|h| !h.is_empty())?;
    Some(PathBuf::from(home).join(".cache").join("fleetrl"))
}

/// Where `scripts/setup-ort` and [`fetch`] keep the pinned library.
pub fn cached_path() -> Option<PathBuf> {
    let v = pinned_version();
    Some(
        cache_dir()?
            .join(format!("onnxruntime-{v}"))
            .join(format!("libonnxruntime.so.{v}")),
    )
}

/// Where the library is: `explicit`, else `$ORT_DYLIB_PATH`, else the cached copy when it
/// exists. `None`: nothing configured and nothing cached.
pub fn locate(explicit: Option<&Path>) -> Option<PathBuf> {
    if let Some(p) = explicit {
        return Some(p.to_path_buf());
    }
    if let Some(p) = std::env::var_os(DYLIB_ENV).filter(|p| !p.is_empty()) {
        return Some(PathBuf::from(p));
    }
    cached_path().filter(|p| p.is_file())
}

/// How to get the library, in one sentence (for messages).
pub fn how_to_get() -> String {
    format!(
        "run scripts/setup-ort (it fetches the onnxruntime {} wheel from PyPI into \
         ~/.cache/fleetrl, where fleetrl finds it), or set {DYLIB_ENV} to a libonnxruntime.so >= 1.31",
        pinned_version()
    )
}

#[derive(Debug, thiserror::Error)]
pub enum FetchError {
    #[error("$HOME is not set: nowhere to keep the library")]
    NoHome,
    #[error("{step}: {message}")]
    Step { step: &'static str, message: String },
}

/// Installs the pinned library into [`cached_path`] with `python3 -m pip download` (PyPI's
/// `onnxruntime` wheel, ~30 MB) and returns its path; an existing copy is returned as it is.
/// Concurrent callers (and `scripts/setup-ort`) take the same lock file, so one fetches and the
/// others reuse its copy. `progress` is told once before the download starts.
///
/// # Errors
/// No `$HOME`; no `python3` or `pip`; the download or the extraction failed.
pub fn fetch(progress: &dyn Fn(&str)) -> Result<PathBuf, FetchError> {
    let lib = cached_path().ok_or(FetchError::NoHome)?;
    let dir = lib.parent().expect("a file in a folder");
    let io = |step: &'static str| {
        move |e: std::io::Error| FetchError::Step {
            step,
            message: e.to_string(),
        }
    };
    std::fs::create_dir_all(dir).map_err(io("creating the cache folder"))?;
    let lock_path = PathBuf::from(format!("{}.lock", dir.display()));
    let lock = std::fs::File::create(&lock_path).map_err(io("opening the lock file"))?;
    lock.lock().map_err(io("taking the lock"))?;
    if lib.is_file() {
        return Ok(lib);
    }
    let version = pinned_version();
    progress(&format!(
        "fetching onnxruntime {version} from PyPI with pip (~30 MB, once) into {}",
        dir.display()
    ));
    let tmp = dir.join(format!(".download-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(io("creating the download folder"))?;
    let result = download_and_extract(version, &tmp, &lib);
    let _ = std::fs::remove_dir_all(&tmp);
    result.map(|()| lib)
}

fn download_and_extract(version: &str, tmp: &Path, lib: &Path) -> Result<(), FetchError> {
    let run = |step: &'static str, cmd: &mut Command| -> Result<(), FetchError> {
        let out = cmd.output().map_err(|e| FetchError::Step {
            step,
            message: format!("python3: {e}"),
        })?;
        if out.status.success() {
            return Ok(());
        }
        let stderr = String::from_utf8_lossy(&out.stderr);
        let last = stderr
            .lines()
            .rev()
            .find(|l| !l.trim().is_empty())
            .unwrap_or("");
        Err(FetchError::Step {
            step,
            message: format!("{} ({})", last.trim(), out.status),
        })
    };
    run(
        "pip download",
        Command::new("python3")
            .args([
                "-m",
                "pip",
                "download",
                "--quiet",
                "--no-deps",
                "--only-binary=:all:",
                &format!("onnxruntime=={version}"),
                "-d",
            ])
            .arg(tmp),
    )?;
    const EXTRACT: &str = "import glob, shutil, sys, zipfile\n\
        wheel = glob.glob(sys.argv[1] + '/onnxruntime-*.whl')[0]\n\
        out = sys.argv[2]\n\
        name = 'onnxruntime/capi/' + out.rsplit('/', 1)[1]\n\
        with zipfile.ZipFile(wheel) as z, z.open(name) as src, open(out + '.part', 'wb') as dst:\n    shutil.copyfileobj(src, dst)\n\
        shutil.move(out + '.part', out)\n";
    run(
        "extracting the library from the wheel",
        Command::new("python3")
            .args(["-c", EXTRACT])
            .arg(tmp)
            .arg(lib),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_pinned_version_is_the_requirements_pin() {
        let v = pinned_version();
        assert!(v.split('.').count() == 3, "{v}");
        assert!(v.split('.').all(|p| p.parse::<u32>().is_ok()), "{v}");
        let path = cached_path().expect("HOME is set in tests");
        assert!(
            path.ends_with(format!("onnxruntime-{v}/libonnxruntime.so.{v}")),
            "{path:?}"
        );
    }

    #[test]
    fn an_explicit_path_wins() {
        let p = Path::new("/nonexistent/libonnxruntime.so");
        assert_eq!(locate(Some(p)).as_deref(), Some(p));
    }
}
