//! The demo scenes bundled with the binary (the files of `models/`), and the first start of a server on the
//! default scenes folder, which copies them in.
//!
//! The scenes folder is state, not source (issue 20): the server's default folder lives in the user's data
//! directory, so that no API call (a `PUT` over the demo, a `DELETE`) can change a tracked file of the checkout.
//! The demo is seeded once, when that folder does not exist yet; a folder that exists is never written here, so a
//! deleted demo stays deleted across restarts.

use std::ffi::OsString;
use std::fs;
use std::path::{Path, PathBuf};

use crate::Error;

/// `(file name, bytes)` of each bundled scene, as committed under `models/`.
pub const BUNDLED_SCENES: &[(&str, &[u8])] = &[
    ("redkitchen.onnx", include_bytes!("../../models/redkitchen.onnx")),
    ("redkitchen-sparse.onnx", include_bytes!("../../models/redkitchen-sparse.onnx")),
];

/// The default scenes folder: `$XDG_DATA_HOME/ascore/scenes`, else `$HOME/.local/share/ascore/scenes` (the XDG
/// base directory rule; a relative `XDG_DATA_HOME` is ignored, as the specification says). `var` reads the
/// environment. Neither set (a service without a home) is a configuration error naming the setting to use.
pub fn default_scenes_dir(var: impl Fn(&str) -> Option<OsString>) -> Result<PathBuf, Error> {
    let absolute = |key: &str| var(key).map(PathBuf::from).filter(|p| p.is_absolute());
    let data_home =
        absolute("XDG_DATA_HOME").or_else(|| absolute("HOME").map(|home| home.join(".local/share")));
    data_home.map(|d| d.join("ascore").join("scenes")).ok_or_else(|| {
        Error::Config(
            "no default scenes folder: neither XDG_DATA_HOME nor HOME is an absolute path; set scenes \
             (ASCORE_SCENES, --scenes)"
                .into(),
        )
    })
}

/// Creates `dir` holding the bundled scenes when it does not exist; returns the names written (empty when `dir`
/// existed). The files are written into a temporary sibling folder that is then renamed to `dir`, so that an
/// interrupted first start leaves no half-seeded folder that later starts would take as the user's.
pub fn seed_new_folder(dir: &Path) -> Result<Vec<&'static str>, Error> {
    if dir.exists() {
        return Ok(Vec::new());
    }
    let parent = dir.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
    let name = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let staging = parent.join(format!(".{name}.seeding-{}", std::process::id()));
    let result = (|| {
        if staging.exists() {
            fs::remove_dir_all(&staging).map_err(|e| Error::io(&staging, e))?;
        }
        fs::create_dir(&staging).map_err(|e| Error::io(&staging, e))?;
        for (file, bytes) in BUNDLED_SCENES {
            let path = staging.join(file);
            fs::write(&path, bytes).map_err(|e| Error::io(&path, e))?;
        }
        fs::rename(&staging, dir).map_err(|e| Error::io(dir, e))
    })();
    if result.is_err() {
        let _ = fs::remove_dir_all(&staging);
    }
    result.map(|()| BUNDLED_SCENES.iter().map(|(file, _)| *file).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_folder_follows_xdg_data_home_then_home() {
        let env = |pairs: &'static [(&'static str, &'static str)]| {
            move |key: &str| pairs.iter().find(|(k, _)| *k == key).map(|(_, v)| OsString::from(v))
        };
        let both = env(&[("XDG_DATA_HOME", "/data"), ("HOME", "/home/u")]);
        assert_eq!(default_scenes_dir(both).expect("dir"), PathBuf::from("/data/ascore/scenes"));
        let relative_xdg = env(&[("XDG_DATA_HOME", "data"), ("HOME", "/home/u")]);
        assert_eq!(
            default_scenes_dir(relative_xdg).expect("dir"),
            PathBuf::from("/home/u/.local/share/ascore/scenes")
        );
        let error = default_scenes_dir(env(&[("HOME", "relative")])).expect_err("no absolute base");
        assert_eq!(error.code(), "invalid_config");
    }

    #[test]
    fn every_scene_file_of_models_is_bundled() {
        let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
        let mut files: Vec<String> = fs::read_dir(&models)
            .expect("models/")
            .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
            .filter(|name| name.ends_with(".onnx"))
            .collect();
        files.sort();
        let mut bundled: Vec<&str> = BUNDLED_SCENES.iter().map(|(file, _)| *file).collect();
        bundled.sort();
        assert_eq!(files, bundled);
    }

    #[test]
    fn a_new_folder_gets_the_bundled_scenes_and_an_existing_one_is_left_alone() {
        let root = tempfile::tempdir().expect("tempdir");
        let dir = root.path().join("share/ascore/scenes");
        assert_eq!(seed_new_folder(&dir).expect("seed"), ["redkitchen.onnx", "redkitchen-sparse.onnx"]);
        for (file, bytes) in BUNDLED_SCENES {
            assert_eq!(fs::read(dir.join(file)).expect("seeded file"), *bytes);
        }
        // A user's deletion is state: the next start does not bring the demo back.
        fs::remove_file(dir.join("redkitchen.onnx")).expect("delete");
        assert!(seed_new_folder(&dir).expect("second start").is_empty());
        assert!(!dir.join("redkitchen.onnx").exists());
        let names: Vec<_> = fs::read_dir(root.path().join("share/ascore")).expect("parent").collect();
        assert_eq!(names.len(), 1, "no staging folder left beside it");
    }
}
