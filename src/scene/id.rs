//! Scene ids, validated once at the edge so that the rest of the code can use them as file names and metric
//! labels.

use std::fmt;

use crate::Error;

/// Longest accepted id, in bytes.
pub const MAX_SCENE_ID_LEN: usize = 64;

/// A scene id: 1-64 characters from `[a-z0-9_-]`, starting with a letter or digit. Safe as a directory entry
/// (no `/`, `.`, `..`, no hidden files), as a URL path segment and as a Prometheus label value.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize)]
#[serde(transparent)]
pub struct SceneId(String);

impl SceneId {
    /// Validates `id`.
    pub fn parse(id: &str) -> Result<Self, Error> {
        let reject = |reason| Err(Error::InvalidSceneId { id: id.chars().take(80).collect(), reason });
        if id.is_empty() {
            return reject("empty");
        }
        if id.len() > MAX_SCENE_ID_LEN {
            return reject("longer than 64 bytes");
        }
        if !id.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-' || b == b'_') {
            return reject("only lowercase letters, digits, '-' and '_' are allowed");
        }
        if !id.as_bytes()[0].is_ascii_alphanumeric() {
            return reject("must start with a letter or digit");
        }
        Ok(Self(id.to_owned()))
    }

    /// The id as a string.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for SceneId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accepts_safe_ids() {
        for id in ["kitchen", "redkitchen-demo", "a", "7scenes_chess", &"x".repeat(64)] {
            assert_eq!(SceneId::parse(id).map(|s| s.to_string()).ok().as_deref(), Some(id));
        }
    }

    #[test]
    fn rejects_path_like_and_odd_ids() {
        for id in
            ["", "../x", "..", ".hidden", "a/b", "a\\b", "Kitchen", "-x", "_x", "a b", "é", &"x".repeat(65)]
        {
            let error = SceneId::parse(id).expect_err(id);
            assert_eq!(error.code(), "invalid_scene_id", "{id}");
        }
    }
}
