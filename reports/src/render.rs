//! A [`Report`] in every format: aligned text for the terminal, Markdown, CSV, LaTeX
//! (booktabs), JSON and one self-contained HTML page with inline SVG. Every format marks an
//! incomplete seed group; nothing but the HTML footer's date depends on when it is rendered.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use crate::artifacts::{percentile_name, Cdf, Trajectories};
use crate::model::{coordinate_text, Bars, Cell, Correlations, Matrix, Report, Table};
use crate::stats::significant;
use crate::svg;

pub fn escape_xml(text: &str) -> String {
    text.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

fn escape_latex(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for c in text.chars() {
        match c {
            '_' | '&' | '%' | '#' | '$' | '{' | '}' => {
                out.push('\\');
                out.push(c);
            }
            '~' => out.push_str("\\textasciitilde{}"),
            '^' => out.push_str("\\textasciicircum{}"),
            '\\' => out.push_str("\\textbackslash{}"),
            c => out.push(c),
        }
    }
    out
}

fn csv_field(text: &str) -> String {
    if text.contains([',', '"', '\n']) {
        format!("\"{}\"", text.replace('"', "\"\""))
    } else {
        text.to_owned()
    }
}

/// `0.2512 ± 0.0143 (8/8)`; `± ci95`; an incomplete group says `INCOMPLETE`.
pub fn cell_text(cell: &Cell) -> String {
    let s = &cell.statistics;
    let spread = s
        .ci95
        .map(|c| format!(" ± {}", significant(c)))
        .unwrap_or_default();
    let seeds = if s.complete {
        format!("{}/{}", s.n, s.n_seeds)
    } else {
        format!("{}/{}, INCOMPLETE", s.n, s.n_seeds)
    };
    format!("{}{spread} ({seeds})", significant(s.mean))
}

fn optional_cell(cell: &Option<Cell>) -> String {
    cell.as_ref().map(cell_text).unwrap_or_else(|| "—".into())
}

/// The header and body rows of a table as text cells (stage, axes, metrics).
fn table_grid(table: &Table) -> (Vec<String>, Vec<Vec<String>>) {
    let mut header = vec!["stage".to_owned()];
    header.extend(table.axes.iter().cloned());
    header.extend(table.columns.iter().cloned());
    let rows = table
        .rows
        .iter()
        .map(|row| {
            let mut line = vec![row.stage.clone()];
            line.extend(table.axes.iter().map(|a| {
                row.coordinates
                    .get(a)
                    .map(coordinate_text)
                    .unwrap_or_default()
            }));
            line.extend(row.cells.iter().map(optional_cell));
            line
        })
        .collect();
    (header, rows)
}

/// What is missing from a table: failed nodes with their error, and how many are running or
/// not started.
fn not_done_lines(table: &Table) -> Vec<String> {
    let mut lines = Vec::new();
    let mut waiting = 0;
    for node in &table.not_done {
        match node.state.as_deref() {
            Some("failed") => lines.push(format!(
                "FAILED {}: {}",
                node.node_id,
                node.error.as_deref().unwrap_or("no error recorded")
            )),
            _ => waiting += 1,
        }
    }
    if waiting > 0 {
        lines.push(format!(
            "{waiting} node(s) not done yet (running, cancelled or not started)"
        ));
    }
    lines
}

fn paper_line(table: &Table) -> Option<String> {
    (!table.spec.paper.is_empty()).then(|| {
        table
            .spec
            .paper
            .iter()
            .map(|(metric, value)| format!("{metric} {}", significant(*value)))
            .collect::<Vec<_>>()
            .join(", ")
    })
}

fn aligned(header: &[String], rows: &[Vec<String>]) -> String {
    let mut widths: Vec<usize> = header.iter().map(|h| h.chars().count()).collect();
    for row in rows {
        for (w, cell) in widths.iter_mut().zip(row) {
            *w = (*w).max(cell.chars().count());
        }
    }
    let mut out = String::new();
    let line = |out: &mut String, cells: &[String]| {
        let text: Vec<String> = cells
            .iter()
            .zip(&widths)
            .map(|(c, w)| format!("{c}{}", " ".repeat(w - c.chars().count())))
            .collect();
        let _ = writeln!(out, "{}", text.join("  ").trim_end());
    };
    line(&mut out, header);
    line(
        &mut out,
        &widths.iter().map(|w| "-".repeat(*w)).collect::<Vec<_>>(),
    );
    for row in rows {
        line(&mut out, row);
    }
    out
}

/// A matrix's seen and unseen means per panel and row, where it asks for them.
fn seen_unseen_grid(matrix: &Matrix) -> Option<(Vec<String>, Vec<Vec<String>>)> {
    if matrix.seen_unseen.is_empty() {
        return None;
    }
    let header = vec![
        "stage".to_owned(),
        matrix.spec.rows.clone(),
        format!("seen ({} below)", matrix.spec.columns),
        "unseen".to_owned(),
    ];
    let mean = |v: Option<f64>, n: usize| match v {
        Some(v) => format!("{} ({n})", significant(v)),
        None => "—".into(),
    };
    let rows = matrix
        .seen_unseen
        .iter()
        .map(|r| {
            vec![
                r.stage.clone(),
                coordinate_text(&r.row),
                mean(r.seen, r.seen_cells),
                mean(r.unseen, r.unseen_cells),
            ]
        })
        .collect();
    Some((header, rows))
}

/// Rank correlations, one row per pair of panels.
fn correlation_grid(c: &Correlations) -> (Vec<String>, Vec<Vec<String>>) {
    let header = ["a", "b", "Spearman rho", "cells", "rows averaged"]
        .map(String::from)
        .to_vec();
    let rows = c
        .pairs
        .iter()
        .map(|p| {
            vec![
                p.a.clone(),
                p.b.clone(),
                p.rho
                    .map(|r| format!("{r:.3}"))
                    .unwrap_or_else(|| "—".into()),
                p.cells.to_string(),
                p.rows.map(|r| r.to_string()).unwrap_or_else(|| "—".into()),
            ]
        })
        .collect();
    (header, rows)
}

/// Matrix panels as grids of means (rows by columns), with the seeds each cell holds.
fn matrix_grids(matrix: &Matrix) -> Vec<(String, Vec<String>, Vec<Vec<String>>)> {
    matrix
        .panels
        .iter()
        .map(|panel| {
            let mut header = vec![format!("{} \\ {}", matrix.spec.rows, matrix.spec.columns)];
            header.extend(matrix.column_values.iter().map(coordinate_text));
            let rows = panel
                .cells
                .iter()
                .zip(&matrix.row_values)
                .map(|(cells, r)| {
                    let mut line = vec![coordinate_text(r)];
                    // The seed mean with its 95% interval where there are seeds to spread.
                    let mean = |c: &Cell| {
                        let spread = c
                            .statistics
                            .ci95
                            .map(|w| format!(" ± {}", significant(w)))
                            .unwrap_or_default();
                        format!("{}{spread}", significant(c.statistics.mean))
                    };
                    line.extend(cells.iter().map(|c| match c {
                        Some(c) if c.statistics.complete => mean(c),
                        Some(c) => format!(
                            "{} ({}/{}, INCOMPLETE)",
                            mean(c),
                            c.statistics.n,
                            c.statistics.n_seeds
                        ),
                        None => "—".into(),
                    }));
                    line
                })
                .collect();
            (panel.stage.clone(), header, rows)
        })
        .collect()
}

/// A CDF item's percentile table: a row per line (samples, nodes, each percentile, and the
/// paper's where it states one).
fn cdf_grid(cdf: &Cdf) -> (Vec<String>, Vec<Vec<String>>) {
    let with_paper: Vec<bool> = (0..cdf.spec.percentiles.len())
        .map(|k| cdf.lines.iter().any(|l| l.paper[k].is_some()))
        .collect();
    let mut header = vec![
        "line".to_owned(),
        if cdf.spec.probability.is_some() {
            "quantile functions".to_owned()
        } else {
            "values".to_owned()
        },
        "nodes".to_owned(),
    ];
    for (k, p) in cdf.spec.percentiles.iter().enumerate() {
        header.push(format!("{}.{}", cdf.spec.column, percentile_name(*p)));
        if with_paper[k] {
            header.push(format!("paper {}", percentile_name(*p)));
        }
    }
    let rows = cdf
        .lines
        .iter()
        .map(|line| {
            let mut row = vec![
                line.label.clone(),
                line.samples.to_string(),
                if line.complete {
                    format!("{}/{}", line.nodes, line.nodes_expected)
                } else {
                    format!("{}/{}, INCOMPLETE", line.nodes, line.nodes_expected)
                },
            ];
            for (k, value) in line.percentiles.iter().enumerate() {
                row.push(significant(*value));
                if with_paper[k] {
                    row.push(line.paper[k].map(significant).unwrap_or_else(|| "—".into()));
                }
            }
            row
        })
        .collect();
    (header, rows)
}

fn bars_grid(bars: &Bars) -> (Vec<String>, Vec<Vec<String>>) {
    let header = vec!["seed group".to_owned(), bars.spec.metric.clone()];
    let rows = bars
        .bars
        .iter()
        .map(|b| vec![b.label.clone(), cell_text(&b.cell)])
        .collect();
    (header, rows)
}

fn trajectory_lines(plot: &Trajectories) -> Vec<String> {
    let mut lines: Vec<String> = plot
        .panels
        .iter()
        .map(|panel| {
            let methods: Vec<String> = panel
                .lines
                .iter()
                .map(|l| format!("{} (seed {})", l.source.node_id, l.source.seed))
                .collect();
            format!("{}: {}", panel.title, methods.join(", "))
        })
        .collect();
    lines.extend(plot.missing.iter().map(|m| format!("MISSING {m}")));
    lines
}

/// Aligned tables for the terminal.
pub fn terminal(report: &Report) -> String {
    let mut out = report.title.clone();
    if !report.provenance.overrides.is_empty() {
        let _ = write!(
            out,
            " with --set {}",
            report.provenance.overrides.join(" --set ")
        );
    }
    out.push('\n');
    for table in &report.tables {
        let _ = writeln!(out, "\n{}", heading(&table.spec.name, &table.spec.label));
        let (header, rows) = table_grid(table);
        out.push_str(&aligned(&header, &rows));
        if let Some(paper) = paper_line(table) {
            let _ = writeln!(out, "paper: {paper}");
        }
        for line in not_done_lines(table) {
            let _ = writeln!(out, "{line}");
        }
    }
    for matrix in &report.matrices {
        for (stage, header, rows) in matrix_grids(matrix) {
            let _ = writeln!(
                out,
                "\n{} ({stage}, {})",
                heading(&matrix.spec.name, &matrix.spec.label),
                matrix.spec.metric
            );
            out.push_str(&aligned(&header, &rows));
        }
        if let Some((header, rows)) = seen_unseen_grid(matrix) {
            let _ = writeln!(
                out,
                "\n{} (seen and unseen, {})",
                heading(&matrix.spec.name, &matrix.spec.label),
                matrix.spec.metric
            );
            out.push_str(&aligned(&header, &rows));
        }
    }
    for c in &report.correlations {
        let _ = writeln!(out, "\n{}", heading(&c.spec.name, &c.spec.label));
        let (header, rows) = correlation_grid(c);
        out.push_str(&aligned(&header, &rows));
    }
    for cdf in &report.cdfs {
        let _ = writeln!(out, "\n{}", heading(&cdf.spec.name, &cdf.spec.label));
        let (header, rows) = cdf_grid(cdf);
        out.push_str(&aligned(&header, &rows));
    }
    for bars in &report.bars {
        let _ = writeln!(out, "\n{}", heading(&bars.spec.name, &bars.spec.label));
        let (header, rows) = bars_grid(bars);
        out.push_str(&aligned(&header, &rows));
    }
    for plot in &report.trajectories {
        let _ = writeln!(out, "\n{}", heading(&plot.spec.name, &plot.spec.label));
        for line in trajectory_lines(plot) {
            let _ = writeln!(out, "{line}");
        }
    }
    for curve in &report.curves {
        let _ = writeln!(out, "\n{}", heading(&curve.spec.name, &curve.spec.label));
        for line in &curve.lines {
            if let Some((step, value, n)) = line.points.last() {
                let _ = writeln!(
                    out,
                    "{}: {} at step {step} (n={n}){}",
                    line.label,
                    significant(*value),
                    if line.running { ", running" } else { "" }
                );
            }
        }
    }
    out
}

fn heading(name: &str, label: &str) -> String {
    if label.is_empty() {
        name.to_owned()
    } else {
        format!("{name} [{label}]")
    }
}

pub fn markdown(report: &Report) -> String {
    let md_row = |cells: &[String]| format!("| {} |\n", cells.join(" | ").replace('\n', " "));
    let mut out = format!("# {}\n\n", report.title);
    for table in &report.tables {
        let _ = writeln!(out, "## {}\n", heading(&table.spec.name, &table.spec.label));
        if !table.spec.caption.is_empty() {
            let _ = writeln!(out, "{}\n", table.spec.caption);
        }
        let (header, rows) = table_grid(table);
        out.push_str(&md_row(&header));
        out.push_str(&md_row(&vec!["---".to_owned(); header.len()]));
        for row in &rows {
            out.push_str(&md_row(row));
        }
        if let Some(paper) = paper_line(table) {
            let _ = writeln!(out, "\nThe paper: {paper}.");
        }
        for line in not_done_lines(table) {
            let _ = writeln!(out, "\n{line}");
        }
        out.push('\n');
    }
    for matrix in &report.matrices {
        let _ = writeln!(
            out,
            "## {}\n",
            heading(&matrix.spec.name, &matrix.spec.label)
        );
        if !matrix.spec.caption.is_empty() {
            let _ = writeln!(out, "{}\n", matrix.spec.caption);
        }
        for (stage, header, rows) in matrix_grids(matrix) {
            let _ = writeln!(out, "`{stage}`, {}:\n", matrix.spec.metric);
            out.push_str(&md_row(&header));
            out.push_str(&md_row(&vec!["---".to_owned(); header.len()]));
            for row in &rows {
                out.push_str(&md_row(row));
            }
            out.push('\n');
        }
        if let Some((header, rows)) = seen_unseen_grid(matrix) {
            let _ = writeln!(out, "Seen and unseen, {}:\n", matrix.spec.metric);
            out.push_str(&md_row(&header));
            out.push_str(&md_row(&vec!["---".to_owned(); header.len()]));
            for row in &rows {
                out.push_str(&md_row(row));
            }
            out.push('\n');
        }
    }
    for c in &report.correlations {
        let _ = writeln!(out, "## {}\n", heading(&c.spec.name, &c.spec.label));
        if !c.spec.caption.is_empty() {
            let _ = writeln!(out, "{}\n", c.spec.caption);
        }
        let (header, rows) = correlation_grid(c);
        out.push_str(&md_row(&header));
        out.push_str(&md_row(&vec!["---".to_owned(); header.len()]));
        for row in &rows {
            out.push_str(&md_row(row));
        }
        out.push('\n');
    }
    let sections = report
        .cdfs
        .iter()
        .map(|c| (&c.spec.name, &c.spec.label, &c.spec.caption, cdf_grid(c)))
        .chain(
            report
                .bars
                .iter()
                .map(|b| (&b.spec.name, &b.spec.label, &b.spec.caption, bars_grid(b))),
        );
    for (name, label, caption, (header, rows)) in sections {
        let _ = writeln!(out, "## {}\n", heading(name, label));
        if !caption.is_empty() {
            let _ = writeln!(out, "{caption}\n");
        }
        out.push_str(&md_row(&header));
        out.push_str(&md_row(&vec!["---".to_owned(); header.len()]));
        for row in &rows {
            out.push_str(&md_row(row));
        }
        out.push('\n');
    }
    for plot in &report.trajectories {
        let _ = writeln!(out, "## {}\n", heading(&plot.spec.name, &plot.spec.label));
        for line in trajectory_lines(plot) {
            let _ = writeln!(out, "- {line}");
        }
        out.push('\n');
    }
    out.push_str(&provenance_text(report));
    out
}

fn provenance_text(report: &Report) -> String {
    let p = &report.provenance;
    let mut out = format!(
        "Experiment `{}` ({}, spec {}), store `{}`, xslider {}.",
        p.experiment, p.experiment_file, p.spec_hash, p.store, p.xslider_version
    );
    if !p.overrides.is_empty() {
        let _ = write!(out, " Overrides: --set {}.", p.overrides.join(" --set "));
    }
    out.push_str(
        " Cells: mean ± 95% confidence interval (Student's t over seeds) (seeds done/seeds).\n",
    );
    out
}

/// One CSV file per table, matrix and curve: `(file name, text)`.
pub fn csv_files(report: &Report) -> Vec<(String, String)> {
    let stats_header = |m: &str| {
        ["mean", "std", "ci95", "n", "n_seeds", "complete"]
            .iter()
            .map(|s| format!("{m}.{s}"))
            .collect::<Vec<_>>()
    };
    let stats = |c: &Option<Cell>| -> Vec<String> {
        match c {
            None => vec![String::new(); 6],
            Some(c) => {
                let s = &c.statistics;
                let opt = |v: Option<f64>| v.map(|x| x.to_string()).unwrap_or_default();
                vec![
                    s.mean.to_string(),
                    opt(s.std),
                    opt(s.ci95),
                    s.n.to_string(),
                    s.n_seeds.to_string(),
                    s.complete.to_string(),
                ]
            }
        }
    };
    let join = |cells: Vec<String>| {
        cells
            .iter()
            .map(|c| csv_field(c))
            .collect::<Vec<_>>()
            .join(",")
            + "\n"
    };
    let mut files = Vec::new();
    for table in &report.tables {
        let mut header = vec!["stage".to_owned()];
        header.extend(table.axes.iter().cloned());
        for m in &table.columns {
            header.extend(stats_header(m));
        }
        let mut text = join(header);
        for row in &table.rows {
            let mut line = vec![row.stage.clone()];
            line.extend(table.axes.iter().map(|a| {
                row.coordinates
                    .get(a)
                    .map(coordinate_text)
                    .unwrap_or_default()
            }));
            for c in &row.cells {
                line.extend(stats(c));
            }
            text.push_str(&join(line));
        }
        files.push((format!("{}.csv", table.spec.name), text));
    }
    for matrix in &report.matrices {
        let mut header = vec![
            "stage".to_owned(),
            matrix.spec.rows.clone(),
            matrix.spec.columns.clone(),
        ];
        header.extend(stats_header(&matrix.spec.metric));
        let mut text = join(header);
        for panel in &matrix.panels {
            for (i, cells) in panel.cells.iter().enumerate() {
                for (j, c) in cells.iter().enumerate() {
                    let mut line = vec![
                        panel.stage.clone(),
                        coordinate_text(&matrix.row_values[i]),
                        coordinate_text(&matrix.column_values[j]),
                    ];
                    line.extend(stats(c));
                    text.push_str(&join(line));
                }
            }
        }
        files.push((format!("{}.csv", matrix.spec.name), text));
        if let Some((header, rows)) = seen_unseen_grid(matrix) {
            let mut text = join(header);
            for row in rows {
                text.push_str(&join(row));
            }
            files.push((format!("{}-seen-unseen.csv", matrix.spec.name), text));
        }
    }
    for c in &report.correlations {
        let mut text = join(vec![
            "a".into(),
            "b".into(),
            "rho".into(),
            "cells".into(),
            "rows".into(),
        ]);
        for p in &c.pairs {
            text.push_str(&join(vec![
                p.a.clone(),
                p.b.clone(),
                p.rho.map(|r| r.to_string()).unwrap_or_default(),
                p.cells.to_string(),
                p.rows.map(|r| r.to_string()).unwrap_or_default(),
            ]));
        }
        files.push((format!("{}.csv", c.spec.name), text));
    }
    for curve in &report.curves {
        let mut text = join(vec![
            "line".into(),
            "series".into(),
            "step".into(),
            "mean".into(),
            "n".into(),
        ]);
        for line in &curve.lines {
            for (step, value, n) in &line.points {
                text.push_str(&join(vec![
                    line.label.clone(),
                    line.series.clone(),
                    step.to_string(),
                    value.to_string(),
                    n.to_string(),
                ]));
            }
        }
        files.push((format!("{}.csv", curve.spec.name), text));
    }
    for cdf in &report.cdfs {
        let mut text = join(vec!["line".into(), "value".into(), "probability".into()]);
        for line in &cdf.lines {
            for (value, p) in &line.points {
                text.push_str(&join(vec![
                    line.label.clone(),
                    value.to_string(),
                    p.to_string(),
                ]));
            }
        }
        files.push((format!("{}.csv", cdf.spec.name), text));
        let (header, rows) = cdf_grid(cdf);
        let mut text = join(header);
        for row in rows {
            text.push_str(&join(row));
        }
        files.push((format!("{}-percentiles.csv", cdf.spec.name), text));
    }
    for bars in &report.bars {
        let mut header = vec!["stage".to_owned(), "seed_group".to_owned()];
        header.extend(stats_header(&bars.spec.metric));
        let mut text = join(header);
        for bar in &bars.bars {
            let mut line = vec![bar.stage.clone(), bar.label.clone()];
            line.extend(stats(&Some(bar.cell.clone())));
            text.push_str(&join(line));
        }
        files.push((format!("{}.csv", bars.spec.name), text));
    }
    for plot in &report.trajectories {
        let mut text = join(
            ["panel", "line", "node", "seed", "k", "x_m", "y_m"]
                .map(String::from)
                .to_vec(),
        );
        for panel in &plot.panels {
            let truth = std::iter::once((
                "ground truth".to_owned(),
                String::new(),
                String::new(),
                &panel.truth,
            ));
            let lines = panel.lines.iter().map(|l| {
                (
                    l.label.clone(),
                    l.source.node_id.clone(),
                    l.source.seed.to_string(),
                    &l.points,
                )
            });
            for (label, node, seed, points) in truth.chain(lines) {
                for (k, (x, y)) in points.iter().enumerate() {
                    text.push_str(&join(vec![
                        panel.title.clone(),
                        label.clone(),
                        node.clone(),
                        seed.clone(),
                        k.to_string(),
                        x.to_string(),
                        y.to_string(),
                    ]));
                }
            }
        }
        files.push((format!("{}.csv", plot.spec.name), text));
    }
    files
}

/// The tables and matrices as LaTeX (booktabs), one `table` environment each.
pub fn latex(report: &Report) -> String {
    let mut out = String::from("% Generated by xslider report; needs \\usepackage{booktabs}.\n");
    let mut environment = |header: &[String], rows: &[Vec<String>], caption: &str, label: &str| {
        let _ = writeln!(out, "\\begin{{table}}\n\\centering");
        let _ = writeln!(
            out,
            "\\begin{{tabular}}{{{}}}\n\\toprule",
            "l".repeat(header.len())
        );
        let escaped = |cells: &[String]| {
            cells
                .iter()
                .map(|c| escape_latex(c).replace('±', "$\\pm$"))
                .collect::<Vec<_>>()
                .join(" & ")
        };
        let _ = writeln!(out, "{} \\\\\n\\midrule", escaped(header));
        for row in rows {
            let _ = writeln!(out, "{} \\\\", escaped(row));
        }
        let _ = writeln!(out, "\\bottomrule\n\\end{{tabular}}");
        if !caption.is_empty() {
            let _ = writeln!(out, "\\caption{{{}}}", escape_latex(caption));
        }
        if !label.is_empty() {
            let _ = writeln!(out, "\\label{{{label}}}");
        }
        let _ = writeln!(out, "\\end{{table}}\n");
    };
    for table in &report.tables {
        let (header, rows) = table_grid(table);
        let mut caption = table.spec.caption.clone();
        if let Some(paper) = paper_line(table) {
            caption.push_str(&format!(" The paper: {paper}."));
        }
        environment(&header, &rows, caption.trim(), &table.spec.label);
    }
    for matrix in &report.matrices {
        for (stage, header, rows) in matrix_grids(matrix) {
            let caption = format!("{} ({stage}, {})", matrix.spec.caption, matrix.spec.metric);
            environment(&header, &rows, caption.trim(), &matrix.spec.label);
        }
        if let Some((header, rows)) = seen_unseen_grid(matrix) {
            let caption = format!(
                "{} Seen and unseen domains, {}.",
                matrix.spec.caption, matrix.spec.metric
            );
            environment(&header, &rows, caption.trim(), "");
        }
    }
    for c in &report.correlations {
        let (header, rows) = correlation_grid(c);
        environment(&header, &rows, c.spec.caption.trim(), &c.spec.label);
    }
    for cdf in &report.cdfs {
        let (header, rows) = cdf_grid(cdf);
        environment(&header, &rows, cdf.spec.caption.trim(), &cdf.spec.label);
    }
    for bars in &report.bars {
        let (header, rows) = bars_grid(bars);
        environment(&header, &rows, bars.spec.caption.trim(), &bars.spec.label);
    }
    out
}

/// Every SVG figure, `(file name, svg)`: the matrices' in order, then the curves'.
pub fn figures(report: &Report) -> Vec<(String, String)> {
    let mut figures = Vec::new();
    for matrix in &report.matrices {
        figures.push((format!("{}.svg", matrix.spec.name), svg::matrix_svg(matrix)));
    }
    for curve in &report.curves {
        figures.push((format!("{}.svg", curve.spec.name), svg::curve_svg(curve)));
    }
    for cdf in &report.cdfs {
        figures.push((format!("{}.svg", cdf.spec.name), svg::cdf_svg(cdf)));
    }
    for bars in &report.bars {
        figures.push((format!("{}.svg", bars.spec.name), svg::bars_svg(bars)));
    }
    for plot in &report.trajectories {
        figures.push((
            format!("{}.svg", plot.spec.name),
            svg::trajectories_svg(plot),
        ));
    }
    figures
}

/// The provenance of a cell, for its hover text: which node (and key) gave which seed.
fn sources_title(cell: &Cell) -> String {
    let mut by_node: BTreeMap<&str, (&str, i64)> = BTreeMap::new();
    for s in &cell.sources {
        by_node.insert(&s.node_id, (&s.key, s.seed));
    }
    by_node
        .iter()
        .map(|(node, (key, seed))| format!("{node} (seed {seed}) key {key}"))
        .collect::<Vec<_>>()
        .join("\n")
}

fn html_table(out: &mut String, header: &[String], rows: &[(Vec<String>, Vec<Option<&Cell>>)]) {
    out.push_str("<table>\n<thead><tr>");
    for h in header {
        let _ = write!(out, "<th>{}</th>", escape_xml(h));
    }
    out.push_str("</tr></thead>\n<tbody>\n");
    for (cells, provenance) in rows {
        out.push_str("<tr>");
        for (k, text) in cells.iter().enumerate() {
            match provenance.get(k).copied().flatten() {
                Some(cell) => {
                    let class = if cell.statistics.complete {
                        "num"
                    } else {
                        "num incomplete"
                    };
                    let _ = write!(
                        out,
                        "<td class=\"{class}\" title=\"{}\">{}</td>",
                        escape_xml(&sources_title(cell)),
                        escape_xml(text)
                    );
                }
                None => {
                    let _ = write!(out, "<td>{}</td>", escape_xml(text));
                }
            }
        }
        out.push_str("</tr>\n");
    }
    out.push_str("</tbody>\n</table>\n");
}

/// A section's opening, heading and caption.
fn section_start(
    out: &mut String,
    class: &str,
    name: &str,
    data: &str,
    title: &str,
    caption: &str,
) {
    let _ = writeln!(
        out,
        "<section class=\"{class}\" id=\"{}\"{data}>\n<h2>{}</h2>",
        escape_xml(name),
        escape_xml(title)
    );
    if !caption.is_empty() {
        let _ = writeln!(out, "<p>{}</p>", escape_xml(caption));
    }
}

/// One self-contained page: inline CSS and SVG, no script, nothing fetched; prints as it shows.
/// `figures` are [`figures`]'s, drawn once for the page and the SVG files. `generated` is the
/// date line, the one thing that differs between two renderings.
pub fn html(report: &Report, figures: &[(String, String)], generated: &str) -> String {
    let (matrix_figures, rest) = figures.split_at(report.matrices.len());
    let (curve_figures, rest) = rest.split_at(report.curves.len());
    let (cdf_figures, rest) = rest.split_at(report.cdfs.len());
    let (bar_figures, trajectory_figures) = rest.split_at(report.bars.len());
    let mut out = String::new();
    let _ = write!(
        out,
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n<title>{}</title>\n<style>\n{}</style>\n</head>\n<body>\n<h1>{}</h1>\n",
        escape_xml(&report.title),
        STYLE,
        escape_xml(&report.title)
    );
    // Figures first, as a reader looks at them, then the tables they summarise.
    let plain = |text: Vec<String>| (text, Vec::<Option<&Cell>>::new());
    for (cdf, (_, figure)) in report.cdfs.iter().zip(cdf_figures) {
        let spec = &cdf.spec;
        let points: usize = cdf.lines.iter().map(|l| l.points.len()).sum();
        let data = format!(
            " data-lines=\"{}\" data-points=\"{points}\"",
            cdf.lines.len()
        );
        let title = heading(&spec.name, &spec.label);
        section_start(
            &mut out,
            "figure cdf",
            &spec.name,
            &data,
            &title,
            &spec.caption,
        );
        out.push_str(figure);
        out.push('\n');
        let (header, rows) = cdf_grid(cdf);
        html_table(
            &mut out,
            &header,
            &rows.into_iter().map(plain).collect::<Vec<_>>(),
        );
        out.push_str("</section>\n");
    }
    for (plot, (_, figure)) in report.trajectories.iter().zip(trajectory_figures) {
        let spec = &plot.spec;
        let lines: usize = plot.panels.iter().map(|p| 1 + p.lines.len()).sum();
        let data = format!(
            " data-panels=\"{}\" data-lines=\"{lines}\"",
            plot.panels.len()
        );
        let title = heading(&spec.name, &spec.label);
        section_start(
            &mut out,
            "figure trajectories",
            &spec.name,
            &data,
            &title,
            &spec.caption,
        );
        out.push_str(figure);
        out.push('\n');
        for m in &plot.missing {
            let _ = writeln!(out, "<p class=\"not-done\">MISSING {}</p>", escape_xml(m));
        }
        out.push_str("</section>\n");
    }
    for (matrix, (_, figure)) in report.matrices.iter().zip(matrix_figures) {
        let spec = &matrix.spec;
        let cells: usize = matrix
            .panels
            .iter()
            .map(|p| p.cells.iter().flatten().filter(|c| c.is_some()).count())
            .sum();
        let data = format!(" data-cells=\"{cells}\"");
        let title = heading(&spec.name, &spec.label);
        section_start(
            &mut out,
            "figure matrix",
            &spec.name,
            &data,
            &title,
            &spec.caption,
        );
        out.push_str(figure);
        out.push('\n');
        for (k, (stage, header, text_rows)) in matrix_grids(matrix).into_iter().enumerate() {
            let _ = writeln!(
                out,
                "<h3>{} ({})</h3>",
                escape_xml(&stage),
                escape_xml(&matrix.spec.metric)
            );
            let rows: Vec<_> = text_rows
                .into_iter()
                .zip(&matrix.panels[k].cells)
                .map(|(text, cells)| {
                    let mut provenance: Vec<Option<&Cell>> = vec![None];
                    provenance.extend(cells.iter().map(Option::as_ref));
                    (text, provenance)
                })
                .collect();
            html_table(&mut out, &header, &rows);
        }
        if let Some((header, rows)) = seen_unseen_grid(matrix) {
            let _ = writeln!(
                out,
                "<h3>seen and unseen ({})</h3>",
                escape_xml(&matrix.spec.metric)
            );
            html_table(
                &mut out,
                &header,
                &rows.into_iter().map(plain).collect::<Vec<_>>(),
            );
        }
        out.push_str("</section>\n");
    }
    for c in &report.correlations {
        let spec = &c.spec;
        let title = heading(&spec.name, &spec.label);
        section_start(
            &mut out,
            "correlations",
            &spec.name,
            "",
            &title,
            &spec.caption,
        );
        let (header, rows) = correlation_grid(c);
        html_table(
            &mut out,
            &header,
            &rows.into_iter().map(plain).collect::<Vec<_>>(),
        );
        out.push_str("</section>\n");
    }
    for (curve, (_, figure)) in report.curves.iter().zip(curve_figures) {
        let spec = &curve.spec;
        let data = format!(" data-lines=\"{}\"", curve.lines.len());
        let title = heading(&spec.name, &spec.label);
        section_start(
            &mut out,
            "figure curve",
            &spec.name,
            &data,
            &title,
            &spec.caption,
        );
        out.push_str(figure);
        out.push_str("\n</section>\n");
    }
    for (bars, (_, figure)) in report.bars.iter().zip(bar_figures) {
        let spec = &bars.spec;
        let data = format!(" data-bars=\"{}\"", bars.bars.len());
        let title = heading(&spec.name, &spec.label);
        section_start(
            &mut out,
            "figure bars",
            &spec.name,
            &data,
            &title,
            &spec.caption,
        );
        out.push_str(figure);
        out.push('\n');
        let (header, text_rows) = bars_grid(bars);
        let rows: Vec<_> = text_rows
            .into_iter()
            .zip(&bars.bars)
            .map(|(text, bar)| (text, vec![None, Some(&bar.cell)]))
            .collect();
        html_table(&mut out, &header, &rows);
        out.push_str("</section>\n");
    }
    for table in &report.tables {
        let spec = &table.spec;
        let title = heading(&spec.name, &spec.label);
        section_start(&mut out, "table", &spec.name, "", &title, &spec.caption);
        let (header, text_rows) = table_grid(table);
        let leading = 1 + table.axes.len();
        let rows: Vec<_> = text_rows
            .into_iter()
            .zip(&table.rows)
            .map(|(text, row)| {
                let mut provenance: Vec<Option<&Cell>> = vec![None; leading];
                provenance.extend(row.cells.iter().map(Option::as_ref));
                (text, provenance)
            })
            .collect();
        html_table(&mut out, &header, &rows);
        if let Some(paper) = paper_line(table) {
            let _ = writeln!(
                out,
                "<p class=\"paper\">The paper: {}.</p>",
                escape_xml(&paper)
            );
        }
        for line in not_done_lines(table) {
            let _ = writeln!(out, "<p class=\"not-done\">{}</p>", escape_xml(&line));
        }
        out.push_str("</section>\n");
    }
    let _ = write!(
        out,
        "<footer>\n<p>{}</p>\n<p>{}</p>\n</footer>\n</body>\n</html>\n",
        escape_xml(&provenance_text(report)),
        escape_xml(generated)
    );
    out
}

const STYLE: &str =
    "body { font-family: sans-serif; margin: 2em auto; max-width: 72em; color: #111; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 0.9em; }
th, td { padding: 0.2em 0.7em; border-bottom: 1px solid #ccc; text-align: left; }
th { border-bottom: 2px solid #333; }
td.num { font-variant-numeric: tabular-nums; }
td.incomplete { background: #fde8e8; }
p.not-done { color: #a00; }
section { page-break-inside: avoid; }
svg { max-width: 100%; height: auto; }
footer { margin-top: 3em; font-size: 0.8em; color: #555; }
@media print { body { margin: 0; } }
";
