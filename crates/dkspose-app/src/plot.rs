//! Small line charts rendered to PNG without fonts or plotting dependencies: accuracy
//! vs threshold curves of an evaluation and loss curves of a training run.
//!
//! Text uses an embedded 5×7 bitmap font (upper-case letters, digits and a few
//! punctuation marks; lower-case is drawn as upper-case, other characters as a box).

use std::path::Path;

use dks_geom::Rgb8;

use anyhow::Result;

/// One curve of a chart: points in data units, drawn in `color` (sRGB).
#[derive(Debug, Clone)]
pub struct Series {
    pub name: String,
    pub color: [u8; 3],
    pub points: Vec<(f64, f64)>,
}

/// A line chart. Axis ranges are in data units; `None` fits the data.
#[derive(Debug, Clone, Default)]
pub struct LineChart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub x_range: Option<(f64, f64)>,
    pub y_range: Option<(f64, f64)>,
    /// Draw the y axis on a log10 scale (all y must be > 0; others are skipped).
    pub log_y: bool,
    pub series: Vec<Series>,
}

/// A qualitative palette for series (Tableau 10).
pub const PALETTE: [[u8; 3]; 10] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
    [188, 189, 34],
    [23, 190, 207],
];

/// 5×7 glyphs: seven rows, the low 5 bits of each row, MSB = leftmost pixel.
fn glyph(c: char) -> [u8; 7] {
    match c.to_ascii_uppercase() {
        ' ' => [0; 7],
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        'A' => [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'D' => [0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
        'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'V' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        'Y' => [0x11, 0x11, 0x11, 0x0A, 0x04, 0x04, 0x04],
        'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
        '.' => [0, 0, 0, 0, 0, 0x0C, 0x0C],
        ',' => [0, 0, 0, 0, 0x0C, 0x04, 0x08],
        ':' => [0, 0x0C, 0x0C, 0, 0x0C, 0x0C, 0],
        '-' => [0, 0, 0, 0x1F, 0, 0, 0],
        '+' => [0, 0x04, 0x04, 0x1F, 0x04, 0x04, 0],
        '_' => [0, 0, 0, 0, 0, 0, 0x1F],
        '/' => [0, 0x01, 0x02, 0x04, 0x08, 0x10, 0],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        '%' => [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03],
        '=' => [0, 0, 0x1F, 0, 0x1F, 0, 0],
        '<' => [0x02, 0x04, 0x08, 0x10, 0x08, 0x04, 0x02],
        '>' => [0x08, 0x04, 0x02, 0x01, 0x02, 0x04, 0x08],
        '#' => [0x0A, 0x0A, 0x1F, 0x0A, 0x1F, 0x0A, 0x0A],
        '*' => [0, 0x04, 0x15, 0x0E, 0x15, 0x04, 0],
        '[' => [0x0E, 0x08, 0x08, 0x08, 0x08, 0x08, 0x0E],
        ']' => [0x0E, 0x02, 0x02, 0x02, 0x02, 0x02, 0x0E],
        '\'' => [0x04, 0x04, 0x08, 0, 0, 0, 0],
        _ => [0x1F, 0x11, 0x11, 0x11, 0x11, 0x11, 0x1F],
    }
}

/// An RGB canvas with clipped drawing primitives.
struct Canvas {
    w: usize,
    h: usize,
    px: Vec<[u8; 3]>,
}

impl Canvas {
    fn new(w: usize, h: usize) -> Self {
        Canvas { w, h, px: vec![[255, 255, 255]; w * h] }
    }

    fn set(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.w && (y as usize) < self.h {
            self.px[y as usize * self.w + x as usize] = c;
        }
    }

    fn rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: [u8; 3]) {
        for y in y0..=y1 {
            for x in x0..=x1 {
                self.set(x, y, c);
            }
        }
    }

    /// A line `thick` pixels wide (Bresenham with a square brush).
    fn line(&mut self, a: (f64, f64), b: (f64, f64), c: [u8; 3], thick: i64) {
        let (mut x0, mut y0) = (a.0.round() as i64, a.1.round() as i64);
        let (x1, y1) = (b.0.round() as i64, b.1.round() as i64);
        let dx = (x1 - x0).abs();
        let dy = -(y1 - y0).abs();
        let sx = if x0 < x1 { 1 } else { -1 };
        let sy = if y0 < y1 { 1 } else { -1 };
        let mut err = dx + dy;
        let r0 = -(thick - 1) / 2;
        let r1 = thick / 2;
        loop {
            self.rect(x0 + r0, y0 + r0, x0 + r1, y0 + r1, c);
            if x0 == x1 && y0 == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x0 += sx;
            }
            if e2 <= dx {
                err += dx;
                y0 += sy;
            }
        }
    }

    /// Text with its top-left corner at (x, y), glyphs scaled by `s`.
    fn text(&mut self, x: i64, y: i64, s: &str, c: [u8; 3], scale: i64) {
        for (i, ch) in s.chars().enumerate() {
            let g = glyph(ch);
            let ox = x + i as i64 * 6 * scale;
            for (row, bits) in g.iter().enumerate() {
                for col in 0..5 {
                    if bits & (0x10 >> col) != 0 {
                        let px = ox + col * scale;
                        let py = y + row as i64 * scale;
                        self.rect(px, py, px + scale - 1, py + scale - 1, c);
                    }
                }
            }
        }
    }

    /// Vertical text (rotated 90° counter-clockwise), reading bottom to top, with the
    /// bottom-left of the first glyph at (x, y).
    fn text_vertical(&mut self, x: i64, y: i64, s: &str, c: [u8; 3], scale: i64) {
        for (i, ch) in s.chars().enumerate() {
            let g = glyph(ch);
            let oy = y - i as i64 * 6 * scale;
            for (row, bits) in g.iter().enumerate() {
                for col in 0..5 {
                    if bits & (0x10 >> col) != 0 {
                        let px = x + row as i64 * scale;
                        let py = oy - col * scale;
                        self.rect(px, py - scale + 1, px + scale - 1, py, c);
                    }
                }
            }
        }
    }

    fn into_image(self) -> Rgb8 {
        let mut data = Vec::with_capacity(self.w * self.h * 3);
        for p in self.px {
            data.extend_from_slice(&p);
        }
        Rgb8 { width: self.w, height: self.h, data }
    }
}

fn text_width(s: &str, scale: i64) -> i64 {
    s.chars().count() as i64 * 6 * scale
}

/// "Nice" tick positions covering [lo, hi] (about `n` of them).
fn ticks(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    let span = (hi - lo).abs().max(1e-12);
    let raw = span / n.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| span / s <= n as f64)
        .unwrap_or(10.0 * mag);
    let mut t = (lo / step).ceil() * step;
    let mut out = Vec::new();
    while t <= hi + step * 1e-9 {
        out.push(if t.abs() < step * 1e-9 { 0.0 } else { t });
        t += step;
    }
    out
}

/// Ticks of a log10 axis spanning `[lo, hi]` (in log10 units) as (position in log10
/// units, label of the value): whole decades when the span covers more than 1.5 of
/// them, else "nice" linear ticks of the values themselves (a loss between 7 and 11
/// gets 7, 8, 9, 10, 11, not exponents).
fn log_ticks(lo: f64, hi: f64, n: usize) -> Vec<(f64, String)> {
    if hi - lo > 1.5 {
        return (lo.ceil() as i64..=hi.floor() as i64)
            .map(|k| {
                let v = 10f64.powi(k as i32);
                let decimals = if k < 0 { (-k) as usize } else { 0 };
                (k as f64, format!("{v:.decimals$}"))
            })
            .collect();
    }
    let (a, b) = (10f64.powf(lo), 10f64.powf(hi));
    let t = ticks(a, b, n);
    let step = if t.len() > 1 { t[1] - t[0] } else { a.max(1e-12) };
    t.into_iter().filter(|&v| v > 0.0).map(|v| (v.log10(), fmt_tick(v, step))).collect()
}

fn fmt_tick(v: f64, step: f64) -> String {
    let decimals = if step >= 1.0 { 0 } else { (-step.log10()).ceil() as usize };
    format!("{v:.decimals$}")
}

impl LineChart {
    /// Renders the chart into a `width`×`height` image (pixels).
    pub fn render(&self, width: usize, height: usize) -> Rgb8 {
        let mut cv = Canvas::new(width, height);
        let fy = |y: f64| if self.log_y { y.log10() } else { y };
        let mut xs = Vec::new();
        let mut ys = Vec::new();
        for s in &self.series {
            for &(x, y) in &s.points {
                if x.is_finite() && y.is_finite() && (!self.log_y || y > 0.0) {
                    xs.push(x);
                    ys.push(fy(y));
                }
            }
        }
        let minmax = |v: &[f64]| {
            let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            if lo.is_finite() && hi.is_finite() {
                if hi > lo {
                    (lo, hi)
                } else {
                    (lo - 0.5, hi + 0.5)
                }
            } else {
                (0.0, 1.0)
            }
        };
        let (x0, x1) = self.x_range.unwrap_or_else(|| minmax(&xs));
        let (y0, y1) = self.y_range.map(|(a, b)| (fy(a), fy(b))).unwrap_or_else(|| minmax(&ys));
        let scale = 2;
        let (left, right, top, bottom) = (90i64, 20i64, 40i64, 60i64);
        let pw = (width as i64 - left - right).max(10);
        let ph = (height as i64 - top - bottom).max(10);
        let map = |x: f64, y: f64| {
            (
                left as f64 + (x - x0) / (x1 - x0) * pw as f64,
                (top + ph) as f64 - (y - y0) / (y1 - y0) * ph as f64,
            )
        };
        let grid = [230, 230, 230];
        let axis = [40, 40, 40];
        let xt = ticks(x0, x1, 8);
        let xstep = if xt.len() > 1 { xt[1] - xt[0] } else { 1.0 };
        let yt: Vec<(f64, String)> = if self.log_y {
            log_ticks(y0, y1, 6)
        } else {
            let t = ticks(y0, y1, 6);
            let ystep = if t.len() > 1 { t[1] - t[0] } else { 1.0 };
            t.into_iter().map(|v| (v, fmt_tick(v, ystep))).collect()
        };
        for &t in &xt {
            let (px, _) = map(t, y0);
            cv.line((px, top as f64), (px, (top + ph) as f64), grid, 1);
            let label = fmt_tick(t, xstep);
            cv.text(px as i64 - text_width(&label, scale) / 2, top + ph + 8, &label, axis, scale);
        }
        for (t, label) in &yt {
            let (_, py) = map(x0, *t);
            cv.line((left as f64, py), ((left + pw) as f64, py), grid, 1);
            cv.text(left - 8 - text_width(label, scale), py as i64 - 7, label, axis, scale);
        }
        cv.line((left as f64, top as f64), (left as f64, (top + ph) as f64), axis, 2);
        cv.line((left as f64, (top + ph) as f64), ((left + pw) as f64, (top + ph) as f64), axis, 2);
        for s in &self.series {
            let mut prev: Option<(f64, f64)> = None;
            for &(x, y) in &s.points {
                if !(x.is_finite() && y.is_finite()) || (self.log_y && y <= 0.0) {
                    prev = None;
                    continue;
                }
                let p = map(x.clamp(x0, x1), fy(y).clamp(y0, y1));
                if let Some(q) = prev {
                    cv.line(q, p, s.color, 2);
                }
                prev = Some(p);
            }
        }
        cv.text(left, 12, &self.title, axis, scale);
        let xl = &self.x_label;
        cv.text(left + pw / 2 - text_width(xl, scale) / 2, top + ph + 34, xl, axis, scale);
        let yl = &self.y_label;
        cv.text_vertical(10, top + ph / 2 + text_width(yl, scale) / 2, yl, axis, scale);
        // Legend, bottom-right inside the plot (accuracy curves rise on the left),
        // one line per series.
        let lw = self.series.iter().map(|s| text_width(&s.name, scale)).max().unwrap_or(0) + 34;
        let lx = left + pw - lw - 8;
        let lh = self.series.len() as i64 * 20 + 6;
        let mut ly = (top + ph - lh - 4).max(top + 8);
        if !self.series.is_empty() {
            cv.rect(lx - 4, ly - 4, lx + lw, ly + lh - 4, [250, 250, 250]);
        }
        for s in &self.series {
            cv.line((lx as f64, (ly + 7) as f64), ((lx + 24) as f64, (ly + 7) as f64), s.color, 3);
            cv.text(lx + 30, ly, &s.name, axis, scale);
            ly += 20;
        }
        cv.into_image()
    }

    /// Renders and writes the chart as a PNG (atomically).
    pub fn write_png(&self, path: &Path, width: usize, height: usize) -> Result<()> {
        let img = self.render(width, height);
        rgbd_io::write_rgb_png(path, &img)?;
        Ok(())
    }
}

/// Accuracy vs threshold: the fraction (%) of `errors` (metres; `f64::INFINITY` for
/// misses) below each of `n` thresholds evenly spaced in (0, max], starting at 0.
pub fn accuracy_curve(errors: &[f64], max: f64, n: usize) -> Vec<(f64, f64)> {
    let mut sorted: Vec<f64> = errors.to_vec();
    sorted.sort_by(f64::total_cmp);
    (0..=n)
        .map(|i| {
            let th = max * i as f64 / n as f64;
            let below = sorted.partition_point(|&e| e < th);
            let acc =
                if sorted.is_empty() { 0.0 } else { 100.0 * below as f64 / sorted.len() as f64 };
            (th, acc)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_cover_range_with_round_steps() {
        let t = ticks(0.0, 0.1, 8);
        assert_eq!(t.first().copied(), Some(0.0));
        assert!((t.last().copied().unwrap() - 0.1).abs() < 1e-12);
        assert!(t.len() >= 5 && t.len() <= 9, "{t:?}");
        let t = ticks(3.0, 97.0, 6);
        assert!(t.iter().all(|v| *v >= 3.0 && *v <= 97.0));
        assert!((t[1] - t[0] - 20.0).abs() < 1e-9, "{t:?}");
    }

    #[test]
    fn accuracy_curve_counts_strictly_below() {
        let e = [0.01, 0.02, 0.02, f64::INFINITY];
        let c = accuracy_curve(&e, 0.04, 4);
        assert_eq!(c.len(), 5);
        assert_eq!(c[0].1, 0.0);
        assert_eq!(c[1].1, 0.0); // 0.01 is not < 0.01
        assert_eq!(c[2].1, 25.0);
        assert_eq!(c[3].1, 75.0);
        assert_eq!(c[4].1, 75.0); // the miss never counts
    }

    #[test]
    fn chart_draws_series_in_its_colour() {
        let chart = LineChart {
            title: "T".into(),
            x_label: "x".into(),
            y_label: "y".into(),
            x_range: Some((0.0, 1.0)),
            y_range: Some((0.0, 1.0)),
            log_y: false,
            series: vec![Series {
                name: "diag".into(),
                color: [255, 0, 0],
                points: vec![(0.0, 0.0), (1.0, 1.0)],
            }],
        };
        let img = chart.render(400, 300);
        assert_eq!((img.width, img.height, img.data.len()), (400, 300, 400 * 300 * 3));
        let red = img.data.chunks(3).filter(|p| p == &[255, 0, 0]).count();
        // The diagonal of a ~290×200 plot area, 2 px wide, plus the legend swatch.
        assert!(red > 400, "{red} red pixels");
        // The plot centre lies on the diagonal.
        let (cx, cy) = (90 + (400 - 110) / 2, 40 + (300 - 100) / 2);
        let near = (-2i64..=2).any(|d| {
            let i = ((cy as i64 + d) as usize * 400 + cx) * 3;
            img.data[i..i + 3] == [255, 0, 0]
        });
        assert!(near, "no red near the centre of the plot");
    }

    #[test]
    fn log_axis_labels_are_values() {
        // Within a decade: linear ticks of the values, at their log10 positions.
        let t = log_ticks(7f64.log10(), 11f64.log10(), 6);
        let labels: Vec<&str> = t.iter().map(|(_, l)| l.as_str()).collect();
        assert_eq!(labels, ["7", "8", "9", "10", "11"]);
        assert!((t[3].0 - 1.0).abs() < 1e-12);
        // Over several decades: one tick per decade.
        let t = log_ticks(-2.5, 1.2, 6);
        let labels: Vec<&str> = t.iter().map(|(_, l)| l.as_str()).collect();
        assert_eq!(labels, ["0.01", "0.1", "1", "10"]);
        assert_eq!(t[0].0, -2.0);
    }

    #[test]
    fn log_scale_skips_non_positive_values() {
        let chart = LineChart {
            log_y: true,
            series: vec![Series {
                name: "loss".into(),
                color: [0, 0, 255],
                points: vec![(0.0, 0.0), (1.0, 10.0), (2.0, 1.0), (3.0, f64::NAN)],
            }],
            ..Default::default()
        };
        let img = chart.render(300, 200);
        assert!(img.data.chunks(3).any(|p| p == [0, 0, 255]));
    }
}
