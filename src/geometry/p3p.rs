//! The P3P minimal solver: camera pose from three 2D-3D correspondences.
//!
//! Lambda Twist (M. Persson and K. Nordberg, "Lambda Twist: An Accurate Fast Robust Perspective Three Point
//! (P3P) Solver", ECCV 2018). The three depth equations `|l_i y_i - l_j y_j|^2 = |x_i - x_j|^2` are quadrics in
//! `lambda = (l_1, l_2, l_3)`; a degenerate member `D0 = D1 + g D2` of their pencil (a root `g` of the cubic
//! `det(D1 + g D2) = 0`) factors into two planes through the origin, and each plane reduces the system to a
//! quadratic. The depths are polished by Gauss-Newton on the original equations, and the rotation follows from
//! the two triangles `R [d12 d13 d12 x d13] = [e12 e13 e12 x e13]`.

use nalgebra::{Matrix3, Vector3};

use super::transform::CameraFromWorld;

/// Gauss-Newton steps that polish the depths (Lambda Twist uses 5; 3 reach machine precision in our tests).
const DEPTH_REFINEMENT_STEPS: usize = 5;

/// Solves P3P (Lambda Twist) and appends every real solution with positive depths to `out` (at most 4).
///
/// `bearings` are unit vectors in the camera frame (OpenCV axes), `points_world` the matching scene points.
/// Degenerate samples (coincident or collinear scene points, coincident bearings, non-finite input) give no
/// solution, never a NaN. Returns the number of solutions appended.
pub fn p3p(
    bearings: &[Vector3<f64>; 3],
    points_world: &[Vector3<f64>; 3],
    out: &mut Vec<CameraFromWorld>,
) -> usize {
    let [y1, y2, y3] = bearings;
    let [x1, x2, x3] = points_world;

    let d12 = x1 - x2;
    let d13 = x1 - x3;
    let d23 = x2 - x3;
    let a12 = d12.norm_squared();
    let a13 = d13.norm_squared();
    let a23 = d23.norm_squared();
    let normal = d12.cross(&d13);
    // Collinear or coincident scene points (relative sine of the triangle's angle below 1e-7).
    if !(normal.norm_squared() > 1e-14 * a12 * a13) || !(a23 > 0.0) {
        return 0;
    }
    let c12 = y1.dot(y2);
    let c13 = y1.dot(y3);
    let c23 = y2.dot(y3);
    // Coincident bearings, or NaN anywhere in the bearings.
    const MAX_COSINE: f64 = 1.0 - 1e-12;
    if !(c12 < MAX_COSINE && c13 < MAX_COSINE && c23 < MAX_COSINE) {
        return 0;
    }
    let b12 = -2.0 * c12;
    let b13 = -2.0 * c13;
    let b23 = -2.0 * c23;

    // Quadrics lambda^T M_ij lambda = a_ij and two homogeneous combinations of them.
    // M12 = [[1, -c12, 0], [-c12, 1, 0], [0, 0, 0]], M13 and M23 alike; D1 = a23 M12 - a12 M23 and
    // D2 = a23 M13 - a13 M23 vanish on the true depths.
    let d1 = Matrix3::new(a23, -c12 * a23, 0.0, -c12 * a23, a23 - a12, c23 * a12, 0.0, c23 * a12, -a12);
    let d2 = Matrix3::new(a23, 0.0, -c13 * a23, 0.0, -a13, c23 * a13, -c13 * a23, c23 * a13, a23 - a13);

    let Some(d0) = degenerate_pencil_member(&d1, &d2) else {
        return 0;
    };
    let Some((e1, e2, ratio)) = plane_pair(&d0) else {
        return 0;
    };
    let Some(x_inverse) = Matrix3::from_columns(&[d12, d13, normal]).try_inverse() else {
        return 0;
    };

    let before = out.len();
    let signs: &[f64] = if ratio > 0.0 { &[1.0, -1.0] } else { &[1.0] };
    for &sign in signs {
        // Plane n . lambda = 0 with n = e1 - s e2, solved for l1 = w0 l2 + w1 l3.
        let n = e1 - e2 * (sign * ratio);
        if !(n.x.abs() > 1e-12 * n.norm()) {
            continue;
        }
        let w0 = -n.y / n.x;
        let w1 = -n.z / n.x;
        // a13 * eq12 - a12 * eq13 = 0, divided by l2^2, with tau = l3 / l2: a quadratic in tau.
        let qa = (a13 - a12) * w1 * w1 - a12 * b13 * w1 - a12;
        let qb = a13 * b12 * w1 - a12 * b13 * w0 - 2.0 * w0 * w1 * (a12 - a13);
        let qc = (a13 - a12) * w0 * w0 + a13 * b12 * w0 + a13;
        for tau in real_quadratic_roots(qa, qb, qc).into_iter().flatten() {
            if !(tau > 0.0) {
                continue;
            }
            let l2_squared = a23 / (tau * (b23 + tau) + 1.0);
            if !(l2_squared > 0.0) {
                continue;
            }
            let l2 = l2_squared.sqrt();
            let l3 = tau * l2;
            let l1 = w0 * l2 + w1 * l3;
            if !(l1 > 0.0) {
                continue;
            }
            let depths = refine_depths([l1, l2, l3], [a12, a13, a23], [b12, b13, b23]);
            if !depths.iter().all(|&l| l > 0.0 && l.is_finite()) || out.len() - before >= 4 {
                continue;
            }
            // A root of a numerically degenerate factorisation may not satisfy the original equations even after
            // polishing; it would give a matrix that is not a rotation.
            if depth_residual(depths, [a12, a13, a23], [b12, b13, b23]) > 1e-9 * a12.max(a13).max(a23) {
                continue;
            }
            let p1 = y1 * depths[0];
            let e12 = p1 - y2 * depths[1];
            let e13 = p1 - y3 * depths[2];
            let y_matrix = Matrix3::from_columns(&[e12, e13, e12.cross(&e13)]);
            let rotation = y_matrix * x_inverse;
            let translation = p1 - rotation * x1;
            if rotation.iter().chain(translation.iter()).all(|v| v.is_finite()) {
                out.push(CameraFromWorld::from_matrix_unchecked(rotation, translation));
            }
        }
    }
    out.len() - before
}

/// A member `D0` of the pencil `D1 + g D2` (or `D2 + h D1`) with `det(D0) = 0`, at the largest real root of the
/// cubic (parametrised so that its leading coefficient is the larger of `det D1`, `det D2`). Lambda Twist also
/// takes a single root; with the largest one the true pose is among the solutions in all 20 000 random
/// configurations of the test below.
fn degenerate_pencil_member(d1: &Matrix3<f64>, d2: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    // det(A + g B) = det A + g tr(adj(A) B) + g^2 tr(adj(B) A) + g^3 det B.
    let det1 = d1.determinant();
    let det2 = d2.determinant();
    let mixed1 = trace_of_product(&adjugate(d1), d2);
    let mixed2 = trace_of_product(&adjugate(d2), d1);
    let (a, b, coefficients) = if det2.abs() >= det1.abs() {
        (d1, d2, [det2, mixed2, mixed1, det1])
    } else {
        (d2, d1, [det1, mixed1, mixed2, det2])
    };
    let g = largest_real_cubic_root(coefficients)?;
    Some(a + b * g)
}

/// `tr(A B)` without forming the product.
#[inline]
fn trace_of_product(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
    a.component_mul(&b.transpose()).sum()
}

/// For a symmetric rank-2 `d0 = s1 e1 e1^T + s2 e2 e2^T` with `|s1| >= |s2|`, returns `(e1, e2, sqrt(-s2/s1))`.
/// When both eigenvalues have the same sign the quadric is only the line `e1 . lambda = e2 . lambda = 0`; the
/// ratio is then 0 and the plane `e1 . lambda = 0` containing it is used, candidates off the line being
/// removed by the residual check in [`p3p`].
fn plane_pair(d0: &Matrix3<f64>) -> Option<(Vector3<f64>, Vector3<f64>, f64)> {
    let trace = d0.trace();
    let minors = principal_minor_sum(d0);
    let root = (trace * trace - 4.0 * minors).max(0.0).sqrt();
    let (sa, sb) = (0.5 * (trace + root), 0.5 * (trace - root));
    let (s1, s2) = if sa.abs() >= sb.abs() { (sa, sb) } else { (sb, sa) };
    if !(s1.abs() > 0.0) {
        return None;
    }
    let e1 = null_vector(&(d0 - Matrix3::identity() * s1))?;
    let e2 = null_vector(&(d0 - Matrix3::identity() * s2))?;
    Some((e1, e2, (-s2 / s1).max(0.0).sqrt()))
}

/// Unit vector spanning the null space of a rank-2 3x3 matrix: the largest cross product of two rows.
#[inline]
fn null_vector(m: &Matrix3<f64>) -> Option<Vector3<f64>> {
    let r0 = Vector3::new(m[(0, 0)], m[(0, 1)], m[(0, 2)]);
    let r1 = Vector3::new(m[(1, 0)], m[(1, 1)], m[(1, 2)]);
    let r2 = Vector3::new(m[(2, 0)], m[(2, 1)], m[(2, 2)]);
    let c01 = r0.cross(&r1);
    let c02 = r0.cross(&r2);
    let c12 = r1.cross(&r2);
    let (n01, n02, n12) = (c01.norm_squared(), c02.norm_squared(), c12.norm_squared());
    let (best, norm_sq) = if n01 >= n02 && n01 >= n12 {
        (c01, n01)
    } else if n02 >= n12 {
        (c02, n02)
    } else {
        (c12, n12)
    };
    (norm_sq > 0.0 && norm_sq.is_finite()).then(|| best / norm_sq.sqrt())
}

fn principal_minor_sum(m: &Matrix3<f64>) -> f64 {
    m[(0, 0)] * m[(1, 1)] - m[(0, 1)] * m[(1, 0)] + m[(0, 0)] * m[(2, 2)] - m[(0, 2)] * m[(2, 0)]
        + m[(1, 1)] * m[(2, 2)]
        - m[(1, 2)] * m[(2, 1)]
}

fn adjugate(m: &Matrix3<f64>) -> Matrix3<f64> {
    let c =
        |r0: usize, r1: usize, c0: usize, c1: usize| m[(r0, c0)] * m[(r1, c1)] - m[(r0, c1)] * m[(r1, c0)];
    Matrix3::new(
        c(1, 2, 1, 2),
        -c(0, 2, 1, 2),
        c(0, 1, 1, 2),
        -c(1, 2, 0, 2),
        c(0, 2, 0, 2),
        -c(0, 1, 0, 2),
        c(1, 2, 0, 1),
        -c(0, 2, 0, 1),
        c(0, 1, 0, 1),
    )
}

/// Largest absolute residual of the three depth equations.
fn depth_residual(l: [f64; 3], a: [f64; 3], b: [f64; 3]) -> f64 {
    let [l1, l2, l3] = l;
    let r12 = l1 * l1 + l2 * l2 + b[0] * l1 * l2 - a[0];
    let r13 = l1 * l1 + l3 * l3 + b[1] * l1 * l3 - a[1];
    let r23 = l2 * l2 + l3 * l3 + b[2] * l2 * l3 - a[2];
    r12.abs().max(r13.abs()).max(r23.abs())
}

/// Gauss-Newton on `l_i^2 + l_j^2 + b_ij l_i l_j = a_ij` (three equations, three unknowns).
fn refine_depths(mut l: [f64; 3], a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    let [a12, a13, a23] = a;
    let [b12, b13, b23] = b;
    for _ in 0..DEPTH_REFINEMENT_STEPS {
        let [l1, l2, l3] = l;
        let r = Vector3::new(
            l1 * l1 + l2 * l2 + b12 * l1 * l2 - a12,
            l1 * l1 + l3 * l3 + b13 * l1 * l3 - a13,
            l2 * l2 + l3 * l3 + b23 * l2 * l3 - a23,
        );
        if r.amax() < 1e-13 * a12.max(a13).max(a23) {
            break;
        }
        let j = Matrix3::new(
            2.0 * l1 + b12 * l2,
            2.0 * l2 + b12 * l1,
            0.0,
            2.0 * l1 + b13 * l3,
            0.0,
            2.0 * l3 + b13 * l1,
            0.0,
            2.0 * l2 + b23 * l3,
            2.0 * l3 + b23 * l2,
        );
        let Some(j_inverse) = j.try_inverse() else { break };
        let step = j_inverse * r;
        if !step.iter().all(|v| v.is_finite()) {
            break;
        }
        l = [l1 - step.x, l2 - step.y, l3 - step.z];
    }
    l
}

/// Real roots of `a t^2 + b t + c` in a cancellation-free form; a slightly negative discriminant (rounding
/// at a double root) counts as zero.
fn real_quadratic_roots(a: f64, b: f64, c: f64) -> [Option<f64>; 2] {
    let mut disc = b * b - 4.0 * a * c;
    if disc < 0.0 && disc > -1e-12 * (b * b + (4.0 * a * c).abs()) {
        disc = 0.0;
    }
    if !(disc >= 0.0) {
        return [None, None];
    }
    if a == 0.0 {
        return [(b != 0.0).then(|| -c / b), None];
    }
    let q = -0.5 * (b + disc.sqrt().copysign(b));
    if q == 0.0 {
        return [Some(0.0), None];
    }
    [Some(q / a), Some(c / q)]
}

/// Cube root of a non-negative finite `x`: an exponent-dividing bit estimate polished by Halley steps (cubic
/// convergence, one division each) to about 1e-15 relative error. The software `cbrt` behind `f64::cbrt`
/// costs several times more, and the roots are polished on the cubic afterwards anyway.
#[inline]
fn cube_root(x: f64) -> f64 {
    if !(x > 0.0) || !x.is_finite() {
        return if x.is_finite() { 0.0 } else { x };
    }
    // Dividing the biased exponent by three (Kahan's trick); within a few per cent of the root.
    let mut y = f64::from_bits(x.to_bits() / 3 + 0x2A9F_7893_782D_A1CE);
    for _ in 0..3 {
        let y3 = y * y * y;
        y *= (y3 + 2.0 * x) / (2.0 * y3 + x);
    }
    y
}

/// Largest real root of `k[0] t^3 + k[1] t^2 + k[2] t + k[3]` (Cardano, or the trigonometric form when all three
/// roots are real), polished by two Newton steps. `None` if the leading coefficient is zero or anything is
/// non-finite.
fn largest_real_cubic_root(k: [f64; 4]) -> Option<f64> {
    if !(k[0] != 0.0 && k.iter().all(|v| v.is_finite())) {
        return None;
    }
    let (p, q, r) = (k[1] / k[0], k[2] / k[0], k[3] / k[0]);
    // t = s - p/3 gives s^3 + P s + Q = 0.
    let big_p = q - p * p / 3.0;
    let big_q = 2.0 * p * p * p / 27.0 - p * q / 3.0 + r;
    let shift = -p / 3.0;
    let disc = 0.25 * big_q * big_q + big_p * big_p * big_p / 27.0;
    let mut t = if disc > 0.0 || big_p >= 0.0 {
        let a = -cube_root(0.5 * big_q.abs() + disc.max(0.0).sqrt()).copysign(big_q);
        let b = if a != 0.0 { -big_p / (3.0 * a) } else { 0.0 };
        a + b + shift
    } else {
        // Three real roots m cos(theta - 2 pi k / 3) + shift; k = 0 is the largest since theta is in [0, pi/3].
        let m = 2.0 * (-big_p / 3.0).sqrt();
        let cos_arg = (3.0 * big_q / (big_p * m)).clamp(-1.0, 1.0);
        m * (cos_arg.acos() / 3.0).cos() + shift
    };
    for _ in 0..2 {
        let f = ((t + p) * t + q) * t + r;
        let df = (3.0 * t + 2.0 * p) * t + q;
        if df != 0.0 && (t - f / df).is_finite() {
            t -= f / df;
        }
    }
    t.is_finite().then_some(t)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::rng::Rng;
    use nalgebra::{Quaternion, UnitQuaternion};

    fn random_pose(rng: &mut Rng) -> CameraFromWorld {
        let q = Quaternion::new(rng.normal(), rng.normal(), rng.normal(), rng.normal());
        let rotation = UnitQuaternion::from_quaternion(q).to_rotation_matrix();
        let centre =
            Vector3::new(rng.uniform_in(-5.0, 5.0), rng.uniform_in(-5.0, 5.0), rng.uniform_in(-5.0, 5.0));
        CameraFromWorld::from_parts(rotation, -(rotation * centre))
    }

    /// Three points in front of the camera within a 60 degree field of view, at 0.5 to 10 m.
    fn random_sample(
        rng: &mut Rng,
        camera_from_world: &CameraFromWorld,
    ) -> ([Vector3<f64>; 3], [Vector3<f64>; 3]) {
        let world_from_camera = camera_from_world.inverse();
        let mut bearings = [Vector3::zeros(); 3];
        let mut points = [Vector3::zeros(); 3];
        for i in 0..3 {
            let b = Vector3::new(rng.uniform_in(-0.6, 0.6), rng.uniform_in(-0.45, 0.45), 1.0).normalize();
            let depth = rng.uniform_in(0.5, 10.0);
            bearings[i] = b;
            points[i] = world_from_camera.transform_point(&(b * depth));
        }
        (bearings, points)
    }

    fn pose_error(a: &CameraFromWorld, b: &CameraFromWorld) -> f64 {
        (a.rotation_matrix() - b.rotation_matrix()).abs().max() + (a.translation() - b.translation()).amax()
    }

    #[test]
    fn true_pose_is_among_the_roots_over_many_random_configurations() {
        let mut rng = Rng::seed_from_u64(2018);
        let trials = 20_000;
        let mut found = 0;
        let mut errors = Vec::with_capacity(trials);
        let mut out = Vec::new();
        for _ in 0..trials {
            let truth = random_pose(&mut rng);
            let (bearings, points) = random_sample(&mut rng, &truth);
            out.clear();
            p3p(&bearings, &points, &mut out);
            assert!(out.len() <= 4);
            let best = out.iter().map(|s| pose_error(s, &truth)).fold(f64::INFINITY, f64::min);
            errors.push(best);
            if best < 1e-6 {
                found += 1;
            }
        }
        errors.sort_by(f64::total_cmp);
        let median = errors[trials / 2];
        assert_eq!(found, trials, "true pose (within 1e-6) among the roots");
        assert!(median < 1e-10, "median error {median:e}");
    }

    #[test]
    fn every_returned_solution_reprojects_the_sample_exactly() {
        let mut rng = Rng::seed_from_u64(7);
        let mut out = Vec::new();
        let mut solutions = 0;
        for _ in 0..2000 {
            let truth = random_pose(&mut rng);
            let (bearings, points) = random_sample(&mut rng, &truth);
            out.clear();
            solutions += p3p(&bearings, &points, &mut out);
            for solution in &out {
                let r = solution.rotation_matrix();
                assert!((r.transpose() * r - Matrix3::identity()).amax() < 1e-9, "not a rotation");
                assert!((r.determinant() - 1.0).abs() < 1e-9);
                for i in 0..3 {
                    let p = solution.transform_point(&points[i]);
                    assert!(p.z > 0.0);
                    assert!((p.normalize() - bearings[i]).norm() < 1e-7, "bearing residual");
                }
            }
        }
        assert!(solutions >= 2000, "{solutions} solutions in 2000 samples");
    }

    #[test]
    fn degenerate_samples_give_no_solution_and_no_nan() {
        let mut rng = Rng::seed_from_u64(9);
        let truth = random_pose(&mut rng);
        let (bearings, points) = random_sample(&mut rng, &truth);
        let mut out = Vec::new();

        let coincident = [points[0], points[0], points[2]];
        assert_eq!(p3p(&bearings, &coincident, &mut out), 0);

        let collinear = [points[0], points[1], points[0] * 2.0 - points[1]];
        assert_eq!(p3p(&bearings, &collinear, &mut out), 0);

        let same_bearing = [bearings[0], bearings[0], bearings[2]];
        assert_eq!(p3p(&same_bearing, &points, &mut out), 0);

        let nan_point = [points[0], Vector3::new(f64::NAN, 0.0, 0.0), points[2]];
        assert_eq!(p3p(&bearings, &nan_point, &mut out), 0);

        let inf_bearing = [bearings[0], bearings[1], Vector3::new(f64::INFINITY, 0.0, 1.0)];
        assert_eq!(p3p(&inf_bearing, &points, &mut out), 0);
        assert!(out.is_empty());
    }

    #[test]
    fn cube_root_is_accurate_over_many_magnitudes() {
        for e in -300..300 {
            for m in [1.0, 1.7, 3.3, 7.9] {
                let x = m * 10f64.powi(e);
                let y = cube_root(x);
                assert!(((y * y * y) / x - 1.0).abs() < 1e-14, "cube_root({x}) = {y}");
            }
        }
        assert!(cube_root(0.0).abs() < f64::MIN_POSITIVE);
    }

    #[test]
    fn cubic_and_quadratic_roots_are_correct() {
        // (t - 1)(t - 2)(t + 3) = t^3 - 7t + 6: three real roots, the largest is 2.
        let largest = largest_real_cubic_root([1.0, 0.0, -7.0, 6.0]).expect("cubic");
        assert!((largest - 2.0).abs() < 1e-12, "{largest}");
        // -(t - 1)(t - 5)(t - 9), leading coefficient negative.
        let largest = largest_real_cubic_root([-1.0, 15.0, -59.0, 45.0]).expect("cubic");
        assert!((largest - 9.0).abs() < 1e-12, "{largest}");
        // 2 (t^3 + t + 1) has one real root near -0.6823278.
        let one = largest_real_cubic_root([2.0, 0.0, 2.0, 2.0]).expect("cubic");
        assert!((one + 0.682_327_803_828_019_3).abs() < 1e-12);
        assert!(largest_real_cubic_root([0.0, 1.0, 2.0, 3.0]).is_none());
        let q: Vec<f64> = real_quadratic_roots(1.0, -3.0, 2.0).into_iter().flatten().collect();
        assert!(q.contains(&1.0) && q.contains(&2.0));
        assert_eq!(real_quadratic_roots(1.0, 0.0, 1.0), [None, None]);
    }
}
