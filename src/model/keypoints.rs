//! Sparse-mode arithmetic shared with the trainer (training/src/ascore_train/detector.py and sparse.py), written
//! once here: keypoints from the detector's score map, and bilinear sampling of the stride-8 descriptor map at
//! them. Pixel convention: input pixels, centres at integers, x = column, y = row; feature cell (i, j) sits at
//! pixel (8j + 4, 8i + 4).

/// Keypoints from a `height x width` score map (row-major) whose non-zero entries are the detector's kept maxima:
/// every pixel with score > 0, by score descending, ties by row-major index ascending, at most `max_keypoints`.
/// Returns `[x, y]` in input pixels. The trainer's `select_keypoints` applies the same rule.
pub fn select_keypoints(scores_hw: &[f32], width: usize, max_keypoints: usize) -> Vec<[f32; 2]> {
    let mut kept: Vec<(f32, usize)> =
        scores_hw.iter().enumerate().filter(|(_, s)| **s > 0.0).map(|(index, &s)| (s, index)).collect();
    // Scores are finite and positive here, so total_cmp is the numeric order.
    kept.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
    kept.truncate(max_keypoints);
    kept.into_iter().map(|(_, index)| [(index % width) as f32, (index / width) as f32]).collect()
}

/// Samples a `dim x rows x cols` feature map (row-major) at each keypoint, bilinearly: grid position
/// gx = (x - 4) / 8, gy = (y - 4) / 8 for stride 8, clamped to the grid, then the four neighbouring cells.
/// Returns `keypoints.len() x dim` descriptors, row-major.
pub fn sample_bilinear(
    features_dhw: &[f32],
    dim: usize,
    rows: usize,
    cols: usize,
    stride: usize,
    keypoints: &[[f32; 2]],
) -> Vec<f32> {
    let half = stride as f32 / 2.0;
    let plane = rows * cols;
    let mut out = Vec::with_capacity(keypoints.len() * dim);
    for &[x, y] in keypoints {
        let gx = ((x - half) / stride as f32).clamp(0.0, (cols - 1) as f32);
        let gy = ((y - half) / stride as f32).clamp(0.0, (rows - 1) as f32);
        let (x0, y0) = (gx.floor() as usize, gy.floor() as usize);
        let (x1, y1) = ((x0 + 1).min(cols - 1), (y0 + 1).min(rows - 1));
        let (ax, ay) = (gx - x0 as f32, gy - y0 as f32);
        let weights = [(1.0 - ax) * (1.0 - ay), ax * (1.0 - ay), (1.0 - ax) * ay, ax * ay];
        let cells = [y0 * cols + x0, y0 * cols + x1, y1 * cols + x0, y1 * cols + x1];
        for channel in 0..dim {
            let base = channel * plane;
            out.push(weights.iter().zip(cells).map(|(w, cell)| w * features_dhw[base + cell]).sum());
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keypoints_follow_score_then_row_major_order() {
        let width = 4;
        let mut scores = vec![0.0_f32; 12];
        scores[5] = 0.5; // (1, 1)
        scores[2] = 0.9; // (2, 0)
        scores[10] = 0.5; // (2, 2): same score as index 5, later in row-major order
        scores[7] = -1.0; // negative: not a keypoint
        assert_eq!(select_keypoints(&scores, width, 10), vec![[2.0, 0.0], [1.0, 1.0], [2.0, 2.0]]);
        assert_eq!(select_keypoints(&scores, width, 2), vec![[2.0, 0.0], [1.0, 1.0]]);
        assert!(select_keypoints(&[0.0; 6], 3, 5).is_empty());
    }

    /// A feature map linear in pixel position, F[c](u, v) = a_c u + b_c v + c_c at cell centres: bilinear
    /// sampling must give the same linear function at any keypoint inside the cell-centre grid, and the border
    /// cells' values beyond it (clamping).
    #[test]
    fn bilinear_sampling_reproduces_an_analytic_linear_map() {
        let (dim, rows, cols, stride) = (3, 5, 7, 8);
        let coefficients = [(0.5_f32, -0.25_f32, 1.0_f32), (0.0, 1.0, -2.0), (-1.5, 0.75, 0.25)];
        let mut features = vec![0.0_f32; dim * rows * cols];
        for (c, (a, b, k)) in coefficients.iter().enumerate() {
            for i in 0..rows {
                for j in 0..cols {
                    let (u, v) = ((8 * j + 4) as f32, (8 * i + 4) as f32);
                    features[c * rows * cols + i * cols + j] = a * u + b * v + k;
                }
            }
        }
        let interior = [[4.0, 4.0], [13.0, 9.5], [27.25, 30.0], [52.0, 36.0], [44.0, 21.0]];
        let sampled = sample_bilinear(&features, dim, rows, cols, stride, &interior);
        for (n, [u, v]) in interior.iter().enumerate() {
            for (c, (a, b, k)) in coefficients.iter().enumerate() {
                let expected = a * u + b * v + k;
                assert!((sampled[n * dim + c] - expected).abs() < 1e-4, "{u},{v} c{c}");
            }
        }
        // Outside the centre grid the position is clamped: pixel (0, 0) reads cell (0, 0) exactly, pixel
        // (55, 39) (last pixel) reads the last cell.
        let corners = sample_bilinear(&features, dim, rows, cols, stride, &[[0.0, 0.0], [55.0, 39.0]]);
        for (c, (a, b, k)) in coefficients.iter().enumerate() {
            assert!((corners[c] - (a * 4.0 + b * 4.0 + k)).abs() < 1e-5);
            assert!((corners[dim + c] - (a * 52.0 + b * 36.0 + k)).abs() < 1e-5);
        }
    }
}
