//! The scene directory on disk: one `<id>.onnx` per scene, written atomically.
//!
//! A write goes to a hidden temporary file in the same directory, is fsynced, renamed over the target and the
//! directory is fsynced, so that after a crash at any point the directory holds the old file or the new one,
//! never a partial one. Leftover temporary files from a crash are removed when the store opens.
//!
//! Several servers may share one directory (a network volume, issue 15): temporary names carry a random
//! per-process token (every container's server may be PID 1), only temporary files older than any write takes
//! are removed at open (another server's may be in progress), and [`SceneStore::stamps`] lets each server see
//! files that another one wrote or removed.

use std::collections::BTreeMap;
use std::fs;
use std::hash::{BuildHasher, RandomState};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, SystemTime};

use super::SceneId;
use crate::Error;

/// Extension of scene files.
const SCENE_EXTENSION: &str = "onnx";
/// Suffix of temporary files (they also start with `.`, so they never parse as scene ids).
const TEMP_SUFFIX: &str = ".partial";
/// Age beyond which a temporary file is a crash's leftover: a write (one buffered file, fsynced) takes seconds.
const STALE_TEMP: Duration = Duration::from_secs(600);

/// What identifies one version of a scene file without reading it: a replacement is a rename of a new file (a new
/// inode, and a new modification time), so any write through a store changes the stamp.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FileStamp {
    /// Size in bytes.
    pub len: u64,
    /// Modification time.
    pub modified: SystemTime,
    /// Inode number (0 where the platform has none).
    pub inode: u64,
}

impl FileStamp {
    fn of(metadata: &fs::Metadata) -> Self {
        #[cfg(unix)]
        let inode = std::os::unix::fs::MetadataExt::ino(metadata);
        #[cfg(not(unix))]
        let inode = 0;
        Self { len: metadata.len(), modified: metadata.modified().unwrap_or(SystemTime::UNIX_EPOCH), inode }
    }
}

/// The scene directory.
#[derive(Debug)]
pub struct SceneStore {
    dir: PathBuf,
    /// Random per process: temporary names never collide between servers sharing the directory.
    instance: u64,
    next_temp: AtomicU64,
}

impl SceneStore {
    /// Opens (and creates) the directory and removes temporary files left by an interrupted write (those older
    /// than any write takes: a younger one may be another server's write in progress).
    pub fn open(dir: impl Into<PathBuf>) -> Result<Self, Error> {
        let dir = dir.into();
        fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        for entry in fs::read_dir(&dir).map_err(|e| Error::io(&dir, e))? {
            let entry = entry.map_err(|e| Error::io(&dir, e))?;
            let path = entry.path();
            let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default();
            let age = entry.metadata().ok().and_then(|m| m.modified().ok()).and_then(|t| t.elapsed().ok());
            if name.starts_with('.') && name.ends_with(TEMP_SUFFIX) && age.is_some_and(|age| age > STALE_TEMP)
            {
                tracing::warn!(file = %path.display(), "removing a partial scene file left by an interrupted write");
                fs::remove_file(&path).map_err(|e| Error::io(&path, e))?;
            }
        }
        Ok(Self {
            dir,
            instance: RandomState::new().hash_one(std::process::id()),
            next_temp: AtomicU64::new(0),
        })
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

    /// The stamp of every scene file present (ids as [`SceneStore::list`]); a file removed between the listing
    /// and its stamp is left out.
    pub fn stamps(&self) -> Result<BTreeMap<SceneId, FileStamp>, Error> {
        let mut stamps = BTreeMap::new();
        for id in self.list()? {
            if let Some(stamp) = self.stamp(&id)? {
                stamps.insert(id, stamp);
            }
        }
        Ok(stamps)
    }

    /// The stamp of a scene's file; `None` when there is none.
    pub fn stamp(&self, id: &SceneId) -> Result<Option<FileStamp>, Error> {
        let path = self.path(id);
        match fs::metadata(&path) {
            Ok(metadata) => Ok(Some(FileStamp::of(&metadata))),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(Error::io(&path, e)),
        }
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
        let temp = self.dir.join(format!(".{id}.{:016x}.{n}{TEMP_SUFFIX}", self.instance));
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
    fn stale_partial_files_from_a_crash_are_removed_a_recent_one_kept_and_none_listed() {
        let dir = tempfile::tempdir().expect("tempdir");
        let stale = dir.path().join(".kitchen.123.0.partial");
        fs::write(&stale, b"half a model").expect("write");
        let an_hour_ago = SystemTime::now() - Duration::from_secs(3600);
        fs::File::options()
            .write(true)
            .open(&stale)
            .and_then(|f| f.set_modified(an_hour_ago))
            .expect("mtime");
        // Another server's write in progress in a shared directory.
        let recent = dir.path().join(".kitchen.456.0.partial");
        fs::write(&recent, b"a quarter").expect("write");
        fs::write(dir.path().join("Not A Scene.onnx"), b"x").expect("write");
        let store = SceneStore::open(dir.path()).expect("open");
        assert!(store.list().expect("list").is_empty());
        assert!(!stale.exists());
        assert!(recent.exists());
    }

    #[test]
    fn every_write_changes_the_stamp_and_two_stores_never_share_a_temporary_name() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (one, two) =
            (SceneStore::open(dir.path()).expect("open"), SceneStore::open(dir.path()).expect("open"));
        assert_ne!(one.instance, two.instance);
        one.write(&id("a"), b"same bytes").expect("write");
        let first = one.stamp(&id("a")).expect("stamp").expect("present");
        two.write(&id("a"), b"same bytes").expect("rewrite");
        let second = two.stamp(&id("a")).expect("stamp").expect("present");
        assert_ne!(first, second, "a rewrite with equal bytes is a new file");
        assert_eq!(one.stamps().expect("stamps").get(&id("a")), Some(&second));
        assert!(one.remove(&id("a")).expect("remove"));
        assert_eq!(two.stamp(&id("a")).expect("stamp"), None);
    }
}
