//! Small raster drawing for the evaluation's PNGs: an RGB canvas with lines, boxes and text in
//! the built-in bitmap font ([`crate::font`]), and a line chart (recall against distance, one
//! series per method).

use crate::font::{GLYPH_H, GLYPH_W, glyph};

/// An RGB image, row-major from the top row.
#[derive(Debug, Clone, PartialEq)]
pub struct Canvas {
    /// Width \[pixels\].
    pub width: u32,
    /// Height \[pixels\].
    pub height: u32,
    /// 3 bytes per pixel.
    pub rgb: Vec<u8>,
}

/// Colours.
pub type Rgb = [u8; 3];

impl Canvas {
    /// A canvas filled with `background`.
    pub fn new(width: u32, height: u32, background: Rgb) -> Canvas {
        let mut rgb = Vec::with_capacity(3 * width as usize * height as usize);
        for _ in 0..width as usize * height as usize {
            rgb.extend_from_slice(&background);
        }
        Canvas { width, height, rgb }
    }

    /// Wraps existing pixels (e.g. a bird's-eye view).
    pub fn from_rgb(width: u32, height: u32, rgb: Vec<u8>) -> Canvas {
        assert_eq!(rgb.len(), 3 * width as usize * height as usize);
        Canvas { width, height, rgb }
    }

    /// Sets one pixel; outside the canvas nothing happens.
    pub fn set(&mut self, x: i64, y: i64, c: Rgb) {
        if x >= 0 && y >= 0 && (x as u32) < self.width && (y as u32) < self.height {
            let q = 3 * (y as usize * self.width as usize + x as usize);
            self.rgb[q..q + 3].copy_from_slice(&c);
        }
    }

    /// The colour of a pixel.
    #[cfg(test)]
    pub fn get(&self, x: u32, y: u32) -> Rgb {
        let q = 3 * (y as usize * self.width as usize + x as usize);
        [self.rgb[q], self.rgb[q + 1], self.rgb[q + 2]]
    }

    /// A filled rectangle, corners inclusive.
    pub fn fill_rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb) {
        for y in y0.min(y1)..=y0.max(y1) {
            for x in x0.min(x1)..=x0.max(x1) {
                self.set(x, y, c);
            }
        }
    }

    /// A line `width` pixels thick (a square brush along Bresenham's path).
    pub fn line(&mut self, (x0, y0): (i64, i64), (x1, y1): (i64, i64), width: i64, c: Rgb) {
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        let r0 = (width - 1) / 2;
        let r1 = width / 2;
        loop {
            self.fill_rect(x - r0, y - r0, x + r1, y + r1, c);
            if x == x1 && y == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    /// Text with its top-left corner at `(x, y)`, each font cell `scale` pixels square.
    /// Returns the width drawn \[pixels\].
    pub fn text(&mut self, x: i64, y: i64, s: &str, scale: i64, c: Rgb) -> i64 {
        let mut cx = x;
        for ch in s.chars() {
            let g = glyph(ch);
            for (r, bits) in g.iter().enumerate() {
                for col in 0..GLYPH_W {
                    if bits & (1 << (GLYPH_W - 1 - col)) != 0 {
                        let px = cx + col as i64 * scale;
                        let py = y + r as i64 * scale;
                        self.fill_rect(px, py, px + scale - 1, py + scale - 1, c);
                    }
                }
            }
            cx += (GLYPH_W as i64 + 1) * scale;
        }
        cx - x
    }

    /// Text turned 90° counter-clockwise (reading upwards), its baseline's start at the
    /// bottom-left corner `(x, y)`. Returns the height drawn \[pixels\].
    pub fn text_up(&mut self, x: i64, y: i64, s: &str, scale: i64, c: Rgb) -> i64 {
        let mut cy = y;
        for ch in s.chars() {
            let g = glyph(ch);
            for (r, bits) in g.iter().enumerate() {
                for col in 0..GLYPH_W {
                    if bits & (1 << (GLYPH_W - 1 - col)) != 0 {
                        // Glyph column → up the image, glyph row → right.
                        let px = x + r as i64 * scale;
                        let py = cy - (col as i64 + 1) * scale;
                        self.fill_rect(px, py, px + scale - 1, py + scale - 1, c);
                    }
                }
            }
            cy -= (GLYPH_W as i64 + 1) * scale;
        }
        y - cy
    }

    /// The width `s` would take \[pixels\].
    pub fn text_width(s: &str, scale: i64) -> i64 {
        s.chars().count() as i64 * (GLYPH_W as i64 + 1) * scale
    }

    /// Text height \[pixels\].
    pub fn text_height(scale: i64) -> i64 {
        GLYPH_H as i64 * scale
    }

    /// Text on a filled box, for captions over images.
    pub fn label(&mut self, x: i64, y: i64, s: &str, scale: i64, fg: Rgb, bg: Rgb) {
        let pad = scale * 2;
        self.fill_rect(
            x,
            y,
            x + Canvas::text_width(s, scale) + 2 * pad,
            y + Canvas::text_height(scale) + 2 * pad,
            bg,
        );
        self.text(x + pad, y + pad, s, scale, fg);
    }

    /// The canvas as PNG bytes (8-bit RGB).
    pub fn encode_png(&self) -> anyhow::Result<Vec<u8>> {
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, self.width, self.height);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut w = enc.write_header()?;
            w.write_image_data(&self.rgb)?;
            w.finish()?;
        }
        Ok(out)
    }
}

/// Splits `line` at spaces into pieces at most `width` pixels wide at font `scale` (a word
/// longer than that stays whole).
pub fn wrap(line: &str, width: i64, scale: i64) -> Vec<String> {
    let mut out = Vec::new();
    let mut cur = String::new();
    for word in line.split(' ') {
        let next = if cur.is_empty() {
            word.to_string()
        } else {
            format!("{cur} {word}")
        };
        if Canvas::text_width(&next, scale) > width && !cur.is_empty() {
            out.push(std::mem::take(&mut cur));
            cur = word.to_string();
        } else {
            cur = next;
        }
    }
    if !cur.is_empty() || out.is_empty() {
        out.push(cur);
    }
    out
}

/// A bird's-eye view with its captions (top left, wrapped to the image width at a readable
/// size) and its scale bar labelled (`apr_sim::bev` draws a 10 m bar in the lower left corner).
pub fn annotate_bev(img: &apr_sim::bev::BevImage, lines: &[String]) -> Canvas {
    let mut cv = Canvas::from_rgb(img.width, img.height, img.rgb.clone());
    let scale = 2;
    let width = img.width as i64 - 24;
    let mut y = 8;
    for line in lines.iter().flat_map(|l| wrap(l, width, scale)) {
        cv.label(8, y, &line, scale, [240, 240, 240], [12, 12, 16]);
        y += Canvas::text_height(scale) + 6 * scale;
    }
    let bar = (10.0 / img.resolution).round() as i64;
    let label_y = img.height as i64 - 12 - 6 - Canvas::text_height(scale);
    cv.text(10, label_y, "10 m", scale, [240, 240, 240]);
    if bar < Canvas::text_width("10 m", scale) {
        // A bar shorter than its label: the label says what it is.
        cv.text(
            10 + Canvas::text_width("10 m ", scale),
            label_y,
            "(bar)",
            scale,
            [240, 240, 240],
        );
    }
    cv
}

/// One line of a chart: points `(x, y)`, `None` y values leave a gap.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    /// Legend label.
    pub name: String,
    /// Colour.
    pub color: Rgb,
    /// The points.
    pub points: Vec<(f64, Option<f64>)>,
    /// A vertical interval `(low, high)` per point, drawn as a whisker with caps (e.g. a 95 %
    /// Wilson interval); empty, or `None` entries, for none.
    pub intervals: Vec<Option<(f64, f64)>>,
}

/// A line chart.
#[derive(Debug, Clone, PartialEq)]
pub struct LineChart {
    /// Title above the plot.
    pub title: String,
    /// X axis label.
    pub x_label: String,
    /// Y axis label.
    pub y_label: String,
    /// X range.
    pub x_range: (f64, f64),
    /// Y range.
    pub y_range: (f64, f64),
    /// Labelled x ticks: position and text (`\n` starts a second line under the first).
    pub x_ticks: Vec<(f64, String)>,
    /// Labelled y ticks.
    pub y_ticks: Vec<f64>,
    /// Decimals of the y tick labels.
    pub y_decimals: usize,
    /// Draw the legend right of the plot (the plot narrower) instead of inside its top right
    /// corner, where lines near the top would pass under it.
    pub legend_outside: bool,
    /// The lines.
    pub series: Vec<Series>,
}

const WHITE: Rgb = [255, 255, 255];
const INK: Rgb = [30, 30, 30];
const GRID: Rgb = [225, 225, 225];

impl LineChart {
    /// Draws the chart into a `width × height` canvas.
    pub fn render(&self, width: u32, height: u32) -> Canvas {
        let mut cv = Canvas::new(width, height, WHITE);
        let s = 2; // font scale
        let th = Canvas::text_height(s);
        let tick_lines = self
            .x_ticks
            .iter()
            .map(|(_, t)| t.lines().count().max(1) as i64)
            .max()
            .unwrap_or(1);
        let legend_w = self
            .series
            .iter()
            .map(|s2| Canvas::text_width(&s2.name, s))
            .max()
            .unwrap_or(0)
            + 40;
        let (left, right, top, bottom) = (
            16 + th
                + 16
                + self
                    .y_ticks
                    .iter()
                    .map(|v| Canvas::text_width(&format!("{v:.*}", self.y_decimals), s))
                    .max()
                    .unwrap_or(0)
                    .max(Canvas::text_width("100", s))
                + 10,
            if self.legend_outside {
                legend_w + 36
            } else {
                24
            },
            20 + th + 16,
            16 + th + 12 + tick_lines * (th + 6) - 6 + 14,
        );
        let (x0, y0) = (left, height as i64 - bottom);
        let (x1, y1) = (width as i64 - right, top);
        let px = |x: f64| {
            x0 as f64 + (x - self.x_range.0) / (self.x_range.1 - self.x_range.0) * (x1 - x0) as f64
        };
        let py = |y: f64| {
            y0 as f64 - (y - self.y_range.0) / (self.y_range.1 - self.y_range.0) * (y0 - y1) as f64
        };
        // Title.
        let tw = Canvas::text_width(&self.title, s);
        cv.text((width as i64 - tw) / 2, 16, &self.title, s, INK);
        // Grid and y ticks.
        for &v in &self.y_ticks {
            let y = py(v).round() as i64;
            cv.line((x0, y), (x1, y), 1, GRID);
            let t = format!("{v:.*}", self.y_decimals);
            cv.text(x0 - 8 - Canvas::text_width(&t, s), y - th / 2, &t, s, INK);
        }
        for (x, t) in &self.x_ticks {
            let xp = px(*x).round() as i64;
            cv.line((xp, y0), (xp, y1), 1, GRID);
            cv.line((xp, y0), (xp, y0 + 5), 2, INK);
            for (k, line) in t.lines().enumerate() {
                let y = y0 + 10 + k as i64 * (th + 6);
                cv.text(xp - Canvas::text_width(line, s) / 2, y, line, s, INK);
            }
        }
        // Axes.
        cv.line((x0, y0), (x1, y0), 2, INK);
        cv.line((x0, y0), (x0, y1), 2, INK);
        // Axis labels.
        let xl = Canvas::text_width(&self.x_label, s);
        cv.text(
            x0 + (x1 - x0 - xl) / 2,
            height as i64 - 12 - th,
            &self.x_label,
            s,
            INK,
        );
        let yl = Canvas::text_width(&self.y_label, s);
        cv.text_up(16, y0 - (y0 - y1 - yl) / 2, &self.y_label, s, INK);
        // Lines and markers; series side by side by a few pixels, so equal values stay
        // visible.
        let n = self.series.len() as i64;
        for (k, series) in self.series.iter().enumerate() {
            let dx = (2 * k as i64 - (n - 1)) * 3;
            let mut prev: Option<(i64, i64)> = None;
            for (x, y) in &series.points {
                match y {
                    Some(y) => {
                        let p = (px(*x).round() as i64 + dx, py(*y).round() as i64);
                        if let Some(q) = prev {
                            cv.line(q, p, 3, series.color);
                        }
                        prev = Some(p);
                    }
                    None => prev = None,
                }
            }
            for (k, (x, y)) in series.points.iter().enumerate() {
                if let Some(Some((lo, hi))) = series.intervals.get(k) {
                    let cx = px(*x).round() as i64 + dx;
                    let (ylo, yhi) = (py(*lo).round() as i64, py(*hi).round() as i64);
                    cv.line((cx, ylo), (cx, yhi), 1, series.color);
                    cv.line((cx - 4, ylo), (cx + 4, ylo), 1, series.color);
                    cv.line((cx - 4, yhi), (cx + 4, yhi), 1, series.color);
                }
                if let Some(y) = y {
                    let (cx, cy) = (px(*x).round() as i64 + dx, py(*y).round() as i64);
                    cv.fill_rect(cx - 4, cy - 4, cx + 4, cy + 4, series.color);
                }
            }
        }
        // Legend, top right inside the plot, or right of it.
        let lw = legend_w;
        let lx = if self.legend_outside {
            x1 + 24
        } else {
            x1 - lw - 12
        };
        let mut ly = y1 + 10;
        cv.fill_rect(
            lx - 8,
            ly - 6,
            x1 - 6,
            ly + self.series.len() as i64 * (th + 8) - 2,
            WHITE,
        );
        for series in &self.series {
            // The swatch is what the plot draws: the line and its square marker.
            cv.line((lx, ly + th / 2), (lx + 24, ly + th / 2), 3, series.color);
            cv.fill_rect(
                lx + 8,
                ly + th / 2 - 4,
                lx + 16,
                ly + th / 2 + 4,
                series.color,
            );
            cv.text(lx + 32, ly, &series.name, s, INK);
            ly += th + 8;
        }
        cv
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_and_lines_land_where_asked() {
        let mut c = Canvas::new(40, 20, WHITE);
        let w = c.text(1, 1, "I", 1, INK);
        assert_eq!(w, 6);
        // 'I' row 0 is ".###.": columns 2..=4 from x = 1.
        assert_eq!(c.get(2, 1), INK);
        assert_eq!(c.get(1, 1), WHITE);
        c.line((0, 19), (39, 19), 1, [255, 0, 0]);
        assert_eq!(c.get(20, 19), [255, 0, 0]);
        let h = c.text_up(30, 12, "I", 1, INK);
        assert_eq!(h, 6);
        // Turned: glyph row 0 (".###.") becomes column x = 30, glyph columns 1..=3 run up
        // from y = 12 - 2 to 12 - 4.
        assert_eq!(c.get(30, 10), INK);
        assert_eq!(c.get(30, 8), INK);
        assert_eq!(c.get(30, 11), WHITE);
        c.line((10, 0), (10, 10), 3, [0, 0, 255]);
        assert_eq!(c.get(9, 5), [0, 0, 255]);
        assert_eq!(c.get(11, 5), [0, 0, 255]);
        assert_eq!(c.get(12, 5), WHITE);
        let png = c.encode_png().unwrap();
        assert_eq!(&png[1..4], b"PNG");
    }

    #[test]
    fn captions_wrap_at_the_width_and_keep_long_words() {
        let w = Canvas::text_width("aaa bbb", 2);
        assert_eq!(wrap("aaa bbb ccc", w, 2), ["aaa bbb", "ccc"]);
        assert_eq!(
            wrap("averyveryverylongword x", 10, 2),
            ["averyveryverylongword", "x"]
        );
        assert_eq!(wrap("", 10, 2), [""]);
    }

    #[test]
    fn chart_draws_each_series_in_its_colour() {
        let chart = LineChart {
            title: "RR vs distance".into(),
            x_label: "distance (m)".into(),
            y_label: "RR (%)".into(),
            x_range: (0.0, 50.0),
            y_range: (-4.0, 104.0),
            x_ticks: vec![(7.5, "[5, 10]".into()), (45.0, "[40, 50]".into())],
            y_ticks: vec![0.0, 50.0, 100.0],
            y_decimals: 0,
            legend_outside: false,
            series: vec![
                Series {
                    name: "A".into(),
                    color: [200, 0, 0],
                    points: vec![(7.5, Some(100.0)), (45.0, Some(0.0))],
                    intervals: Vec::new(),
                },
                Series {
                    name: "B".into(),
                    color: [0, 0, 200],
                    points: vec![(7.5, Some(50.0)), (25.0, None), (45.0, Some(50.0))],
                    intervals: Vec::new(),
                },
            ],
        };
        let c = chart.render(600, 400);
        let count = |col: Rgb| c.rgb.chunks(3).filter(|p| *p == col).count();
        // A: a 3 px line across the plot; B: two 9 × 9 markers and its legend swatch only
        // (a 3 × 25 line under a 9 × 9 marker, 27 pixels shared), the missing middle value
        // leaves a gap.
        assert!(count([200, 0, 0]) > 1000, "{}", count([200, 0, 0]));
        let b = count([0, 0, 200]);
        let swatch = 3 * 25 + 81 - 27;
        assert!((2 * 81 + swatch..2 * 81 + swatch + 10).contains(&b), "{b}");
    }

    #[test]
    fn intervals_draw_whiskers_with_caps() {
        let series = |intervals| Series {
            name: "A".into(),
            color: [0, 150, 0],
            points: vec![(1.0, Some(50.0))],
            intervals,
        };
        let chart = |intervals| LineChart {
            title: "t".into(),
            x_label: "x".into(),
            y_label: "y".into(),
            x_range: (0.0, 2.0),
            y_range: (0.0, 100.0),
            x_ticks: vec![(1.0, "1".into())],
            y_ticks: vec![0.0, 0.5, 1.0],
            y_decimals: 1,
            legend_outside: true,
            series: vec![series(intervals)],
        };
        let green = |c: &Canvas| c.rgb.chunks(3).filter(|p| *p == [0, 150, 0]).count();
        let plain = green(&chart(Vec::new()).render(400, 300));
        let whisker = green(&chart(vec![Some((20.0, 80.0))]).render(400, 300));
        // A 60 % tall whisker (minus the 9 px marker over it) and two 9 px caps.
        assert!(whisker > plain + 60, "{plain} -> {whisker}");
    }
}
