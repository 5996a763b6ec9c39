//! Minimal, dependency-free SVG plotting for the capsid paper figures.
//!
//! The figures need only line plots, histograms and a shaded view of a
//! triangulated capsid; a plotting crate would drag fonts, rasterisers and a
//! large dependency tree into a numerical code, so this module writes plain
//! SVG 1.1 text by hand. Output uses the generic `sans-serif` font family, so
//! browsers, `rsvg-convert` and ImageMagick open it without extra files.
//!
//! Conventions shared by every function:
//! * each returns a complete standalone document (XML prolog, `xmlns`,
//!   white background); [`grid_svg`] composes several into one figure;
//! * non-finite data (and non-positive data on log axes) are skipped, so no
//!   `NaN`/`inf` ever reaches the SVG;
//! * coordinates are rounded to 0.1 px to keep large meshes compact;
//! * all user-supplied text (titles, labels, colours) is XML-escaped.

use crate::mesh::{cross, dot, sub, try_normalize as normalize};
use std::fmt::Write as _;

// Writing into a `String` cannot fail, so the `fmt::Result` is noise.
macro_rules! put {
    ($($arg:tt)*) => {{
        let _ = write!($($arg)*);
    }};
}

/// Values beyond this are treated like non-finite ones: spans of such numbers
/// overflow to infinity and would poison the axis arithmetic.
const BIG: f64 = 1e300;
/// Average glyph advance of a sans-serif font, in ems; used to reserve room
/// for text because an SVG writer cannot measure it.
const CHAR_W: f64 = 0.6;
const FONT_TICK: f64 = 11.0;
const FONT_LABEL: f64 = 12.5;
const FONT_TITLE: f64 = 15.0;
const FONT_LEGEND: f64 = 11.0;

// ---------------------------------------------------------------------------
// Colours
// ---------------------------------------------------------------------------

/// Tableau-10 colours: distinct on white and in greyscale print, widely used.
const PALETTE: [&str; 10] = [
    "#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
    "#bcbd22", "#17becf",
];

/// Categorical colour number `i` (cycles after 10), used when a series or
/// histogram group has no explicit colour.
pub fn palette(i: usize) -> &'static str {
    PALETTE[i % PALETTE.len()]
}

/// Anchors sampled from matplotlib's viridis: perceptually uniform and
/// readable by colour-blind readers, so field values are not distorted.
const VIRIDIS: [(f64, f64, f64); 9] = [
    (68.0, 1.0, 84.0),
    (71.0, 44.0, 122.0),
    (59.0, 81.0, 139.0),
    (44.0, 113.0, 142.0),
    (33.0, 144.0, 141.0),
    (39.0, 173.0, 129.0),
    (92.0, 200.0, 99.0),
    (170.0, 220.0, 50.0),
    (253.0, 231.0, 37.0),
];

/// Viridis-like colormap: `t` in [0, 1] (clamped; NaN maps to 0) to sRGB.
pub fn colormap(t: f64) -> (u8, u8, u8) {
    let t = if t.is_nan() { 0.0 } else { t.clamp(0.0, 1.0) };
    let s = t * (VIRIDIS.len() - 1) as f64;
    let i = (s.floor() as usize).min(VIRIDIS.len() - 2);
    let f = s - i as f64;
    let (a, b) = (VIRIDIS[i], VIRIDIS[i + 1]);
    let mix = |x: f64, y: f64| (x + (y - x) * f).round().clamp(0.0, 255.0) as u8;
    (mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

fn hex((r, g, b): (u8, u8, u8)) -> String {
    format!("#{r:02x}{g:02x}{b:02x}")
}

// ---------------------------------------------------------------------------
// Text and number formatting
// ---------------------------------------------------------------------------

/// XML-escapes text for element content and attribute values. Control
/// characters are dropped because XML 1.0 forbids them even when escaped.
fn esc(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            '\'' => o.push_str("&apos;"),
            '\t' | '\n' | '\r' => o.push(' '),
            c if (c as u32) < 0x20 || c == '\u{FFFE}' || c == '\u{FFFF}' => {}
            c => o.push(c),
        }
    }
    o
}

/// Appends a pixel coordinate rounded to 0.1 px in its shortest form
/// ("12", "12.3", "-0.5"); non-finite input becomes 0 so it can never leak.
fn push_px(out: &mut String, x: f64) {
    push_tenths(out, tenths(x), false);
}

/// A pixel coordinate in integer tenths (non-finite becomes 0).
fn tenths(x: f64) -> i64 {
    let x = if x.is_finite() {
        x.clamp(-1e9, 1e9)
    } else {
        0.0
    };
    (x * 10.0).round() as i64
}

/// Appends a value given in tenths; `sep` asks for a separator from a
/// preceding number, which a leading minus sign already provides.
fn push_tenths(out: &mut String, t: i64, sep: bool) {
    if t < 0 {
        out.push('-');
    } else if sep {
        out.push(' ');
    }
    let a = t.unsigned_abs();
    put!(out, "{}", a / 10);
    if !a.is_multiple_of(10) {
        put!(out, ".{}", a % 10);
    }
}

fn px(x: f64) -> String {
    let mut s = String::new();
    push_px(&mut s, x);
    s
}

/// Drops trailing zeros of a decimal mantissa ("1.50e-6" -> "1.5e-6").
fn trim_zeros(s: &str) -> String {
    let (mant, exp) = match s.find('e') {
        Some(i) => (&s[..i], &s[i..]),
        None => (s, ""),
    };
    let mant = if mant.contains('.') {
        mant.trim_end_matches('0').trim_end_matches('.')
    } else {
        mant
    };
    let mant = if mant == "-0" { "0" } else { mant };
    format!("{mant}{exp}")
}

/// `floor(log10(x))`, nudged so exact powers of ten are not off by one.
fn exp10(x: f64) -> i32 {
    (x.abs().log10() + 1e-9).floor() as i32
}

/// Tick label for `v` on a linear axis with tick spacing `step`; switches to
/// scientific notation when the axis magnitude is outside [1e-3, 1e5).
fn fmt_tick(v: f64, step: f64, max_abs: f64) -> String {
    if v.abs() < step * 1e-6 {
        return "0".into();
    }
    if !(1e-3..1e5).contains(&max_abs) {
        let digits = (exp10(v) - exp10(step)).clamp(0, 15) as usize;
        trim_zeros(&format!("{v:.digits$e}"))
    } else {
        let dec = (-exp10(step)).max(0) as usize;
        trim_zeros(&format!("{v:.dec$}"))
    }
}

/// `v` to `sig` significant digits, short form (colour-bar end labels).
fn fmt_sig(v: f64, sig: usize) -> String {
    if v == 0.0 || !v.is_finite() {
        return "0".into();
    }
    let a = v.abs();
    if !(1e-3..1e5).contains(&a) {
        let d = sig.saturating_sub(1);
        trim_zeros(&format!("{v:.d$e}"))
    } else {
        let dec = (sig as i32 - 1 - exp10(a)).max(0) as usize;
        trim_zeros(&format!("{v:.dec$}"))
    }
}

/// Tick label as SVG markup plus its approximate length in characters.
#[derive(Clone, Debug)]
struct Label {
    markup: String,
    chars: f64,
}

impl Label {
    fn plain(s: String) -> Self {
        let chars = s.chars().count() as f64;
        Label {
            markup: esc(&s),
            chars,
        }
    }
}

fn text_w(chars: f64, size: f64) -> f64 {
    chars * CHAR_W * size
}

fn str_w(s: &str, size: f64) -> f64 {
    text_w(s.chars().count() as f64, size)
}

/// Width/height given by the caller, with a fallback for nonsense values.
fn dim(v: f64, default: f64) -> f64 {
    if v.is_finite() && v > 0.0 {
        v.clamp(40.0, 1e6)
    } else {
        default
    }
}

// ---------------------------------------------------------------------------
// Axes and ticks
// ---------------------------------------------------------------------------

/// Smallest 1-2-5 x 10^k step giving at most `target` intervals over `span`.
fn nice_step(span: f64, target: usize) -> f64 {
    let raw = span / target.max(1) as f64;
    let mag = 10f64.powi(raw.log10().floor() as i32);
    let r = raw / mag;
    let m = if r <= 1.0 + 1e-9 {
        1.0
    } else if r <= 2.0 + 1e-9 {
        2.0
    } else if r <= 5.0 + 1e-9 {
        5.0
    } else {
        10.0
    };
    m * mag
}

/// A mapped axis: data range, major ticks with labels, unlabelled minor ticks.
#[derive(Clone, Debug)]
struct Axis {
    lo: f64,
    hi: f64,
    log: bool,
    major: Vec<f64>,
    minor: Vec<f64>,
    labels: Vec<Label>,
}

impl Axis {
    /// Position of `v` along the axis, 0 at `lo` and 1 at `hi`.
    fn frac(&self, v: f64) -> f64 {
        if self.log {
            (v.log10() - self.lo.log10()) / (self.hi.log10() - self.lo.log10())
        } else {
            (v - self.lo) / (self.hi - self.lo)
        }
    }

    fn accepts(&self, v: f64) -> bool {
        valid(v, self.log)
    }

    fn max_label_chars(&self) -> f64 {
        self.labels.iter().map(|l| l.chars).fold(0.0, f64::max)
    }
}

fn valid(v: f64, log: bool) -> bool {
    v.is_finite() && v.abs() < BIG && (!log || v > 0.0)
}

fn minmax(it: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    it.fold(None, |acc, v| match acc {
        None => Some((v, v)),
        Some((a, b)) => Some((a.min(v), b.max(v))),
    })
}

/// Widens a degenerate range so a single value (or none) still gets an axis.
fn pad_range(lo: f64, hi: f64, log: bool) -> (f64, f64) {
    if log {
        if hi > lo * (1.0 + 1e-9) {
            (lo, hi)
        } else {
            (lo / 2.0, hi * 2.0)
        }
    } else if hi - lo > 1e-12 * lo.abs().max(hi.abs()) && hi > lo {
        (lo, hi)
    } else {
        let d = if lo == 0.0 { 1.0 } else { lo.abs() * 0.1 };
        (lo - d, hi + d)
    }
}

/// Builds an axis. `fixed` (if valid) is used verbatim; otherwise the data
/// range is padded and, with `extend`, widened to the enclosing ticks so
/// both axis ends carry a label. `min_step` keeps count axes from getting
/// fractional ticks.
fn build_axis(
    data: Option<(f64, f64)>,
    fixed: Option<(f64, f64)>,
    log: bool,
    extend: bool,
    min_step: f64,
) -> Axis {
    let fixed = fixed
        .filter(|&(a, b)| valid(a, log) && valid(b, log) && a != b)
        .map(|(a, b)| (a.min(b), a.max(b)));
    let (lo, hi, extend) = match fixed {
        Some((a, b)) => (a, b, false),
        None => {
            let (a, b) = data.unwrap_or(if log { (1.0, 10.0) } else { (0.0, 1.0) });
            let (a, b) = pad_range(a, b, log);
            (a, b, extend)
        }
    };
    if log {
        log_axis(lo, hi, extend)
    } else {
        linear_axis(lo, hi, extend, min_step)
    }
}

fn linear_axis(lo: f64, hi: f64, extend: bool, min_step: f64) -> Axis {
    let step = nice_step(hi - lo, 6).max(min_step);
    let (k0, k1) = if extend {
        ((lo / step + 1e-9).floor(), (hi / step - 1e-9).ceil())
    } else {
        ((lo / step - 1e-9).ceil(), (hi / step + 1e-9).floor())
    };
    let major: Vec<f64> = (k0 as i64..=k1 as i64)
        .map(|k| {
            let v = k as f64 * step;
            if v.abs() < step * 1e-9 {
                0.0
            } else {
                v
            }
        })
        .collect();
    let (lo, hi) = if extend {
        (k0 * step, k1 * step)
    } else {
        (lo, hi)
    };
    let max_abs = major.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let labels = major
        .iter()
        .map(|&v| Label::plain(fmt_tick(v, step, max_abs)))
        .collect();
    Axis {
        lo,
        hi,
        log: false,
        major,
        minor: Vec::new(),
        labels,
    }
}

/// Decade ticks; more than ~8 decades are thinned to every k-th decade.
fn log_axis(lo: f64, hi: f64, extend: bool) -> Axis {
    let (a, b) = (lo.log10(), hi.log10());
    let (mut e0, mut e1) = if extend {
        ((a + 1e-9).floor(), (b - 1e-9).ceil())
    } else {
        ((a - 1e-9).ceil(), (b + 1e-9).floor())
    };
    if extend && e1 <= e0 {
        e1 = e0 + 1.0;
    }
    let n = (e1 - e0).max(0.0);
    let k = (n / 8.0).ceil().max(1.0);
    if extend {
        e0 = (e0 / k).floor() * k;
        e1 = (e1 / k).ceil() * k;
    } else {
        e0 = (e0 / k).ceil() * k;
    }
    let (lo, hi) = if extend {
        (10f64.powi(e0 as i32), 10f64.powi(e1 as i32))
    } else {
        (lo, hi)
    };
    let mut exps = Vec::new();
    let mut e = e0;
    while e <= e1 + 1e-9 {
        exps.push(e as i32);
        e += k;
    }
    if exps.len() < 2 && !extend {
        // Less than a decade visible: decade ticks would leave the axis bare,
        // so fall back to linear 1-2-5 values placed on the log scale.
        let mut ax = linear_axis(lo, hi, false, 0.0);
        ax.log = true;
        ax.lo = lo;
        ax.hi = hi;
        let keep: Vec<bool> = ax.major.iter().map(|&v| v > 0.0).collect();
        let mut it = keep.iter();
        ax.major.retain(|_| *it.next().unwrap_or(&false));
        let mut it = keep.iter();
        ax.labels.retain(|_| *it.next().unwrap_or(&false));
        return ax;
    }
    let major: Vec<f64> = exps.iter().map(|&e| 10f64.powi(e)).collect();
    let mut minor = Vec::new();
    if k == 1.0 && n <= 6.0 {
        for e in (e0 as i32 - 1)..=(e1 as i32) {
            for m in 2..=9 {
                let v = m as f64 * 10f64.powi(e);
                if v >= lo * (1.0 - 1e-9) && v <= hi * (1.0 + 1e-9) {
                    minor.push(v);
                }
            }
        }
    }
    let plain = exps.iter().all(|e| (-3..=4).contains(e));
    let labels = exps
        .iter()
        .map(|&e| {
            if plain {
                let dec = (-e).max(0) as usize;
                Label::plain(format!("{:.*}", dec, 10f64.powi(e)))
            } else {
                let es = e.to_string();
                Label {
                    chars: 2.0 + 0.75 * es.len() as f64,
                    markup: format!("10<tspan dy=\"-0.45em\" font-size=\"75%\">{es}</tspan>"),
                }
            }
        })
        .collect();
    Axis {
        lo,
        hi,
        log: true,
        major,
        minor,
        labels,
    }
}

// ---------------------------------------------------------------------------
// Chart frame, axes drawing, legend
// ---------------------------------------------------------------------------

/// Plot area in pixels; `y0` is the top edge.
#[derive(Clone, Copy, Debug)]
struct Frame {
    x0: f64,
    y0: f64,
    x1: f64,
    y1: f64,
}

impl Frame {
    fn px(&self, ax: &Axis, v: f64) -> f64 {
        self.x0 + ax.frac(v) * (self.x1 - self.x0)
    }
    fn py(&self, ax: &Axis, v: f64) -> f64 {
        self.y1 - ax.frac(v) * (self.y1 - self.y0)
    }
}

/// Everything around the plot area that takes room.
struct Chrome<'a> {
    width: f64,
    height: f64,
    title: &'a str,
    x_label: &'a str,
    y_label: &'a str,
}

/// Lays out the plot area, reserving room for labels and `extra_right` px
/// (an outside legend).
fn layout(c: &Chrome, xa: &Axis, ya: &Axis, extra_right: f64) -> Frame {
    let left = 10.0
        + if c.y_label.is_empty() { 0.0 } else { 20.0 }
        + text_w(ya.max_label_chars(), FONT_TICK)
        + 9.0;
    let bottom = 8.0 + FONT_TICK + 8.0 + if c.x_label.is_empty() { 0.0 } else { 20.0 };
    let top = if c.title.is_empty() { 14.0 } else { 36.0 };
    // The last x label is centred on the right edge and sticks out by half.
    let last = xa
        .labels
        .last()
        .map_or(0.0, |l| text_w(l.chars, FONT_TICK) / 2.0);
    let right = (last + 6.0).max(18.0) + extra_right;
    let mut f = Frame {
        x0: left,
        y0: top,
        x1: c.width - right,
        y1: c.height - bottom,
    };
    // Keep a usable area even for silly sizes so the mapping stays finite.
    if f.x1 - f.x0 < 20.0 {
        f.x1 = f.x0 + 20.0;
    }
    if f.y1 - f.y0 < 20.0 {
        f.y1 = f.y0 + 20.0;
    }
    f
}

fn svg_open(out: &mut String, w: f64, h: f64) {
    let (w, h) = (px(w), px(h));
    out.push_str("<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n");
    put!(
        out,
        "<svg xmlns=\"http://www.w3.org/2000/svg\" version=\"1.1\" width=\"{w}\" height=\"{h}\" \
         viewBox=\"0 0 {w} {h}\" font-family=\"sans-serif\">\n\
         <rect width=\"{w}\" height=\"{h}\" fill=\"#fff\"/>\n"
    );
}

fn text(out: &mut String, x: f64, y: f64, size: f64, anchor: &str, markup: &str) {
    put!(
        out,
        "<text x=\"{}\" y=\"{}\" font-size=\"{}\" text-anchor=\"{anchor}\">{markup}</text>\n",
        px(x),
        px(y),
        px(size)
    );
}

fn draw_title(out: &mut String, width: f64, title: &str) {
    if !title.is_empty() {
        text(out, width / 2.0, 23.0, FONT_TITLE, "middle", &esc(title));
    }
}

/// Grid lines (behind the data).
fn draw_grid(out: &mut String, f: &Frame, xa: &Axis, ya: &Axis, grid_x: bool) {
    let mut d = String::new();
    if grid_x {
        for &v in &xa.major {
            let x = f.px(xa, v);
            if x > f.x0 + 0.5 && x < f.x1 - 0.5 {
                put!(d, "M{} {}V{}", px(x), px(f.y0), px(f.y1));
            }
        }
    }
    for &v in &ya.major {
        let y = f.py(ya, v);
        if y > f.y0 + 0.5 && y < f.y1 - 0.5 {
            put!(d, "M{} {}H{}", px(f.x0), px(y), px(f.x1));
        }
    }
    if !d.is_empty() {
        put!(
            out,
            "<path d=\"{d}\" fill=\"none\" stroke=\"#e6e6e6\" stroke-width=\"1\"/>\n"
        );
    }
}

/// Frame, ticks, tick labels and axis labels (on top of the data).
fn draw_axes(out: &mut String, f: &Frame, xa: &Axis, ya: &Axis, c: &Chrome) {
    let mut d = String::new();
    for (v, len) in xa
        .major
        .iter()
        .map(|&v| (v, 5.0))
        .chain(xa.minor.iter().map(|&v| (v, 3.0)))
    {
        let x = f.px(xa, v);
        put!(d, "M{} {}v{}", px(x), px(f.y1), px(len));
    }
    for (v, len) in ya
        .major
        .iter()
        .map(|&v| (v, 5.0))
        .chain(ya.minor.iter().map(|&v| (v, 3.0)))
    {
        let y = f.py(ya, v);
        put!(d, "M{} {}h-{}", px(f.x0), px(y), px(len));
    }
    put!(
        out,
        "<rect x=\"{}\" y=\"{}\" width=\"{}\" height=\"{}\" fill=\"none\" stroke=\"#222\" stroke-width=\"1\"/>\n",
        px(f.x0),
        px(f.y0),
        px(f.x1 - f.x0),
        px(f.y1 - f.y0)
    );
    if !d.is_empty() {
        put!(
            out,
            "<path d=\"{d}\" stroke=\"#222\" stroke-width=\"1\"/>\n"
        );
    }
    out.push_str("<g fill=\"#222\">\n");
    for (v, l) in xa.major.iter().zip(&xa.labels) {
        text(
            out,
            f.px(xa, *v),
            f.y1 + 7.0 + FONT_TICK,
            FONT_TICK,
            "middle",
            &l.markup,
        );
    }
    for (v, l) in ya.major.iter().zip(&ya.labels) {
        text(
            out,
            f.x0 - 8.0,
            f.py(ya, *v) + 4.0,
            FONT_TICK,
            "end",
            &l.markup,
        );
    }
    if !c.x_label.is_empty() {
        let y = f.y1 + 7.0 + FONT_TICK + 21.0;
        text(
            out,
            (f.x0 + f.x1) / 2.0,
            y,
            FONT_LABEL,
            "middle",
            &esc(c.x_label),
        );
    }
    if !c.y_label.is_empty() {
        let (x, y) = (16.0, (f.y0 + f.y1) / 2.0);
        put!(
            out,
            "<text x=\"{0}\" y=\"{1}\" font-size=\"{2}\" text-anchor=\"middle\" transform=\"rotate(-90 {0} {1})\">{3}</text>\n",
            px(x),
            px(y),
            px(FONT_LABEL),
            esc(c.y_label)
        );
    }
    out.push_str("</g>\n");
}

/// Where the legend box goes. `Auto` picks the first inside corner not
/// covering any data, else `Outside` (right of the plot area).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum LegendPos {
    #[default]
    Auto,
    TopRight,
    TopLeft,
    BottomRight,
    BottomLeft,
    Outside,
    Hidden,
}

/// How a legend entry is drawn.
enum Swatch {
    /// Line sample, optionally with the series' marker shape.
    Line(Option<usize>),
    /// Marker shape only.
    Marker(usize),
    /// Filled box (histogram groups).
    Block,
}

struct Entry {
    label: String,
    color: String,
    swatch: Swatch,
    /// Hollow marker and dashed line, as the series draws them.
    open: bool,
    dashed: bool,
}

const LEG_ROW: f64 = 17.0;
const LEG_SAMPLE: f64 = 24.0;

fn legend_size(entries: &[Entry]) -> (f64, f64) {
    let tw = entries
        .iter()
        .map(|e| str_w(&e.label, FONT_LEGEND))
        .fold(0.0, f64::max);
    (
        8.0 + LEG_SAMPLE + 6.0 + tw + 8.0,
        6.0 + LEG_ROW * entries.len() as f64 + 2.0,
    )
}

/// Top-left corner of the legend box for an inside/outside position.
fn legend_origin(f: &Frame, pos: LegendPos, (w, h): (f64, f64)) -> (f64, f64) {
    match pos {
        LegendPos::TopLeft => (f.x0 + 8.0, f.y0 + 8.0),
        LegendPos::BottomRight => (f.x1 - 8.0 - w, f.y1 - 8.0 - h),
        LegendPos::BottomLeft => (f.x0 + 8.0, f.y1 - 8.0 - h),
        LegendPos::Outside => (f.x1 + 12.0, f.y0),
        _ => (f.x1 - 8.0 - w, f.y0 + 8.0),
    }
}

/// First inside corner whose box avoids all obstacle rectangles
/// `(x0, y0, x1, y1)`; `Outside` when every corner is taken or too small.
fn choose_legend(f: &Frame, size: (f64, f64), obstacles: &[(f64, f64, f64, f64)]) -> LegendPos {
    if size.0 + 16.0 > f.x1 - f.x0 || size.1 + 16.0 > f.y1 - f.y0 {
        return LegendPos::Outside;
    }
    for pos in [
        LegendPos::TopRight,
        LegendPos::TopLeft,
        LegendPos::BottomRight,
        LegendPos::BottomLeft,
    ] {
        let (x, y) = legend_origin(f, pos, size);
        let (bx0, by0, bx1, by1) = (x - 3.0, y - 3.0, x + size.0 + 3.0, y + size.1 + 3.0);
        let hit = obstacles
            .iter()
            .any(|&(ox0, oy0, ox1, oy1)| ox1 >= bx0 && ox0 <= bx1 && oy1 >= by0 && oy0 <= by1);
        if !hit {
            return pos;
        }
    }
    LegendPos::Outside
}

/// Appends one marker of shape `shape` (circle, square, triangle, diamond)
/// as a subpath, so a whole series becomes a single `<path>`.
fn marker_path(d: &mut String, shape: usize, x: f64, y: f64, r: f64) {
    match shape % 4 {
        0 => put!(
            d,
            "M{} {}A{r2} {r2} 0 1 0 {} {}A{r2} {r2} 0 1 0 {} {}Z",
            px(x - r),
            px(y),
            px(x + r),
            px(y),
            px(x - r),
            px(y),
            r2 = px(r)
        ),
        1 => {
            let s = r * 0.88;
            put!(
                d,
                "M{} {}H{}V{}H{}Z",
                px(x - s),
                px(y - s),
                px(x + s),
                px(y + s),
                px(x - s)
            )
        }
        2 => put!(
            d,
            "M{} {}L{} {} {} {}Z",
            px(x),
            px(y - r * 1.2),
            px(x + r * 1.1),
            px(y + r * 0.8),
            px(x - r * 1.1),
            px(y + r * 0.8)
        ),
        _ => {
            let s = r * 1.25;
            put!(
                d,
                "M{} {}L{} {} {} {} {} {}Z",
                px(x),
                px(y - s),
                px(x + s),
                px(y),
                px(x),
                px(y + s),
                px(x - s),
                px(y)
            )
        }
    }
}

const MARKER_R: f64 = 3.2;
const DASH: &str = " stroke-dasharray=\"6 4\"";

/// The `<path>` of a series' markers: filled, or hollow (white inside, outlined in the colour).
fn marker_fill(out: &mut String, d: &str, col: &str, open: bool) {
    if open {
        put!(
            out,
            "<path d=\"{d}\" fill=\"#fff\" stroke=\"{col}\" stroke-width=\"1.4\"/>\n"
        );
    } else {
        put!(
            out,
            "<path d=\"{d}\" fill=\"{col}\" stroke=\"#fff\" stroke-width=\"0.5\"/>\n"
        );
    }
}

fn draw_legend(out: &mut String, x: f64, y: f64, size: (f64, f64), entries: &[Entry]) {
    put!(
        out,
        "<g font-size=\"{}\">\n<rect x=\"{}\" y=\"{}\" width=\"{}\" height=\"{}\" fill=\"#fff\" fill-opacity=\"0.9\" stroke=\"#999\" stroke-width=\"0.8\"/>\n",
        px(FONT_LEGEND),
        px(x),
        px(y),
        px(size.0),
        px(size.1)
    );
    for (i, e) in entries.iter().enumerate() {
        let cy = y + 4.0 + LEG_ROW * (i as f64 + 0.5);
        let (sx0, sx1) = (x + 8.0, x + 8.0 + LEG_SAMPLE);
        let col = esc(&e.color);
        let mut shape = None;
        match e.swatch {
            Swatch::Line(m) => {
                put!(
                    out,
                    "<path d=\"M{} {}H{}\" stroke=\"{col}\" stroke-width=\"1.8\"{}/>\n",
                    px(sx0),
                    px(cy),
                    px(sx1),
                    if e.dashed { DASH } else { "" }
                );
                shape = m;
            }
            Swatch::Marker(m) => shape = Some(m),
            Swatch::Block => put!(
                out,
                "<rect x=\"{}\" y=\"{}\" width=\"{}\" height=\"10\" fill=\"{col}\"/>\n",
                px(sx0 + 4.0),
                px(cy - 5.0),
                px(LEG_SAMPLE - 8.0)
            ),
        }
        if let Some(m) = shape {
            let mut d = String::new();
            marker_path(&mut d, m, (sx0 + sx1) / 2.0, cy, MARKER_R);
            marker_fill(out, &d, &col, e.open);
        }
        text(
            out,
            sx1 + 6.0,
            cy + 4.0,
            FONT_LEGEND,
            "start",
            &esc(&e.label),
        );
    }
    out.push_str("</g>\n");
}

/// Deterministic clip-path id derived from the rectangle itself: documents
/// nested by [`grid_svg`] share one id space, and equal ids then always mean
/// equal rectangles, so collisions are harmless.
fn clip_id(f: &Frame) -> String {
    format!(
        "clip{}_{}_{}_{}",
        (f.x0 * 10.0).round() as i64,
        (f.y0 * 10.0).round() as i64,
        (f.x1 * 10.0).round() as i64,
        (f.y1 * 10.0).round() as i64
    )
}

fn open_clip(out: &mut String, f: &Frame) {
    let id = clip_id(f);
    put!(
        out,
        "<defs><clipPath id=\"{id}\"><rect x=\"{}\" y=\"{}\" width=\"{}\" height=\"{}\"/></clipPath></defs>\n<g clip-path=\"url(#{id})\">\n",
        px(f.x0),
        px(f.y0),
        px(f.x1 - f.x0),
        px(f.y1 - f.y0)
    );
}

// ---------------------------------------------------------------------------
// Line plot
// ---------------------------------------------------------------------------

/// How a [`Series`] is drawn.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Style {
    /// Polyline through the points (broken at skipped points).
    #[default]
    Line,
    /// One marker per point; the shape cycles with the series index.
    Markers,
    /// Both.
    LineMarkers,
}

/// One data set of a [`LinePlot`]. Points are drawn in the given order.
/// `color: None` takes [`palette`] of the series index; an empty label keeps
/// the series out of the legend.
#[derive(Clone, Debug, Default)]
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64)>,
    pub style: Style,
    pub color: Option<String>,
    /// Marker shape (cycled like the series index); `None`: the series index, so that an
    /// overlay series can repeat another's shape.
    pub shape: Option<usize>,
    /// Hollow markers: white inside, outlined in the colour (e.g. a point that is not final).
    pub open: bool,
    /// Dashed line (e.g. a reference value).
    pub dashed: bool,
}

impl Series {
    /// Shorthand for a series with palette colour.
    pub fn new(label: impl Into<String>, points: Vec<(f64, f64)>, style: Style) -> Self {
        Series {
            label: label.into(),
            points,
            style,
            ..Series::default()
        }
    }
}

/// An x-y chart of several series.
///
/// Axis ranges are the data range widened to the enclosing 1-2-5 ticks
/// (decades on log axes) unless `x_range`/`y_range` fix them, in which case
/// the data are clipped to the frame. On log axes non-positive values are
/// skipped like non-finite ones.
#[derive(Clone, Debug)]
pub struct LinePlot {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
    pub log_x: bool,
    pub log_y: bool,
    /// Image size in px.
    pub width: f64,
    pub height: f64,
    /// Fixed axis range `(min, max)`; `None` fits the data.
    pub x_range: Option<(f64, f64)>,
    pub y_range: Option<(f64, f64)>,
    pub legend: LegendPos,
}

impl Default for LinePlot {
    fn default() -> Self {
        LinePlot {
            title: String::new(),
            x_label: String::new(),
            y_label: String::new(),
            series: Vec::new(),
            log_x: false,
            log_y: false,
            width: 640.0,
            height: 420.0,
            x_range: None,
            y_range: None,
            legend: LegendPos::Auto,
        }
    }
}

fn series_color(s: &Series, i: usize) -> String {
    s.color.clone().unwrap_or_else(|| palette(i).to_string())
}

/// Pixel positions of a series; `None` where a point is skipped, so lines
/// break there instead of bridging the gap.
fn map_points(f: &Frame, xa: &Axis, ya: &Axis, s: &Series) -> Vec<Option<(f64, f64)>> {
    s.points
        .iter()
        .map(|&(x, y)| (xa.accepts(x) && ya.accepts(y)).then(|| (f.px(xa, x), f.py(ya, y))))
        .collect()
}

/// Renders a [`LinePlot`] as a standalone SVG document.
pub fn line_plot_svg(p: &LinePlot) -> String {
    let (w, h) = (dim(p.width, 640.0), dim(p.height, 420.0));
    let ok = |&&(x, y): &&(f64, f64)| valid(x, p.log_x) && valid(y, p.log_y);
    let pts = || p.series.iter().flat_map(|s| s.points.iter()).filter(ok);
    let xa = build_axis(minmax(pts().map(|q| q.0)), p.x_range, p.log_x, true, 0.0);
    let ya = build_axis(minmax(pts().map(|q| q.1)), p.y_range, p.log_y, true, 0.0);
    let chrome = Chrome {
        width: w,
        height: h,
        title: &p.title,
        x_label: &p.x_label,
        y_label: &p.y_label,
    };
    let entries: Vec<Entry> = p
        .series
        .iter()
        .enumerate()
        .filter(|(_, s)| !s.label.is_empty())
        .map(|(i, s)| Entry {
            label: s.label.clone(),
            color: series_color(s, i),
            swatch: match s.style {
                Style::Line => Swatch::Line(None),
                Style::Markers => Swatch::Marker(s.shape.unwrap_or(i)),
                Style::LineMarkers => Swatch::Line(Some(s.shape.unwrap_or(i))),
            },
            open: s.open,
            dashed: s.dashed,
        })
        .collect();
    let size = legend_size(&entries);
    let mut pos = if entries.is_empty() {
        LegendPos::Hidden
    } else {
        p.legend
    };
    let mut frame = layout(&chrome, &xa, &ya, 0.0);
    if pos == LegendPos::Auto {
        // Obstacles: every point plus samples along each segment, so a
        // line crossing a corner counts even if no vertex lies there.
        let mut obs = Vec::new();
        for s in &p.series {
            let m = map_points(&frame, &xa, &ya, s);
            for (i, q) in m.iter().enumerate() {
                let Some((x, y)) = *q else { continue };
                obs.push((x - MARKER_R, y - MARKER_R, x + MARKER_R, y + MARKER_R));
                if s.style != Style::Markers {
                    if let Some(Some((x2, y2))) = m.get(i + 1) {
                        for k in 1..8 {
                            let t = k as f64 / 8.0;
                            let (sx, sy) = (x + (x2 - x) * t, y + (y2 - y) * t);
                            obs.push((sx, sy, sx, sy));
                        }
                    }
                }
            }
        }
        pos = choose_legend(&frame, size, &obs);
    }
    if pos == LegendPos::Outside {
        frame = layout(&chrome, &xa, &ya, size.0 + 14.0);
    }

    let mut out = String::new();
    svg_open(&mut out, w, h);
    draw_title(&mut out, w, &p.title);
    draw_grid(&mut out, &frame, &xa, &ya, true);
    let clip = p.x_range.is_some() || p.y_range.is_some();
    if clip {
        open_clip(&mut out, &frame);
    }
    for (i, s) in p.series.iter().enumerate() {
        let col = esc(&series_color(s, i));
        let m = map_points(&frame, &xa, &ya, s);
        if s.style != Style::Markers {
            let mut d = String::new();
            for seg in m.split(|q| q.is_none()).filter(|g| !g.is_empty()) {
                for (j, &(x, y)) in seg.iter().flatten().enumerate() {
                    d.push_str(match j {
                        0 => "M",
                        1 => "L",
                        _ => " ",
                    });
                    push_px(&mut d, x);
                    d.push(' ');
                    push_px(&mut d, y);
                }
                if seg.len() == 1 {
                    // Zero-length segment: round caps render it as a dot.
                    d.push_str("h0");
                }
            }
            if !d.is_empty() {
                put!(
                    out,
                    "<path d=\"{d}\" fill=\"none\" stroke=\"{col}\" stroke-width=\"1.6\" stroke-linejoin=\"round\" stroke-linecap=\"round\"{}/>\n",
                    if s.dashed { DASH } else { "" }
                );
            }
        }
        if s.style != Style::Line {
            let mut d = String::new();
            for &(x, y) in m.iter().flatten() {
                marker_path(&mut d, s.shape.unwrap_or(i), x, y, MARKER_R);
            }
            if !d.is_empty() {
                marker_fill(&mut out, &d, &col, s.open);
            }
        }
    }
    if clip {
        out.push_str("</g>\n");
    }
    draw_axes(&mut out, &frame, &xa, &ya, &chrome);
    if pos != LegendPos::Hidden {
        let (x, y) = legend_origin(&frame, pos, size);
        draw_legend(&mut out, x, y, size, &entries);
    }
    out.push_str("</svg>\n");
    out
}

// ---------------------------------------------------------------------------
// Histogram
// ---------------------------------------------------------------------------

/// Histograms of several groups over common bin edges (so they compare).
///
/// Edges span `range` or the joint data range; values outside `range` and
/// non-finite values are dropped. `bins == 0` picks Sturges' rule.
#[derive(Clone, Debug)]
pub struct Histogram {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    /// `(label, values)`; an empty label keeps the group out of the legend.
    pub groups: Vec<(String, Vec<f64>)>,
    pub bins: usize,
    pub width: f64,
    pub height: f64,
    /// Stack groups on top of each other instead of side by side.
    pub stacked: bool,
    /// Normalise each group to unit area (compares groups of different size).
    pub density: bool,
    /// Fixed bin range `(min, max)`; `None` fits the data.
    pub range: Option<(f64, f64)>,
    /// Per-group colours; missing entries take [`palette`].
    pub colors: Vec<String>,
    pub legend: LegendPos,
}

impl Default for Histogram {
    fn default() -> Self {
        Histogram {
            title: String::new(),
            x_label: String::new(),
            y_label: String::new(),
            groups: Vec::new(),
            bins: 20,
            width: 640.0,
            height: 420.0,
            stacked: false,
            density: false,
            range: None,
            colors: Vec::new(),
            legend: LegendPos::Auto,
        }
    }
}

/// Renders a [`Histogram`] as a standalone SVG document.
pub fn histogram_svg(hg: &Histogram) -> String {
    let (w, h) = (dim(hg.width, 640.0), dim(hg.height, 420.0));
    let good = |v: &&f64| valid(**v, false);
    let range = hg
        .range
        .filter(|&(a, b)| valid(a, false) && valid(b, false) && b > a)
        .or_else(|| {
            minmax(
                hg.groups
                    .iter()
                    .flat_map(|g| g.1.iter())
                    .filter(good)
                    .copied(),
            )
        })
        .unwrap_or((0.0, 1.0));
    let (lo, hi) = pad_range(range.0, range.1, false);
    let total: usize = hg
        .groups
        .iter()
        .map(|g| g.1.iter().filter(good).count())
        .sum();
    let bins = if hg.bins == 0 {
        ((total.max(1) as f64).log2().ceil() as usize + 1).max(1)
    } else {
        hg.bins.min(100_000)
    };
    let bw = (hi - lo) / bins as f64;
    let counts: Vec<Vec<f64>> = hg
        .groups
        .iter()
        .map(|(_, vals)| {
            let mut c = vec![0.0; bins];
            for &v in vals.iter().filter(good) {
                if v < lo || v > hi {
                    continue;
                }
                let b = (((v - lo) / bw).floor() as usize).min(bins - 1);
                c[b] += 1.0;
            }
            if hg.density {
                let n: f64 = c.iter().sum();
                if n > 0.0 {
                    c.iter_mut().for_each(|x| *x /= n * bw);
                }
            }
            c
        })
        .collect();
    let ymax = if hg.stacked {
        (0..bins)
            .map(|b| counts.iter().map(|c| c[b]).sum::<f64>())
            .fold(0.0, f64::max)
    } else {
        counts.iter().flatten().copied().fold(0.0, f64::max)
    };
    let ymax = if ymax > 0.0 { ymax } else { 1.0 };
    let xa = build_axis(Some((lo, hi)), None, false, false, 0.0);
    let min_step = if hg.density { 0.0 } else { 1.0 };
    let ya = build_axis(Some((0.0, ymax)), None, false, true, min_step);
    let chrome = Chrome {
        width: w,
        height: h,
        title: &hg.title,
        x_label: &hg.x_label,
        y_label: &hg.y_label,
    };
    let color = |g: usize| {
        hg.colors
            .get(g)
            .cloned()
            .unwrap_or_else(|| palette(g).to_string())
    };
    let entries: Vec<Entry> = hg
        .groups
        .iter()
        .enumerate()
        .filter(|(_, g)| !g.0.is_empty())
        .map(|(i, g)| Entry {
            label: g.0.clone(),
            color: color(i),
            swatch: Swatch::Block,
            open: false,
            dashed: false,
        })
        .collect();
    let size = legend_size(&entries);
    let mut pos = if entries.is_empty() {
        LegendPos::Hidden
    } else {
        hg.legend
    };

    // Bar rectangles per group, (x0, y0, x1, y1) in px.
    let bars = |f: &Frame| -> Vec<Vec<(f64, f64, f64, f64)>> {
        let ng = counts.len().max(1) as f64;
        let mut base = vec![0.0; bins];
        counts
            .iter()
            .enumerate()
            .map(|(g, c)| {
                let mut r = Vec::new();
                for b in 0..bins {
                    let xl = f.px(&xa, lo + bw * b as f64);
                    let xr = f.px(&xa, lo + bw * (b + 1) as f64);
                    if c[b] <= 0.0 {
                        continue;
                    }
                    if hg.stacked {
                        let y0 = f.py(&ya, base[b] + c[b]);
                        let y1 = f.py(&ya, base[b]);
                        base[b] += c[b];
                        r.push((xl, y0, xr, y1));
                    } else {
                        let inner = (xr - xl) * 0.9;
                        let sub = inner / ng;
                        let x0 = xl + (xr - xl) * 0.05 + sub * g as f64;
                        r.push((x0, f.py(&ya, c[b]), x0 + sub, f.y1));
                    }
                }
                r
            })
            .collect()
    };

    let mut frame = layout(&chrome, &xa, &ya, 0.0);
    if pos == LegendPos::Auto {
        let obs: Vec<_> = bars(&frame).into_iter().flatten().collect();
        pos = choose_legend(&frame, size, &obs);
    }
    if pos == LegendPos::Outside {
        frame = layout(&chrome, &xa, &ya, size.0 + 14.0);
    }

    let mut out = String::new();
    svg_open(&mut out, w, h);
    draw_title(&mut out, w, &hg.title);
    draw_grid(&mut out, &frame, &xa, &ya, false);
    let bin_px = (frame.x1 - frame.x0) / bins as f64;
    // Thin white outlines separate adjacent/stacked bars, but would swallow
    // bars only a few pixels wide.
    let stroke = if bin_px > 4.0 {
        " stroke=\"#fff\" stroke-width=\"0.5\""
    } else {
        ""
    };
    for (g, rects) in bars(&frame).iter().enumerate() {
        if rects.is_empty() {
            continue;
        }
        let mut d = String::new();
        for &(x0, y0, x1, y1) in rects {
            put!(
                d,
                "M{} {}H{}V{}H{}Z",
                px(x0),
                px(y0),
                px(x1),
                px(y1),
                px(x0)
            );
        }
        put!(
            out,
            "<path d=\"{d}\" fill=\"{}\"{stroke}/>\n",
            esc(&color(g))
        );
    }
    draw_axes(&mut out, &frame, &xa, &ya, &chrome);
    if pos != LegendPos::Hidden {
        let (x, y) = legend_origin(&frame, pos, size);
        draw_legend(&mut out, x, y, size, &entries);
    }
    out.push_str("</svg>\n");
    out
}

// ---------------------------------------------------------------------------
// Mesh view
// ---------------------------------------------------------------------------

/// A point drawn on top of a [`MeshView`] (e.g. a five-fold defect).
#[derive(Clone, Debug)]
pub struct Marker {
    /// World coordinates, same frame as the mesh vertices.
    pub position: [f64; 3],
    pub color: String,
    pub radius_px: f64,
    pub label: Option<String>,
}

impl Default for Marker {
    fn default() -> Self {
        Marker {
            position: [0.0; 3],
            color: "#d62728".into(),
            radius_px: 4.0,
            label: None,
        }
    }
}

/// Orthographic, flat-shaded view of a closed triangle mesh coloured by a
/// per-vertex scalar.
///
/// Camera convention: `view_dir` points from the mesh towards the viewer
/// (the camera sits at `+inf * view_dir` and looks along `-view_dir`);
/// `up` is projected to the screen's vertical (any `up` not parallel to
/// `view_dir` works). With the defaults, `view_dir = +z`, `up = +y`, the
/// screen shows x to the right and y upwards.
///
/// The mesh must be consistently wound (either orientation: the global sign
/// is found from the signed volume), which back-face culling relies on.
/// Triangles with out-of-range indices or non-finite vertices are skipped.
/// A triangle's colour is the mean of its vertices' `values` mapped through
/// [`colormap`] over `range` (default: min/max of the finite values),
/// darkened by Lambert shading from a light above-left of the camera;
/// triangles with no finite value are grey. `values` shorter than
/// `vertices` count as non-finite for the missing vertices.
#[derive(Clone, Debug)]
pub struct MeshView<'a> {
    pub vertices: &'a [[f64; 3]],
    pub triangles: &'a [[usize; 3]],
    /// One value per vertex.
    pub values: &'a [f64],
    /// Drawn on top where not hidden: a marker is hidden when a front-facing
    /// triangle covers its projected position and is nearer the camera by
    /// more than 2% of the mesh diameter (the tolerance lets markers sit
    /// slightly inside a faceted surface).
    pub markers: Vec<Marker>,
    /// Segments between two markers (indices into `markers`, e.g. neighbours in a defect
    /// chain), drawn under the markers when both ends are drawn.
    pub links: Vec<[usize; 2]>,
    pub view_dir: [f64; 3],
    pub up: [f64; 3],
    pub title: String,
    pub colorbar_label: String,
    /// Colour range `(min, max)`; `None` uses the data range.
    pub range: Option<(f64, f64)>,
    pub width: f64,
    pub height: f64,
}

impl Default for MeshView<'_> {
    fn default() -> Self {
        MeshView {
            vertices: &[],
            triangles: &[],
            values: &[],
            markers: Vec::new(),
            links: Vec::new(),
            view_dir: [0.0, 0.0, 1.0],
            up: [0.0, 1.0, 0.0],
            title: String::new(),
            colorbar_label: String::new(),
            range: None,
            width: 520.0,
            height: 480.0,
        }
    }
}

type V3 = [f64; 3];

/// Orthonormal camera frame: `u` screen right, `v` screen up, `w` towards
/// the viewer; `light` is the unit direction towards the light.
struct Camera {
    u: V3,
    v: V3,
    w: V3,
    light: V3,
}

impl Camera {
    fn new(view_dir: V3, up: V3) -> Self {
        let w = normalize(view_dir).unwrap_or([0.0, 0.0, 1.0]);
        let u = normalize(cross(up, w))
            .filter(|_| normalize(up).is_some_and(|up| dot(up, w).abs() < 0.999))
            .unwrap_or_else(|| {
                // `up` unusable: take the world axis least aligned with w.
                let a = if w[0].abs() < 0.6 {
                    [1.0, 0.0, 0.0]
                } else {
                    [0.0, 1.0, 0.0]
                };
                normalize(cross(cross(w, a), w))
                    .and_then(|upp| normalize(cross(upp, w)))
                    .unwrap_or([1.0, 0.0, 0.0])
            });
        let v = cross(w, u);
        let l = [
            -0.35 * u[0] + 0.45 * v[0] + w[0],
            -0.35 * u[1] + 0.45 * v[1] + w[1],
            -0.35 * u[2] + 0.45 * v[2] + w[2],
        ];
        Camera {
            u,
            v,
            w,
            light: normalize(l).unwrap_or(w),
        }
    }

    /// Camera coordinates `(right, up, depth)`; larger depth is nearer.
    fn project(&self, p: V3) -> V3 {
        [dot(p, self.u), dot(p, self.v), dot(p, self.w)]
    }
}

/// A front-facing triangle in camera coordinates.
struct Face {
    tri: usize,
    q: [V3; 3],
    depth: f64,
    /// Lambert factor `max(0, n.l)`.
    lambert: f64,
}

/// Back-face culling: keeps triangles whose outward normal faces the camera,
/// sorted far to near (painter's algorithm).
fn visible_faces(verts: &[V3], tris: &[[usize; 3]], cam: &Camera) -> Vec<Face> {
    let ok = |t: &[usize; 3]| {
        t.iter()
            .all(|&i| i < verts.len() && verts[i].iter().all(|c| c.is_finite()))
    };
    let finite: Vec<&V3> = verts
        .iter()
        .filter(|p| p.iter().all(|c| c.is_finite()))
        .collect();
    let nf = finite.len().max(1) as f64;
    let centre = finite.iter().fold([0.0; 3], |a, p| {
        [a[0] + p[0] / nf, a[1] + p[1] / nf, a[2] + p[2] / nf]
    });
    // Signed volume decides the winding convention, so either consistent
    // orientation works (relative to the centre for round-off).
    let vol: f64 = tris
        .iter()
        .filter(|t| ok(t))
        .map(|t| {
            let [a, b, c] = t.map(|i| sub(verts[i], centre));
            dot(a, cross(b, c))
        })
        .sum();
    let orient = if vol < 0.0 { -1.0 } else { 1.0 };
    let mut faces: Vec<Face> = tris
        .iter()
        .enumerate()
        .filter(|(_, t)| ok(t))
        .filter_map(|(k, t)| {
            let [a, b, c] = t.map(|i| verts[i]);
            let n = cross(sub(b, a), sub(c, a));
            let n = normalize([n[0] * orient, n[1] * orient, n[2] * orient])?;
            if dot(n, cam.w) <= 0.0 {
                return None;
            }
            let q = [cam.project(a), cam.project(b), cam.project(c)];
            Some(Face {
                tri: k,
                q,
                depth: (q[0][2] + q[1][2] + q[2][2]) / 3.0,
                lambert: dot(n, cam.light).max(0.0),
            })
        })
        .collect();
    faces.sort_by(|a, b| a.depth.total_cmp(&b.depth));
    faces
}

/// True if a front face covers camera-space point `p` and lies more than
/// `tol` nearer the camera.
fn occluded(faces: &[Face], p: V3, tol: f64) -> bool {
    let (x, y) = (p[0], p[1]);
    faces.iter().any(|f| {
        let [a, b, c] = f.q;
        if x < a[0].min(b[0]).min(c[0])
            || x > a[0].max(b[0]).max(c[0])
            || y < a[1].min(b[1]).min(c[1])
            || y > a[1].max(b[1]).max(c[1])
        {
            return false;
        }
        let d = (b[1] - c[1]) * (a[0] - c[0]) + (c[0] - b[0]) * (a[1] - c[1]);
        if d.abs() < 1e-300 {
            return false;
        }
        let la = ((b[1] - c[1]) * (x - c[0]) + (c[0] - b[0]) * (y - c[1])) / d;
        let lb = ((c[1] - a[1]) * (x - c[0]) + (a[0] - c[0]) * (y - c[1])) / d;
        let lc = 1.0 - la - lb;
        let e = -1e-9;
        la >= e && lb >= e && lc >= e && la * a[2] + lb * b[2] + lc * c[2] > p[2] + tol
    })
}

const CB_W: f64 = 14.0;
const FONT_CB: f64 = 10.5;

/// Renders a [`MeshView`] as a standalone SVG document.
pub fn mesh_view_svg(mv: &MeshView) -> String {
    let (w, h) = (dim(mv.width, 520.0), dim(mv.height, 480.0));
    let cam = Camera::new(mv.view_dir, mv.up);
    let faces = visible_faces(mv.vertices, mv.triangles, &cam);
    let value = |i: usize| mv.values.get(i).copied().filter(|v| valid(*v, false));

    let used = minmax(
        mv.triangles
            .iter()
            .flatten()
            .filter(|&&i| i < mv.vertices.len())
            .filter_map(|&i| value(i)),
    );
    let range = mv
        .range
        .filter(|&(a, b)| valid(a, false) && valid(b, false) && a != b)
        .map(|(a, b)| (a.min(b), a.max(b)))
        .or(used.map(|(a, b)| pad_range(a, b, false)));

    // Colour bar labels decide how much room the bar needs on the right.
    let cb_labels: Vec<(f64, String)> = match range {
        Some((lo, hi)) => {
            let mut l = vec![(lo, fmt_sig(lo, 3)), (hi, fmt_sig(hi, 3))];
            let ax = linear_axis(lo, hi, false, 0.0);
            for (v, lab) in ax.major.iter().zip(ax.labels) {
                // Skip interior ticks crowding the end labels (12% of the bar).
                if (v - lo) / (hi - lo) > 0.12 && (hi - v) / (hi - lo) > 0.12 {
                    l.push((*v, lab.markup));
                }
            }
            l
        }
        None => Vec::new(),
    };
    let lab_w = cb_labels
        .iter()
        .map(|(_, s)| str_w(s, FONT_CB))
        .fold(0.0, f64::max);
    let reserve = if range.is_some() {
        10.0 + CB_W
            + 5.0
            + lab_w
            + if mv.colorbar_label.is_empty() {
                0.0
            } else {
                20.0
            }
            + 8.0
    } else {
        0.0
    };
    let top = if mv.title.is_empty() { 8.0 } else { 34.0 };
    let (ax0, ay0, ax1, ay1) = (
        8.0,
        top,
        (w - reserve - 8.0).max(28.0),
        (h - 8.0).max(top + 20.0),
    );

    // Fit the projection of the whole mesh (not only the visible half) so
    // the silhouette does not shift with culling.
    let proj: Vec<V3> = mv
        .vertices
        .iter()
        .filter(|p| p.iter().all(|c| c.is_finite()))
        .map(|&p| cam.project(p))
        .collect();
    let bu = minmax(proj.iter().map(|q| q[0])).unwrap_or((-1.0, 1.0));
    let bv = minmax(proj.iter().map(|q| q[1])).unwrap_or((-1.0, 1.0));
    let bd = minmax(proj.iter().map(|q| q[2])).unwrap_or((-1.0, 1.0));
    let (du, dv) = (bu.1 - bu.0, bv.1 - bv.0);
    let ext = du.max(dv);
    let s = if ext > 0.0 {
        0.95 * ((ax1 - ax0) / du.max(ext * 1e-6)).min((ay1 - ay0) / dv.max(ext * 1e-6))
    } else {
        1.0
    };
    let (mu, mvv) = ((bu.0 + bu.1) / 2.0, (bv.0 + bv.1) / 2.0);
    let (cx, cy) = ((ax0 + ax1) / 2.0, (ay0 + ay1) / 2.0);
    let sx = |u: f64| cx + s * (u - mu);
    let sy = |v: f64| cy - s * (v - mvv);

    let mut out = String::with_capacity(64 * faces.len() + 4096);
    svg_open(&mut out, w, h);
    draw_title(&mut out, w, &mv.title);
    // Same-colour strokes close the hairline gaps anti-aliasing leaves
    // between adjacent filled triangles.
    out.push_str("<g stroke-width=\"0.5\" stroke-linejoin=\"round\">\n");
    for f in &faces {
        let t = mv.triangles[f.tri];
        let vals: Vec<f64> = t.iter().filter_map(|&i| value(i)).collect();
        let base = match (range, vals.is_empty()) {
            (Some((lo, hi)), false) => {
                let m = vals.iter().sum::<f64>() / vals.len() as f64;
                let c = colormap((m - lo) / (hi - lo));
                (c.0 as f64, c.1 as f64, c.2 as f64)
            }
            _ => (150.0, 150.0, 150.0),
        };
        // Mostly-ambient shading keeps colours readable against the bar.
        let k = 0.45 + 0.55 * f.lambert;
        let col = hex((
            (base.0 * k).round() as u8,
            (base.1 * k).round() as u8,
            (base.2 * k).round() as u8,
        ));
        // Relative moves between pre-rounded points: shortest text for the
        // bulk of a large figure, and no accumulated rounding drift.
        let t: Vec<(i64, i64)> =
            f.q.iter()
                .map(|q| (tenths(sx(q[0])), tenths(sy(q[1]))))
                .collect();
        out.push_str("<path d=\"M");
        push_tenths(&mut out, t[0].0, false);
        push_tenths(&mut out, t[0].1, true);
        out.push('l');
        push_tenths(&mut out, t[1].0 - t[0].0, false);
        push_tenths(&mut out, t[1].1 - t[0].1, true);
        push_tenths(&mut out, t[2].0 - t[1].0, true);
        push_tenths(&mut out, t[2].1 - t[1].1, true);
        put!(out, "z\" fill=\"{col}\" stroke=\"{col}\"/>\n");
    }
    out.push_str("</g>\n");

    // Markers, far to near, skipping hidden ones.
    let diam = (du * du + dv * dv + (bd.1 - bd.0).powi(2)).sqrt();
    let tol = 0.02 * diam;
    let shown: Vec<Option<V3>> = mv
        .markers
        .iter()
        .map(|m| {
            Some(m.position)
                .filter(|p| p.iter().all(|c| c.is_finite()))
                .map(|p| cam.project(p))
                .filter(|q| !occluded(&faces, *q, tol))
        })
        .collect();
    // Links: a white casing under a dark line, so they read on any colour.
    let segs: Vec<(V3, V3)> = mv
        .links
        .iter()
        .filter_map(|&[a, b]| Some((*shown.get(a)?.as_ref()?, *shown.get(b)?.as_ref()?)))
        .collect();
    for (width, colour) in [(4.0, "#fff"), (2.0, "#111")] {
        for (a, b) in &segs {
            put!(
                out,
                "<line x1=\"{}\" y1=\"{}\" x2=\"{}\" y2=\"{}\" stroke=\"{colour}\" stroke-width=\"{width}\" stroke-linecap=\"round\"/>\n",
                px(sx(a[0])),
                px(sy(a[1])),
                px(sx(b[0])),
                px(sy(b[1]))
            );
        }
    }
    let mut marks: Vec<(V3, &Marker)> = shown
        .iter()
        .zip(&mv.markers)
        .filter_map(|(q, m)| Some(((*q)?, m)))
        .collect();
    marks.sort_by(|a, b| a.0[2].total_cmp(&b.0[2]));
    for (q, m) in &marks {
        let r = if m.radius_px.is_finite() && m.radius_px > 0.0 {
            m.radius_px.min(100.0)
        } else {
            4.0
        };
        let (x, y) = (sx(q[0]), sy(q[1]));
        put!(
            out,
            "<circle cx=\"{}\" cy=\"{}\" r=\"{}\" fill=\"{}\" stroke=\"#111\" stroke-width=\"0.8\"/>\n",
            px(x),
            px(y),
            px(r),
            esc(&m.color)
        );
        if let Some(l) = m.label.as_deref().filter(|l| !l.is_empty()) {
            let (tx, ty, l) = (px(x + r + 2.0), px(y - r - 1.0), esc(l));
            // A white outline copy underneath keeps labels readable on any
            // colour without relying on `paint-order` support.
            put!(
                out,
                "<g font-size=\"10\"><text x=\"{tx}\" y=\"{ty}\" fill=\"#fff\" stroke=\"#fff\" stroke-width=\"2.5\" stroke-linejoin=\"round\">{l}</text><text x=\"{tx}\" y=\"{ty}\" fill=\"#111\">{l}</text></g>\n"
            );
        }
    }

    if let Some((lo, hi)) = range {
        let bx = w - reserve + 10.0;
        let (by0, by1) = (ay0 + 0.12 * (ay1 - ay0), ay1 - 0.12 * (ay1 - ay0));
        let n = 64;
        let step = (by1 - by0) / n as f64;
        for i in 0..n {
            let c = hex(colormap((i as f64 + 0.5) / n as f64));
            // Slight overlap hides seams between the strips.
            put!(
                out,
                "<rect x=\"{}\" y=\"{}\" width=\"{}\" height=\"{}\" fill=\"{c}\"/>\n",
                px(bx),
                px(by1 - (i + 1) as f64 * step),
                px(CB_W),
                px(step + 0.4)
            );
        }
        put!(
            out,
            "<rect x=\"{}\" y=\"{}\" width=\"{}\" height=\"{}\" fill=\"none\" stroke=\"#333\" stroke-width=\"0.6\"/>\n",
            px(bx),
            px(by0),
            px(CB_W),
            px(by1 - by0)
        );
        let mut d = String::new();
        put!(out, "<g fill=\"#222\">\n");
        for (v, lab) in &cb_labels {
            let y = by1 - (v - lo) / (hi - lo) * (by1 - by0);
            put!(d, "M{} {}h3", px(bx + CB_W), px(y));
            text(&mut out, bx + CB_W + 5.0, y + 3.5, FONT_CB, "start", lab);
        }
        if !mv.colorbar_label.is_empty() {
            let (x, y) = (bx + CB_W + 5.0 + lab_w + 14.0, (by0 + by1) / 2.0);
            put!(
                out,
                "<text x=\"{0}\" y=\"{1}\" font-size=\"{2}\" text-anchor=\"middle\" transform=\"rotate(-90 {0} {1})\">{3}</text>\n",
                px(x),
                px(y),
                px(FONT_LABEL),
                esc(&mv.colorbar_label)
            );
        }
        out.push_str("</g>\n");
        put!(
            out,
            "<path d=\"{d}\" stroke=\"#333\" stroke-width=\"0.6\"/>\n"
        );
    }
    out.push_str("</svg>\n");
    out
}

// ---------------------------------------------------------------------------
// Grid composition
// ---------------------------------------------------------------------------

/// Skips an XML prolog, comments and a doctype before the root element.
fn skip_prolog(mut s: &str) -> &str {
    loop {
        s = s.trim_start_matches('\u{feff}').trim_start();
        let (open, close) = if s.starts_with("<?") {
            ("<?", "?>")
        } else if s.starts_with("<!--") {
            ("<!--", "-->")
        } else if s.starts_with("<!") {
            ("<!", ">")
        } else {
            return s;
        };
        match s[open.len()..].find(close) {
            Some(i) => s = &s[open.len() + i + close.len()..],
            None => return "",
        }
    }
}

/// Index of the `>` closing the tag starting at 0, ignoring quoted `>`.
fn tag_end(s: &str) -> Option<usize> {
    let mut quote = None;
    for (i, c) in s.char_indices() {
        match (quote, c) {
            (None, '"' | '\'') => quote = Some(c),
            (Some(q), c) if c == q => quote = None,
            (None, '>') => return Some(i),
            _ => {}
        }
    }
    None
}

/// Attributes of a start tag body (`name="value"` pairs, values raw).
fn parse_attrs(s: &str) -> Vec<(String, String)> {
    let mut out = Vec::new();
    let mut rest = s;
    loop {
        rest = rest.trim_start();
        let Some(eq) = rest.find('=') else { break };
        let name = rest[..eq].trim().to_string();
        let after = rest[eq + 1..].trim_start();
        let Some(q) = after.chars().next().filter(|c| *c == '"' || *c == '\'') else {
            break;
        };
        let Some(end) = after[1..].find(q) else { break };
        out.push((name, after[1..1 + end].to_string()));
        rest = &after[end + 2..];
    }
    out
}

/// Re-roots one SVG document as a nested `<svg>` at `(x, y)` scaled into a
/// `w x h` cell (aspect ratio kept by the default `xMidYMid meet`).
fn nest(doc: &str, x: f64, y: f64, w: f64, h: f64) -> String {
    let body = skip_prolog(doc);
    let placeholder = || {
        format!(
            "<g><rect x=\"{0}\" y=\"{1}\" width=\"{2}\" height=\"{3}\" fill=\"#fee\" stroke=\"#c00\"/>\
             <text x=\"{4}\" y=\"{5}\" font-size=\"12\" text-anchor=\"middle\">invalid panel</text></g>\n",
            px(x),
            px(y),
            px(w),
            px(h),
            px(x + w / 2.0),
            px(y + h / 2.0)
        )
    };
    let is_svg = body.starts_with("<svg")
        && body[4..]
            .chars()
            .next()
            .is_some_and(|c| c.is_whitespace() || c == '>' || c == '/');
    if !is_svg {
        return placeholder();
    }
    let Some(end) = tag_end(body) else {
        return placeholder();
    };
    let self_closing = body[..end].ends_with('/');
    let attr_src = &body[4..if self_closing { end - 1 } else { end }];
    let attrs = parse_attrs(attr_src);
    let get = |n: &str| attrs.iter().find(|(k, _)| k == n).map(|(_, v)| v.as_str());
    let mut o = format!(
        "<svg x=\"{}\" y=\"{}\" width=\"{}\" height=\"{}\"",
        px(x),
        px(y),
        px(w),
        px(h)
    );
    if get("viewBox").is_none() {
        let num =
            |n: &str| get(n).and_then(|v| v.trim_end_matches("px").trim().parse::<f64>().ok());
        if let (Some(iw), Some(ih)) = (num("width"), num("height")) {
            if iw.is_finite() && ih.is_finite() && iw > 0.0 && ih > 0.0 {
                put!(o, " viewBox=\"0 0 {} {}\"", px(iw), px(ih));
            }
        }
    }
    for (k, v) in &attrs {
        if !matches!(k.as_str(), "x" | "y" | "width" | "height") {
            put!(o, " {k}=\"{}\"", v.replace('"', "&quot;"));
        }
    }
    if self_closing {
        o.push_str("/>\n");
    } else {
        o.push('>');
        let rest = &body[end + 1..];
        let stop = rest.rfind("</svg>").map_or(rest.len(), |i| i + 6);
        o.push_str(&rest[..stop]);
        o.push('\n');
    }
    o
}

/// Composes standalone SVG documents (e.g. from the functions above) into a
/// `cols`-wide grid of `panel_w x panel_h` cells, row-major, with an optional
/// title. Each panel keeps its own coordinate system via a nested `<svg>`
/// and is scaled to fit its cell. `cols == 0` puts all panels in one row.
pub fn grid_svg(panels: &[String], cols: usize, panel_w: f64, panel_h: f64, title: &str) -> String {
    let cols = if cols == 0 { panels.len().max(1) } else { cols };
    let rows = panels.len().div_ceil(cols);
    let (pw, ph) = (dim(panel_w, 400.0), dim(panel_h, 300.0));
    let top = if title.is_empty() { 0.0 } else { 34.0 };
    let w = pw * cols.min(panels.len().max(1)) as f64;
    let h = (top + ph * rows as f64).max(40.0);
    let mut out = String::new();
    svg_open(&mut out, w, h);
    draw_title(&mut out, w, title);
    for (i, p) in panels.iter().enumerate() {
        let (r, c) = ((i / cols) as f64, (i % cols) as f64);
        out.push_str(&nest(p, c * pw, top + r * ph, pw, ph));
    }
    out.push_str("</svg>\n");
    out
}

// ---------------------------------------------------------------------------
// Tests
// ---------------------------------------------------------------------------

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    /// Minimal XML well-formedness check: balanced tags, one root, quoted
    /// unique attributes, valid entity references, no stray `<`/`&`.
    fn check_xml(s: &str) -> Result<(), String> {
        fn entity_ok(s: &str) -> Option<usize> {
            let end = s.find(';')?;
            let e = &s[1..end];
            let ok = matches!(e, "amp" | "lt" | "gt" | "quot" | "apos")
                || e.strip_prefix("#x")
                    .is_some_and(|h| !h.is_empty() && h.chars().all(|c| c.is_ascii_hexdigit()))
                || e.strip_prefix('#')
                    .is_some_and(|d| !d.is_empty() && d.chars().all(|c| c.is_ascii_digit()));
            ok.then_some(end + 1)
        }
        fn name_len(s: &str) -> usize {
            s.char_indices()
                .find(|&(i, c)| {
                    !(c.is_ascii_alphabetic()
                        || c == '_'
                        || c == ':'
                        || (i > 0 && (c.is_ascii_digit() || c == '-' || c == '.')))
                })
                .map_or(s.len(), |(i, _)| i)
        }
        let mut stack: Vec<String> = Vec::new();
        let mut roots = 0;
        let mut i = 0;
        while i < s.len() {
            let r = &s[i..];
            if r.starts_with("<?") {
                if i != 0 || !stack.is_empty() {
                    return Err("prolog not at start".into());
                }
                i += r.find("?>").ok_or("unterminated PI")? + 2;
            } else if r.starts_with("<!--") {
                i += r.find("-->").ok_or("unterminated comment")? + 3;
            } else if let Some(tail) = r.strip_prefix("</") {
                let n = name_len(tail);
                let name = &tail[..n];
                if !tail[n..].trim_start().starts_with('>') {
                    return Err(format!("bad end tag {name}"));
                }
                match stack.pop() {
                    Some(open) if open == name => {}
                    other => return Err(format!("</{name}> closes {other:?}")),
                }
                i += r.find('>').unwrap() + 1;
            } else if let Some(tail) = r.strip_prefix('<') {
                let n = name_len(tail);
                if n == 0 {
                    return Err(format!("bad tag at {i}"));
                }
                let name = tail[..n].to_string();
                if stack.is_empty() {
                    roots += 1;
                }
                let mut j = 1 + n;
                let mut seen = Vec::new();
                loop {
                    let t = &r[j..];
                    let ws = t.len() - t.trim_start().len();
                    j += ws;
                    let t = &r[j..];
                    if t.starts_with("/>") {
                        j += 2;
                        break;
                    }
                    if t.starts_with('>') {
                        j += 1;
                        stack.push(name.clone());
                        break;
                    }
                    if ws == 0 {
                        return Err(format!("missing space in <{name}>"));
                    }
                    let an = name_len(t);
                    if an == 0 || !t[an..].starts_with('=') {
                        return Err(format!(
                            "bad attribute in <{name}>: {}",
                            &t[..t.len().min(20)]
                        ));
                    }
                    let aname = &t[..an];
                    if seen.contains(&aname) {
                        return Err(format!("duplicate {aname} in <{name}>"));
                    }
                    seen.push(aname);
                    let q = t[an + 1..].chars().next().ok_or("eof")?;
                    if q != '"' && q != '\'' {
                        return Err("unquoted attribute".into());
                    }
                    let vstart = an + 2;
                    let vlen = t[vstart..].find(q).ok_or("unterminated value")?;
                    let val = &t[vstart..vstart + vlen];
                    if val.contains('<') {
                        return Err("< in attribute".into());
                    }
                    for (k, _) in val.match_indices('&') {
                        entity_ok(&val[k..]).ok_or("bad entity in attribute")?;
                    }
                    j += vstart + vlen + 1;
                }
                i += j;
            } else if r.starts_with('&') {
                i += entity_ok(r).ok_or_else(|| format!("bad entity at {i}"))?;
            } else {
                let c = r.chars().next().unwrap();
                if stack.is_empty() && !c.is_whitespace() {
                    return Err(format!("text outside root at {i}"));
                }
                i += c.len_utf8();
            }
        }
        if !stack.is_empty() {
            return Err(format!("unclosed {stack:?}"));
        }
        if roots != 1 {
            return Err(format!("{roots} root elements"));
        }
        Ok(())
    }

    fn assert_svg(s: &str) {
        if let Err(e) = check_xml(s) {
            panic!("malformed SVG: {e}");
        }
        let root = skip_prolog(s);
        assert!(root.starts_with("<svg xmlns=\"http://www.w3.org/2000/svg\""));
        for bad in ["NaN", "inf", "Inf"] {
            assert!(!s.contains(bad), "SVG contains {bad}");
        }
    }

    fn icosphere(subdiv: usize) -> (Vec<V3>, Vec<[usize; 3]>) {
        let (mut v, mut f) = crate::mesh::icosahedron();
        for _ in 0..subdiv {
            let mut cache: HashMap<(usize, usize), usize> = HashMap::new();
            let mut mid = |a: usize, b: usize, v: &mut Vec<V3>| {
                *cache.entry((a.min(b), a.max(b))).or_insert_with(|| {
                    let m = [
                        (v[a][0] + v[b][0]) / 2.0,
                        (v[a][1] + v[b][1]) / 2.0,
                        (v[a][2] + v[b][2]) / 2.0,
                    ];
                    v.push(normalize(m).unwrap());
                    v.len() - 1
                })
            };
            let mut nf = Vec::with_capacity(f.len() * 4);
            for &[a, b, c] in &f {
                let (ab, bc, ca) = (mid(a, b, &mut v), mid(b, c, &mut v), mid(c, a, &mut v));
                nf.extend([[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
            }
            f = nf;
        }
        (v, f)
    }

    fn is_nice(step: f64) -> bool {
        let m = step / 10f64.powi(step.log10().floor() as i32);
        [1.0, 2.0, 5.0, 10.0].iter().any(|&n| (m - n).abs() < 1e-6)
    }

    #[test]
    fn linear_ticks_are_nice_and_cover() {
        let cases = [
            (0.0, 1.0),
            (-3.7, 12.2),
            (-1e-3, -5e-4),
            (1e-9, 3e-9),
            (1e9, 5e12),
            (0.001, 0.0011),
            (-250.0, -249.0),
            (1e6, 1e6 + 1e-3),
            (5.0, 5.0),
            (0.0, 0.0),
            (-1e200, 1e200),
        ];
        for &(lo, hi) in &cases {
            let ax = build_axis(Some((lo, hi)), None, false, true, 0.0);
            let t = &ax.major;
            assert!(
                t.len() >= 3 && t.len() <= 12,
                "{lo}..{hi}: {} ticks",
                t.len()
            );
            assert!(
                t[0] <= lo && *t.last().unwrap() >= hi,
                "{lo}..{hi} not covered by {t:?}"
            );
            assert_eq!(ax.lo, t[0]);
            // Averaged, since a difference of two large ticks loses digits.
            let step = (t[t.len() - 1] - t[0]) / (t.len() - 1) as f64;
            assert!(is_nice(step), "{lo}..{hi}: step {step}");
            for w in t.windows(2) {
                assert!(((w[1] - w[0]) / step - 1.0).abs() < 1e-6);
            }
            let step = nice_step(step * 0.9999999, 1);
            for v in t {
                let r = v - (v / step).round() * step;
                assert!(
                    r.abs() < 1e-9 * v.abs().max(step),
                    "{v} not a multiple of {step}"
                );
            }
            // Labels are distinct and finite.
            let labels: Vec<&str> = ax.labels.iter().map(|l| l.markup.as_str()).collect();
            for w in labels.windows(2) {
                assert_ne!(w[0], w[1], "{lo}..{hi}: duplicate labels {labels:?}");
            }
        }
        let ax = build_axis(Some((0.0, 1.0)), None, false, true, 0.0);
        let l: Vec<_> = ax.labels.iter().map(|l| l.markup.clone()).collect();
        assert_eq!(
            l,
            ["0", "0.2", "0.4", "0.6", "0.8", "1"]
                .map(String::from)
                .to_vec()
        );
        let ax = build_axis(Some((0.0, 3e6)), None, false, true, 0.0);
        assert_eq!(ax.labels[1].markup, "5e5");
        // Count axes never get fractional ticks.
        let ax = build_axis(Some((0.0, 3.0)), None, false, true, 1.0);
        assert!(ax.major.iter().all(|v| v.fract() == 0.0));
    }

    #[test]
    fn log_ticks_are_decades_and_cover() {
        for &(lo, hi) in &[
            (1.0, 1000.0),
            (3e-7, 2e-2),
            (2.0, 8.0),
            (1e-30, 1e30),
            (5.0, 5.0),
            (0.5, 1.0),
        ] {
            let ax = build_axis(Some((lo, hi)), None, true, true, 0.0);
            let t = &ax.major;
            assert!(t.len() >= 2 && t.len() <= 12, "{lo}..{hi}: {t:?}");
            assert!(t[0] <= lo && *t.last().unwrap() >= hi, "{lo}..{hi}: {t:?}");
            for v in t {
                let e = v.log10();
                assert!((e - e.round()).abs() < 1e-9, "{v} not a decade");
            }
        }
        let ax = build_axis(Some((1.0, 1000.0)), None, true, true, 0.0);
        assert_eq!(ax.major.len(), 4);
        assert!(!ax.minor.is_empty());
        assert_eq!(ax.labels[3].markup, "1000");
        let ax = build_axis(Some((1e-30, 1e30)), None, true, true, 0.0);
        assert!(ax.labels[0].markup.starts_with("10<tspan"));
        // A fixed range inside one decade still gets labels.
        let ax = build_axis(None, Some((2.0, 8.0)), true, true, 0.0);
        assert!(ax.major.len() >= 2 && ax.major.iter().all(|&v| (2.0..=8.0).contains(&v)));
    }

    #[test]
    fn number_formatting() {
        assert_eq!(px(12.04), "12");
        assert_eq!(px(-0.04), "0");
        assert_eq!(px(-3.25), "-3.3");
        assert_eq!(px(f64::NAN), "0");
        assert_eq!(fmt_sig(0.123456, 3), "0.123");
        assert_eq!(fmt_sig(-1.0, 3), "-1");
        assert_eq!(fmt_sig(1.5e-6, 3), "1.5e-6");
        assert_eq!(fmt_tick(-0.0, 0.1, 1.0), "0");
    }

    #[test]
    fn escaping() {
        assert_eq!(esc("a<b>&\"c'\u{1}"), "a&lt;b&gt;&amp;&quot;c&apos;");
        let p = LinePlot {
            title: "<&>\"'".into(),
            x_label: "x & y".into(),
            series: vec![Series::new(
                "a < b",
                vec![(0.0, 1.0), (1.0, 2.0)],
                Style::Line,
            )],
            ..Default::default()
        };
        let s = line_plot_svg(&p);
        assert_svg(&s);
        assert!(s.contains("&lt;&amp;&gt;&quot;&apos;"));
        assert!(s.contains("a &lt; b"));
    }

    #[test]
    fn line_plot_robust() {
        let mut pts: Vec<(f64, f64)> = (0..50)
            .map(|i| (i as f64 * 0.1, (i as f64 * 0.1).sin()))
            .collect();
        pts[10] = (f64::NAN, 1.0);
        pts[20] = (1.0, f64::INFINITY);
        let series = vec![
            Series::new("sin", pts.clone(), Style::Line),
            Series::new(
                "markers",
                pts.iter().map(|&(x, y)| (x, y * 0.5)).collect(),
                Style::Markers,
            ),
            Series::new("both", vec![(1.0, -0.3), (2.0, 0.1)], Style::LineMarkers),
            Series::new("empty", vec![], Style::Line),
            Series::new("lone", vec![(2.5, 0.0)], Style::Line),
            Series {
                label: "custom colour".into(),
                color: Some("rgb(10,20,30)".into()),
                points: vec![(0.0, 0.0), (4.0, -1.0)],
                style: Style::Line,
                ..Series::default()
            },
        ];
        let p = LinePlot {
            title: "t".into(),
            x_label: "x".into(),
            y_label: "y".into(),
            series,
            ..Default::default()
        };
        let s = line_plot_svg(&p);
        assert_svg(&s);
        for ser in &p.series {
            assert!(
                s.contains(&format!(">{}</text>", esc(&ser.label))),
                "legend misses {}",
                ser.label
            );
        }
        // Degenerate inputs.
        for series in [
            vec![],
            vec![Series::new("one", vec![(3.0, 3.0)], Style::Markers)],
            vec![Series::new(
                "nan",
                vec![(f64::NAN, f64::NAN)],
                Style::LineMarkers,
            )],
        ] {
            for (lx, ly) in [(false, false), (true, true)] {
                let p = LinePlot {
                    series: series.clone(),
                    log_x: lx,
                    log_y: ly,
                    ..Default::default()
                };
                assert_svg(&line_plot_svg(&p));
            }
        }
        // Log axes drop non-positive values; fixed ranges clip.
        let p = LinePlot {
            series: vec![Series::new(
                "p",
                vec![(-1.0, 1.0), (0.0, 2.0), (1e-3, 1e4), (10.0, 5e-2)],
                Style::LineMarkers,
            )],
            log_x: true,
            log_y: true,
            y_range: Some((1e-1, 1e3)),
            width: f64::NAN,
            ..Default::default()
        };
        let s = line_plot_svg(&p);
        assert_svg(&s);
        assert!(s.contains("clip-path"));
    }

    #[test]
    fn histogram_robust() {
        let a: Vec<f64> = (0..500)
            .map(|i| ((i * 37 % 101) as f64 / 101.0 - 0.5) * 3.0)
            .collect();
        let b: Vec<f64> = (0..300)
            .map(|i| ((i * 13 % 97) as f64 / 97.0) * 2.0 + 0.5)
            .chain([f64::NAN])
            .collect();
        for stacked in [false, true] {
            for density in [false, true] {
                let hg = Histogram {
                    title: "hist".into(),
                    x_label: "value".into(),
                    y_label: "count".into(),
                    groups: vec![("A & a".into(), a.clone()), ("B".into(), b.clone())],
                    stacked,
                    density,
                    ..Default::default()
                };
                let s = histogram_svg(&hg);
                assert_svg(&s);
                assert!(s.contains(">A &amp; a</text>") && s.contains(">B</text>"));
            }
        }
        for groups in [
            vec![],
            vec![("e".to_string(), vec![])],
            vec![("c".to_string(), vec![2.0; 10])],
            vec![("n".to_string(), vec![f64::NAN])],
        ] {
            let hg = Histogram {
                groups,
                bins: 0,
                ..Default::default()
            };
            assert_svg(&histogram_svg(&hg));
        }
    }

    #[test]
    fn culling_keeps_half_a_sphere() {
        let (v, f) = icosphere(3);
        let flipped: Vec<[usize; 3]> = f.iter().map(|&[a, b, c]| [a, c, b]).collect();
        for dir in [[0.0, 0.0, 1.0], [1.0, 2.0, 3.0], [-0.3, 0.1, -1.0]] {
            let cam = Camera::new(dir, [0.0, 1.0, 0.0]);
            for tris in [&f, &flipped] {
                let faces = visible_faces(&v, tris, &cam);
                let frac = faces.len() as f64 / tris.len() as f64;
                assert!(
                    (0.45..0.55).contains(&frac),
                    "{dir:?}: visible fraction {frac}"
                );
                // Visible faces are on the camera side and sorted far to near.
                assert!(faces.iter().all(|fc| fc.depth > -0.1));
                assert!(faces.windows(2).all(|w| w[0].depth <= w[1].depth));
            }
        }
    }

    #[test]
    fn camera_convention() {
        let cam = Camera::new([0.0, 0.0, 1.0], [0.0, 1.0, 0.0]);
        assert_eq!(cam.project([1.0, 2.0, 3.0]), [1.0, 2.0, 3.0]);
        // `up` parallel to the view direction still gives an orthonormal frame.
        let cam = Camera::new([0.0, 1.0, 0.0], [0.0, 2.0, 0.0]);
        assert!(dot(cam.u, cam.v).abs() < 1e-12 && dot(cam.u, cam.w).abs() < 1e-12);
        assert!((dot(cam.u, cam.u) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn mesh_markers_hidden_behind_sphere() {
        let (v, f) = icosphere(2);
        let cam = Camera::new([0.3, 0.2, 1.0], [0.0, 1.0, 0.0]);
        let faces = visible_faces(&v, &f, &cam);
        for p in &v[..12] {
            let q = cam.project(*p);
            assert_eq!(
                occluded(&faces, q, 0.04),
                q[2] < -0.05,
                "{p:?} depth {}",
                q[2]
            );
        }
    }

    #[test]
    fn mesh_view_valid() {
        let (v, f) = icosphere(3);
        let vals: Vec<f64> = v.iter().map(|p| p[2]).collect();
        let markers = v[..12]
            .iter()
            .enumerate()
            .map(|(i, &p)| Marker {
                position: p,
                label: Some(format!("v{i}")),
                ..Default::default()
            })
            .collect();
        let mv = MeshView {
            vertices: &v,
            triangles: &f,
            values: &vals,
            markers,
            view_dir: [0.4, 0.3, 1.0],
            title: "sphere <z>".into(),
            colorbar_label: "z".into(),
            ..Default::default()
        };
        let s = mesh_view_svg(&mv);
        assert_svg(&s);
        let circles = s.matches("<circle").count();
        assert!((4..=9).contains(&circles), "{circles} markers drawn");
        // Degenerate meshes.
        let bad_tris = [[0, 1, 99], [0, 0, 0]];
        for (verts, tris, vals) in [
            (&[][..], &[][..], &[][..]),
            (&v[..], &bad_tris[..], &[f64::NAN][..]),
            (&v[..], &f[..], &[][..]),
        ] {
            let mv = MeshView {
                vertices: verts,
                triangles: tris,
                values: vals,
                range: Some((1.0, 1.0)),
                ..Default::default()
            };
            assert_svg(&mesh_view_svg(&mv));
        }
    }

    #[test]
    fn links_join_visible_markers_only() {
        let m = crate::mesh::SphereMesh::geodesic(6, 1.0);
        let vals: Vec<f64> = m.vertices.iter().map(|p| p[2]).collect();
        let at = |p: [f64; 3]| Marker {
            position: p,
            ..Default::default()
        };
        let s = 0.5f64.sqrt();
        let mv = MeshView {
            vertices: &m.vertices,
            triangles: &m.triangles,
            values: &vals,
            // Two on the near side, one on the far side (hidden), one index out of range.
            markers: vec![
                at([0.0, 0.0, 1.01]),
                at([s, 0.0, s * 1.01]),
                at([0.0, 0.0, -1.01]),
            ],
            links: vec![[0, 1], [0, 2], [1, 7]],
            view_dir: [0.0, 0.0, 1.0],
            ..Default::default()
        };
        let svg = mesh_view_svg(&mv);
        assert_svg(&svg);
        let dark = svg.matches("stroke=\"#111\" stroke-width=\"2\"").count();
        let casing = svg.matches("stroke=\"#fff\" stroke-width=\"4\"").count();
        assert_eq!((dark, casing), (1, 1), "one visible link");
        assert_eq!(svg.matches("<circle").count(), 2);
    }

    #[test]
    fn colours() {
        assert_eq!(colormap(0.0), (68, 1, 84));
        assert_eq!(colormap(1.0), (253, 231, 37));
        assert_eq!(colormap(-5.0), colormap(0.0));
        assert_eq!(colormap(f64::NAN), colormap(0.0));
        assert_eq!(colormap(7.0), colormap(1.0));
        let p: Vec<_> = (0..8).map(palette).collect();
        for i in 0..8 {
            assert!(p[i].starts_with('#'));
            for j in 0..i {
                assert_ne!(p[i], p[j]);
            }
        }
    }

    #[test]
    fn grid_nests_panels() {
        let a = line_plot_svg(&LinePlot {
            series: vec![Series::new("a", vec![(0.0, 0.0), (1.0, 1.0)], Style::Line)],
            ..Default::default()
        });
        let b = histogram_svg(&Histogram {
            groups: vec![("g".into(), vec![1.0, 2.0, 2.5])],
            ..Default::default()
        });
        let foreign = "<?xml version='1.0'?>\n<!-- c -->\n<svg xmlns='http://www.w3.org/2000/svg' width='10px' height='20'><rect width='5' height='5'/></svg>\n".to_string();
        let s = grid_svg(
            &[a, b, foreign, "garbage".into()],
            3,
            320.0,
            210.0,
            "Fig & 1",
        );
        assert_svg(&s);
        assert_eq!(s.matches("<?xml").count(), 1);
        assert_eq!(s.matches("<svg").count(), 4);
        assert!(s.contains("viewBox=\"0 0 10 20\""));
        assert!(s.contains("invalid panel"));
        assert_svg(&grid_svg(&[], 0, 100.0, 100.0, ""));
    }

    /// One figure of each kind is well-formed SVG that shows what it was given (every legend
    /// label, both histogram groups, the markers), and the grid nests every panel. With
    /// PLOT_SVG_DIR set the figures are also written there, for looking at them.
    #[test]
    fn sample_figures_are_well_formed_and_grid_nests_them() {
        let xs: Vec<f64> = (0..=60).map(|i| i as f64 / 10.0).collect();
        let lp = LinePlot {
            title: "Energy relaxation".into(),
            x_label: "time t".into(),
            y_label: "F(t) - F_min".into(),
            series: vec![
                Series::new(
                    "R = 10",
                    xs.iter().map(|&x| (x, (-x).exp() * 3.0)).collect(),
                    Style::Line,
                ),
                Series::new(
                    "R = 20",
                    xs.iter().map(|&x| (x, (-0.6 * x).exp() * 2.0)).collect(),
                    Style::LineMarkers,
                ),
                Series::new(
                    "R = 40",
                    xs.iter()
                        .step_by(3)
                        .map(|&x| (x, 1.0 / (1.0 + x)))
                        .collect(),
                    Style::Markers,
                ),
            ],
            ..Default::default()
        };
        let mut lplog = lp.clone();
        lplog.log_y = true;
        lplog.title = "log y".into();
        let hg = Histogram {
            title: "Defect spacing".into(),
            x_label: "distance".into(),
            y_label: "count".into(),
            groups: vec![
                (
                    "5-fold".into(),
                    (0..400)
                        .map(|i| (i * 37 % 101) as f64 / 101.0 + (i * 11 % 7) as f64 / 7.0)
                        .collect(),
                ),
                (
                    "7-fold".into(),
                    (0..250)
                        .map(|i| ((i * 13 % 97) as f64 / 97.0) * 1.2 + 0.4)
                        .collect(),
                ),
            ],
            ..Default::default()
        };
        let mut hs = hg.clone();
        hs.stacked = true;
        let (v, f) = icosphere(4);
        let vals: Vec<f64> = v.iter().map(|p| p[2]).collect();
        let markers = v[..12]
            .iter()
            .enumerate()
            .map(|(i, &p)| Marker {
                position: p,
                label: Some(format!("{i}")),
                ..Default::default()
            })
            .collect();
        let mv = MeshView {
            vertices: &v,
            triangles: &f,
            values: &vals,
            markers,
            view_dir: [0.5, 0.35, 1.0],
            title: "Icosphere, value = z".into(),
            colorbar_label: "z".into(),
            ..Default::default()
        };
        let sci = LinePlot {
            title: "Crowded, tiny values".into(),
            x_label: "x".into(),
            y_label: "y".into(),
            series: (0..4)
                .map(|k| {
                    let pts = (0..40)
                        .map(|i| {
                            let x = -2.0 + i as f64 * 0.1;
                            (x, 1e-7 * ((x * (k + 1) as f64).sin() * 3.0 + k as f64))
                        })
                        .collect();
                    Series::new(format!("k = {k}"), pts, Style::LineMarkers)
                })
                .collect(),
            ..Default::default()
        };
        let files = [
            ("sci.svg", line_plot_svg(&sci)),
            ("line.svg", line_plot_svg(&lp)),
            ("linelog.svg", line_plot_svg(&lplog)),
            ("hist.svg", histogram_svg(&hg)),
            ("hist_stacked.svg", histogram_svg(&hs)),
            ("sphere.svg", mesh_view_svg(&mv)),
        ];
        for (name, svg) in &files {
            assert_svg(svg);
            assert!(svg.len() > 500, "{name} is nearly empty");
        }
        for label in [
            "R = 10",
            "R = 20",
            "R = 40",
            "Energy relaxation",
            "F(t) - F_min",
        ] {
            assert!(files[1].1.contains(label), "line plot lacks {label}");
        }
        for label in ["5-fold", "7-fold", "Defect spacing"] {
            assert!(
                files[3].1.contains(label) && files[4].1.contains(label),
                "{label}"
            );
        }
        assert!(files[0].1.contains("k = 3"));
        assert!(files[5].1.matches("<circle").count() >= 4, "markers drawn");
        assert!(files[5].1.contains("<polygon") || files[5].1.contains("<path"));
        let panels: Vec<String> = files.iter().map(|(_, s)| s.clone()).collect();
        let grid = grid_svg(&panels, 3, 400.0, 300.0, "Figure 1");
        assert_svg(&grid);
        assert!(grid.contains("Figure 1"));
        assert_eq!(
            grid.matches("<svg").count(),
            1 + panels.len(),
            "one nested svg per panel"
        );
        for label in ["R = 10", "7-fold", "k = 3"] {
            assert!(grid.contains(label), "grid lacks {label}");
        }
        if let Ok(dir) = std::env::var("PLOT_SVG_DIR") {
            let dir = std::path::Path::new(&dir);
            std::fs::create_dir_all(dir).unwrap();
            for (n, s) in &files {
                std::fs::write(dir.join(n), s).unwrap();
            }
            std::fs::write(dir.join("grid.svg"), grid).unwrap();
        }
    }

    /// Hollow markers are white inside and outlined in the series colour, with the shape asked
    /// for; a dashed series is dashed in the plot and in its legend; the default is neither.
    #[test]
    fn open_markers_and_dashed_lines() {
        let plot = |s: Series| {
            line_plot_svg(&LinePlot {
                series: vec![s],
                legend: LegendPos::Outside,
                ..LinePlot::default()
            })
        };
        let plain = plot(Series {
            label: "a".into(),
            points: vec![(1.0, 1.0), (2.0, 2.0)],
            style: Style::LineMarkers,
            color: Some("#123456".into()),
            ..Series::default()
        });
        assert!(!plain.contains("stroke-dasharray"));
        assert!(plain.contains("fill=\"#123456\" stroke=\"#fff\""));
        let open = plot(Series {
            label: "a".into(),
            points: vec![(1.0, 1.0)],
            style: Style::Markers,
            color: Some("#123456".into()),
            shape: Some(1),
            open: true,
            ..Series::default()
        });
        // Plot and legend: two hollow squares (shape 1 is a square: "H…V…H…Z").
        let hollow = open.matches("fill=\"#fff\" stroke=\"#123456\"").count();
        assert_eq!(hollow, 2, "{open}");
        assert!(!open.contains("fill=\"#123456\""));
        let d = open
            .lines()
            .find(|l| l.contains("fill=\"#fff\" stroke=\"#123456\""))
            .unwrap();
        assert!(
            d.contains('V') && !d.contains('A'),
            "a square, not a circle: {d}"
        );
        let dashed = plot(Series {
            label: "ref".into(),
            points: vec![(1.0, 1.0), (2.0, 1.0)],
            dashed: true,
            ..Series::default()
        });
        assert_eq!(dashed.matches("stroke-dasharray").count(), 2, "{dashed}");
    }
}
