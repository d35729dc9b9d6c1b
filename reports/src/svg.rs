//! Figures as SVG, drawn with plotters' SVG backend (text is left to the viewer's fonts, so no
//! system font library is needed). One look for every figure: white ground, sans-serif labels,
//! viridis for values (its lightness rises monotonically, so it reads in grey too).

use plotters::coord::ranged1d::SegmentValue;
use plotters::prelude::*;
use plotters::style::colors::colormaps::ViridisRGB;

use crate::model::{coordinate_text, Curve, Matrix};
use crate::stats::tick;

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
            .y_label_formatter(&|v| tick(*v))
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
            .y_label_formatter(&|v| tick(*v))
            .label_style((FONT, 12))
            .light_line_style(WHITE.mix(0.0))
            .draw()
            .map_err(|x| e(&x))?;
        let n = curve.lines.len();
        for (k, line) in curve.lines.iter().enumerate() {
            let colour = line_colour(k, n);
            let label = if line.running {
                format!("{} (running)", line.label)
            } else {
                line.label.clone()
            };
            let points: Vec<(i32, i32)> = line
                .points
                .iter()
                .map(|&(step, v, _)| chart.backend_coord(&(step as f64, v)))
                .collect();
            marks.push(polyline(
                "series",
                &points,
                colour,
                DASHES[k % DASHES.len()],
                &label,
            ));
            legend_entry(&mut chart, label, colour)?;
        }
        legend(&mut chart, SeriesLabelPosition::MiddleRight)?;
        root.present().map_err(|x| e(&x))?;
        Ok(())
    })();
    drawn(result, with_marks(out, &marks))
}

/// A line's colour: evenly spaced along viridis, short of its darkest end (black is the truth)
/// and of its lightest (yellow on white).
fn line_colour(k: usize, lines: usize) -> RGBColor {
    // From 0.2, so that the first line is not taken for a black ground truth.
    ViridisRGB::get_color(0.2 + 0.65 * k as f64 / lines.max(2).saturating_sub(1) as f64)
}

/// Each line's stroke pattern beside its colour, so that lines part in grey print too.
const DASHES: [&str; 4] = ["", "6 3", "2 3", "8 3 2 3"];

fn polyline(
    class: &str,
    points: &[(i32, i32)],
    colour: RGBColor,
    dash: &str,
    title: &str,
) -> String {
    let text: Vec<String> = points.iter().map(|(x, y)| format!("{x},{y}")).collect();
    let dash = if dash.is_empty() {
        String::new()
    } else {
        format!(" stroke-dasharray=\"{dash}\"")
    };
    format!(
        "<polyline class=\"{class}\" data-points=\"{}\" points=\"{}\" fill=\"none\" stroke=\"#{:02X}{:02X}{:02X}\" stroke-width=\"2\"{dash}><title>{}</title></polyline>",
        points.len(),
        text.join(" "),
        colour.0,
        colour.1,
        colour.2,
        crate::render::escape_xml(title)
    )
}

/// A legend entry drawn by plotters for a line whose mark is written by hand.
fn legend_entry<DB: DrawingBackend, CT: CoordTranslate<From = (f64, f64)>>(
    chart: &mut ChartContext<'_, DB, CT>,
    label: String,
    colour: RGBColor,
) -> Result<(), String> {
    chart
        .draw_series(LineSeries::new(
            std::iter::empty::<(f64, f64)>(),
            colour.stroke_width(2),
        ))
        .map_err(|x| x.to_string())?
        .label(label)
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], colour.stroke_width(2)));
    Ok(())
}

/// The legend of a chart's labelled series, in the figures' one style.
fn legend<'a, DB: DrawingBackend + 'a, CT: CoordTranslate>(
    chart: &mut ChartContext<'a, DB, CT>,
    position: SeriesLabelPosition,
) -> Result<(), String> {
    chart
        .configure_series_labels()
        .position(position)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font((FONT, 11))
        .draw()
        .map_err(|x| x.to_string())
}

/// The empirical CDFs of a CDF item: value on x, cumulative probability on y.
pub fn cdf_svg(cdf: &crate::artifacts::Cdf) -> String {
    let mut out = String::new();
    let mut marks: Vec<String> = Vec::new();
    let result = (|| -> Result<(), String> {
        let e = |e: &dyn std::fmt::Display| e.to_string();
        let root = SVGBackend::with_string(&mut out, (640, 420)).into_drawing_area();
        root.fill(&WHITE).map_err(|x| e(&x))?;
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        let clip = cdf.spec.clip;
        for &(v, p) in cdf.lines.iter().flat_map(|l| l.points.iter()) {
            if p >= clip {
                lo = lo.min(v);
            }
            if p <= 1.0 - clip || clip == 0.0 {
                hi = hi.max(v);
            }
        }
        if !lo.is_finite() {
            (lo, hi) = (0.0, 1.0);
        }
        let pad = ((hi - lo) * 0.03).max(1e-12);
        let x_desc = if cdf.spec.unit.is_empty() {
            cdf.spec.column.clone()
        } else {
            format!("{} ({})", cdf.spec.column, cdf.spec.unit)
        };
        let mut chart = ChartBuilder::on(&root)
            .caption(&cdf.spec.name, (FONT, 15))
            .margin(8)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d((lo - pad)..(hi + pad), 0f64..1f64)
            .map_err(|x| e(&x))?;
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .y_desc("cumulative probability")
            .x_label_formatter(&|v| tick(*v))
            .label_style((FONT, 12))
            .light_line_style(WHITE.mix(0.0))
            .draw()
            .map_err(|x| e(&x))?;
        let n = cdf.lines.len();
        for (k, line) in cdf.lines.iter().enumerate() {
            let colour = line_colour(k, n);
            let points: Vec<(i32, i32)> = line
                .points
                .iter()
                .map(|&(v, p)| chart.backend_coord(&(v.clamp(lo - pad, hi + pad), p)))
                .collect();
            let title = format!(
                "{}: {} values from {} of {} nodes",
                line.label, line.samples, line.nodes, line.nodes_expected
            );
            marks.push(polyline(
                "cdf",
                &points,
                colour,
                DASHES[k % DASHES.len()],
                &title,
            ));
            let label = if line.complete {
                line.label.clone()
            } else {
                format!("{} (INCOMPLETE)", line.label)
            };
            legend_entry(&mut chart, label, colour)?;
        }
        legend(&mut chart, SeriesLabelPosition::LowerRight)?;
        root.present().map_err(|x| e(&x))?;
        Ok(())
    })();
    drawn(result, with_marks(out, &marks))
}

/// One horizontal bar per seed group with its 95% interval as a whisker.
pub fn bars_svg(bars: &crate::model::Bars) -> String {
    let mut out = String::new();
    let mut marks: Vec<String> = Vec::new();
    let rows = bars.bars.len().max(1);
    let height = 80 + 26 * rows as u32;
    let result = (|| -> Result<(), String> {
        let e = |e: &dyn std::fmt::Display| e.to_string();
        let root = SVGBackend::with_string(&mut out, (640, height)).into_drawing_area();
        root.fill(&WHITE).map_err(|x| e(&x))?;
        let top = bars
            .bars
            .iter()
            .map(|b| b.cell.statistics.mean + b.cell.statistics.ci95.unwrap_or(0.0))
            .fold(0.0f64, f64::max)
            .max(1e-12);
        let longest = bars
            .bars
            .iter()
            .map(|b| b.label.chars().count())
            .max()
            .unwrap_or(1) as u32;
        let label = |v: &SegmentValue<usize>| match v {
            SegmentValue::CenterOf(k) | SegmentValue::Exact(k) if *k < bars.bars.len() => {
                bars.bars[bars.bars.len() - 1 - *k].label.clone()
            }
            _ => String::new(),
        };
        let x_desc = if bars.spec.unit.is_empty() {
            bars.spec.metric.clone()
        } else {
            format!("{} ({})", bars.spec.metric, bars.spec.unit)
        };
        let mut chart = ChartBuilder::on(&root)
            .caption(&bars.spec.name, (FONT, 15))
            .margin(8)
            .x_label_area_size(40)
            .y_label_area_size((longest * 7 + 16).clamp(60, 320))
            .build_cartesian_2d(0f64..top * 1.05, (0..rows - 1).into_segmented())
            .map_err(|x| e(&x))?;
        chart
            .configure_mesh()
            .disable_y_mesh()
            .y_labels(rows)
            .y_label_formatter(&label)
            .x_label_formatter(&|v| tick(*v))
            .x_desc(x_desc)
            .label_style((FONT, 11))
            .light_line_style(WHITE.mix(0.0))
            .draw()
            .map_err(|x| e(&x))?;
        let colour = ViridisRGB::get_color(0.35);
        for (k, bar) in bars.bars.iter().enumerate() {
            let y = bars.bars.len() - 1 - k;
            let s = &bar.cell.statistics;
            let (x0, y0) = chart.backend_coord(&(0.0, SegmentValue::Exact(y + 1)));
            let (x1, y1) = chart.backend_coord(&(s.mean, SegmentValue::Exact(y)));
            let inset = ((y1 - y0).abs() / 6).max(1);
            marks.push(format!(
                "<rect class=\"bar\" x=\"{}\" y=\"{}\" width=\"{}\" height=\"{}\" fill=\"#{:02X}{:02X}{:02X}\"><title>{}</title></rect>",
                x0.min(x1),
                y0.min(y1) + inset,
                (x1 - x0).abs(),
                ((y1 - y0).abs() - 2 * inset).max(1),
                colour.0,
                colour.1,
                colour.2,
                crate::render::escape_xml(&format!("{}: {}", bar.label, crate::render::cell_text(&bar.cell)))
            ));
            if let Some(ci) = s.ci95 {
                let (a, mid) = chart.backend_coord(&(s.mean - ci, SegmentValue::CenterOf(y)));
                let (b, _) = chart.backend_coord(&(s.mean + ci, SegmentValue::CenterOf(y)));
                marks.push(format!(
                    "<path class=\"whisker\" d=\"M{a},{mid}H{b}M{a},{}V{}M{b},{}V{}\" stroke=\"#111\" fill=\"none\"/>",
                    mid - 4,
                    mid + 4,
                    mid - 4,
                    mid + 4
                ));
            }
        }
        root.present().map_err(|x| e(&x))?;
        Ok(())
    })();
    drawn(result, with_marks(out, &marks))
}

/// Trajectory panels, three to a row: the true track in black, each stage's in colour, on
/// equal scales in x and y (metres from the sequence's start).
pub fn trajectories_svg(plot: &crate::artifacts::Trajectories) -> String {
    const SIDE: u32 = 300;
    let mut out = String::new();
    let mut marks: Vec<String> = Vec::new();
    let panels = plot.panels.len().max(1);
    let per_row = panels.min(3);
    let rows = panels.div_ceil(per_row);
    let legend_height =
        22 * (1 + plot.panels.iter().map(|p| p.lines.len()).max().unwrap_or(0)) as u32;
    let size = (SIDE * per_row as u32, SIDE * rows as u32 + legend_height);
    let result = (|| -> Result<(), String> {
        let e = |e: &dyn std::fmt::Display| e.to_string();
        let root = SVGBackend::with_string(&mut out, size).into_drawing_area();
        root.fill(&WHITE).map_err(|x| e(&x))?;
        let (grid, legend) = root.split_vertically(SIDE * rows as u32);
        // Colours by stage, the same in every panel.
        let stages: Vec<&str> = plot.spec.stages.iter().map(String::as_str).collect();
        let colour_of = |stage: &str| {
            line_colour(
                stages.iter().position(|s| *s == stage).unwrap_or(0),
                stages.len(),
            )
        };
        for (area, panel) in grid.split_evenly((rows, per_row)).iter().zip(&plot.panels) {
            let all = panel
                .truth
                .iter()
                .chain(panel.lines.iter().flat_map(|l| l.points.iter()));
            let (mut x0, mut x1, mut y0, mut y1) = (
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::INFINITY,
                f64::NEG_INFINITY,
            );
            for &(x, y) in all.filter(|(x, y)| x.is_finite() && y.is_finite()) {
                (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
            }
            if !x0.is_finite() {
                (x0, x1, y0, y1) = (-1.0, 1.0, -1.0, 1.0);
            }
            // Equal scales: both axes span the larger range, centred.
            let half = ((x1 - x0).max(y1 - y0) / 2.0 * 1.08).max(0.05);
            let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
            let mut chart = ChartBuilder::on(area)
                .caption(&panel.title, (FONT, 13))
                .margin(6)
                .x_label_area_size(32)
                .y_label_area_size(44)
                .build_cartesian_2d((cx - half)..(cx + half), (cy - half)..(cy + half))
                .map_err(|x| e(&x))?;
            chart
                .configure_mesh()
                .x_desc("x (m)")
                .y_desc("y (m)")
                .x_labels(5)
                .y_labels(5)
                .x_label_formatter(&|v| tick(*v))
                .y_label_formatter(&|v| tick(*v))
                .label_style((FONT, 10))
                .light_line_style(WHITE.mix(0.0))
                .draw()
                .map_err(|x| e(&x))?;
            let coords = |points: &[(f64, f64)]| -> Vec<(i32, i32)> {
                points.iter().map(|p| chart.backend_coord(p)).collect()
            };
            marks.push(polyline(
                "track truth",
                &coords(&panel.truth),
                BLACK,
                "",
                &format!("{}: ground truth", panel.title),
            ));
            for line in &panel.lines {
                let k = stages.iter().position(|s| *s == line.stage).unwrap_or(0);
                marks.push(polyline(
                    "track",
                    &coords(&line.points),
                    colour_of(&line.stage),
                    DASHES[k % DASHES.len()],
                    &format!(
                        "{}: {} (seed {})",
                        panel.title, line.label, line.source.seed
                    ),
                ));
            }
        }
        // One legend for all panels.
        let mut entries = vec![("ground truth".to_owned(), BLACK)];
        entries.extend(stages.iter().map(|s| (s.to_string(), colour_of(s))));
        for (k, (text, colour)) in entries.iter().enumerate() {
            let y = 14 + 20 * k as i32;
            legend
                .draw(&PathElement::new(
                    vec![(12, y), (40, y)],
                    colour.stroke_width(2),
                ))
                .map_err(|x| e(&x))?;
            legend
                .draw(&Text::new(text.clone(), (48, y - 7), (FONT, 12)))
                .map_err(|x| e(&x))?;
        }
        root.present().map_err(|x| e(&x))?;
        Ok(())
    })();
    drawn(result, with_marks(out, &marks))
}
