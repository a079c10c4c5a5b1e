//! The scene directory on disk: one `<id>.onnx` per scene, written atomically.
//!
//! A write goes to a hidden temporary file in the same directory, is fsynced, renamed over the target and the
//! directory is fsynced, so that after a crash at any point the directory holds the old file or the new one,
//! never a partial one. Leftover temporary files from a crash are removed when the store opens.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use super::SceneId;
use crate::Error;

/// Extension of scene files.
const SCENE_EXTENSION: &str = "onnx";
/// Suffix of temporary files (they also start with `.`, so they never parse as scene ids).
const TEMP_SUFFIX: &str = ".partial";

/// The scene directory.
#[derive(Debug)]
pub struct SceneStore {
    dir: PathBuf,
    next_temp: AtomicU64,
}

impl SceneStore {
    /// Opens (and creates) the directory and removes temporary files left by an interrupted write.
    pub fn open(dir: impl Into<PathBuf>) -> Result<Self, Error> {
        let dir = dir.into();
        fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        for entry in fs::read_dir(&dir).map_err(|e| Error::io(&dir, e))? {
            let path = entry.map_err(|e| Error::io(&dir, e))?.path();
            let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default();
            if name.starts_with('.') && name.ends_with(TEMP_SUFFIX) {
                tracing::warn!(file = %path.display(), "removing a partial scene file left by an interrupted write");
                fs::remove_file(&path).map_err(|e| Error::io(&path, e))?;
            }
        }
        Ok(Self { dir, next_temp: AtomicU64::new(0) })
    }

    /// The directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Path of a scene's file.
    pub fn path(&self, id: &SceneId) -> PathBuf {
        self.dir.join(format!("{id}.{SCENE_EXTENSION}"))
    }

    /// Ids of the scene files present, sorted. Files whose stem is not a valid id are skipped with a warning.
    pub fn list(&self) -> Result<Vec<SceneId>, Error> {
        let mut ids = Vec::new();
        for entry in fs::read_dir(&self.dir).map_err(|e| Error::io(&self.dir, e))? {
            let path = entry.map_err(|e| Error::io(&self.dir, e))?.path();
            if path.extension().and_then(|e| e.to_str()) != Some(SCENE_EXTENSION) || !path.is_file() {
                continue;
            }
            let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or_default();
            match SceneId::parse(stem) {
                Ok(id) => ids.push(id),
                Err(error) => {
                    tracing::warn!(file = %path.display(), %error, "skipping a file that is not a scene")
                }
            }
        }
        ids.sort();
        Ok(ids)
    }

    /// Reads a scene's file.
    pub fn read(&self, id: &SceneId) -> Result<Vec<u8>, Error> {
        let path = self.path(id);
        fs::read(&path).map_err(|e| Error::io(&path, e))
    }

    /// Writes a scene's file atomically (temporary file, fsync, rename, fsync of the directory).
    pub fn write(&self, id: &SceneId, bytes: &[u8]) -> Result<(), Error> {
        let target = self.path(id);
        let n = self.next_temp.fetch_add(1, Ordering::Relaxed);
        let temp = self.dir.join(format!(".{id}.{}.{n}{TEMP_SUFFIX}", std::process::id()));
        let result = (|| {
            let mut file = fs::File::create(&temp)?;
            file.write_all(bytes)?;
            file.sync_all()?;
            drop(file);
            fs::rename(&temp, &target)?;
            fs::File::open(&self.dir)?.sync_all()
        })();
        if let Err(error) = result {
            // Best effort: the temporary file may not exist if creating it failed.
            let _ = fs::remove_file(&temp);
            return Err(Error::io(&target, error));
        }
        Ok(())
    }

    /// Removes a scene's file (and fsyncs the directory). Returns whether it existed.
    pub fn remove(&self, id: &SceneId) -> Result<bool, Error> {
        let path = self.path(id);
        match fs::remove_file(&path) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(false),
            Err(e) => return Err(Error::io(&path, e)),
        }
        fs::File::open(&self.dir).and_then(|d| d.sync_all()).map_err(|e| Error::io(&self.dir, e))?;
        Ok(true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn id(s: &str) -> SceneId {
        SceneId::parse(s).expect("valid id")
    }

    #[test]
    fn write_replace_list_remove() {
        let dir = tempfile::tempdir().expect("tempdir");
        let store = SceneStore::open(dir.path()).expect("open");
        assert!(store.list().expect("list").is_empty());
        store.write(&id("b"), b"one").expect("write");
        store.write(&id("a"), b"two").expect("write");
        store.write(&id("b"), b"three").expect("replace");
        assert_eq!(store.list().expect("list"), [id("a"), id("b")]);
        assert_eq!(store.read(&id("b")).expect("read"), b"three");
        assert!(store.remove(&id("a")).expect("remove"));
        assert!(!store.remove(&id("a")).expect("remove again"));
        assert_eq!(store.list().expect("list"), [id("b")]);
        let leftovers: Vec<_> = fs::read_dir(dir.path()).expect("dir").collect();
        assert_eq!(leftovers.len(), 1, "no temporary files remain");
    }

    #[test]
    fn partial_files_from_a_crash_are_removed_and_never_listed() {
        let dir = tempfile::tempdir().expect("tempdir");
        fs::write(dir.path().join(".kitchen.123.0.partial"), b"half a model").expect("write");
        fs::write(dir.path().join("Not A Scene.onnx"), b"x").expect("write");
        let store = SceneStore::open(dir.path()).expect("open");
        assert!(store.list().expect("list").is_empty());
        assert!(!dir.path().join(".kitchen.123.0.partial").exists());
    }
}
