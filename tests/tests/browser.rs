//! A report page in a real browser: headless Chromium opens `index.html` from disk, and the
//! DOM it renders holds every figure's marks (one per matrix cell, one line per curve with all
//! its points); its screenshot is not blank. Without Chromium the test says so and passes,
//! except where `XSLIDER_REQUIRE_BROWSER` is set (`.ci/run` sets it and installs Chromium).

use std::path::{Path, PathBuf};
use std::process::Command;

use xslider_tests::Harness;

const EXPERIMENT: &str = r#"experiment: page
stages:
  grid:
    kind: emit
    params: { series_steps: 4 }
    seeds: 2
    sweep:
      value: [a, bb, ccc]
      mode: [plain, fancy]
report:
  matrices:
    - name: lengths
      stages: [grid]
      metric: length
      rows: value
      columns: mode
  curves:
    - name: progress
      stage: grid
      series: [progress]
"#;

fn chromium() -> Option<PathBuf> {
    if let Ok(path) = std::env::var("XSLIDER_CHROMIUM") {
        return Some(PathBuf::from(path));
    }
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .flat_map(|dir| {
            ["chromium", "chromium-browser", "google-chrome"].map(|name| dir.join(name))
        })
        .find(|candidate| candidate.is_file())
}

/// Chromium, or None after saying the test is skipped; where `XSLIDER_REQUIRE_BROWSER` is set
/// (in CI) a missing browser fails the test instead.
fn chromium_or_skip() -> Option<PathBuf> {
    let found = chromium();
    if found.is_none() {
        assert!(
            std::env::var_os("XSLIDER_REQUIRE_BROWSER").is_none(),
            "XSLIDER_REQUIRE_BROWSER is set but no Chromium was found (set XSLIDER_CHROMIUM or put chromium on PATH)"
        );
        eprintln!(
            "skipped: no Chromium on PATH (install Debian's chromium, or set XSLIDER_CHROMIUM)"
        );
    }
    found
}

/// Headless Chromium as root needs `--no-sandbox`; the other flags keep it off this machine's
/// closed network.
fn headless(browser: &Path, profile: &Path, args: &[&str]) -> std::process::Output {
    Command::new(browser)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .args(args)
        .output()
        .expect("chromium starts")
}

/// Writes the report's files and opens `index.html` in headless Chromium: the page's URL and
/// the DOM Chromium rendered.
fn rendered(browser: &Path, h: &Harness, report: &xslider_reports::Report) -> (String, String) {
    let out = h.path("report");
    xslider_reports::write_report(report, &out, "Generated for the browser test.").unwrap();
    let page = format!("file://{}", out.join("index.html").display());
    let dumped = headless(browser, &h.path("profile-dom"), &["--dump-dom", &page]);
    assert!(
        dumped.status.success(),
        "{}",
        String::from_utf8_lossy(&dumped.stderr)
    );
    (page, String::from_utf8(dumped.stdout).unwrap())
}

/// The text of each `<section ...>` of a class, from the rendered DOM.
fn sections<'a>(dom: &'a str, class: &str) -> Vec<&'a str> {
    let opening = format!("<section class=\"{class}\"");
    dom.match_indices(&opening)
        .map(|(start, _)| {
            let end = dom[start..].find("</section>").expect("sections close") + start;
            &dom[start..end]
        })
        .collect()
}

fn attribute(section: &str, name: &str) -> usize {
    let key = format!("{name}=\"");
    let start = section.find(&key).expect("the attribute is there") + key.len();
    let end = section[start..].find('"').unwrap() + start;
    section[start..end].parse().unwrap()
}

#[tokio::test]
async fn the_report_page_renders_every_mark_in_headless_chromium() {
    let Some(browser) = chromium_or_skip() else {
        return;
    };
    let h = Harness::new();
    let file = h.write("page.yaml", EXPERIMENT);
    assert_eq!(h.run(&file).await.exit_code(), 0);
    let report = h.report(&file).await;
    let (page, dom) = rendered(&browser, &h, &report);
    let matrices = sections(&dom, "figure matrix");
    assert_eq!(matrices.len(), 1, "{dom}");
    // 3 values x 2 modes, each a rendered <rect class="cell">.
    assert_eq!(attribute(matrices[0], "data-cells"), 6);
    assert_eq!(matrices[0].matches("class=\"cell\"").count(), 6);
    let curves = sections(&dom, "figure curve");
    assert_eq!(curves.len(), 1);
    let lines: Vec<&str> = curves[0].split("class=\"series\"").skip(1).collect();
    assert_eq!(lines.len(), attribute(curves[0], "data-lines"));
    assert_eq!(lines.len(), 6, "one line per seed group");
    for line in lines {
        assert_eq!(attribute(line, "data-points"), 4);
        let points = &line[line.find(" points=\"").unwrap() + 9..];
        let points = &points[..points.find('"').unwrap()];
        assert_eq!(points.split_whitespace().count(), 4, "{points}");
    }

    let shot = h.path("page.png");
    let screenshot = headless(
        &browser,
        &h.path("profile-shot"),
        &[
            &format!("--screenshot={}", shot.display()),
            "--window-size=1000,1400",
            &page,
        ],
    );
    assert!(
        screenshot.status.success(),
        "{}",
        String::from_utf8_lossy(&screenshot.stderr)
    );
    let png = std::fs::read(&shot).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    // A blank 1000 x 1400 page compresses to a few kB; tables and figures do not.
    assert!(
        png.len() > 30_000,
        "the screenshot is {} bytes: blank?",
        png.len()
    );
}

/// The polylines of a class in a section, each with its `data-points` and its drawn points.
fn polylines(section: &str, class: &str) -> Vec<(usize, usize)> {
    let marker = format!("<polyline class=\"{class}\"");
    section
        .match_indices(&marker)
        .map(|(start, _)| {
            let line = &section[start..];
            let line = &line[..line.find('>').unwrap()];
            let points = &line[line.find(" points=\"").unwrap() + 9..];
            let points = &points[..points.find('"').unwrap()];
            (
                attribute(line, "data-points"),
                points.split_whitespace().count(),
            )
        })
        .collect()
}

#[tokio::test]
async fn cdfs_bars_and_tracks_read_from_artifacts_render_in_headless_chromium() {
    let Some(browser) = chromium_or_skip() else {
        return;
    };
    let h = Harness::new();
    let file = h.write("artifacts.yaml", xslider_tests::SIMULATED_REPORT_EXPERIMENT);
    let report = xslider_tests::run_and_report_builtin(&file, &h.store()).await;
    let (_, dom) = rendered(&browser, &h, &report);

    let cdfs = sections(&dom, "figure cdf");
    assert_eq!(cdfs.len(), 2);
    for (section, cdf) in cdfs.iter().zip(&report.cdfs) {
        let lines = polylines(section, "cdf");
        assert_eq!(lines.len(), attribute(section, "data-lines"));
        assert_eq!(lines.len(), cdf.lines.len());
        for ((declared, drawn), line) in lines.iter().zip(&cdf.lines) {
            assert_eq!((*declared, *drawn), (line.points.len(), line.points.len()));
        }
    }
    let bars = sections(&dom, "figure bars");
    assert_eq!(bars.len(), 1);
    assert_eq!(bars[0].matches("<rect class=\"bar\"").count(), 6);
    assert_eq!(attribute(bars[0], "data-bars"), 6);
    let tracks = sections(&dom, "figure trajectories");
    assert_eq!(tracks.len(), 1);
    let truths = polylines(tracks[0], "track truth");
    let predicted = polylines(tracks[0], "track");
    assert_eq!(truths.len(), 2, "one true track per panel");
    assert_eq!(
        truths.len() + predicted.len(),
        attribute(tracks[0], "data-lines")
    );
    for ((declared, drawn), panel) in truths.iter().zip(&report.trajectories[0].panels) {
        assert_eq!((*declared, *drawn), (panel.truth.len(), panel.truth.len()));
    }
    let matrices = sections(&dom, "figure matrix");
    assert_eq!(
        matrices[0].matches("class=\"cell\"").count(),
        6,
        "the mirrored 3 x 3 without its diagonal"
    );
}
