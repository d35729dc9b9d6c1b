//! Figures as SVG, drawn with plotters' SVG backend (text is left to the viewer's fonts, so no
//! system font library is needed). One look for every figure: white ground, sans-serif labels,
//! viridis for values (its lightness rises monotonically, so it reads in grey too).

use plotters::coord::ranged1d::SegmentValue;
use plotters::prelude::*;
use plotters::style::colors::colormaps::ViridisRGB;

use crate::model::{coordinate_text, Curve, Matrix};
use crate::stats::significant;

const FONT: &str = "sans-serif";
const PANEL: (u32, u32) = (340, 340);
const COLOUR_BAR: u32 = 90;

/// Where plotters fails (it only can on a drawing error of its own), the figure says so
/// instead of failing the report.
fn drawn(result: Result<(), String>, out: String) -> String {
    match result {
        Ok(()) => out,
        Err(e) => format!(
            "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"400\" height=\"40\"><text x=\"4\" y=\"24\">figure not drawn: {}</text></svg>",
            crate::render::escape_xml(&e)
        ),
    }
}

fn colour(value: f64, min: f64, max: f64) -> RGBColor {
    if max > min {
        ViridisRGB::get_color_normalized(value, min, max)
    } else {
        ViridisRGB::get_color(0.5)
    }
}

/// One heatmap panel per stage on the matrix's shared scale, and the scale.
pub fn matrix_svg(matrix: &Matrix) -> String {
    let mut out = String::new();
    let mut marks: Vec<String> = Vec::new();
    let panels = matrix.panels.len().max(1) as u32;
    let size = (PANEL.0 * panels + COLOUR_BAR, PANEL.1 + 40);
    let result = (|| -> Result<(), String> {
        let e = |e: &dyn std::fmt::Display| e.to_string();
        let root = SVGBackend::with_string(&mut out, size).into_drawing_area();
        root.fill(&WHITE).map_err(|x| e(&x))?;
        let (plots, bar) = root.split_horizontally(PANEL.0 * panels);
        let (rows, columns) = (matrix.row_values.len(), matrix.column_values.len());
        if rows == 0 || columns == 0 {
            root.present().map_err(|x| e(&x))?;
            return Ok(());
        }
        // Row 0 at the top, as a matrix is read; plotters' y grows upwards.
        let row_label = |v: &SegmentValue<usize>| match v {
            SegmentValue::CenterOf(k) | SegmentValue::Exact(k) if *k < rows => matrix
                .row_values
                .get(rows - 1 - *k)
                .map(coordinate_text)
                .unwrap_or_default(),
            _ => String::new(),
        };
        let longest_row_label = matrix
            .row_values
            .iter()
            .map(|v| coordinate_text(v).chars().count())
            .max()
            .unwrap_or(1) as u32;
        let column_label = |v: &SegmentValue<usize>| match v {
            SegmentValue::CenterOf(i) | SegmentValue::Exact(i) => matrix
                .column_values
                .get(*i)
                .map(coordinate_text)
                .unwrap_or_default(),
            SegmentValue::Last => String::new(),
        };
        for (area, panel) in plots
            .split_evenly((1, panels as usize))
            .iter()
            .zip(&matrix.panels)
        {
            let mut chart = ChartBuilder::on(area)
                .caption(&panel.stage, (FONT, 15))
                .margin(6)
                .x_label_area_size(40)
                .y_label_area_size((longest_row_label * 7 + 24).clamp(36, 160))
                // An integer range includes its end: n - 1 gives n segments.
                .build_cartesian_2d(
                    (0..columns - 1).into_segmented(),
                    (0..rows - 1).into_segmented(),
                )
                .map_err(|x| e(&x))?;
            chart
                .configure_mesh()
                .disable_mesh()
                .x_labels(columns)
                .y_labels(rows)
                .x_label_formatter(&column_label)
                .y_label_formatter(&row_label)
                .x_desc(&matrix.spec.columns)
                .y_desc(&matrix.spec.rows)
                .label_style((FONT, 12))
                .draw()
                .map_err(|x| e(&x))?;
            // The cells are written by hand, with what they hold on hover and a class a test
            // (or a user's script) can count them by; plotters places them.
            for (i, row) in panel.cells.iter().enumerate() {
                for (j, c) in row.iter().enumerate() {
                    let Some(c) = c else { continue };
                    let y = rows - 1 - i;
                    let (x0, y0) =
                        chart.backend_coord(&(SegmentValue::Exact(j), SegmentValue::Exact(y + 1)));
                    let (x1, y1) =
                        chart.backend_coord(&(SegmentValue::Exact(j + 1), SegmentValue::Exact(y)));
                    let fill = colour(c.statistics.mean, matrix.min, matrix.max);
                    marks.push(format!(
                        "<rect class=\"cell\" x=\"{}\" y=\"{}\" width=\"{}\" height=\"{}\" fill=\"#{:02X}{:02X}{:02X}\"><title>{}</title></rect>",
                        x0.min(x1),
                        y0.min(y1),
                        (x1 - x0).abs(),
                        (y1 - y0).abs(),
                        fill.0,
                        fill.1,
                        fill.2,
                        crate::render::escape_xml(&format!(
                            "{} {}={}, {}={}: {}",
                            panel.stage,
                            matrix.spec.rows,
                            coordinate_text(&matrix.row_values[i]),
                            matrix.spec.columns,
                            coordinate_text(&matrix.column_values[j]),
                            crate::render::cell_text(c)
                        ))
                    ));
                }
            }
        }
        // The shared colour scale.
        let mut scale = ChartBuilder::on(&bar)
            .margin_top(30)
            .margin_bottom(46)
            .margin_right(8)
            .y_label_area_size(52)
            .build_cartesian_2d(
                0f64..1f64,
                matrix.min.min(matrix.max)..matrix.max.max(matrix.min + 1e-12),
            )
            .map_err(|x| e(&x))?;
        scale
            .configure_mesh()
            .disable_mesh()
            .disable_x_axis()
            .y_labels(5)
            .y_label_formatter(&|v| significant(*v))
            .y_desc(&matrix.spec.metric)
            .label_style((FONT, 11))
            .draw()
            .map_err(|x| e(&x))?;
        let steps = 48;
        let span = matrix.max - matrix.min;
        scale
            .draw_series((0..steps).map(|k| {
                let (a, b) = (
                    matrix.min + span * k as f64 / steps as f64,
                    matrix.min + span * (k + 1) as f64 / steps as f64,
                );
                Rectangle::new(
                    [(0.0, a), (1.0, b)],
                    colour(a, matrix.min, matrix.max).filled(),
                )
            }))
            .map_err(|x| e(&x))?;
        root.present().map_err(|x| e(&x))?;
        Ok(())
    })();
    drawn(result, with_marks(out, &marks))
}

/// Inserts hand-written marks at the end of a plotters figure, on top of what it drew.
fn with_marks(mut svg: String, marks: &[String]) -> String {
    if let Some(end) = svg.rfind("</svg>") {
        let mut inserted = marks.join("\n");
        inserted.push('\n');
        svg.insert_str(end, &inserted);
    }
    svg
}

/// The curve's lines over steps; a line whose nodes still run is dashed in the legend's words.
pub fn curve_svg(curve: &Curve) -> String {
    let mut out = String::new();
    let mut marks: Vec<String> = Vec::new();
    let result = (|| -> Result<(), String> {
        let e = |e: &dyn std::fmt::Display| e.to_string();
        let root = SVGBackend::with_string(&mut out, (640, 400)).into_drawing_area();
        root.fill(&WHITE).map_err(|x| e(&x))?;
        let points = curve.lines.iter().flat_map(|l| l.points.iter());
        let (mut x_max, mut y_min, mut y_max) = (1i64, f64::INFINITY, f64::NEG_INFINITY);
        for &(step, value, _) in points {
            x_max = x_max.max(step);
            y_min = y_min.min(value);
            y_max = y_max.max(value);
        }
        if !y_min.is_finite() {
            (y_min, y_max) = (0.0, 1.0);
        }
        let pad = ((y_max - y_min) * 0.05).max(1e-12);
        let mut chart = ChartBuilder::on(&root)
            .caption(&curve.spec.stage, (FONT, 15))
            .margin(8)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0f64..x_max as f64, (y_min - pad)..(y_max + pad))
            .map_err(|x| e(&x))?;
        chart
            .configure_mesh()
            .x_desc("step")
            .y_desc(curve.spec.series.join(", "))
            .y_label_formatter(&|v| significant(*v))
            .label_style((FONT, 12))
            .light_line_style(WHITE.mix(0.0))
            .draw()
            .map_err(|x| e(&x))?;
        for (k, line) in curve.lines.iter().enumerate() {
            let colour = ViridisRGB::get_color(k as f64 / curve.lines.len().max(2) as f64 * 0.9);
            let label = if line.running {
                format!("{} (running)", line.label)
            } else {
                line.label.clone()
            };
            let points: Vec<String> = line
                .points
                .iter()
                .map(|&(step, v, _)| {
                    let (x, y) = chart.backend_coord(&(step as f64, v));
                    format!("{x},{y}")
                })
                .collect();
            marks.push(format!(
                "<polyline class=\"series\" data-points=\"{}\" points=\"{}\" fill=\"none\" stroke=\"#{:02X}{:02X}{:02X}\" stroke-width=\"2\"><title>{}</title></polyline>",
                line.points.len(),
                points.join(" "),
                colour.0,
                colour.1,
                colour.2,
                crate::render::escape_xml(&label)
            ));
            // An empty series carries the legend entry; the line itself is the mark above.
            chart
                .draw_series(LineSeries::new(
                    std::iter::empty::<(f64, f64)>(),
                    colour.stroke_width(2),
                ))
                .map_err(|x| e(&x))?
                .label(label)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], colour.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font((FONT, 11))
            .draw()
            .map_err(|x| e(&x))?;
        root.present().map_err(|x| e(&x))?;
        Ok(())
    })();
    drawn(result, with_marks(out, &marks))
}
