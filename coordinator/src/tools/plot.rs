//! `ddabs plot`: the winning domain, target and obstacles of a run (projected on two state
//! coordinates), with closed-loop trajectories from `ddabs simulate`, as in the paper's figures
//! (an LTL run: the domain of one automaton state and every proposition's set, named in the
//! caption; a controller with memory: the domain of one of its modes);
//! for the power system also the frequency `60·(1 + y)` over time with the 59.1 Hz limit and the
//! 59.52–60.48 Hz band. Both formats carry their labels in DejaVu Sans, which is compiled into
//! the binary (the `dejavu` crate), so a picture does not depend on the machine's fonts.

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

/// The colours of an LTL run's propositions, in their order, with the names the caption gives.
const PALETTE: [(&str, RGBColor); 8] = [
    ("orange", RGBColor(240, 150, 40)),
    ("purple", RGBColor(150, 80, 200)),
    ("green", RGBColor(60, 170, 80)),
    ("grey", RGBColor(90, 90, 90)),
    ("brown", RGBColor(150, 90, 40)),
    ("teal", RGBColor(40, 150, 150)),
    ("pink", RGBColor(230, 120, 170)),
    ("olive", RGBColor(130, 130, 40)),
];

fn modes_of(f: &crate::pipeline::output::AbstractionFile) -> usize {
    f.game.controller.allowed.len()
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

/// Draws the plot of the run in `dir` into `out` (`.svg` or `.png`).
pub fn plot(
    dir: &Path,
    trajectories: &[std::path::PathBuf],
    dims: (usize, usize),
    mode: usize,
    out: &Path,
) -> Result<()> {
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
            if r.spec.ltl.is_some() {
                " (one per automaton state)"
            } else {
                ""
            }
        );
    }
    let power = r.config.system.simulator == "power3a3m" && !trs.is_empty();
    let size = if power { (900, 1000) } else { (900, 800) };
    let ext = out
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    register_font()?;
    match ext.as_str() {
        "svg" => {
            let root = SVGBackend::new(out, size).into_drawing_area();
            draw(&root, &r, &f, &trs, dims, mode, power)?;
            root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
        }
        "png" => {
            let root = BitMapBackend::new(out, size).into_drawing_area();
            draw(&root, &r, &f, &trs, dims, mode, power)?;
            root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
        }
        _ => bail!("--out {}: give a .svg or .png file", out.display()),
    }
    Ok(())
}

fn draw<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    r: &Resolved,
    f: &crate::pipeline::output::AbstractionFile,
    trs: &[Trajectory],
    (a, b): (usize, usize),
    mode: usize,
    power: bool,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow::anyhow!("{e}");
    root.fill(&WHITE).map_err(e)?;
    let (top, bottom) = if power {
        let (t, b) = root.split_vertically(600);
        (t, Some(b))
    } else {
        (root.clone(), None)
    };
    let g = &f.state_grid;
    let ext = g.extent();
    // project the cells on (a, b): obstacle / target / winning if any cell along the others is
    let (na, nb) = (g.n[a] as usize, g.n[b] as usize);
    // 0 none, 1 winning, 2 target (or safe set), 3 obstacle (the strongest along the others)
    let mut cls = vec![0u8; na * nb];
    let avoid = if r.spec.avoid.is_empty() {
        vec![false; g.len()]
    } else {
        r.spec.avoid.cells_meeting(g)
    };
    let target = match r.spec.kind {
        ddabs_common::config::SpecKind::Safety => r.spec.safe.cells_inside(g),
        ddabs_common::config::SpecKind::Recurrence => {
            let mut t = vec![false; g.len()];
            for set in &r.spec.targets {
                for (c, inside) in set.cells_inside(g).into_iter().enumerate() {
                    t[c] |= inside;
                }
            }
            t
        }
        _ => r.spec.target.cells_inside(g),
    };
    // the domain drawn: the winning cells (from the start), or those of another mode
    let winning = |c: usize| {
        if mode == 0 {
            f.game.winning[c]
        } else {
            !f.game.controller.inputs(mode, c).is_empty()
        }
    };
    let ltl = r.spec.ltl.as_ref();
    let mut idx = vec![0u32; g.dim()];
    for c in 0..g.len() {
        g.index(c, &mut idx);
        let q = idx[a] as usize + na * idx[b] as usize;
        let v = if avoid[c] {
            3
        } else if target[c] {
            2
        } else if winning(c) {
            1
        } else {
            0
        };
        cls[q] = cls[q].max(v);
    }
    // LTL: each proposition's set (the cells meeting it, projected) in a colour of its own
    let mut props: Vec<(String, RGBColor, Vec<bool>)> = Vec::new();
    if let Some(l) = ltl {
        for (i, (name, set)) in l.dfa.props.iter().zip(&l.labels).enumerate() {
            let (cname, col) = PALETTE[i % PALETTE.len()];
            let mut on = vec![false; na * nb];
            for (c, meets) in set.cells_meeting(g).into_iter().enumerate() {
                if meets {
                    g.index(c, &mut idx);
                    on[idx[a] as usize + na * idx[b] as usize] = true;
                }
            }
            props.push((format!("{name} ({cname})"), col, on));
        }
    }
    let domain = match (ltl, modes_of(f)) {
        (Some(_), _) => format!("winning in automaton state {mode} (blue)"),
        (None, m) if m > 1 => format!("the domain of mode {mode} (blue)"),
        _ => "winning (blue)".to_string(),
    };
    let sets = if ltl.is_some() {
        props
            .iter()
            .map(|p| p.0.as_str())
            .collect::<Vec<_>>()
            .join(", ")
    } else {
        "target or safe set (green), obstacles (grey)".to_string()
    };
    let mut cb = ChartBuilder::on(&top);
    cb.margin(12);
    cb.caption(
        format!(
            "{}: {domain}, {sets}{}",
            r.config.system.simulator,
            if trs.is_empty() {
                ""
            } else {
                ", trajectories (red)"
            }
        ),
        ("sans-serif", if ltl.is_some() { 14 } else { 18 }),
    )
    .x_label_area_size(35)
    .y_label_area_size(50);
    let mut chart = cb
        .build_cartesian_2d(ext.lo[a]..ext.hi[a], ext.lo[b]..ext.hi[b])
        .map_err(e)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc(format!("x_{a}"))
        .y_desc(format!("x_{b}"))
        .draw()
        .map_err(e)?;
    let blue = RGBColor(120, 160, 230);
    let green = RGBColor(60, 170, 80);
    let grey = RGBColor(90, 90, 90);
    let (ea, eb) = (g.eta[a], g.eta[b]);
    let (fa, fb) = (g.first[a] - 0.5 * ea, g.first[b] - 0.5 * eb);
    chart
        .draw_series(
            cls.iter()
                .enumerate()
                .filter(|(_, &v)| v > 0)
                .map(|(q, &v)| {
                    let (i, j) = ((q % na) as f64, (q / na) as f64);
                    let col = match v {
                        1 => blue,
                        2 => green,
                        _ => grey,
                    };
                    Rectangle::new(
                        [
                            (fa + i * ea, fb + j * eb),
                            (fa + (i + 1.0) * ea, fb + (j + 1.0) * eb),
                        ],
                        col.filled(),
                    )
                }),
        )
        .map_err(e)?;
    for (_, col, on) in &props {
        chart
            .draw_series(on.iter().enumerate().filter(|(_, &v)| v).map(|(q, _)| {
                let (i, j) = ((q % na) as f64, (q / na) as f64);
                Rectangle::new(
                    [
                        (fa + i * ea, fb + j * eb),
                        (fa + (i + 1.0) * ea, fb + (j + 1.0) * eb),
                    ],
                    col.mix(0.7).filled(),
                )
            }))
            .map_err(e)?;
    }
    for t in trs {
        chart
            .draw_series(LineSeries::new(
                t.x.iter().map(|x| (x[a], x[b])),
                RED.stroke_width(2),
            ))
            .map_err(e)?;
        if let Some(x0) = t.x.first() {
            chart
                .draw_series(std::iter::once(Circle::new(
                    (x0[a], x0[b]),
                    4,
                    RED.filled(),
                )))
                .map_err(e)?;
        }
    }
    if let Some(area) = bottom {
        // frequency 60 (1 + y), y = C x
        let c = ddabs_sim_adapters::Power3a3m::C;
        let hz = |x: &[f64]| 60.0 * (1.0 + c.iter().zip(x).map(|(a, b)| a * b).sum::<f64>());
        let t_max = trs
            .iter()
            .filter_map(|t| t.t.last())
            .cloned()
            .fold(1.0, f64::max);
        let mut cb = ChartBuilder::on(&area);
        cb.margin(12);
        cb.caption(
            "frequency 60 (1 + y) in Hz; limit 59.1 Hz, band 59.52-60.48 Hz",
            ("sans-serif", 16),
        )
        .x_label_area_size(35)
        .y_label_area_size(50);
        let mut ch = cb.build_cartesian_2d(0.0..t_max, 58.9..60.7).map_err(e)?;
        ch.configure_mesh()
            .x_desc("t (s)")
            .y_desc("Hz")
            .draw()
            .map_err(e)?;
        ch.draw_series(std::iter::once(Rectangle::new(
            [(0.0, 59.52), (t_max, 60.48)],
            RGBColor(200, 235, 200).filled(),
        )))
        .map_err(e)?;
        ch.draw_series(LineSeries::new(
            vec![(0.0, 59.1), (t_max, 59.1)],
            BLACK.stroke_width(1),
        ))
        .map_err(e)?;
        for t in trs {
            ch.draw_series(LineSeries::new(
                t.t.iter().zip(&t.x).map(|(s, x)| (*s, hz(x))),
                RED.stroke_width(2),
            ))
            .map_err(e)?;
        }
    }
    Ok(())
}
