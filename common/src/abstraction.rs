//! The finite abstraction: per (cell, input) a status and the post as a box of cell indices,
//! never explicit transition lists.
//!
//! Stored compactly (issue 28): a pair's status takes four bits, its post box two fields a
//! dimension — the lower corner as an offset from the pair's own cell (in cells) and the box's
//! extent (cells minus one), a byte each (`i8`, `u8`). A post that does not fit (an offset beyond
//! ±127 cells or an extent above 254 cells in some dimension) is kept whole in a side table, so
//! every post is represented exactly. When more than one post in 64 would go to the side table (a
//! fine grid whose posts travel far, as SCOTS's DC-DC example with a third of its posts more than
//! 127 cells away), every field takes two bytes instead (`i16`, `u16`). A 3-D run holds 6.5 bytes
//! a pair, a 4-D run 8.5 (12.5 and 16.5 with two-byte fields), against 25 and 33 with two `u32`
//! corners. The file form (the `Abstraction` of `abstraction.bin` versions 1 and 2: statuses, then
//! every lower corner, then every upper corner, as `u32`) is unchanged: [`Abstraction`]'s
//! `Serialize` writes it from the compact form and its `Deserialize` reads it back, checking
//! every size and box.

use crate::grid::{Grid, GridConvention};
use crate::growth::PairStatus;
use rayon::prelude::*;
use serde::ser::{SerializeSeq, SerializeStruct};
use serde::{Deserialize, Serialize, Serializer};
use std::collections::BTreeMap;

/// The largest value of an extent field of `fw` bytes, which in dimension 0 says "this post is
/// in the side table".
#[inline]
fn wide_mark(fw: usize) -> u32 {
    if fw == 1 {
        u8::MAX as u32
    } else {
        u16::MAX as u32
    }
}

/// The largest offset a field of `fw` bytes holds (either sign).
#[inline]
fn max_offset(fw: usize) -> i64 {
    if fw == 1 {
        i8::MAX as i64
    } else {
        i16::MAX as i64
    }
}

/// Statuses in the order of their four-bit codes (their numbers).
const STATUSES: [PairStatus; 6] = PairStatus::ALL;

fn code(s: PairStatus) -> u8 {
    s as u8
}

/// The abstraction of a run. Pair `p = cell * n_u + input`.
#[derive(Clone, Debug, Deserialize)]
#[serde(try_from = "AbstractionV1")]
pub struct Abstraction {
    /// State dimension.
    pub dim: usize,
    /// Number of cells.
    pub n_x: usize,
    /// Number of inputs.
    pub n_u: usize,
    /// Cells per dimension.
    pub n: Vec<u32>,
    /// Four bits a pair, pair `2i` in the low half of byte `i`.
    status: Vec<u8>,
    /// `2 dim fw` bytes a pair: per dimension the lower corner's offset from the cell (`i8` or
    /// `i16`) and the extent (`u8` or `u16`); unused for a pair that is not valid.
    posts: Vec<u8>,
    /// Bytes a field: 1, or 2 when one-byte fields sent too many posts to the side table.
    fw: usize,
    /// Posts too far or too large for the bytes: `lo` then `hi`, `2 dim` entries.
    wide: BTreeMap<usize, Box<[u32]>>,
}

/// Two abstractions are equal when they have the same grid, inputs, statuses and posts, however
/// each stores them (one- or two-byte fields, what is in the side table).
impl PartialEq for Abstraction {
    fn eq(&self, other: &Abstraction) -> bool {
        if (self.dim, self.n_x, self.n_u, &self.n) != (other.dim, other.n_x, other.n_u, &other.n) {
            return false;
        }
        let d = self.dim;
        let (mut a, mut b) = (vec![0u32; 2 * d], vec![0u32; 2 * d]);
        (0..self.pairs()).all(|p| {
            let s = self.status(p);
            if s != other.status(p) {
                return false;
            }
            if s != PairStatus::Valid {
                return true;
            }
            let (alo, ahi) = a.split_at_mut(d);
            self.post_into(p, alo, ahi);
            let (blo, bhi) = b.split_at_mut(d);
            other.post_into(p, blo, bhi);
            a == b
        })
    }
}

/// Cells of `grid` per chunk of a parallel fill (even, so that a chunk's statuses start on a byte).
const FILL_CELLS: usize = 1024;

impl Abstraction {
    /// An abstraction with every pair out of domain (to be filled).
    pub fn new(grid: &Grid, n_u: usize) -> Abstraction {
        let n_x = grid.len();
        let dim = grid.dim();
        let np = n_x * n_u;
        let ood = code(PairStatus::OutOfDomain);
        Abstraction {
            dim,
            n_x,
            n_u,
            n: grid.n.clone(),
            status: vec![ood | ood << 4; np.div_ceil(2)],
            posts: vec![0; np * 2 * dim],
            fw: 1,
            wide: BTreeMap::new(),
        }
    }

    /// Bytes of one pair's post fields.
    #[inline]
    fn stride(&self) -> usize {
        2 * self.dim * self.fw
    }

    /// Pair p's post fields.
    #[inline]
    fn bytes(&self, p: usize) -> &[u8] {
        let st = self.stride();
        &self.posts[p * st..(p + 1) * st]
    }

    /// Field `i` of a pair's bytes `b` (an offset at `2k`, an extent at `2k + 1`), as unsigned.
    #[inline]
    fn field(&self, b: &[u8], i: usize) -> u32 {
        if self.fw == 1 {
            b[i] as u32
        } else {
            u16::from_le_bytes([b[2 * i], b[2 * i + 1]]) as u32
        }
    }

    /// The offset of dimension k in a pair's bytes `b`.
    #[inline]
    fn offset(&self, b: &[u8], k: usize) -> i64 {
        if self.fw == 1 {
            b[2 * k] as i8 as i64
        } else {
            i16::from_le_bytes([b[4 * k], b[4 * k + 1]]) as i64
        }
    }

    /// Whether a pair's bytes `b` say its post is in the side table.
    #[inline]
    fn is_wide(&self, b: &[u8]) -> bool {
        self.dim > 0 && self.field(b, 1) == wide_mark(self.fw)
    }

    /// Bytes the abstraction holds per pair with one-byte fields (its arrays, not counting the
    /// side table; two-byte fields take `0.5 + 4 dim`).
    pub const fn bytes_per_pair(dim: usize) -> f64 {
        0.5 + 2.0 * dim as f64
    }

    /// Number of pairs.
    pub fn pairs(&self) -> usize {
        self.n_x * self.n_u
    }

    /// Status of pair p.
    #[inline]
    pub fn status(&self, p: usize) -> PairStatus {
        STATUSES[((self.status[p / 2] >> (4 * (p % 2))) & 0xF) as usize]
    }

    /// Every pair's status, in pair order.
    pub fn statuses(&self) -> impl Iterator<Item = PairStatus> + '_ {
        (0..self.pairs()).map(|p| self.status(p))
    }

    /// How many pairs have each status, indexed by the status's number ([`PairStatus::ALL`]).
    pub fn status_counts(&self) -> [usize; 6] {
        use rayon::prelude::*;
        (0..self.pairs())
            .into_par_iter()
            .with_min_len(1 << 14)
            .fold(
                || [0usize; 6],
                |mut c, p| {
                    c[self.status(p) as usize] += 1;
                    c
                },
            )
            .reduce(|| [0; 6], |a, b| std::array::from_fn(|i| a[i] + b[i]))
    }

    /// Whether pair p has a valid post.
    #[inline]
    pub fn valid(&self, p: usize) -> bool {
        self.status(p) == PairStatus::Valid
    }

    /// The cell coordinates of pair p's cell.
    #[inline]
    fn cell_coords(&self, p: usize, ci: &mut [u32]) {
        let mut rest = p / self.n_u;
        for (c, &nk) in ci.iter_mut().zip(&self.n) {
            *c = (rest % nk as usize) as u32;
            rest /= nk as usize;
        }
    }

    /// Writes the post corners of pair p (a valid pair) into `lo` and `hi` (`dim` entries each).
    pub fn post_into(&self, p: usize, lo: &mut [u32], hi: &mut [u32]) {
        let d = self.dim;
        let b = self.bytes(p);
        if self.is_wide(b) {
            let w = &self.wide[&p];
            lo.copy_from_slice(&w[..d]);
            hi.copy_from_slice(&w[d..]);
            return;
        }
        self.cell_coords(p, lo);
        for k in 0..d {
            let l = (lo[k] as i64 + self.offset(b, k)) as u32;
            lo[k] = l;
            hi[k] = l + self.field(b, 2 * k + 1);
        }
    }

    /// Calls `f(p, lo, hi)` for every valid pair of the cells `cells`, in pair order, with its
    /// post's corners (the cells' coordinates are stepped, not divided out pair by pair).
    pub fn for_each_valid_post(
        &self,
        cells: std::ops::Range<usize>,
        mut f: impl FnMut(usize, &[u32], &[u32]),
    ) {
        let d = self.dim;
        let (mut ci, mut lo, mut hi) = (vec![0u32; d], vec![0u32; d], vec![0u32; d]);
        if cells.is_empty() {
            return;
        }
        self.cell_coords(cells.start * self.n_u, &mut ci);
        for c in cells {
            for p in c * self.n_u..(c + 1) * self.n_u {
                if !self.valid(p) {
                    continue;
                }
                let b = self.bytes(p);
                if self.is_wide(b) {
                    self.post_into(p, &mut lo, &mut hi);
                } else {
                    for k in 0..d {
                        lo[k] = (ci[k] as i64 + self.offset(b, k)) as u32;
                        hi[k] = lo[k] + self.field(b, 2 * k + 1);
                    }
                }
                f(p, &lo, &hi);
            }
            for k in 0..d {
                ci[k] += 1;
                if ci[k] < self.n[k] {
                    break;
                }
                ci[k] = 0;
            }
        }
    }

    /// Post corners of pair p (allocating; [`Abstraction::post_into`] in loops).
    pub fn post(&self, p: usize) -> (Vec<u32>, Vec<u32>) {
        let (mut lo, mut hi) = (vec![0; self.dim], vec![0; self.dim]);
        self.post_into(p, &mut lo, &mut hi);
        (lo, hi)
    }

    /// Extent of pair p's post in dimension k, in cells minus one.
    #[inline]
    pub fn extent(&self, p: usize, k: usize) -> u32 {
        let b = self.bytes(p);
        if self.is_wide(b) {
            let w = &self.wide[&p];
            w[self.dim + k] - w[k]
        } else {
            self.field(b, 2 * k + 1)
        }
    }

    /// Number of cells in the post of pair p.
    pub fn post_volume(&self, p: usize) -> u64 {
        (0..self.dim)
            .map(|k| self.extent(p, k) as u64 + 1)
            .product()
    }

    /// Encodes a status and post of pair p into its four bits and bytes; returns the post when it
    /// belongs in the side table.
    fn encode(
        &self,
        p: usize,
        lo: &[u32],
        hi: &[u32],
        bytes: &mut [u8],
        ci: &mut [u32],
    ) -> Option<Box<[u32]>> {
        self.cell_coords(p, ci);
        let (d, fw) = (self.dim, self.fw);
        let m = max_offset(fw);
        let fits = (0..d).all(|k| {
            let off = lo[k] as i64 - ci[k] as i64;
            (-m..=m).contains(&off) && hi[k] - lo[k] < wide_mark(fw)
        });
        let put = |bytes: &mut [u8], i: usize, v: u32| {
            if fw == 1 {
                bytes[i] = v as u8;
            } else {
                bytes[2 * i..2 * i + 2].copy_from_slice(&(v as u16).to_le_bytes());
            }
        };
        if !fits {
            bytes.fill(0);
            put(bytes, 1, wide_mark(fw));
            return Some(lo.iter().chain(hi).copied().collect());
        }
        for k in 0..d {
            // two's complement in the field's width: `as u32` then truncation keeps the low bytes
            put(bytes, 2 * k, (lo[k] as i64 - ci[k] as i64) as u32);
            put(bytes, 2 * k + 1, hi[k] - lo[k]);
        }
        None
    }

    fn set_status(status: &mut [u8], p: usize, s: PairStatus) {
        let shift = 4 * (p % 2);
        let b = &mut status[p / 2];
        *b = (*b & !(0xF << shift)) | (code(s) << shift);
    }

    /// Sets pair p: `status`, and for a valid pair its post `[lo, hi]` (cell indices, inclusive;
    /// ignored for any other status).
    pub fn set(&mut self, p: usize, status: PairStatus, lo: &[u32], hi: &[u32]) {
        let (d, st) = (self.dim, self.stride());
        Abstraction::set_status(&mut self.status, p, status);
        self.wide.remove(&p);
        let mut bytes = vec![0u8; st];
        if status == PairStatus::Valid {
            let mut ci = vec![0u32; d];
            if let Some(w) = self.encode(p, lo, hi, &mut bytes, &mut ci) {
                self.wide.insert(p, w);
            }
        }
        self.posts[p * st..(p + 1) * st].copy_from_slice(&bytes);
    }

    /// Sets every pair, in parallel on the current rayon pool: `f(p, lo, hi)` gives pair p's
    /// status and, when valid, writes its post into `lo` and `hi`. The result does not depend on
    /// the pool's size.
    ///
    /// Two-byte fields are chosen when more than one pair in 64 would have its post in the side
    /// table with one-byte fields: judged first on every 61st pair (so `f` may be called twice
    /// for a pair and must give the same answer), and if the whole fill still sends too many
    /// there, by encoding every post again ([`Abstraction::widen`]).
    pub fn fill(&mut self, f: impl Fn(usize, &mut [u32], &mut [u32]) -> PairStatus + Sync) {
        let all = 0..self.pairs();
        if self.fw == 1 && self.far_in_sample(all.clone(), &f) {
            self.set_width(2);
        }
        self.fill_with(all, f);
        self.widen_if_far();
    }

    /// [`Abstraction::fill`] from data that come a part at a time (growth bounds read back from
    /// a file): `load(range)` gives the data of the pairs of `range` (consecutive ranges of about
    /// `chunk` pairs, in order, each loaded once), and `f(data, p, lo, hi)` pair p's status and
    /// post from them. The field width is judged on every 61st pair of the first part (the
    /// posts encoded again at the end if the whole fill sends too many to the side table), so
    /// the abstraction equals [`Abstraction::fill`]'s; only its storage may differ.
    pub fn fill_chunked<T: Sync, E>(
        &mut self,
        chunk: usize,
        mut load: impl FnMut(std::ops::Range<usize>) -> Result<T, E>,
        f: impl Fn(&T, usize, &mut [u32], &mut [u32]) -> PairStatus + Sync,
    ) -> Result<(), E> {
        let block = FILL_CELLS * self.n_u.max(1);
        let step = chunk.div_ceil(block).max(1) * block;
        let np = self.pairs();
        for start in (0..np).step_by(step) {
            let range = start..(start + step).min(np);
            let data = load(range.clone())?;
            let g = |p: usize, lo: &mut [u32], hi: &mut [u32]| f(&data, p, lo, hi);
            if start == 0 && self.fw == 1 && self.far_in_sample(range.clone(), &g) {
                self.set_width(2);
            }
            self.fill_with(range, g);
        }
        self.widen_if_far();
        Ok(())
    }

    /// Every field `fw` bytes wide, every post cleared (to be filled).
    fn set_width(&mut self, fw: usize) {
        self.fw = fw;
        self.posts = vec![0; self.pairs() * self.stride()];
        self.wide.clear();
    }

    /// Two-byte fields when the one-byte ones sent more than one post in 64 to the side table.
    fn widen_if_far(&mut self) {
        if self.fw == 1 && self.wide.len() > self.pairs() / 64 {
            self.widen();
        }
    }

    /// Whether more than one in 64 of every 61st pair of `range` has a post that one-byte fields
    /// don't hold.
    fn far_in_sample(
        &self,
        range: std::ops::Range<usize>,
        f: &(impl Fn(usize, &mut [u32], &mut [u32]) -> PairStatus + Sync),
    ) -> bool {
        const EVERY: usize = 61;
        let d = self.dim;
        let sampled = range.len().div_ceil(EVERY);
        let far = (0..sampled)
            .into_par_iter()
            .with_min_len(1024)
            .map_init(
                || {
                    (
                        vec![0u32; d],
                        vec![0u32; d],
                        vec![0u32; d],
                        vec![0u8; self.stride()],
                    )
                },
                |(lo, hi, ci, bytes), i| {
                    let p = range.start + i * EVERY;
                    f(p, lo, hi) == PairStatus::Valid && self.encode(p, lo, hi, bytes, ci).is_some()
                },
            )
            .filter(|&far| far)
            .count();
        far > sampled / 64
    }

    /// Every post again with two-byte fields: the same posts (decoded and encoded anew), most
    /// of the side table's back in the fields.
    fn widen(&mut self) {
        let old = std::mem::replace(
            self,
            Abstraction {
                dim: self.dim,
                n_x: self.n_x,
                n_u: self.n_u,
                n: self.n.clone(),
                status: Vec::new(),
                posts: vec![0; self.pairs() * 4 * self.dim],
                fw: 2,
                wide: BTreeMap::new(),
            },
        );
        self.fill_with(0..old.pairs(), |p, lo, hi| {
            let s = old.status(p);
            if s == PairStatus::Valid {
                old.post_into(p, lo, hi);
            }
            s
        });
    }

    /// Sets the pairs of `range` (starting at a multiple of `FILL_CELLS · n_u`) with `f`, on
    /// the pool.
    fn fill_with(
        &mut self,
        range: std::ops::Range<usize>,
        f: impl Fn(usize, &mut [u32], &mut [u32]) -> PairStatus + Sync,
    ) {
        let d = self.dim;
        let n_u = self.n_u;
        let stride = self.stride();
        let chunk = FILL_CELLS * n_u;
        debug_assert!(range.start.is_multiple_of(chunk.max(1)));
        let ood = code(PairStatus::OutOfDomain);
        self.status.resize(self.pairs().div_ceil(2), ood | ood << 4);
        self.wide.retain(|p, _| !range.contains(p));
        let mut status = std::mem::take(&mut self.status);
        let mut posts = std::mem::take(&mut self.posts);
        let this = &*self;
        let (first, last) = (range.start, range.end);
        let wide: Vec<Vec<(usize, Box<[u32]>)>> = status[first / 2..last.div_ceil(2)]
            .par_chunks_mut((chunk / 2).max(1))
            .zip(posts[first * stride..last * stride].par_chunks_mut((chunk * stride).max(1)))
            .enumerate()
            .map(|(i, (st, po))| {
                let (mut lo, mut hi, mut ci) = (vec![0u32; d], vec![0u32; d], vec![0u32; d]);
                let mut wide = Vec::new();
                let from = first + i * chunk;
                let to = (from + chunk).min(last);
                for p in from..to {
                    let s = f(p, &mut lo, &mut hi);
                    Abstraction::set_status(st, p - from, s);
                    let bytes = &mut po[(p - from) * stride..(p - from + 1) * stride];
                    bytes.fill(0);
                    if s == PairStatus::Valid {
                        if let Some(w) = this.encode(p, &lo, &hi, bytes, &mut ci) {
                            wide.push((p, w));
                        }
                    }
                }
                wide
            })
            .collect();
        self.status = status;
        self.posts = posts;
        self.wide.extend(wide.into_iter().flatten());
    }

    /// Posts kept whole in the side table (too far from their cell or too large for the bytes).
    pub fn wide_posts(&self) -> usize {
        self.wide.len()
    }

    /// Number of valid pairs.
    pub fn valid_pairs(&self) -> usize {
        use rayon::prelude::*;
        (0..self.pairs())
            .into_par_iter()
            .with_min_len(1 << 14)
            .filter(|&p| self.valid(p))
            .count()
    }

    /// Number of explicit transitions the posts stand for (sum of post volumes of valid pairs).
    pub fn transitions(&self) -> u64 {
        use rayon::prelude::*;
        (0..self.pairs())
            .into_par_iter()
            .with_min_len(1 << 14)
            .filter(|&p| self.valid(p))
            .map(|p| self.post_volume(p))
            .sum()
    }

    /// Calls `f(cell)` for every cell of the post of pair p.
    pub fn for_each_post_cell(&self, p: usize, strides: &[u64], mut f: impl FnMut(usize)) {
        let d = self.dim;
        let mut inline = [0u32; 24];
        let mut heap;
        let buf: &mut [u32] = if d <= 8 {
            &mut inline[..3 * d]
        } else {
            heap = vec![0u32; 3 * d];
            &mut heap
        };
        let (lo, rest) = buf.split_at_mut(d);
        let (hi, idx) = rest.split_at_mut(d);
        self.post_into(p, lo, hi);
        idx.copy_from_slice(lo);
        loop {
            let id: u64 = idx.iter().zip(strides).map(|(&i, &s)| i as u64 * s).sum();
            f(id as usize);
            let mut k = 0;
            loop {
                if k == d {
                    return;
                }
                if idx[k] < hi[k] {
                    idx[k] += 1;
                    break;
                }
                idx[k] = lo[k];
                k += 1;
            }
        }
    }
}

/// A sequence of `len` items made on the fly (the file form's long arrays).
struct Seq<F>(usize, F);

impl<T: Serialize, F: Fn(usize) -> T> Serialize for Seq<F> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut seq = s.serialize_seq(Some(self.0))?;
        for i in 0..self.0 {
            seq.serialize_element(&(self.1)(i))?;
        }
        seq.end()
    }
}

/// Every pair's lower (or upper) corner in pair order, zeros for a pair that is not valid.
struct Corners<'a>(&'a Abstraction, bool);

impl Serialize for Corners<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let a = self.0;
        let d = a.dim;
        let mut seq = s.serialize_seq(Some(a.pairs() * d))?;
        let (mut lo, mut hi) = (vec![0u32; d], vec![0u32; d]);
        for p in 0..a.pairs() {
            if a.valid(p) {
                a.post_into(p, &mut lo, &mut hi);
            } else {
                lo.fill(0);
                hi.fill(0);
            }
            for v in if self.1 { &hi } else { &lo } {
                seq.serialize_element(v)?;
            }
        }
        seq.end()
    }
}

impl Serialize for Abstraction {
    /// The file form: `dim`, `n_x`, `n_u`, `n`, a status per pair, every pair's lower corner,
    /// every pair's upper corner (zeros for a pair that is not valid).
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut st = s.serialize_struct("Abstraction", 7)?;
        st.serialize_field("dim", &self.dim)?;
        st.serialize_field("n_x", &self.n_x)?;
        st.serialize_field("n_u", &self.n_u)?;
        st.serialize_field("n", &self.n)?;
        st.serialize_field("status", &Seq(self.pairs(), |p| self.status(p)))?;
        st.serialize_field("post_lo", &Corners(self, false))?;
        st.serialize_field("post_hi", &Corners(self, true))?;
        st.end()
    }
}

/// The file form of [`Abstraction`] as read.
#[derive(Deserialize)]
struct AbstractionV1 {
    dim: usize,
    n_x: usize,
    n_u: usize,
    n: Vec<u32>,
    status: Vec<PairStatus>,
    post_lo: Vec<u32>,
    post_hi: Vec<u32>,
}

impl TryFrom<AbstractionV1> for Abstraction {
    type Error = String;

    fn try_from(v: AbstractionV1) -> Result<Abstraction, String> {
        let cells =
            v.n.iter()
                .try_fold(1usize, |a, &c| a.checked_mul(c as usize));
        let pairs = v.n_x.checked_mul(v.n_u);
        let corners = pairs.and_then(|p| p.checked_mul(v.dim));
        if v.n.len() != v.dim
            || cells != Some(v.n_x)
            || pairs != Some(v.status.len())
            || corners != Some(v.post_lo.len())
            || corners != Some(v.post_hi.len())
        {
            return Err("the abstraction's sizes do not agree".into());
        }
        let d = v.dim;
        let ood = code(PairStatus::OutOfDomain);
        let mut a = Abstraction {
            dim: d,
            n_x: v.n_x,
            n_u: v.n_u,
            n: v.n,
            status: vec![ood | ood << 4; v.status.len().div_ceil(2)],
            posts: vec![0; v.status.len() * 2 * d],
            fw: 1,
            wide: BTreeMap::new(),
        };
        if let Some(p) = (0..v.status.len()).find(|&p| {
            let (lo, hi) = (
                &v.post_lo[p * d..(p + 1) * d],
                &v.post_hi[p * d..(p + 1) * d],
            );
            v.status[p] == PairStatus::Valid && !(0..d).all(|k| lo[k] <= hi[k] && hi[k] < a.n[k])
        }) {
            return Err(format!("pair {p}'s post lies outside the grid"));
        }
        a.fill(|p, lo, hi| {
            lo.copy_from_slice(&v.post_lo[p * d..(p + 1) * d]);
            hi.copy_from_slice(&v.post_hi[p * d..(p + 1) * d]);
            v.status[p]
        });
        Ok(a)
    }
}

/// The cells a post box `[center - radius, center + radius]` meets, or `None` when it leaves
/// the domain:
/// - `tile` grids: the post must lie inside X = [lb, ub] (closed);
/// - `scots` grids: SCOTS's rule, out when it reaches `first - eta/2` or `last + eta/2`.
pub fn post_cells(
    grid: &Grid,
    center: &[f64],
    radius: &[f64],
    lo: &mut [u32],
    hi: &mut [u32],
) -> bool {
    for k in 0..grid.dim() {
        let plo = center[k] - radius[k];
        let phi = center[k] + radius[k];
        if !(plo.is_finite() && phi.is_finite()) {
            return false;
        }
        match grid.convention {
            GridConvention::Tile => {
                if plo < grid.lb[k] || phi > grid.ub[k] {
                    return false;
                }
            }
            GridConvention::Scots => {
                let first = grid.first[k] - 0.5 * grid.eta[k];
                let last = grid.first[k] + (grid.n[k] as f64 - 0.5) * grid.eta[k];
                if plo <= first || phi >= last {
                    return false;
                }
            }
        }
    }
    // only once every dimension is inside: a post outside in dimension 1 is out of domain even
    // when it meets no cell in dimension 0
    for k in 0..grid.dim() {
        match grid.cells_meeting_dim(k, center[k] - radius[k], center[k] + radius[k]) {
            Some((l, h)) => (lo[k], hi[k]) = (l, h),
            None => return false,
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn posts_and_domain() {
        let g = Grid::new(GridConvention::Tile, &[0.0, 0.0], &[1.0, 1.0], &[0.1, 0.1]).unwrap();
        let (mut lo, mut hi) = ([0u32; 2], [0u32; 2]);
        assert!(post_cells(
            &g,
            &[0.55, 0.55],
            &[0.05, 0.01],
            &mut lo,
            &mut hi
        ));
        assert_eq!((lo, hi), ([4, 5], [6, 5]));
        assert!(!post_cells(
            &g,
            &[0.98, 0.5],
            &[0.05, 0.01],
            &mut lo,
            &mut hi
        ));
        let mut a = Abstraction::new(&g, 2);
        a.set(3, PairStatus::Valid, &[4, 5], &[6, 5]);
        assert_eq!(a.post_volume(3), 3);
        let mut cells = vec![];
        a.for_each_post_cell(3, &[1, 10], |c| cells.push(c));
        assert_eq!(cells, vec![54, 55, 56]);
        assert_eq!(a.valid_pairs(), 1);
        assert_eq!(a.transitions(), 3);
    }

    /// The layout `abstraction.bin` version 1 wrote (two `u32` corners a pair), as an oracle.
    #[derive(Serialize)]
    struct PlainV1 {
        dim: usize,
        n_x: usize,
        n_u: usize,
        n: Vec<u32>,
        status: Vec<PairStatus>,
        post_lo: Vec<u32>,
        post_hi: Vec<u32>,
    }

    fn cfg() -> impl bincode::config::Config {
        bincode::config::standard()
            .with_little_endian()
            .with_fixed_int_encoding()
    }

    /// Every post is kept exactly, near ones in bytes and far or large ones in the side table,
    /// with one-byte fields when few posts are far and two-byte fields when many are; the file
    /// form is byte for byte the plain one and reads back to the same abstraction.
    #[test]
    fn compact_posts_are_exact_and_the_file_form_is_version_1() {
        // one post in 400 far from its cell (one-byte fields), then one in 2 (two-byte fields)
        for (far_in, fw) in [(400u32, 1usize), (2, 2)] {
            compact_posts_round_trip(far_in, fw);
        }
    }

    fn compact_posts_round_trip(far_in: u32, fw: usize) {
        let g = Grid::new(
            GridConvention::Tile,
            &[0.0, 0.0, 0.0],
            &[400.0, 3.0, 2.0],
            &[1.0, 1.0, 1.0],
        )
        .unwrap();
        let n_u = 3;
        let np = g.len() * n_u;
        let mut s = 7u64;
        let mut next = |m: u32| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 33) % m as u64) as u32
        };
        let mut plain = PlainV1 {
            dim: 3,
            n_x: g.len(),
            n_u,
            n: g.n.clone(),
            status: vec![],
            post_lo: vec![0; np * 3],
            post_hi: vec![0; np * 3],
        };
        let mut ci = [0u32; 3];
        for p in 0..np {
            let st = STATUSES[next(12).min(5) as usize * (next(2) as usize)];
            plain.status.push(st);
            if st == PairStatus::Valid {
                let far = next(far_in) == 0;
                let mut rest = p / n_u;
                for k in 0..3 {
                    ci[k] = (rest % g.n[k] as usize) as u32;
                    rest /= g.n[k] as usize;
                    let lo = if far {
                        next(g.n[k])
                    } else {
                        (ci[k] + next(7)).saturating_sub(3).min(g.n[k] - 1)
                    };
                    let room = g.n[k] - lo;
                    plain.post_lo[p * 3 + k] = lo;
                    plain.post_hi[p * 3 + k] = lo + next(if far { room } else { room.min(4) });
                }
            }
        }
        let mut a = Abstraction::new(&g, n_u);
        for p in 0..np {
            let (lo, hi) = (
                &plain.post_lo[p * 3..p * 3 + 3],
                &plain.post_hi[p * 3..p * 3 + 3],
            );
            a.set(p, plain.status[p], lo, hi);
        }
        assert!(a.wide_posts() > 0, "some posts are far from their cell");
        assert!(a.wide_posts() < a.valid_pairs(), "and some are near");
        // a filled abstraction is the same, whatever the pool
        let mut b = Abstraction::new(&g, n_u);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        pool.install(|| {
            b.fill(|p, lo, hi| {
                lo.copy_from_slice(&plain.post_lo[p * 3..p * 3 + 3]);
                hi.copy_from_slice(&plain.post_hi[p * 3..p * 3 + 3]);
                plain.status[p]
            })
        });
        assert_eq!(b.fw, fw, "one far post in {far_in}");
        if fw == 2 {
            assert_eq!(b.wide_posts(), 0, "two-byte fields hold every post here");
        }
        assert_eq!(a, b);
        // filled a part at a time (growth bounds read back from a file): the same, whatever the
        // parts' size, each part loaded once and in order
        let mut c = Abstraction::new(&g, n_u);
        for chunk in [1usize, 5000, np] {
            let mut next_start = 0;
            pool.install(|| {
                c.fill_chunked(
                    chunk,
                    |r| {
                        assert_eq!(r.start, next_start, "parts in order");
                        next_start = r.end;
                        Ok::<_, ()>(r)
                    },
                    |r, p, lo, hi| {
                        assert!(r.contains(&p), "pair {p} from its own part {r:?}");
                        lo.copy_from_slice(&plain.post_lo[p * 3..p * 3 + 3]);
                        hi.copy_from_slice(&plain.post_hi[p * 3..p * 3 + 3]);
                        plain.status[p]
                    },
                )
            })
            .unwrap();
            assert_eq!(next_start, np, "every pair");
            assert_eq!(c.fw, fw, "one far post in {far_in}, parts of {chunk}");
            assert_eq!(a, c, "parts of {chunk}");
        }
        let c = &c;
        for x in [&a, &b, c] {
            for p in 0..np {
                assert_eq!(x.status(p), plain.status[p]);
                if x.valid(p) {
                    let (lo, hi) = x.post(p);
                    assert_eq!(lo, &plain.post_lo[p * 3..p * 3 + 3], "pair {p}");
                    assert_eq!(hi, &plain.post_hi[p * 3..p * 3 + 3], "pair {p}");
                    let vol: u64 = (0..3).map(|k| (hi[k] - lo[k] + 1) as u64).product();
                    assert_eq!(x.post_volume(p), vol);
                }
            }
            let mut seen = 0;
            x.for_each_valid_post(0..x.n_x, |p, lo, hi| {
                assert_eq!((lo.to_vec(), hi.to_vec()), x.post(p));
                seen += 1;
            });
            assert_eq!(seen, x.valid_pairs());
        }
        for x in [&a, &b] {
            let bytes = bincode::serde::encode_to_vec(x, cfg()).unwrap();
            assert_eq!(bytes, bincode::serde::encode_to_vec(&plain, cfg()).unwrap());
            let (back, _): (Abstraction, usize) =
                bincode::serde::decode_from_slice(&bytes, cfg()).unwrap();
            assert_eq!(&back, x);
        }
    }

    /// A file whose sizes disagree or whose post leaves the grid is refused, not trusted.
    #[test]
    fn a_damaged_file_form_is_refused() {
        let good = || PlainV1 {
            dim: 1,
            n_x: 4,
            n_u: 1,
            n: vec![4],
            status: vec![PairStatus::Valid; 4],
            post_lo: vec![0, 1, 2, 3],
            post_hi: vec![1, 2, 3, 3],
        };
        let read = |v: &PlainV1| {
            let bytes = bincode::serde::encode_to_vec(v, cfg()).unwrap();
            bincode::serde::decode_from_slice::<Abstraction, _>(&bytes, cfg()).map(|r| r.0)
        };
        assert_eq!(read(&good()).unwrap().post(1), (vec![1], vec![2]));
        let mut v = good();
        v.post_hi[3] = 4;
        assert!(read(&v).is_err(), "a post beyond the grid");
        let mut v = good();
        v.post_lo[2] = 3;
        v.post_hi[2] = 2;
        assert!(read(&v).is_err(), "lo above hi");
        let mut v = good();
        v.n_x = 5;
        assert!(read(&v).is_err(), "cells and n disagree");
        let mut v = good();
        v.status.pop();
        assert!(read(&v).is_err(), "a status short");
    }
}
