//! Checked extraction of a capture archive (tar, gzip-compressed tar or zip) into one folder. Everything an
//! archive can do to the machine is refused here, before any trainer reads a byte of it: entries that would land
//! outside the folder (`..`, absolute paths, Windows prefixes), links and special files, more entries or more
//! expanded bytes than the limits (a zip bomb stops at the limit, whatever its headers claim), images over the
//! pixel limit (read from their headers), duplicate entries, and truncated or corrupt archives. No link is ever
//! created, so no later entry can be redirected through one.

use std::fs;
use std::io::{self, Read, Write};
use std::path::{Component, Path, PathBuf};

use crate::Error;

/// What a capture archive may hold (`capture_max_*`; images also by `max_image_pixels`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CaptureLimits {
    /// Largest archive as uploaded, in bytes (2 GiB).
    pub max_archive_bytes: u64,
    /// Most bytes the archive's files may expand to (4 GiB).
    pub max_expanded_bytes: u64,
    /// Most entries, files and folders (20 000).
    pub max_entries: usize,
    /// Most pixels of one image in the capture (the server's `max_image_pixels`, 40 000 000).
    pub max_image_pixels: u64,
}

/// What an extraction wrote.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize, utoipa::ToSchema,
)]
pub struct ExtractStats {
    /// Entries read (files and folders).
    pub entries: usize,
    /// Files written.
    pub files: usize,
    /// Bytes written.
    pub expanded_bytes: u64,
    /// Of the files, images (`.png`, `.jpg`, `.jpeg`) whose size was checked.
    pub images: usize,
}

/// The archive formats, told by their first bytes (not by a name or media type, which a client may get wrong).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Format {
    Tar,
    TarGz,
    Zip,
}

fn sniff(head: &[u8]) -> Option<Format> {
    if head.starts_with(b"PK\x03\x04") || head.starts_with(b"PK\x05\x06") {
        Some(Format::Zip)
    } else if head.starts_with(&[0x1f, 0x8b]) {
        Some(Format::TarGz)
    } else if head.len() >= 262 && &head[257..262] == b"ustar" {
        Some(Format::Tar)
    } else {
        None
    }
}

fn refuse(message: impl Into<String>) -> Error {
    Error::InvalidCapture(message.into())
}

/// Extracts `archive` into `dest` (created; it must not exist) under `limits`. On an error `dest` may hold part
/// of the archive: the caller removes it.
pub fn extract(archive: &Path, dest: &Path, limits: &CaptureLimits) -> Result<ExtractStats, Error> {
    let mut head = [0u8; 512];
    let read = {
        let mut file = fs::File::open(archive).map_err(|e| Error::io(archive, e))?;
        read_up_to(&mut file, &mut head).map_err(|e| Error::io(archive, e))?
    };
    let format = sniff(&head[..read])
        .ok_or_else(|| refuse("not a tar, gzip-compressed tar or zip archive (told by its first bytes)"))?;
    fs::create_dir(dest).map_err(|e| Error::io(dest, e))?;
    let file = fs::File::open(archive).map_err(|e| Error::io(archive, e))?;
    let mut writer = Writer { dest, limits, stats: ExtractStats::default() };
    match format {
        Format::Tar => writer.tar(io::BufReader::new(file))?,
        Format::TarGz => writer.tar(flate2::read::GzDecoder::new(io::BufReader::new(file)))?,
        Format::Zip => writer.zip(file)?,
    }
    if writer.stats.files == 0 {
        return Err(refuse("the archive holds no files"));
    }
    Ok(writer.stats)
}

fn read_up_to(reader: &mut impl Read, buffer: &mut [u8]) -> io::Result<usize> {
    let mut filled = 0;
    while filled < buffer.len() {
        match reader.read(&mut buffer[filled..])? {
            0 => break,
            n => filled += n,
        }
    }
    Ok(filled)
}

/// The relative path of an entry inside the capture folder, or a refusal: only plain names, no `..`, no root,
/// no drive prefix; `.` components are dropped; backslashes are refused (a Windows path in a zip).
fn safe_relative(name: &str) -> Result<Option<PathBuf>, Error> {
    if name.contains('\\') || name.contains('\0') {
        return Err(refuse(format!("entry {name:?}: backslashes and NUL are not allowed in entry names")));
    }
    let mut relative = PathBuf::new();
    for component in Path::new(name).components() {
        match component {
            Component::Normal(part) => relative.push(part),
            Component::CurDir => {}
            Component::ParentDir | Component::RootDir | Component::Prefix(_) => {
                return Err(refuse(format!("entry {name:?} would be written outside the capture folder")));
            }
        }
    }
    Ok((!relative.as_os_str().is_empty()).then_some(relative))
}

struct Writer<'a> {
    dest: &'a Path,
    limits: &'a CaptureLimits,
    stats: ExtractStats,
}

impl Writer<'_> {
    fn count_entry(&mut self) -> Result<(), Error> {
        self.stats.entries += 1;
        if self.stats.entries > self.limits.max_entries {
            return Err(refuse(format!(
                "more than {} entries (capture_max_entries)",
                self.limits.max_entries
            )));
        }
        Ok(())
    }

    fn directory(&mut self, name: &str) -> Result<(), Error> {
        if let Some(relative) = safe_relative(name)? {
            let path = self.dest.join(relative);
            fs::create_dir_all(&path).map_err(|e| Error::io(&path, e))?;
        }
        Ok(())
    }

    /// Writes one file from `content`, counting its bytes against the expanded limit as they arrive.
    fn file(&mut self, name: &str, content: &mut dyn Read) -> Result<(), Error> {
        let relative =
            safe_relative(name)?.ok_or_else(|| refuse(format!("entry {name:?} has no file name")))?;
        let path = self.dest.join(&relative);
        if let Some(parent) = path.parent() {
            fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
        }
        let mut out = fs::OpenOptions::new().write(true).create_new(true).open(&path).map_err(|e| {
            if e.kind() == io::ErrorKind::AlreadyExists {
                refuse(format!("entry {name:?} appears twice"))
            } else {
                Error::io(&path, e)
            }
        })?;
        let left = self.limits.max_expanded_bytes - self.stats.expanded_bytes;
        // One byte past what is left tells "over the limit" from "exactly at it" without reading further.
        let written = io::copy(&mut content.take(left + 1), &mut out).map_err(|e| corrupt(name, &e))?;
        out.flush().map_err(|e| Error::io(&path, e))?;
        if written > left {
            return Err(refuse(format!(
                "the archive expands to more than {} bytes (capture_max_expanded_bytes); extraction stopped there",
                self.limits.max_expanded_bytes
            )));
        }
        self.stats.expanded_bytes += written;
        self.stats.files += 1;
        if is_image(&relative) {
            self.check_image(&path, name)?;
            self.stats.images += 1;
        }
        Ok(())
    }

    fn check_image(&self, path: &Path, name: &str) -> Result<(), Error> {
        let (width, height) = image::ImageReader::open(path)
            .and_then(|reader| reader.with_guessed_format())
            .map_err(|e| Error::io(path, e))?
            .into_dimensions()
            .map_err(|e| refuse(format!("entry {name:?} is not a readable image: {e}")))?;
        let pixels = u64::from(width) * u64::from(height);
        if pixels > self.limits.max_image_pixels {
            return Err(refuse(format!(
                "entry {name:?} is {width}x{height} = {pixels} pixels, more than the limit of {} (max_image_pixels)",
                self.limits.max_image_pixels
            )));
        }
        Ok(())
    }

    fn tar(&mut self, reader: impl Read) -> Result<(), Error> {
        let mut archive = tar::Archive::new(reader);
        let entries = archive.entries().map_err(|e| corrupt("the archive", &e))?;
        for entry in entries {
            let mut entry = entry.map_err(|e| corrupt("the archive", &e))?;
            self.count_entry()?;
            let name = String::from_utf8_lossy(&entry.path_bytes()).into_owned();
            match entry.header().entry_type() {
                tar::EntryType::Regular | tar::EntryType::Continuous => self.file(&name, &mut entry)?,
                tar::EntryType::Directory => self.directory(&name)?,
                // pax and GNU long-name headers describe the next entry; the tar crate applies them itself.
                tar::EntryType::XGlobalHeader | tar::EntryType::XHeader => {}
                other => {
                    return Err(refuse(format!(
                        "entry {name:?} is a {}: only files and folders are allowed",
                        kind_name(other)
                    )));
                }
            }
        }
        Ok(())
    }

    fn zip(&mut self, file: fs::File) -> Result<(), Error> {
        let mut archive =
            zip::ZipArchive::new(io::BufReader::new(file)).map_err(|e| zip_error("the archive", &e))?;
        if archive.len() > self.limits.max_entries {
            return Err(refuse(format!(
                "{} entries, more than {} (capture_max_entries)",
                archive.len(),
                self.limits.max_entries
            )));
        }
        for index in 0..archive.len() {
            let mut entry = archive.by_index(index).map_err(|e| zip_error("the archive", &e))?;
            self.count_entry()?;
            let name = entry.name().map_err(|e| zip_error("an entry's name", &e))?.into_owned();
            if entry.is_symlink() {
                return Err(refuse(format!(
                    "entry {name:?} is a symbolic link: only files and folders are allowed"
                )));
            }
            if entry.is_dir() {
                self.directory(&name)?;
            } else {
                self.file(&name, &mut entry)?;
            }
        }
        Ok(())
    }
}

fn is_image(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| ["png", "jpg", "jpeg"].iter().any(|x| e.eq_ignore_ascii_case(x)))
}

fn kind_name(kind: tar::EntryType) -> &'static str {
    match kind {
        tar::EntryType::Symlink => "symbolic link",
        tar::EntryType::Link => "hard link",
        tar::EntryType::Char | tar::EntryType::Block => "device",
        tar::EntryType::Fifo => "named pipe",
        _ => "special entry",
    }
}

fn corrupt(what: &str, error: &io::Error) -> Error {
    refuse(format!("{what} is truncated or corrupt ({error})"))
}

fn zip_error(what: &str, error: &zip::result::ZipError) -> Error {
    refuse(format!("{what} is truncated or corrupt ({error})"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn entry_names_stay_inside_the_folder() {
        assert_eq!(safe_relative("frames/a.png").expect("a plain name"), Some(PathBuf::from("frames/a.png")));
        assert_eq!(
            safe_relative("./frames/./a.png").expect("a plain name"),
            Some(PathBuf::from("frames/a.png"))
        );
        assert_eq!(safe_relative("./").expect("the folder itself"), None);
        for bad in ["../a", "frames/../../a", "/etc/passwd", "a\\..\\b", "a\0b"] {
            assert_eq!(safe_relative(bad).expect_err("refused").code(), "invalid_capture", "{bad}");
        }
    }

    fn limits(max_expanded_bytes: u64) -> CaptureLimits {
        CaptureLimits {
            max_archive_bytes: 1 << 30,
            max_expanded_bytes,
            max_entries: 100,
            max_image_pixels: 1 << 20,
        }
    }

    /// A gzip-compressed tar of one file of `size` zero bytes (a 64 MiB one compresses to about 64 KiB).
    fn zeros_tar_gz(dir: &Path, size: usize) -> PathBuf {
        let mut builder =
            tar::Builder::new(flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best()));
        let mut header = tar::Header::new_gnu();
        header.set_size(size as u64);
        header.set_mode(0o644);
        header.set_cksum();
        builder.append_data(&mut header, "zeros.bin", io::repeat(0).take(size as u64)).expect("tar entry");
        let path = dir.join("bomb.tar.gz");
        let gz = builder.into_inner().expect("tar").finish().expect("gzip");
        fs::write(&path, gz).expect("write the archive");
        path
    }

    #[test]
    fn a_bomb_is_cut_off_at_the_expanded_limit() {
        let dir = std::env::temp_dir().join(format!("ascore-bomb-{}", std::process::id()));
        fs::create_dir_all(&dir).expect("temp folder");
        let archive = zeros_tar_gz(&dir, 64 << 20);
        assert!(fs::metadata(&archive).expect("archive").len() < 1 << 20);
        let dest = dir.join("out");
        let error = extract(&archive, &dest, &limits(1 << 20)).expect_err("over the limit");
        assert!(error.to_string().contains("more than 1048576 bytes"), "{error}");
        // What was written before the refusal: the limit and the one byte that told it was passed, no more.
        assert_eq!(fs::metadata(dest.join("zeros.bin")).expect("the partial file").len(), (1 << 20) + 1);
        let dest = dir.join("whole");
        let stats = extract(&archive, &dest, &limits(64 << 20)).expect("within the limit");
        assert_eq!((stats.files, stats.expanded_bytes), (1, 64 << 20));
        fs::remove_dir_all(&dir).expect("clean up");
    }

    #[test]
    fn formats_are_told_by_their_first_bytes() {
        let mut tar_head = vec![0u8; 512];
        tar_head[257..262].copy_from_slice(b"ustar");
        assert_eq!(sniff(&tar_head), Some(Format::Tar));
        assert_eq!(sniff(&[0x1f, 0x8b, 8]), Some(Format::TarGz));
        assert_eq!(sniff(b"PK\x03\x04rest"), Some(Format::Zip));
        assert_eq!(sniff(b"\x89PNG\r\n"), None);
    }
}
