//! Precision-recall curves as PNG pictures, as the official devkit draws them: per class and
//! metric, the 41 interpolated precision values of each difficulty against recall, the AP in the
//! legend; or several prediction sets on the same axes.
//!
//! Drawn with `plotters` into a memory bitmap (no system font, no display: the text uses the
//! DejaVu Sans Mono font shipped in `assets/`, under its licence there) and encoded with `image`.

use super::{ApRow, Difficulty, Metric, N_SAMPLE_PTS};
use plotters::prelude::*;
use std::sync::Once;

/// Width and height of every picture, in pixels.
pub const PLOT_SIZE: (u32, u32) = (640, 480);

/// The font of the pictures' text (Bitstream Vera licence: `assets/DejaVu-LICENSE.txt`).
const FONT: &[u8] = include_bytes!("../../assets/DejaVuSansMono.ttf");
const FAMILY: &str = "sans-serif";

/// One colour per curve: the devkit's three difficulties, then further prediction sets.
const COLOURS: [RGBColor; 6] = [
    RGBColor(0, 114, 178),
    RGBColor(213, 94, 0),
    RGBColor(0, 158, 115),
    RGBColor(204, 121, 167),
    RGBColor(86, 180, 233),
    RGBColor(230, 159, 0),
];

fn register_font() -> Result<(), String> {
    static ONCE: Once = Once::new();
    let mut res = Ok(());
    ONCE.call_once(|| {
        res = plotters::style::register_font(FAMILY, FontStyle::Normal, FONT).map_err(|_| "the plots' font does not load".to_string());
    });
    res
}

/// A curve's points: recall 0, 1/40, ..., 1 against its precision.
fn points(row: &ApRow) -> Vec<(f64, f64)> {
    (0..N_SAMPLE_PTS).map(|i| (i as f64 / (N_SAMPLE_PTS - 1) as f64, row.curve[i])).filter(|p| p.1.is_finite()).collect()
}

/// What a metric is called on the picture.
pub fn metric_title(m: Metric) -> &'static str {
    match m {
        Metric::Bbox => "2D",
        Metric::Bev => "BEV",
        Metric::Box3d => "3D",
        Metric::Aos => "AOS",
    }
}

/// One curve to draw and its legend: `label` shows with the row's AP_R40 (and AP_R11).
pub struct Curve<'a> {
    pub label: String,
    pub row: &'a ApRow,
}

/// A PNG (of [`PLOT_SIZE`]) of `curves` under `title`; the y axis is precision (orientation
/// similarity for AOS).
pub fn curves_png(title: &str, metric: Metric, curves: &[Curve<'_>]) -> Result<Vec<u8>, String> {
    register_font()?;
    let (w, h) = PLOT_SIZE;
    let mut buf = vec![0u8; (w * h * 3) as usize];
    {
        let err = |e: DrawingAreaErrorKind<_>| format!("drawing {title}: {e}");
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, (FAMILY, 20))
            .margin(14)
            .x_label_area_size(44)
            .y_label_area_size(56)
            .build_cartesian_2d(0f64..1f64, 0f64..1.02f64)
            .map_err(err)?;
        let y_desc = if metric == Metric::Aos { "Orientation similarity" } else { "Precision" };
        chart
            .configure_mesh()
            .x_desc("Recall")
            .y_desc(y_desc)
            .label_style((FAMILY, 14))
            .axis_desc_style((FAMILY, 16))
            .draw()
            .map_err(err)?;
        for (k, c) in curves.iter().enumerate() {
            let colour = COLOURS[k % COLOURS.len()];
            let label = format!("{}: AP_R40 {:.2}, AP_R11 {:.2}", c.label, c.row.ap_r40, c.row.ap_r11);
            chart
                .draw_series(LineSeries::new(points(c.row), colour.stroke_width(2)))
                .map_err(err)?
                .label(label)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], colour.stroke_width(3)));
        }
        chart
            .configure_series_labels()
            .label_font((FAMILY, 14))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .position(SeriesLabelPosition::LowerLeft)
            .draw()
            .map_err(err)?;
        root.present().map_err(err)?;
    }
    let img = image::RgbImage::from_raw(w, h, buf).ok_or("a bitmap of the wrong size")?;
    let mut png = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).map_err(|e| format!("encoding {title}: {e}"))?;
    Ok(png)
}

/// The devkit's pictures of one prediction set: per class and metric of the official overlaps,
/// easy / moderate / hard on one figure. (file stem, PNG) pairs, e.g. `car_3d`.
pub fn difficulty_plots(rows: &[ApRow], name: &str) -> Result<Vec<(String, Vec<u8>)>, String> {
    let mut out = Vec::new();
    for (class, metric) in groups(rows) {
        let curves: Vec<Curve> = Difficulty::ALL
            .iter()
            .filter_map(|&d| find(rows, class, metric, d).map(|row| Curve { label: d.name().to_string(), row }))
            .collect();
        let title = format!("{} {} ({name})", class.name(), metric_title(metric));
        out.push((stem(class, metric, None), curves_png(&title, metric, &curves)?));
    }
    Ok(out)
}

/// Several prediction sets on the same axes: per class, metric and difficulty of the official
/// overlaps, one curve per set (`sets`: name and rows). (file stem, PNG) pairs, e.g.
/// `car_3d_moderate`.
pub fn compare_plots(sets: &[(String, Vec<ApRow>)]) -> Result<Vec<(String, Vec<u8>)>, String> {
    let mut out = Vec::new();
    let mut all: Vec<(geometry::Class, Metric)> = Vec::new();
    for g in sets.iter().flat_map(|(_, rows)| groups(rows)) {
        if !all.contains(&g) {
            all.push(g);
        }
    }
    for (class, metric) in all {
        for d in Difficulty::ALL {
            // a set that did not evaluate this row is left out of the picture
            let curves: Vec<Curve> =
                sets.iter().filter_map(|(name, rows)| find(rows, class, metric, d).map(|row| Curve { label: name.clone(), row })).collect();
            if curves.is_empty() {
                continue;
            }
            let title = format!("{} {}, {}", class.name(), metric_title(metric), d.name());
            out.push((stem(class, metric, Some(d)), curves_png(&title, metric, &curves)?));
        }
    }
    Ok(out)
}

/// The (class, metric) pairs of the official overlaps that `rows` evaluated, AOS left out (the
/// devkit draws it apart; it is in the JSON).
fn groups(rows: &[ApRow]) -> Vec<(geometry::Class, Metric)> {
    let mut g: Vec<(geometry::Class, Metric)> = Vec::new();
    for r in rows.iter().filter(|r| r.overlap == super::OverlapSet::Strict && r.metric != Metric::Aos) {
        if !g.contains(&(r.class, r.metric)) {
            g.push((r.class, r.metric));
        }
    }
    g
}

fn find(rows: &[ApRow], class: geometry::Class, metric: Metric, d: Difficulty) -> Option<&ApRow> {
    rows.iter().find(|r| r.overlap == super::OverlapSet::Strict && r.class == class && r.metric == metric && r.difficulty == d)
}

fn stem(class: geometry::Class, metric: Metric, d: Option<Difficulty>) -> String {
    let base = format!("{}_{}", class.name().to_lowercase(), metric_title(metric).to_lowercase());
    match d {
        Some(d) => format!("{base}_{}", d.name()),
        None => base,
    }
}
