//! Charts as PNG, drawn into an RGB buffer with a built-in 5x7 pixel font and written with
//! the `png` crate: `gallop eval --table --plot` (the success rates as horizontal bars, one
//! group per row, one bar per policy and the reference column) and `gallop plot-run` (a
//! run's curves from metrics.jsonl).
use super::report::Report;
use std::path::Path;

/// 5x7 glyphs, one 5-bit row each (most significant bit left). Lowercase prints as upper.
fn glyph(c: char) -> [u8; 7] {
    match c.to_ascii_uppercase() {
        'A' => [14, 17, 17, 31, 17, 17, 17],
        'B' => [30, 17, 17, 30, 17, 17, 30],
        'C' => [14, 17, 16, 16, 16, 17, 14],
        'D' => [30, 17, 17, 17, 17, 17, 30],
        'E' => [31, 16, 16, 30, 16, 16, 31],
        'F' => [31, 16, 16, 30, 16, 16, 16],
        'G' => [14, 17, 16, 23, 17, 17, 15],
        'H' => [17, 17, 17, 31, 17, 17, 17],
        'I' => [14, 4, 4, 4, 4, 4, 14],
        'J' => [7, 2, 2, 2, 2, 18, 12],
        'K' => [17, 18, 20, 24, 20, 18, 17],
        'L' => [16, 16, 16, 16, 16, 16, 31],
        'M' => [17, 27, 21, 21, 17, 17, 17],
        'N' => [17, 17, 25, 21, 19, 17, 17],
        'O' => [14, 17, 17, 17, 17, 17, 14],
        'P' => [30, 17, 17, 30, 16, 16, 16],
        'Q' => [14, 17, 17, 17, 21, 18, 13],
        'R' => [30, 17, 17, 30, 20, 18, 17],
        'S' => [15, 16, 16, 14, 1, 1, 30],
        'T' => [31, 4, 4, 4, 4, 4, 4],
        'U' => [17, 17, 17, 17, 17, 17, 14],
        'V' => [17, 17, 17, 17, 17, 10, 4],
        'W' => [17, 17, 17, 21, 21, 21, 10],
        'X' => [17, 17, 10, 4, 10, 17, 17],
        'Y' => [17, 17, 10, 4, 4, 4, 4],
        'Z' => [31, 1, 2, 4, 8, 16, 31],
        '0' => [14, 17, 19, 21, 25, 17, 14],
        '1' => [4, 12, 4, 4, 4, 4, 14],
        '2' => [14, 17, 1, 2, 4, 8, 31],
        '3' => [31, 2, 4, 2, 1, 17, 14],
        '4' => [2, 6, 10, 18, 31, 2, 2],
        '5' => [31, 16, 30, 1, 1, 17, 14],
        '6' => [6, 8, 16, 30, 17, 17, 14],
        '7' => [31, 1, 2, 4, 8, 8, 8],
        '8' => [14, 17, 17, 14, 17, 17, 14],
        '9' => [14, 17, 17, 15, 1, 2, 12],
        '%' => [24, 25, 2, 4, 8, 19, 3],
        '.' => [0, 0, 0, 0, 0, 12, 12],
        '-' => [0, 0, 0, 31, 0, 0, 0],
        '/' => [0, 1, 2, 4, 8, 16, 0],
        '(' => [2, 4, 8, 8, 8, 4, 2],
        ')' => [8, 4, 2, 2, 2, 4, 8],
        '_' => [0, 0, 0, 0, 0, 0, 31],
        ':' => [0, 12, 12, 0, 12, 12, 0],
        _ => [0; 7],
    }
}

/// An RGB canvas.
struct Canvas {
    w: usize,
    h: usize,
    px: Vec<u8>,
}

impl Canvas {
    fn new(w: usize, h: usize) -> Self {
        Self { w, h, px: vec![255; w * h * 3] }
    }

    fn rect(&mut self, x: usize, y: usize, w: usize, h: usize, rgb: [u8; 3]) {
        for yy in y..(y + h).min(self.h) {
            for xx in x..(x + w).min(self.w) {
                self.px[(yy * self.w + xx) * 3..][..3].copy_from_slice(&rgb);
            }
        }
    }

    /// `text` with its top-left corner at (x, y), each font pixel `s` x `s`.
    fn text(&mut self, x: usize, y: usize, text: &str, s: usize, rgb: [u8; 3]) {
        for (i, c) in text.chars().enumerate() {
            for (r, bits) in glyph(c).iter().enumerate() {
                for b in 0..5 {
                    if bits >> (4 - b) & 1 == 1 {
                        self.rect(x + (i * 6 + b) * s, y + r * s, s, s, rgb);
                    }
                }
            }
        }
    }
}

/// Bar colours, one per column (the reference column last, in grey).
const PALETTE: [[u8; 3]; 10] = [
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
const REFERENCE: [u8; 3] = [150, 150, 150];

/// Writes the report's success rates as a bar chart.
pub fn bar_chart(path: &Path, rep: &Report) -> std::io::Result<()> {
    let s = 2; // font scale
    let mut names: Vec<(String, [u8; 3])> = rep
        .policies
        .iter()
        .enumerate()
        .map(|(i, p)| (p.0.clone(), PALETTE[i % PALETTE.len()]))
        .collect();
    if let Some(r) = &rep.reference {
        names.push((r.clone(), REFERENCE));
    }
    let labels: Vec<String> =
        rep.rows.iter().map(|r| format!("{} ({})", r.skill, r.direction)).collect();
    let label_w = labels.iter().map(|l| l.len()).max().unwrap_or(0) * 6 * s + 16;
    let (plot_w, bar_h, gap) = (500usize, 12usize, 14usize);
    let group_h = names.len() * bar_h + gap;
    let (top, legend_h) = (40usize, names.len() * 20 + 10);
    let w = label_w + plot_w + 90;
    let h = top + legend_h + rep.rows.len() * group_h + 40;
    let mut c = Canvas::new(w, h);
    let ink = [30, 30, 30];
    c.text(10, 10, &format!("TABLE I SUCCESS RATE - {} ROBOTS PER ROW", rep.robots), s, ink);
    for (i, (name, rgb)) in names.iter().enumerate() {
        let y = top + i * 20;
        c.rect(label_w, y, 14, 14, *rgb);
        c.text(label_w + 22, y, name, s, ink);
    }
    let y0 = top + legend_h;
    let plot_h = rep.rows.len() * group_h;
    // Grid every 25%, labelled below.
    for k in 0..=4 {
        let x = label_w + plot_w * k / 4;
        c.rect(x, y0, 1, plot_h, [210, 210, 210]);
        c.text(x.saturating_sub(12), y0 + plot_h + 8, &format!("{}%", 25 * k), s, ink);
    }
    for (ri, (row, label)) in rep.rows.iter().zip(&labels).enumerate() {
        let gy = y0 + ri * group_h;
        c.text(8, gy + (names.len() * bar_h).saturating_sub(7 * s) / 2, label, s, ink);
        let values: Vec<Option<f64>> = row
            .results
            .iter()
            .map(|x| (x.robots > 0).then_some(x.success))
            .chain(rep.reference.as_ref().map(|_| row.reference))
            .collect();
        for (bi, v) in values.iter().enumerate() {
            let y = gy + bi * bar_h;
            let rgb = names[bi].1;
            match v {
                Some(v) => {
                    let len = (v.clamp(0.0, 1.0) * plot_w as f64).round() as usize;
                    c.rect(label_w, y + 1, len.max(1), bar_h - 2, rgb);
                    c.text(label_w + len + 4, y + 2, &format!("{:.1}%", 100.0 * v), 1, ink);
                }
                None => c.text(label_w + 4, y + 2, "-", 1, ink),
            }
        }
    }
    c.rect(label_w, y0, 1, plot_h, ink);
    write_png(path, &c)
}

/// One line of a [`line_chart`]: its name and (x, y) points.
pub struct Series {
    /// Legend text.
    pub name: String,
    /// Points, x ascending.
    pub points: Vec<(f64, f64)>,
}

/// Stacked line panels sharing the x axis (`xlabel`): each panel a title, a y range and its
/// series, drawn as connected points in the palette's colours.
pub fn line_chart(
    path: &Path,
    title: &str,
    xlabel: &str,
    panels: &[(String, [f64; 2], Vec<Series>)],
) -> std::io::Result<()> {
    let s = 2;
    let (left, plot_w, panel_h, legend_w) = (70usize, 640usize, 220usize, 260usize);
    let w = left + plot_w + legend_w;
    let h = 40 + panels.len() * (panel_h + 50) + 30;
    let mut c = Canvas::new(w, h);
    let ink = [30, 30, 30];
    c.text(10, 10, title, s, ink);
    let xs = || panels.iter().flat_map(|p| p.2.iter()).flat_map(|l| l.points.iter().map(|q| q.0));
    // A run resumed from another starts its axis at its own first iteration.
    let x_max = xs().fold(1.0f64, f64::max);
    let x_min = match xs().fold(f64::INFINITY, f64::min) {
        m if m <= 1.0 || m >= x_max => 0.0,
        m => m.floor(),
    };
    for (pi, (name, [lo, hi], lines)) in panels.iter().enumerate() {
        let y0 = 40 + pi * (panel_h + 50) + 20;
        c.text(left, y0 - 18, name, s, ink);
        for k in 0..=4 {
            let y = y0 + panel_h - panel_h * k / 4;
            c.rect(left, y, plot_w, 1, [215, 215, 215]);
            c.text(
                4,
                y.saturating_sub(3),
                &format!("{:.2}", lo + (hi - lo) * k as f64 / 4.0),
                1,
                ink,
            );
        }
        c.rect(left, y0, 1, panel_h + 1, ink);
        let span = (hi - lo).max(1e-12);
        for (li, line) in lines.iter().enumerate() {
            let rgb = PALETTE[li % PALETTE.len()];
            let px = |(x, y): (f64, f64)| -> (usize, usize) {
                let fx = ((x - x_min) / (x_max - x_min)).clamp(0.0, 1.0);
                let fy = ((y - lo) / span).clamp(0.0, 1.0);
                (
                    left + (fx * (plot_w - 1) as f64) as usize,
                    y0 + panel_h - (fy * panel_h as f64) as usize,
                )
            };
            // Segments as dense dots between consecutive points.
            for pair in line.points.windows(2) {
                let ((ax, ay), (bx, by)) = (px(pair[0]), px(pair[1]));
                let n = ax.abs_diff(bx).max(ay.abs_diff(by)).max(1);
                for t in 0..=n {
                    let x = ax as f64 + (bx as f64 - ax as f64) * t as f64 / n as f64;
                    let y = ay as f64 + (by as f64 - ay as f64) * t as f64 / n as f64;
                    c.rect(x as usize, (y as usize).saturating_sub(1), 2, 2, rgb);
                }
            }
            let ly = y0 + li * 16;
            c.rect(left + plot_w + 14, ly, 12, 12, rgb);
            c.text(left + plot_w + 32, ly + 2, &line.name, 1, ink);
        }
    }
    c.text(left + plot_w / 2 - 40, h - 24, &format!("{xlabel} ({x_min:.0}-{x_max:.0})"), s, ink);
    write_png(path, &c)
}

fn write_png(path: &Path, c: &Canvas) -> std::io::Result<()> {
    let file = std::fs::File::create(path)?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), c.w as u32, c.h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut wr = enc.write_header().map_err(std::io::Error::other)?;
    wr.write_image_data(&c.px).map_err(std::io::Error::other)?;
    wr.finish().map_err(std::io::Error::other)
}
