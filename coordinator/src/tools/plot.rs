//! `ddabs plot`: a run's result projected on two state coordinates, as in the paper's figures.
//!
//! The cells are filled by what the game says of them — winning, losing, or (projected from more
//! than two coordinates) winning for some of the cells along the hidden coordinates only — and
//! the specification's sets (target or safe set, obstacles, an LTL run's propositions) are drawn
//! as outlines of their exact boxes over them, so that a set never hides the result. A legend
//! beside the chart names every colour; closed-loop trajectories from `ddabs simulate` get a
//! colour each, a start and an end marker, and are clipped to the axes. A controller with memory:
//! `--mode Q` draws the domain of one of its modes. For the power system also the frequency
//! `60·(1 + y)` over time with the 59.1 Hz limit and the 59.52–60.48 Hz band, its axis following
//! the data. Both formats carry their text in DejaVu Sans, which is compiled into the binary (the
//! `dejavu` crate), so a picture does not depend on the machine's fonts.

use crate::pipeline::output::read_abstraction;
use anyhow::{bail, Context, Result};
use ddabs_common::config::Resolved;
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;

/// A trajectory read from a `ddabs simulate` CSV: time and state per row.
pub struct Trajectory {
    /// Times.
    pub t: Vec<f64>,
    /// States, one vector per row.
    pub x: Vec<Vec<f64>>,
}

/// Reads the `t` and `x_k` columns of a `ddabs simulate` trace.
pub fn read_trajectory(path: &Path) -> Result<Trajectory> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut lines = text.lines();
    let head: Vec<&str> = lines
        .next()
        .context("an empty trajectory file")?
        .split(',')
        .collect();
    let t_col = head
        .iter()
        .position(|h| *h == "t")
        .context("the trajectory has no `t` column")?;
    let x_cols: Vec<usize> = (0..)
        .map_while(|k| head.iter().position(|h| *h == format!("x_{k}")))
        .collect();
    if x_cols.is_empty() {
        bail!(
            "{} has no x_0 column (not a ddabs simulate trace)",
            path.display()
        );
    }
    let mut tr = Trajectory {
        t: Vec::new(),
        x: Vec::new(),
    };
    for (i, l) in lines.enumerate() {
        let f: Vec<&str> = l.split(',').collect();
        let num = |c: usize| -> Result<f64> {
            f.get(c)
                .and_then(|v| v.parse::<f64>().ok())
                .with_context(|| {
                    format!(
                        "{} line {}: column {c} is not a number",
                        path.display(),
                        i + 2
                    )
                })
        };
        tr.t.push(num(t_col)?);
        tr.x.push(x_cols.iter().map(|&c| num(c)).collect::<Result<_>>()?);
    }
    Ok(tr)
}

/// The fill of a cell that wins (every cell along the hidden coordinates, when projected).
pub const WINNING: RGBColor = RGBColor(66, 118, 214);
/// The fill of a projected cell some of whose cells along the hidden coordinates win.
pub const PARTLY: RGBColor = RGBColor(168, 196, 240);
/// The fill of a cell that loses: the controller promises nothing from it.
pub const LOSING: RGBColor = RGBColor(247, 222, 205);
/// The outline of the target (reach games) or the safe set (safety).
pub const GOAL: RGBColor = RGBColor(0, 150, 70);
/// The outline of an obstacle.
pub const OBSTACLE: RGBColor = RGBColor(30, 30, 30);

/// The outlines of an LTL run's propositions (and a recurrence run's targets), in their order.
const PALETTE: [RGBColor; 6] = [
    RGBColor(235, 130, 0),
    RGBColor(140, 60, 190),
    RGBColor(0, 150, 150),
    RGBColor(215, 90, 160),
    RGBColor(130, 90, 30),
    RGBColor(120, 130, 0),
];

/// The trajectories' colours, in the order of `--trajectory`.
const TRACES: [RGBColor; 5] = [
    RGBColor(215, 25, 28),
    RGBColor(190, 0, 190),
    RGBColor(120, 0, 0),
    RGBColor(200, 150, 0),
    RGBColor(0, 160, 200),
];

/// Where the chart of the cells lies in the picture: the data corners and their pixels, so that
/// a caller (a test) can find the pixel of a state.
#[derive(Clone, Copy, Debug)]
pub struct Layout {
    /// The data coordinates of the lower-left corner (the grid's extent).
    pub lo: (f64, f64),
    /// The data coordinates of the upper-right corner.
    pub hi: (f64, f64),
    /// The pixel of `lo`.
    pub px_lo: (i32, i32),
    /// The pixel of `hi`.
    pub px_hi: (i32, i32),
}

impl Layout {
    /// The pixel of the state whose drawn coordinates are `(x, y)`.
    pub fn pixel(&self, x: f64, y: f64) -> (i32, i32) {
        let f = |v: f64, lo: f64, hi: f64, plo: i32, phi: i32| {
            (plo as f64 + (v - lo) / (hi - lo) * (phi - plo) as f64).round() as i32
        };
        (
            f(x, self.lo.0, self.hi.0, self.px_lo.0, self.px_hi.0),
            f(y, self.lo.1, self.hi.1, self.px_lo.1, self.px_hi.1),
        )
    }
}

/// Registers the embedded DejaVu Sans as plotters' `sans-serif` (once per process).
fn register_font() -> Result<()> {
    static DONE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let ok = *DONE.get_or_init(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular())
            .is_ok()
    });
    if !ok {
        bail!("the embedded DejaVu Sans font could not be read");
    }
    Ok(())
}

/// Draws the plot of the run in `dir` into `out` (`.svg` or `.png`); returns where the chart of
/// the cells lies.
pub fn plot(
    dir: &Path,
    trajectories: &[std::path::PathBuf],
    dims: (usize, usize),
    mode: usize,
    out: &Path,
) -> Result<Layout> {
    let text = std::fs::read_to_string(dir.join("config.toml"))
        .with_context(|| format!("reading {}", dir.join("config.toml").display()))?;
    let r = crate::pipeline::model::parse_in(&text, dir).context("the run's configuration")?;
    let f = read_abstraction(&dir.join("abstraction.bin"))?;
    let n = f.state_grid.dim();
    if dims.0 >= n || dims.1 >= n || dims.0 == dims.1 {
        bail!(
            "--dims {},{}: the state has {n} coordinates; give two different ones",
            dims.0,
            dims.1
        );
    }
    let trs: Vec<Trajectory> = trajectories
        .iter()
        .map(|p| read_trajectory(p))
        .collect::<Result<_>>()?;
    for (p, t) in trajectories.iter().zip(&trs) {
        if t.x.first().is_some_and(|x| x.len() != n) {
            bail!(
                "{} has states of dimension {}, the run {n}",
                p.display(),
                t.x[0].len()
            );
        }
    }
    let modes = f.game.controller.allowed.len();
    if mode >= modes {
        bail!(
            "--mode {mode}: the controller has {modes} mode{}{}",
            if modes == 1 { "" } else { "s" },
            if r.spec.ltl().is_some() {
                " (one per automaton state)"
            } else {
                ""
            }
        );
    }
    let names: Vec<String> = trajectories
        .iter()
        .map(|p| {
            p.file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default()
        })
        .collect();
    let power = r.config.system.simulator == "power3a3m" && !trs.is_empty();
    let size = if power { (1180, 1000) } else { (1180, 800) };
    let ext = out
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    register_font()?;
    let pic = Picture {
        r: &r,
        f: &f,
        trs: &trs,
        names: &names,
        dims,
        mode,
        power,
    };
    let layout = match ext.as_str() {
        "svg" => {
            let root = SVGBackend::new(out, size).into_drawing_area();
            let l = pic.draw(&root)?;
            root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
            l
        }
        "png" => {
            let root = BitMapBackend::new(out, size).into_drawing_area();
            let l = pic.draw(&root)?;
            root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
            l
        }
        _ => bail!("--out {}: give a .svg or .png file", out.display()),
    };
    Ok(layout)
}

/// What one picture shows.
struct Picture<'a> {
    r: &'a Resolved,
    f: &'a crate::pipeline::output::AbstractionFile,
    trs: &'a [Trajectory],
    names: &'a [String],
    dims: (usize, usize),
    mode: usize,
    power: bool,
}

/// A projected cell's fill.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Fill {
    Losing,
    Partly,
    Winning,
}

/// One legend entry: what its swatch looks like, and its words.
enum Swatch {
    Fill(RGBColor),
    Outline(RGBColor),
    Line(RGBColor),
    Start,
    End,
}

/// A set drawn as outlines: boxes by their exact faces, polytopes by the faces of the projected
/// cells wholly inside them.
struct Outline {
    name: String,
    colour: RGBColor,
    boxes: Vec<[(f64, f64); 2]>,
    edges: Vec<[(f64, f64); 2]>,
}

/// The segment from `p` to `q` clipped to the box `lo..hi` (Liang–Barsky), or `None` when it
/// lies outside.
pub fn clip_segment(
    p: (f64, f64),
    q: (f64, f64),
    lo: (f64, f64),
    hi: (f64, f64),
) -> Option<[(f64, f64); 2]> {
    if ![p.0, p.1, q.0, q.1].iter().all(|v| v.is_finite()) {
        return None;
    }
    let (dx, dy) = (q.0 - p.0, q.1 - p.1);
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (den, num) in [
        (-dx, p.0 - lo.0),
        (dx, hi.0 - p.0),
        (-dy, p.1 - lo.1),
        (dy, hi.1 - p.1),
    ] {
        if den == 0.0 {
            if num < 0.0 {
                return None;
            }
        } else {
            let t = num / den;
            if den < 0.0 {
                t0 = t0.max(t);
            } else {
                t1 = t1.min(t);
            }
        }
    }
    (t0 <= t1).then_some([
        (p.0 + t0 * dx, p.1 + t0 * dy),
        (p.0 + t1 * dx, p.1 + t1 * dy),
    ])
}

impl Picture<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<Layout>
    where
        DB::ErrorType: 'static,
    {
        let e = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow::anyhow!("{e}");
        root.fill(&WHITE).map_err(e)?;
        let (top, bottom) = if self.power {
            let (t, b) = root.split_vertically(600);
            (t, Some(b))
        } else {
            (root.clone(), None)
        };
        let (chart_area, legend_area) = top.split_horizontally(top.dim_in_pixel().0 - 300);
        let (r, f) = (self.r, self.f);
        let (a, b) = self.dims;
        let g = &f.state_grid;
        let ext = g.extent();
        let (lo, hi) = ((ext.lo[a], ext.lo[b]), (ext.hi[a], ext.hi[b]));
        let fills = self.fills();
        let outlines = self.outlines();
        let winning = (0..g.len()).filter(|&c| self.winning(c)).count();
        let what = match (r.spec.ltl(), f.game.controller.allowed.len()) {
            (Some(_), _) => format!("the domain of automaton state {}", self.mode),
            (None, m) if m > 1 => format!("the domain of mode {}", self.mode),
            _ => "winning".to_string(),
        };
        let mut cb = ChartBuilder::on(&chart_area);
        cb.margin(12);
        cb.caption(
            format!(
                "{}, {}: {winning} of {} cells {}",
                r.config.system.simulator,
                spec_words(r),
                g.len(),
                if what == "winning" {
                    "win".to_string()
                } else {
                    format!("in {what}")
                }
            ),
            ("sans-serif", 18),
        )
        .x_label_area_size(40)
        .y_label_area_size(60);
        let mut chart = cb.build_cartesian_2d(lo.0..hi.0, lo.1..hi.1).map_err(e)?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc(r.state_label(a))
            .y_desc(r.state_label(b))
            .axis_desc_style(("sans-serif", 16))
            .draw()
            .map_err(e)?;
        let (na, ea, eb) = (g.n[a] as usize, g.eta[a], g.eta[b]);
        let (fa, fb) = (g.first[a] - 0.5 * ea, g.first[b] - 0.5 * eb);
        chart
            .draw_series(fills.iter().enumerate().map(|(q, &v)| {
                let (i, j) = ((q % na) as f64, (q / na) as f64);
                let col = match v {
                    Fill::Winning => WINNING,
                    Fill::Partly => PARTLY,
                    Fill::Losing => LOSING,
                };
                Rectangle::new(
                    [
                        (fa + i * ea, fb + j * eb),
                        (fa + (i + 1.0) * ea, fb + (j + 1.0) * eb),
                    ],
                    col.filled(),
                )
            }))
            .map_err(e)?;
        for o in &outlines {
            let style = o.colour.stroke_width(3);
            chart
                .draw_series(o.boxes.iter().map(|bx| Rectangle::new(*bx, style)))
                .map_err(e)?;
            chart
                .draw_series(
                    o.edges
                        .iter()
                        .map(|s| PathElement::new(vec![s[0], s[1]], style)),
                )
                .map_err(e)?;
        }
        for (k, t) in self.trs.iter().enumerate() {
            let col = TRACES[k % TRACES.len()];
            // segment by segment, each clipped to the axes: no joins to overshoot, nothing
            // drawn past the chart
            let pts: Vec<(f64, f64)> = t.x.iter().map(|x| (x[a], x[b])).collect();
            chart
                .draw_series(
                    pts.windows(2)
                        .filter_map(|w| clip_segment(w[0], w[1], lo, hi))
                        .map(|s| PathElement::new(vec![s[0], s[1]], col.stroke_width(2))),
                )
                .map_err(e)?;
            let inside = |p: &(f64, f64)| p.0 >= lo.0 && p.0 <= hi.0 && p.1 >= lo.1 && p.1 <= hi.1;
            if let Some(p) = pts.first().filter(|p| inside(p)) {
                chart
                    .draw_series(std::iter::once(Circle::new(*p, 6, col.filled())))
                    .map_err(e)?;
                chart
                    .draw_series(std::iter::once(Circle::new(*p, 6, BLACK.stroke_width(1))))
                    .map_err(e)?;
            }
            if let Some(p) = pts.last().filter(|p| inside(p)) {
                let (px, py) = chart.backend_coord(p);
                chart_area
                    .draw(&Rectangle::new(
                        [(px - 6, py - 6), (px + 6, py + 6)],
                        col.filled(),
                    ))
                    .map_err(e)?;
                chart_area
                    .draw(&Rectangle::new(
                        [(px - 6, py - 6), (px + 6, py + 6)],
                        BLACK.stroke_width(1),
                    ))
                    .map_err(e)?;
            }
        }
        let layout = Layout {
            lo,
            hi,
            px_lo: chart.backend_coord(&lo),
            px_hi: chart.backend_coord(&hi),
        };
        // the legend, beside the chart (never over a cell)
        let entries = self.legend(&what, &outlines);
        draw_legend(&legend_area, &entries).map_err(e)?;
        if let Some(area) = bottom {
            self.frequency(&area).map_err(e)?;
        }
        Ok(layout)
    }

    /// The legend's entries: the fills (with the hidden coordinates named), the outlines, the
    /// traces and their ends.
    fn legend(&self, what: &str, outlines: &[Outline]) -> Vec<(Swatch, String)> {
        let mut entries: Vec<(Swatch, String)> = Vec::new();
        let g = &self.f.state_grid;
        let (a, b) = self.dims;
        let hidden: Vec<String> = (0..g.dim())
            .filter(|&k| k != a && k != b)
            .map(|k| self.r.state_label(k))
            .collect();
        entries.push((
            Swatch::Fill(WINNING),
            if hidden.is_empty() {
                what.to_string()
            } else {
                format!("{what} for every {}", hidden.join(", "))
            },
        ));
        if !hidden.is_empty() {
            entries.push((
                Swatch::Fill(PARTLY),
                format!("{what} for some {}", hidden.join(", ")),
            ));
        }
        entries.push((Swatch::Fill(LOSING), "losing: no guarantee".to_string()));
        for o in outlines {
            entries.push((Swatch::Outline(o.colour), o.name.clone()));
        }
        for (k, name) in self.names.iter().enumerate().take(self.trs.len()) {
            entries.push((Swatch::Line(TRACES[k % TRACES.len()]), short(name, 26)));
        }
        if !self.trs.is_empty() {
            entries.push((Swatch::Start, "start".to_string()));
            entries.push((Swatch::End, "end".to_string()));
        }
        entries
    }

    /// Whether cell `c` is in the drawn domain: winning (from the start), or the cells where
    /// mode `mode` has an input.
    fn winning(&self, c: usize) -> bool {
        if self.mode == 0 {
            self.f.game.winning[c]
        } else {
            !self.f.game.controller.inputs(self.mode, c).is_empty()
        }
    }

    /// Each projected cell's fill: winning when every cell along the hidden coordinates is,
    /// losing when none is, partly otherwise.
    fn fills(&self) -> Vec<Fill> {
        let g = &self.f.state_grid;
        let (a, b) = self.dims;
        let (na, nb) = (g.n[a] as usize, g.n[b] as usize);
        let mut count = vec![(0usize, 0usize); na * nb];
        let mut idx = vec![0u32; g.dim()];
        for c in 0..g.len() {
            g.index(c, &mut idx);
            let q = idx[a] as usize + na * idx[b] as usize;
            count[q].0 += 1;
            count[q].1 += self.winning(c) as usize;
        }
        count
            .into_iter()
            .map(|(all, won)| match won {
                0 => Fill::Losing,
                w if w == all => Fill::Winning,
                _ => Fill::Partly,
            })
            .collect()
    }

    /// The specification's sets as outlines, with their names for the legend.
    fn outlines(&self) -> Vec<Outline> {
        use ddabs_common::config::Spec;
        let spec = &self.r.spec;
        let mut out = Vec::new();
        let palette = |i: usize| PALETTE[i % PALETTE.len()];
        match spec {
            Spec::Ltl(l) => {
                for (i, (name, set)) in l.dfa.props.iter().zip(&l.labels).enumerate() {
                    out.push(self.outline(set, format!("proposition {name}"), palette(i)));
                }
            }
            Spec::Safety(s) => out.push(self.outline(&s.safe, "safe set".into(), GOAL)),
            Spec::Recurrence(s) if s.targets.len() > 1 => {
                for (i, t) in s.targets.iter().enumerate() {
                    out.push(self.outline(t, format!("target {i}"), palette(i)));
                }
            }
            Spec::Recurrence(s) => {
                if let Some(t) = s.targets.first() {
                    out.push(self.outline(t, "target".into(), GOAL));
                }
            }
            Spec::ReachAvoid(s) => out.push(self.outline(&s.target, "target".into(), GOAL)),
            Spec::ReachAndStay(s) => out.push(self.outline(&s.target, "target".into(), GOAL)),
        }
        if let Some(a) = spec.avoid().filter(|a| !a.is_empty()) {
            out.push(self.outline(a, "obstacles".into(), OBSTACLE));
        }
        out.retain(|o| !o.boxes.is_empty() || !o.edges.is_empty());
        out
    }

    fn outline(&self, set: &ddabs_common::sets::Region, name: String, colour: RGBColor) -> Outline {
        use ddabs_common::sets::Shape;
        let g = &self.f.state_grid;
        let (a, b) = self.dims;
        let ext = g.extent();
        let mut boxes = Vec::new();
        let mut polytopes = ddabs_common::sets::Region::default();
        for s in &set.shapes {
            match s {
                Shape::Box(bx) => {
                    let x0 = bx.lo[a].max(ext.lo[a]);
                    let x1 = bx.hi[a].min(ext.hi[a]);
                    let y0 = bx.lo[b].max(ext.lo[b]);
                    let y1 = bx.hi[b].min(ext.hi[b]);
                    let others = (0..g.dim())
                        .filter(|&k| k != a && k != b)
                        .all(|k| bx.lo[k] <= ext.hi[k] && bx.hi[k] >= ext.lo[k]);
                    if x0 <= x1 && y0 <= y1 && others {
                        boxes.push([(x0, y0), (x1, y1)]);
                    }
                }
                Shape::Polytope(_) => polytopes.shapes.push(s.clone()),
            }
        }
        let edges = if polytopes.is_empty() {
            Vec::new()
        } else {
            self.cell_edges(&polytopes.cells_inside(g))
        };
        Outline {
            name,
            colour,
            boxes,
            edges,
        }
    }

    /// The faces between projected cells that hold a cell of `on` and those that do not.
    fn cell_edges(&self, on: &[bool]) -> Vec<[(f64, f64); 2]> {
        let g = &self.f.state_grid;
        let (a, b) = self.dims;
        let (na, nb) = (g.n[a] as usize, g.n[b] as usize);
        let mut proj = vec![false; na * nb];
        let mut idx = vec![0u32; g.dim()];
        for (c, &v) in on.iter().enumerate() {
            if v {
                g.index(c, &mut idx);
                proj[idx[a] as usize + na * idx[b] as usize] = true;
            }
        }
        let (ea, eb) = (g.eta[a], g.eta[b]);
        let (fa, fb) = (g.first[a] - 0.5 * ea, g.first[b] - 0.5 * eb);
        let at = |i: usize, j: usize| i < na && j < nb && proj[i + na * j];
        let mut edges = Vec::new();
        for j in 0..=nb {
            for i in 0..=na {
                let here = at(i, j);
                let (x, y) = (fa + i as f64 * ea, fb + j as f64 * eb);
                // the face to the left of (i, j), and the one below it
                if i <= na && j < nb && here != (i > 0 && at(i - 1, j)) {
                    edges.push([(x, y), (x, y + eb)]);
                }
                if j <= nb && i < na && here != (j > 0 && at(i, j - 1)) {
                    edges.push([(x, y), (x + ea, y)]);
                }
            }
        }
        edges
    }

    /// The power system's frequency `60 (1 + y)` over time, its axis covering the limit, the
    /// band and every trace.
    fn frequency<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
    ) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
        let c = ddabs_sim_adapters::Power3a3m::C;
        let hz = |x: &[f64]| 60.0 * (1.0 + c.iter().zip(x).map(|(a, b)| a * b).sum::<f64>());
        let t_max = self
            .trs
            .iter()
            .filter_map(|t| t.t.last())
            .cloned()
            .fold(1.0, f64::max);
        let (mut lo, mut hi) = (58.9f64, 60.7f64);
        for t in self.trs {
            for x in &t.x {
                let v = hz(x);
                if v.is_finite() {
                    lo = lo.min(v - 0.1);
                    hi = hi.max(v + 0.1);
                }
            }
        }
        let mut cb = ChartBuilder::on(area);
        cb.margin(12);
        cb.caption(
            "frequency 60 (1 + y) in Hz; limit 59.1 Hz (black), band 59.52-60.48 Hz (light green)",
            ("sans-serif", 16),
        )
        .x_label_area_size(40)
        .y_label_area_size(60);
        let mut ch = cb.build_cartesian_2d(0.0..t_max, lo..hi)?;
        ch.configure_mesh().x_desc("t (s)").y_desc("Hz").draw()?;
        ch.draw_series(std::iter::once(Rectangle::new(
            [(0.0, 59.52), (t_max, 60.48)],
            RGBColor(200, 235, 200).filled(),
        )))?;
        ch.draw_series(LineSeries::new(
            vec![(0.0, 59.1), (t_max, 59.1)],
            BLACK.stroke_width(1),
        ))?;
        for (k, t) in self.trs.iter().enumerate() {
            let col = TRACES[k % TRACES.len()];
            let pts: Vec<(f64, f64)> = t.t.iter().zip(&t.x).map(|(s, x)| (*s, hz(x))).collect();
            ch.draw_series(
                pts.windows(2)
                    .filter_map(|w| clip_segment(w[0], w[1], (0.0, lo), (t_max, hi)))
                    .map(|s| PathElement::new(vec![s[0], s[1]], col.stroke_width(2))),
            )?;
        }
        Ok(())
    }
}

/// The specification in a few words, for the caption.
fn spec_words(r: &Resolved) -> String {
    use ddabs_common::config::SpecKind;
    match r.spec.kind() {
        SpecKind::Safety => "safety".into(),
        SpecKind::ReachAvoid => "reach-avoid".into(),
        SpecKind::ReachAndStay => "reach-and-stay".into(),
        SpecKind::Recurrence => "recurrence".into(),
        SpecKind::Ltl => "LTL".into(),
    }
}

/// `s` cut to `max` characters (with an ellipsis).
fn short(s: &str, max: usize) -> String {
    if s.chars().count() <= max {
        s.to_string()
    } else {
        let t: String = s.chars().take(max - 1).collect();
        format!("{t}…")
    }
}

/// The legend: one row per entry, its swatch and its words.
fn draw_legend<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    entries: &[(Swatch, String)],
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let font = ("sans-serif", 15).into_font().color(&BLACK);
    let (x0, mut y) = (8i32, 50i32);
    for (sw, text) in entries {
        let (a, b) = ((x0, y), (x0 + 26, y + 16));
        match sw {
            Swatch::Fill(c) => {
                area.draw(&Rectangle::new([a, b], c.filled()))?;
                area.draw(&Rectangle::new(
                    [a, b],
                    RGBColor(150, 150, 150).stroke_width(1),
                ))?;
            }
            Swatch::Outline(c) => {
                area.draw(&Rectangle::new([a, b], c.stroke_width(3)))?;
            }
            Swatch::Line(c) => {
                area.draw(&PathElement::new(
                    vec![(x0, y + 8), (x0 + 26, y + 8)],
                    c.stroke_width(2),
                ))?;
            }
            Swatch::Start => {
                area.draw(&Circle::new((x0 + 13, y + 8), 6, BLACK.stroke_width(1)))?;
            }
            Swatch::End => {
                area.draw(&Rectangle::new(
                    [(x0 + 7, y + 2), (x0 + 19, y + 14)],
                    BLACK.stroke_width(1),
                ))?;
            }
        }
        area.draw(&Text::new(text.clone(), (x0 + 34, y), font.clone()))?;
        y += 26;
    }
    Ok(())
}
