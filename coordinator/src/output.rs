//! Output files: SCOTS v0.2's StaticController text format, the binary abstraction, atomic writes.

use anyhow::{Context, Result};
use ddabs_common::abstraction::Abstraction;
use ddabs_common::games::GameResult;
use ddabs_common::grid::Grid;
use std::fmt::Write as _;
use std::path::Path;

/// Writes `bytes` to `path` through a temporary file and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("partial");
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path)
        .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
    Ok(())
}

/// C's `%.17g` (what SCOTS's `setprecision(max_digits10)` prints for a double).
pub fn fmt_g17(v: f64) -> String {
    if v == 0.0 {
        return if v.is_sign_negative() {
            "-0".into()
        } else {
            "0".into()
        };
    }
    if !v.is_finite() {
        return if v.is_nan() {
            "nan".into()
        } else if v > 0.0 {
            "inf".into()
        } else {
            "-inf".into()
        };
    }
    let p = 17i32;
    let e = format!("{:.*e}", (p - 1) as usize, v);
    let (mant, exp) = e.split_once('e').expect("exponent");
    let x: i32 = exp.parse().expect("exponent digits");
    let strip = |s: String| -> String {
        if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.').to_string()
        } else {
            s
        }
    };
    if x < -4 || x >= p {
        let m = strip(mant.to_string());
        format!("{m}e{}{:02}", if x < 0 { '-' } else { '+' }, x.abs())
    } else {
        strip(format!("{:.*}", (p - 1 - x) as usize, v))
    }
}

fn grid_block(s: &mut String, title: &str, dim: usize, eta: &[f64], ll: &[f64], ur: &[f64]) {
    let vec = |s: &mut String, name: &str, v: &[f64]| {
        let _ = writeln!(s, "#VECTOR:{name}\n#BEGIN:{}", v.len());
        for x in v {
            let _ = writeln!(s, "{}", fmt_g17(*x));
        }
        s.push_str("#END\n");
    };
    let _ = writeln!(s, "#SCOTS:{title}\n#TYPE:UNIFORMGRID\n#MEMBER:DIM\n{dim}");
    vec(s, "ETA", eta);
    vec(s, "LOWER_LEFT", ll);
    vec(s, "UPPER_RIGHT", ur);
}

fn corners(g: &Grid) -> (Vec<f64>, Vec<f64>) {
    let ll = g.first.clone();
    let ur = (0..g.dim())
        .map(|k| g.first[k] + g.eta[k] * (g.n[k] as f64 - 1.0))
        .collect();
    (ll, ur)
}

/// The controller in SCOTS v0.2's StaticController format: winning states with at least one
/// allowed input (for reach games the target cells, where the specification is already met, are
/// not listed, as in SCOTS), each row `i j_0 j_1 ...`.
///
/// LOWER_LEFT is the centre of the first cell and UPPER_RIGHT that of the last, so any reader that
/// takes LOWER_LEFT + k·ETA gets the right cells. SCOTS's own reader rebuilds the grid from
/// multiples of ETA, so it reads back exactly only `scots`-convention grids.
pub fn controller_scs(state: &Grid, input: &Grid, game: &GameResult, target: &[bool]) -> String {
    let mut s = String::with_capacity(64 * 1024);
    s.push_str("#SCOTS:v0.2\n#TYPE:STATICCONTROLLER\n");
    let (ll, ur) = corners(state);
    grid_block(&mut s, "STATE_SPACE", state.dim(), &state.eta, &ll, &ur);
    let (ll, ur) = corners(input);
    grid_block(&mut s, "INPUT_SPACE", input.dim(), &input.eta, &ll, &ur);
    let n_x = state.len();
    let n_u = input.len();
    let _ = writeln!(
        s,
        "#TYPE:WINNINGDOMAIN\n#SCOTS:i (state) j_0 ... j_n (valid inputs)\n#MATRIX:DATA\n#BEGIN:{n_x} {n_u}"
    );
    for c in 0..n_x {
        if !game.winning[c] || target[c] {
            continue;
        }
        let ins = game.controller.inputs(0, c);
        if ins.is_empty() {
            continue;
        }
        let _ = write!(s, "{c} ");
        for u in ins {
            let _ = write!(s, "{u} ");
        }
        s.push('\n');
    }
    s.push_str("#END\n");
    s
}

/// Magic and format version of `abstraction.bin`.
pub const ABSTRACTION_MAGIC: &[u8; 8] = b"DDABSABS";
/// Format version of `abstraction.bin`.
pub const ABSTRACTION_VERSION: u32 = 1;

/// `abstraction.bin`: magic, u32 version, then the abstraction in bincode 2 with little-endian
/// fixed-width integers.
pub fn abstraction_bin(abs: &Abstraction) -> Result<Vec<u8>> {
    let cfg = bincode::config::standard()
        .with_little_endian()
        .with_fixed_int_encoding();
    let mut out = ABSTRACTION_MAGIC.to_vec();
    out.extend_from_slice(&ABSTRACTION_VERSION.to_le_bytes());
    out.extend(bincode::serde::encode_to_vec(abs, cfg).context("encoding the abstraction")?);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn g17_matches_c() {
        // values checked against printf("%.17g")
        assert_eq!(fmt_g17(0.005), "0.0050000000000000001");
        assert_eq!(fmt_g17(1.0), "1");
        assert_eq!(fmt_g17(2.0), "2");
        assert_eq!(fmt_g17(0.6525), "0.65249999999999997");
        assert_eq!(fmt_g17(-3.5), "-3.5");
        assert_eq!(fmt_g17(1e-5), "1.0000000000000001e-05");
        assert_eq!(fmt_g17(1e20), "1e+20");
        assert_eq!(fmt_g17(0.1), "0.10000000000000001");
    }
}
