//! Micro-benchmarks of the pose solver's inner pieces (P3P, one residual), to explain where the RANSAC
//! loop's time goes. Run: `cargo bench --bench solver`. Prints nanoseconds per call; no peer here (the
//! end-to-end comparison with PoseLib and OpenCV is `benches/pnp_compare.sh`).

use std::hint::black_box;
use std::time::Instant;

use ascore::geometry::p3p::p3p;
use ascore::geometry::rng::Rng;
use ascore::geometry::{Camera, CameraFromWorld, Correspondences};
use nalgebra::{Rotation3, Vector2, Vector3};

/// Bearings (camera frame) and scene points of one minimal sample.
type Sample = ([Vector3<f64>; 3], [Vector3<f64>; 3]);

fn main() {
    let mut rng = Rng::seed_from_u64(1);
    let camera_from_world = CameraFromWorld::from_parts(
        Rotation3::from_euler_angles(0.1, 0.2, 0.3),
        Vector3::new(0.1, -0.2, 0.3),
    );
    let world_from_camera = camera_from_world.inverse();
    let samples: Vec<Sample> = (0..4096)
        .map(|_| {
            let mut b = [Vector3::zeros(); 3];
            let mut x = [Vector3::zeros(); 3];
            for i in 0..3 {
                b[i] = Vector3::new(rng.uniform_in(-0.6, 0.6), rng.uniform_in(-0.45, 0.45), 1.0).normalize();
                x[i] = world_from_camera.transform_point(&(b[i] * rng.uniform_in(0.5, 4.0)));
            }
            (b, x)
        })
        .collect();
    let mut out = Vec::with_capacity(4);
    let rounds = 100;
    let start = Instant::now();
    let mut solutions = 0;
    for _ in 0..rounds {
        for (b, x) in &samples {
            out.clear();
            solutions += p3p(black_box(b), black_box(x), &mut out);
        }
    }
    let calls = rounds * samples.len();
    println!(
        "p3p: {:.1} ns/call, {:.2} solutions/call",
        start.elapsed().as_secs_f64() * 1e9 / calls as f64,
        solutions as f64 / calls as f64
    );

    let camera = Camera::pinhole(525.0, 525.0, 320.0, 240.0).expect("valid");
    let pixels: Vec<Vector2<f64>> =
        (0..4800).map(|i| Vector2::new((i % 80 * 8 + 4) as f64, (i / 80 * 8 + 4) as f64)).collect();
    let points: Vec<Vector3<f64>> = pixels
        .iter()
        .map(|p| {
            let xy = camera.normalized(p).expect("pinhole");
            world_from_camera.transform_point(&(Vector3::new(xy.x, xy.y, 1.0) * 2.0))
        })
        .collect();
    let data = Correspondences::new(&camera, &pixels, &points).expect("valid");
    let start = Instant::now();
    let passes = 2000;
    let mut inliers = 0usize;
    for _ in 0..passes {
        inliers += data.count_inliers(black_box(&camera_from_world), 10.0);
    }
    println!(
        "residual: {:.2} ns/point ({inliers} inliers counted)",
        start.elapsed().as_secs_f64() * 1e9 / (passes * data.len()) as f64
    );
}
