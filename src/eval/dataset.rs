//! Dataset layouts `ascore eval` reads, as the trainer's `data.py` does:
//! - original 7-Scenes: `seq-XX/frame-XXXXXX.color.{png,jpg}` + `.pose.txt`, with `TrainSplit.txt` /
//!   `TestSplit.txt` listing `sequenceN` lines; colour intrinsics f = 525, c = (320, 240);
//! - flat: `frame-XXXXXX.color.*` + `.pose.txt` in the folder or its `frames/` subfolder (../shared RedKitchen);
//! - DSAC*/ACE: `[train|test]/{rgb,poses,calibration}/`, calibration one focal length (principal point at the
//!   image centre) or a 3x3 matrix.
//!
//! Poses are 4x4 camera-to-world, metres, OpenCV axes.

use std::path::{Path, PathBuf};

use crate::Error;
use crate::geometry::Camera;

/// 7-Scenes colour camera at 640x480 (reference-facts.md).
pub const SEVEN_SCENES_COLOR: [f64; 4] = [525.0, 525.0, 320.0, 240.0];

/// One frame of a dataset.
#[derive(Debug, Clone)]
pub struct EvalFrame {
    /// Name, prefixed by its sequence or part (`seq-01/frame-000000`, `test/frame-000000`).
    pub name: String,
    /// The number in `frame-XXXXXX`, when the name has one.
    pub index: Option<usize>,
    /// The colour image.
    pub image: PathBuf,
    /// The pose file.
    pub pose: PathBuf,
    /// Intrinsics of the image.
    pub camera: Camera,
}

/// Which part of a dataset to read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Split {
    /// Training sequences or part.
    Train,
    /// Test sequences or part.
    Test,
    /// Everything.
    All,
}

fn is_image(path: &Path) -> bool {
    matches!(
        path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).as_deref(),
        Some("png" | "jpg" | "jpeg")
    )
}

fn list(dir: &Path) -> Result<Vec<PathBuf>, Error> {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, e))?
        .map(|e| e.map(|e| e.path()).map_err(|e| Error::io(dir, e)))
        .collect::<Result<_, _>>()?;
    paths.sort();
    Ok(paths)
}

fn frame_number(key: &str) -> Option<usize> {
    key.strip_prefix("frame-").and_then(|n| n.parse().ok())
}

/// `frame-XXXXXX.color.jpg` frames with their `.pose.txt`, in one folder.
fn seven_scenes_folder(dir: &Path, prefix: &str, camera: Camera) -> Result<Vec<EvalFrame>, Error> {
    let mut frames = Vec::new();
    for path in list(dir)? {
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_owned();
        let Some((key, _)) = name.split_once(".color.") else { continue };
        if !is_image(&path) {
            continue;
        }
        let pose = dir.join(format!("{key}.pose.txt"));
        if !pose.is_file() {
            return Err(Error::format(&path, format!("no pose file {}", pose.display())));
        }
        frames.push(EvalFrame {
            name: format!("{prefix}{key}"),
            index: frame_number(key),
            image: path,
            pose,
            camera,
        });
    }
    Ok(frames)
}

fn split_sequences(root: &Path, split: Split) -> Result<Vec<String>, Error> {
    let file = match split {
        Split::All => {
            let mut names: Vec<String> = list(root)?
                .iter()
                .filter(|p| p.is_dir())
                .filter_map(|p| p.file_name().and_then(|n| n.to_str()).map(str::to_owned))
                .filter(|n| n.starts_with("seq-"))
                .collect();
            names.sort();
            return Ok(names);
        }
        Split::Train => root.join("TrainSplit.txt"),
        Split::Test => root.join("TestSplit.txt"),
    };
    let text = std::fs::read_to_string(&file).map_err(|e| Error::io(&file, e))?;
    text.split_whitespace()
        .map(|line| {
            line.strip_prefix("sequence")
                .and_then(|n| n.parse::<u32>().ok())
                .map(|n| format!("seq-{n:02}"))
                .ok_or_else(|| {
                    Error::format(&file, format!("expected lines like 'sequence1', found {line:?}"))
                })
        })
        .collect()
}

fn calibration(path: &Path, image: &Path) -> Result<Camera, Error> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let values: Vec<f64> = text
        .split_whitespace()
        .map(str::parse)
        .collect::<Result<_, _>>()
        .map_err(|_| Error::format(path, "calibration must hold numbers"))?;
    let camera = match *values.as_slice() {
        [f] => {
            let (width, height) = image::ImageReader::open(image)
                .and_then(|r| r.with_guessed_format())
                .map_err(|e| Error::io(image, e))?
                .into_dimensions()
                .map_err(|e| Error::format(image, format!("cannot read the image size: {e}")))?;
            Camera::pinhole(f, f, f64::from(width) / 2.0, f64::from(height) / 2.0)
        }
        [fx, _, cx, _, fy, cy, _, _, _] => Camera::pinhole(fx, fy, cx, cy),
        _ => return Err(Error::format(path, "calibration must be one focal length or a 3x3 matrix")),
    };
    camera.map_err(|e| Error::format(path, e.to_string()))
}

fn dsacstar_part(dir: &Path, prefix: &str) -> Result<Vec<EvalFrame>, Error> {
    let (rgb, poses, calib) = (dir.join("rgb"), dir.join("poses"), dir.join("calibration"));
    for required in [&rgb, &poses, &calib] {
        if !required.is_dir() {
            return Err(Error::format(dir, format!("missing folder {}", required.display())));
        }
    }
    let mut frames = Vec::new();
    for image in list(&rgb)?.into_iter().filter(|p| is_image(p)) {
        let name = image.file_name().and_then(|n| n.to_str()).unwrap_or_default();
        let key = name.split('.').next().unwrap_or_default().to_owned();
        let pose = poses.join(format!("{key}.pose.txt"));
        let calibration_file = calib.join(format!("{key}.calibration.txt"));
        if !pose.is_file() {
            return Err(Error::format(&image, format!("no pose file {}", pose.display())));
        }
        if !calibration_file.is_file() {
            return Err(Error::format(&image, format!("no calibration file {}", calibration_file.display())));
        }
        let camera = calibration(&calibration_file, &image)?;
        frames.push(EvalFrame {
            name: format!("{prefix}{key}"),
            index: frame_number(&key),
            image,
            pose,
            camera,
        });
    }
    Ok(frames)
}

/// Reads the frames of `root` in whichever layout it has; returns the layout's name and the frames.
pub fn open_dataset(root: &Path, split: Split) -> Result<(&'static str, Vec<EvalFrame>), Error> {
    if !root.is_dir() {
        return Err(Error::io(root, std::io::Error::from(std::io::ErrorKind::NotFound)));
    }
    let kinect = Camera::pinhole(
        SEVEN_SCENES_COLOR[0],
        SEVEN_SCENES_COLOR[1],
        SEVEN_SCENES_COLOR[2],
        SEVEN_SCENES_COLOR[3],
    )?;
    let has_sequences = list(root)?
        .iter()
        .any(|p| p.is_dir() && p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("seq-")));
    let (layout, frames) = if has_sequences {
        let mut frames = Vec::new();
        for sequence in split_sequences(root, split)? {
            let dir = root.join(&sequence);
            if !dir.is_dir() {
                return Err(Error::format(
                    root,
                    format!("sequence folder {sequence} (from the split file) is missing"),
                ));
            }
            frames.extend(seven_scenes_folder(&dir, &format!("{sequence}/"), kinect)?);
        }
        ("7scenes", frames)
    } else if root.join("rgb").is_dir() {
        ("dsacstar", dsacstar_part(root, "")?)
    } else if root.join("train").join("rgb").is_dir() || root.join("test").join("rgb").is_dir() {
        let parts: &[&str] = match split {
            Split::Train => &["train"],
            Split::Test => &["test"],
            Split::All => &["train", "test"],
        };
        let mut frames = Vec::new();
        for part in parts {
            frames.extend(dsacstar_part(&root.join(part), &format!("{part}/"))?);
        }
        ("dsacstar", frames)
    } else {
        let dir = if root.join("frames").is_dir() { root.join("frames") } else { root.to_path_buf() };
        ("flat", seven_scenes_folder(&dir, "", kinect)?)
    };
    if frames.is_empty() {
        return Err(Error::format(
            root,
            "no frames: expected seq-XX folders with split files, frame-XXXXXX.color.* files (or a frames/ folder), \
             or rgb/ poses/ calibration/ folders",
        ));
    }
    Ok((layout, frames))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_the_original_7_scenes_layout_with_its_split_files() {
        let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data/7scenes-stairs-layout");
        let (layout, test) = open_dataset(&root, Split::Test).expect("test split");
        let (_, all) = open_dataset(&root, Split::All).expect("all");
        assert_eq!(layout, "7scenes");
        assert!(!test.is_empty() && test.len() < all.len(), "{} of {}", test.len(), all.len());
        assert!(test.iter().all(|f| f.name.starts_with("seq-") && f.pose.is_file()));
    }

    #[test]
    fn reads_the_dsacstar_layout_with_focal_length_calibration() {
        let dir = tempfile::tempdir().expect("tempdir");
        let part = dir.path().join("test");
        for sub in ["rgb", "poses", "calibration"] {
            std::fs::create_dir_all(part.join(sub)).expect("mkdir");
        }
        image::GrayImage::new(64, 48).save(part.join("rgb/frame-000007.color.png")).expect("png");
        std::fs::write(part.join("poses/frame-000007.pose.txt"), "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
            .expect("pose");
        std::fs::write(part.join("calibration/frame-000007.calibration.txt"), "500\n").expect("calibration");
        let (layout, frames) = open_dataset(dir.path(), Split::Test).expect("dataset");
        assert_eq!((layout, frames.len(), frames[0].index), ("dsacstar", 1, Some(7)));
        assert_eq!(
            (frames[0].camera.fx(), frames[0].camera.cx(), frames[0].camera.cy()),
            (500.0, 32.0, 24.0)
        );
        std::fs::remove_file(part.join("calibration/frame-000007.calibration.txt")).expect("rm");
        let error = open_dataset(dir.path(), Split::Test).expect_err("no calibration");
        assert!(error.to_string().contains("no calibration file"), "{error}");
    }
}
