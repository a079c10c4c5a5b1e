//! A query's inputs, validated once at the edge whatever the transport: the camera's intrinsics and the answer's
//! options. Inside, the pipeline trusts these typed values.

use crate::Error;
use crate::geometry::{BrownConrady, Camera, GeometryError};
use crate::localize::{AxisConvention, LocalizeOptions, PoseDirections};

/// The photo's intrinsics in pixels of the uploaded (EXIF-oriented) image: focal lengths and principal point
/// finite and positive, distortion coefficients finite (`invalid_intrinsics` otherwise).
pub fn camera(fx: f64, fy: f64, cx: f64, cy: f64, distortion: BrownConrady) -> Result<Camera, Error> {
    if !(cx.is_finite() && cy.is_finite() && cx > 0.0 && cy > 0.0) {
        return Err(GeometryError::InvalidIntrinsics(format!(
            "principal point must be finite and positive, got cx={cx}, cy={cy}"
        ))
        .into());
    }
    Ok(Camera::pinhole(fx, fy, cx, cy)?.with_distortion(distortion)?)
}

/// The answer's options from their text forms: `axes` (`opencv`, `opengl`, `arkit`; default OpenCV) and
/// `directions` (comma-separated `world_from_camera`, `camera_from_world`; default both).
pub fn options(axes: Option<&str>, directions: Option<&str>) -> Result<LocalizeOptions, Error> {
    Ok(LocalizeOptions {
        axes: axes.map(AxisConvention::parse).transpose()?.unwrap_or_default(),
        directions: directions.map(PoseDirections::parse).transpose()?.unwrap_or_default(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intrinsics_are_finite_and_positive() {
        assert!(camera(525.0, 525.0, 320.0, 240.0, BrownConrady::default()).is_ok());
        for (fx, cx) in
            [(525.0, -1.0), (525.0, 0.0), (525.0, f64::NAN), (-525.0, 320.0), (f64::INFINITY, 320.0)]
        {
            let error = camera(fx, 525.0, cx, 240.0, BrownConrady::default()).expect_err("refused");
            assert_eq!(error.code(), "invalid_intrinsics", "fx={fx} cx={cx}");
        }
        let distortion = BrownConrady { k1: f64::NAN, ..BrownConrady::default() };
        assert_eq!(
            camera(525.0, 525.0, 320.0, 240.0, distortion).expect_err("NaN k1").code(),
            "invalid_intrinsics"
        );
    }
}
