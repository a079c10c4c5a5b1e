//! A view from above of a scene: world points projected onto a horizontal plane, for the status page's map of
//! camera positions.
//!
//! The plane's normal is the scene's up direction when one is known (the mapping cameras' mean up vector,
//! `-y` of their OpenCV axes, a fair guess of gravity for a handheld capture), else the direction in which
//! the points vary least (principal component analysis; its sign, and so the view's handedness, is then
//! arbitrary). The plan's `u` axis is the points' main horizontal direction, and `u`, `v`, `up` are a
//! right-handed frame, so that a plan seen with `v` upwards on a screen is seen from above, not mirrored.

use nalgebra::{Matrix3, SymmetricEigen, Vector3};

/// An orthographic view from above: plan coordinates `(u, v)` in metres of a world point `p` are
/// `((p - origin) . u_axis, (p - origin) . v_axis)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanView {
    /// The plane's origin in the world frame: the points' centroid.
    pub origin: Vector3<f64>,
    /// The plan's first axis, a unit vector of the world frame, perpendicular to `up`.
    pub u_axis: Vector3<f64>,
    /// The plan's second axis: `up x u_axis`.
    pub v_axis: Vector3<f64>,
    /// The plane's unit normal, pointing up.
    pub up: Vector3<f64>,
}

impl PlanView {
    /// The view of `points_world` (metres) seen along `up` (any length; ignored when zero or not finite).
    /// `None` for fewer than three points, non-finite points, or points that span no plane (all on one line
    /// seen from above, or a single point).
    pub fn fit(points_world: &[[f64; 3]], up: Option<[f64; 3]>) -> Option<Self> {
        if points_world.len() < 3 || points_world.iter().flatten().any(|c| !c.is_finite()) {
            return None;
        }
        let n = points_world.len() as f64;
        let origin = points_world.iter().map(|p| Vector3::from(*p)).sum::<Vector3<f64>>() / n;
        let covariance = points_world
            .iter()
            .map(|p| {
                let d = Vector3::from(*p) - origin;
                d * d.transpose()
            })
            .sum::<Matrix3<f64>>()
            / n;
        let up = match up.map(Vector3::from).and_then(|u| u.try_normalize(1e-12)) {
            Some(up) if up.iter().all(|c| c.is_finite()) => up,
            _ => {
                let eigen = SymmetricEigen::new(covariance);
                eigen.eigenvectors.column(eigen.eigenvalues.imin()).into_owned()
            }
        };
        // The main horizontal direction: the leading eigenvector of the covariance restricted to the plane.
        let flatten = Matrix3::identity() - up * up.transpose();
        let horizontal = flatten * covariance * flatten;
        let eigen = SymmetricEigen::new(horizontal);
        let spread = eigen.eigenvalues.max();
        if !(spread.is_finite() && spread > 1e-12) {
            return None;
        }
        let u_axis = eigen.eigenvectors.column(eigen.eigenvalues.imax()).into_owned().try_normalize(1e-12)?;
        let v_axis = up.cross(&u_axis);
        Some(Self { origin, u_axis, v_axis, up })
    }

    /// Plan coordinates `(u, v)` of a world point, metres.
    pub fn project(&self, point_world: [f64; 3]) -> [f64; 2] {
        let d = Vector3::from(point_world) - self.origin;
        [d.dot(&self.u_axis), d.dot(&self.v_axis)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::rng::Rng;

    /// Points scattered on an ellipse in the world's x-z plane (y is down, as in 7-Scenes), a few centimetres
    /// of height noise: a walk around a room.
    fn walk(rng: &mut Rng) -> Vec<[f64; 3]> {
        (0..200)
            .map(|i| {
                let a = i as f64 * 0.1;
                [2.0 + 3.0 * a.cos(), -1.5 + 0.05 * (rng.uniform() - 0.5), 1.0 + 1.0 * a.sin()]
            })
            .collect()
    }

    #[test]
    fn sees_a_walk_from_above_with_the_long_side_along_u() {
        let mut rng = Rng::seed_from_u64(7);
        let points = walk(&mut rng);
        for up in [Some([0.0, -2.0, 0.0]), None] {
            let plan = PlanView::fit(&points, up).expect("a plane");
            assert!(plan.up.dot(&Vector3::y()).abs() > 0.999, "{up:?}: up {:?}", plan.up);
            assert!(plan.u_axis.dot(&Vector3::x()).abs() > 0.999, "{up:?}: u {:?}", plan.u_axis);
            // Right-handed: u x v = up.
            assert!((plan.u_axis.cross(&plan.v_axis) - plan.up).norm() < 1e-9);
            // Distances in the plane are kept to a millimetre (the 5 cm of height noise tilts a fitted normal).
            let (a, b) = (plan.project(points[0]), plan.project(points[31]));
            let world =
                ((points[0][0] - points[31][0]).powi(2) + (points[0][2] - points[31][2]).powi(2)).sqrt();
            assert!(((a[0] - b[0]).hypot(a[1] - b[1]) - world).abs() < 1e-3, "{up:?}");
        }
    }

    #[test]
    fn a_given_up_fixes_the_handedness_so_the_view_is_not_mirrored() {
        let mut rng = Rng::seed_from_u64(3);
        let points = walk(&mut rng);
        // Seen from above (up = -y), the world's +x and +z axes appear in one rotational order; seen from below
        // they appear in the other. Their plan images' cross product tells the two apart.
        let order = |up: [f64; 3]| {
            let plan = PlanView::fit(&points, Some(up)).expect("a plane");
            let (o, x, z) =
                (plan.project([0.0; 3]), plan.project([1.0, 0.0, 0.0]), plan.project([0.0, 0.0, 1.0]));
            let (ex, ez) = ([x[0] - o[0], x[1] - o[1]], [z[0] - o[0], z[1] - o[1]]);
            ex[0] * ez[1] - ex[1] * ez[0] > 0.0
        };
        assert_ne!(order([0.0, -1.0, 0.0]), order([0.0, 1.0, 0.0]));
    }

    #[test]
    fn refuses_what_spans_no_plane() {
        assert_eq!(PlanView::fit(&[[0.0; 3], [1.0, 0.0, 0.0]], None), None);
        let vertical = [[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 2.0, 0.0]];
        assert_eq!(PlanView::fit(&vertical, Some([0.0, 1.0, 0.0])), None);
        let with_nan = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, f64::NAN]];
        assert_eq!(PlanView::fit(&with_nan, None), None);
    }
}
