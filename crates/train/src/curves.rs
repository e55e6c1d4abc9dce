//! Training curves as PNG: one panel per metric of a `metrics.jsonl`, against the step.

use anyhow::{Context, Result};
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use std::path::Path;
use std::sync::OnceLock;

/// System font files tried in turn for the plots' text; plotters' pure-Rust
/// text rendering needs the font's bytes, and no font ships with a crate.
const FONT_FILES: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
];

/// Registers a sans-serif font once; false when none was found (plots then have no text).
fn have_font() -> bool {
    static FONT: OnceLock<bool> = OnceLock::new();
    *FONT.get_or_init(|| {
        for f in FONT_FILES {
            if let Ok(bytes) = std::fs::read(f) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        tracing::warn!("no TrueType font found in {FONT_FILES:?}: curves are drawn without labels");
        false
    })
}

/// `(step, value)` series of the named fields; rows without a field are skipped.
pub fn read_series(jsonl: &Path, fields: &[&str]) -> Result<Vec<Vec<(f64, f64)>>> {
    let text = std::fs::read_to_string(jsonl).with_context(|| format!("{}: cannot read metrics", jsonl.display()))?;
    let mut series = vec![Vec::new(); fields.len()];
    for (n, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let row: serde_json::Value =
            serde_json::from_str(line).with_context(|| format!("{}: line {}: not JSON", jsonl.display(), n + 1))?;
        let Some(step) = row.get("step").and_then(|s| s.as_f64()) else { continue };
        for (s, f) in series.iter_mut().zip(fields) {
            if let Some(v) = row.get(*f).and_then(|v| v.as_f64()).filter(|v| v.is_finite()) {
                s.push((step, v));
            }
        }
    }
    Ok(series)
}

/// Draws one panel per field of `jsonl` into `png` (log scale for the fields in `log_fields`).
pub fn plot_metrics(jsonl: &Path, png: &Path, title: &str, fields: &[&str], log_fields: &[&str]) -> Result<()> {
    let series = read_series(jsonl, fields)?;
    let text = have_font();
    let (w, h) = (420 * fields.len() as u32, 340);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        let root = if text { root.titled(title, ("sans-serif", 20))? } else { root };
        for ((panel, points), field) in root.split_evenly((1, fields.len())).iter().zip(&series).zip(fields) {
            draw_panel(panel, points, field, log_fields.contains(field), text)?;
        }
        root.present()?;
    }
    let img = image::RgbImage::from_raw(w, h, buf).expect("buffer size");
    vpdd_data::visual::save_png(&img, png).with_context(|| format!("{}: cannot write", png.display()))
}

/// Axis numbers in at most 4 significant digits.
fn short(v: f64) -> String {
    if v != 0.0 && (v.abs() < 1e-3 || v.abs() >= 1e5) {
        format!("{v:.1e}")
    } else {
        format!("{}", (v * 1e4).round() / 1e4)
    }
}

type Panel<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

fn draw_panel(panel: &Panel, points: &[(f64, f64)], field: &str, log: bool, text: bool) -> Result<()> {
    if points.is_empty() {
        return Ok(());
    }
    let x1 = points.iter().map(|p| p.0).fold(1.0, f64::max);
    let x0 = points.iter().map(|p| p.0).fold(x1, f64::min).min(x1 - 1.0);
    let (lo, hi) = points.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.1), b.max(p.1)));
    let mut chart = ChartBuilder::on(panel);
    chart.margin(12);
    if text {
        chart.caption(field, ("sans-serif", 16)).x_label_area_size(30).y_label_area_size(55);
    }
    // A log axis is a linear axis over log10 y, labelled with y itself.
    let log = log && lo > 0.0;
    let (to_axis, from_axis): (fn(f64) -> f64, fn(f64) -> f64) = if log { (f64::log10, |y| 10f64.powf(y)) } else { (|y| y, |y| y) };
    let (lo, hi) = if log { ((lo * 0.9).log10(), (hi * 1.1).log10()) } else { (lo, hi) };
    let pad = if log { 0.0 } else { ((hi - lo) * 0.05).max(1e-9) };
    let mut c = chart.build_cartesian_2d(x0..x1, lo - pad..hi + pad)?;
    if text {
        c.configure_mesh()
            .x_desc("step")
            .max_light_lines(1)
            .x_label_formatter(&|x| format!("{x:.0}"))
            .y_label_formatter(&|y| short(from_axis(*y)))
            .draw()?;
    }
    c.draw_series(LineSeries::new(points.iter().map(|&(x, y)| (x, to_axis(y))), BLUE.stroke_width(1)))?;
    Ok(())
}

/// One line of a [`plot_bands`] chart: points (x, y) with a band [lo, hi] around each.
pub struct BandSeries {
    pub name: String,
    pub points: Vec<(f64, f64, f64, f64)>,
}

/// Matplotlib's first colours: blue, red, green, then orange and purple.
fn band_colour(i: usize) -> RGBAColor {
    const C: [(u8, u8, u8); 5] = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (255, 127, 14), (148, 103, 189)];
    let (r, g, b) = C[i % C.len()];
    RGBAColor(r, g, b, 1.0)
}

/// Lines with shaded bands (say success rates with their 95 % intervals)
/// against an x drawn on a log scale and labelled at the points' own x
/// values (numbers of demos), into `png`.
pub fn plot_bands(png: &Path, title: &str, x_label: &str, y_label: &str, series: &[BandSeries]) -> Result<()> {
    let text = have_font();
    let (w, h) = (640u32, 420u32);
    let mut xs: Vec<f64> = series.iter().flat_map(|s| s.points.iter().map(|p| p.0)).filter(|x| *x > 0.0).collect();
    xs.sort_by(f64::total_cmp);
    xs.dedup();
    anyhow::ensure!(!xs.is_empty(), "nothing to plot: no point with x > 0");
    let (x0, x1) = (xs[0].log10(), xs[xs.len() - 1].log10());
    let pad = ((x1 - x0) * 0.08).max(0.1);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        let mut chart = ChartBuilder::on(&root);
        chart.margin(14);
        if text {
            chart.caption(title, ("sans-serif", 18)).x_label_area_size(36).y_label_area_size(50);
        }
        let mut c = chart.build_cartesian_2d(x0 - pad..x1 + pad, 0.0..1.0)?;
        if text {
            // The x axis is log10(x), and only the measured x are labelled. Each is
            // drawn at its own position: labelling whichever mesh ticks fall near
            // it labels one x twice when the range is narrow (a grid of one n).
            c.configure_mesh()
                .x_desc(x_label)
                .y_desc(y_label)
                .disable_x_mesh()
                .max_light_lines(1)
                .y_labels(11)
                .x_labels(0)
                .y_label_formatter(&|y| format!("{:.0} %", 100.0 * y))
                .draw()?;
            let font = ("sans-serif", 12).into_font().color(&BLACK).pos(Pos::new(HPos::Center, VPos::Top));
            for &x in &xs {
                let (px, py) = c.backend_coord(&(x.log10(), 0.0));
                root.draw(&PathElement::new(vec![(px, py), (px, py + 5)], BLACK))?;
                root.draw(&Text::new(format!("{x}"), (px, py + 8), font.clone()))?;
            }
        }
        for (i, s) in series.iter().enumerate() {
            let color = band_colour(i);
            let mut pts: Vec<(f64, f64, f64, f64)> = s.points.iter().copied().filter(|p| p.0 > 0.0).collect();
            pts.sort_by(|a, b| a.0.total_cmp(&b.0));
            let band: Vec<(f64, f64)> =
                pts.iter().map(|p| (p.0.log10(), p.3)).chain(pts.iter().rev().map(|p| (p.0.log10(), p.2))).collect();
            c.draw_series(std::iter::once(Polygon::new(band, color.mix(0.18).filled())))?;
            let line = c.draw_series(LineSeries::new(pts.iter().map(|p| (p.0.log10(), p.1)), color.stroke_width(2)))?;
            if text {
                line.label(s.name.clone()).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2)));
            }
            c.draw_series(pts.iter().map(|p| Circle::new((p.0.log10(), p.1), 4, color.filled())))?;
        }
        if text {
            c.configure_series_labels()
                .position(SeriesLabelPosition::UpperLeft)
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()?;
        }
        root.present()?;
    }
    let img = image::RgbImage::from_raw(w, h, buf).expect("buffer size");
    vpdd_data::visual::save_png(&img, png).with_context(|| format!("{}: cannot write", png.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plots_each_field_and_skips_rows_without_it() {
        let dir = std::env::temp_dir().join(format!("vpdd-curves-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let jsonl = dir.join("m.jsonl");
        let rows: String = (1..=50)
            .map(|s| {
                if s % 10 == 0 {
                    format!("{{\"step\":{s},\"loss\":{},\"psnr\":{}}}\n", 1.0 / s as f64, s)
                } else {
                    format!("{{\"step\":{s},\"loss\":{}}}\n", 1.0 / s as f64)
                }
            })
            .collect();
        std::fs::write(&jsonl, rows).unwrap();
        let series = read_series(&jsonl, &["loss", "psnr"]).unwrap();
        assert_eq!((series[0].len(), series[1].len()), (50, 5));
        assert_eq!(series[1][2], (30.0, 30.0));
        let png = dir.join("c.png");
        plot_metrics(&jsonl, &png, "t", &["loss", "psnr"], &["loss"]).unwrap();
        let img = image::open(&png).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (840, 340));
        let blue = img.pixels().filter(|p| p[2] > 200 && p[0] < 80 && p[1] < 80).count();
        assert!(blue > 200, "the curves are drawn ({blue} blue pixels)");
        std::fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn bands_are_drawn_around_each_line() {
        let dir = std::env::temp_dir().join(format!("vpdd-bands-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let png = dir.join("b.png");
        let s = |name: &str, y: f64| BandSeries {
            name: name.into(),
            points: [1.0, 5.0, 20.0].iter().map(|&x| (x, y, y - 0.1, y + 0.1)).collect(),
        };
        plot_bands(&png, "success", "demos per task", "success", &[s("a", 0.3), s("b", 0.7)]).unwrap();
        let img = image::open(&png).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (640, 420));
        // each line is drawn in its own colour, and its band paler than it
        for i in 0..2 {
            let RGBAColor(r, g, b, _) = band_colour(i);
            let line = img.pixels().filter(|p| p.0 == [r, g, b]).count();
            assert!(line > 100, "series {i}: {line} pixels of its colour");
            let pale = img.pixels().filter(|p| p.0 != [255; 3] && p.0.iter().zip([r, g, b]).all(|(&v, c)| v > c || c == 255)).count();
            assert!(pale > 1000, "series {i}: {pale} pixels paler than the line (its band)");
        }
        if have_font() {
            // one label under each measured x, however many there are
            let at = |xs: &[f64]| {
                let s = BandSeries { name: "a".into(), points: xs.iter().map(|&x| (x, 0.5, 0.4, 0.6)).collect() };
                plot_bands(&png, "t", "demos per task", "success", &[s]).unwrap();
                x_label_runs(&image::open(&png).unwrap().to_rgb8())
            };
            assert_eq!(at(&[5.0]), 1, "a grid of one n is labelled once");
            assert_eq!(at(&[1.0, 5.0, 20.0]), 3);
            assert_eq!(at(&[1.0, 2.0, 5.0, 10.0, 20.0, 50.0]), 6);
        }
        let e = plot_bands(&png, "t", "x", "y", &[BandSeries { name: "a".into(), points: vec![] }]).unwrap_err();
        assert!(e.to_string().contains("nothing to plot"), "{e}");
        std::fs::remove_dir_all(dir).unwrap();
    }

    /// How many separate runs of dark columns the strip of x tick labels holds
    /// (below the axis, above the axis title): one per label, as a label's glyphs
    /// are at most a pixel or two apart and labels much further.
    fn x_label_runs(img: &image::RgbImage) -> usize {
        // the axis is the lowest row that is dark across most of the plot's width
        let dark = |x: u32, y: u32| img.get_pixel(x, y).0.iter().all(|&v| v < 110);
        let axis = (0..img.height()).rev().find(|&y| (0..img.width()).filter(|&x| dark(x, y)).count() > 300).unwrap();
        let cols: Vec<bool> = (70..img.width()).map(|x| (axis + 7..axis + 20).any(|y| dark(x, y))).collect();
        let (mut runs, mut gap) = (0, usize::MAX);
        for c in cols {
            if c {
                if gap > 4 {
                    runs += 1;
                }
                gap = 0;
            } else {
                gap = gap.saturating_add(1);
            }
        }
        runs
    }
}
