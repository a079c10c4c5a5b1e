//! The pictures `ascore eval --plots DIR` writes (SVG, with plotters): camera positions from above, estimated
//! against true, coloured by error; and the cumulative error curves.

use std::path::Path;

use plotters::prelude::*;

use super::FrameResult;
use crate::Error;

fn plot_error(path: &Path, error: impl std::fmt::Display) -> Error {
    Error::format(path, format!("cannot draw: {error}"))
}

/// Colour of a translation error: green under 5 cm, yellow under 10, orange under 25, red beyond.
fn error_colour(cm: f64) -> RGBColor {
    match cm {
        c if c < 5.0 => RGBColor(0, 150, 60),
        c if c < 10.0 => RGBColor(220, 180, 0),
        c if c < 25.0 => RGBColor(240, 120, 0),
        _ => RGBColor(200, 30, 30),
    }
}

/// Top view: the two world axes along which the true camera centres spread most (the third, the least spread,
/// is taken as up). True centres as black rings, estimates as dots coloured by error, joined by grey lines;
/// frames not localized as red crosses at their true centre.
pub fn positions_svg(results: &[FrameResult], path: &Path) -> Result<(), Error> {
    let truths: Vec<[f64; 3]> = results.iter().filter_map(|r| r.true_center).collect();
    if truths.is_empty() {
        return Err(Error::format(path, "no frame with a true pose to draw"));
    }
    let mean = |k: usize| truths.iter().map(|c| c[k]).sum::<f64>() / truths.len() as f64;
    let variance = |k: usize| truths.iter().map(|c| (c[k] - mean(k)).powi(2)).sum::<f64>();
    let mut axes = [0usize, 1, 2];
    axes.sort_by(|&a, &b| variance(b).total_cmp(&variance(a)));
    let (ax, ay) = (axes[0], axes[1]);
    let points = results.iter().flat_map(|r| r.true_center.into_iter().chain(r.estimated_center));
    let (mut x0, mut x1, mut y0, mut y1) =
        (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for p in points {
        (x0, x1, y0, y1) = (x0.min(p[ax]), x1.max(p[ax]), y0.min(p[ay]), y1.max(p[ay]));
    }
    let margin = 0.05 * (x1 - x0).max(y1 - y0).max(0.1);
    let root = SVGBackend::new(path, (900, 800)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_error(path, e))?;
    let names = ["x", "y", "z"];
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "camera centres from above: true (rings) and estimated (dots, colour = error)",
            ("sans-serif", 18),
        )
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(55)
        .build_cartesian_2d((x0 - margin)..(x1 + margin), (y0 - margin)..(y1 + margin))
        .map_err(|e| plot_error(path, e))?;
    chart
        .configure_mesh()
        .x_desc(format!("world {} (m)", names[ax]))
        .y_desc(format!("world {} (m)", names[ay]))
        .draw()
        .map_err(|e| plot_error(path, e))?;
    for r in results {
        let Some(t) = r.true_center else { continue };
        let truth = (t[ax], t[ay]);
        match (r.estimated_center, r.translation_cm) {
            (Some(e), Some(cm)) => {
                let estimate = (e[ax], e[ay]);
                chart
                    .draw_series(LineSeries::new([truth, estimate], RGBColor(170, 170, 170)))
                    .map_err(|e| plot_error(path, e))?;
                chart
                    .draw_series([Circle::new(estimate, 3, error_colour(cm).filled())])
                    .map_err(|e| plot_error(path, e))?;
            }
            _ => {
                chart.draw_series([Cross::new(truth, 4, RED)]).map_err(|e| plot_error(path, e))?;
            }
        }
        chart.draw_series([Circle::new(truth, 3, BLACK)]).map_err(|e| plot_error(path, e))?;
    }
    let legend = [("< 5 cm", 1.0), ("< 10 cm", 7.0), ("< 25 cm", 20.0), (">= 25 cm", 30.0)];
    for (k, (label, cm)) in legend.iter().enumerate() {
        let y = 60 + 18 * k as i32;
        root.draw(&Circle::new((800, y), 4, error_colour(*cm).filled())).map_err(|e| plot_error(path, e))?;
        root.draw(&Text::new(*label, (810, y - 7), ("sans-serif", 13))).map_err(|e| plot_error(path, e))?;
    }
    root.present().map_err(|e| plot_error(path, e))
}

/// Cumulative curves: the share of frames with translation error at most x cm (left) and rotation error at
/// most x deg (right); frames not localized never count.
pub fn cumulative_svg(results: &[FrameResult], path: &Path) -> Result<(), Error> {
    let n = results.len().max(1) as f64;
    let root = SVGBackend::new(path, (1100, 450)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_error(path, e))?;
    let panels = root.split_evenly((1, 2));
    let series: [(&str, Vec<f64>, f64); 2] = [
        ("translation error (cm)", results.iter().filter_map(|r| r.translation_cm).collect(), 50.0),
        ("rotation error (deg)", results.iter().filter_map(|r| r.rotation_deg).collect(), 20.0),
    ];
    for (panel, (label, mut errors, max_x)) in panels.iter().zip(series) {
        errors.sort_by(f64::total_cmp);
        let mut chart = ChartBuilder::on(panel)
            .caption(format!("frames within a {label}"), ("sans-serif", 16))
            .margin(15)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(0.0..max_x, 0.0..100.0)
            .map_err(|e| plot_error(path, e))?;
        chart.configure_mesh().x_desc(label).y_desc("% of frames").draw().map_err(|e| plot_error(path, e))?;
        let steps = 200;
        let curve = (0..=steps).map(|k| {
            let x = max_x * f64::from(k) / f64::from(steps);
            (x, 100.0 * errors.partition_point(|&e| e <= x) as f64 / n)
        });
        chart.draw_series(LineSeries::new(curve, BLUE.stroke_width(2))).map_err(|e| plot_error(path, e))?;
    }
    root.present().map_err(|e| plot_error(path, e))
}
