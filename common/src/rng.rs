//! The project's own counter-based sample generator, specified bit for bit so that any worker,
//! a replay, or a program in another language regenerates the same points.
//!
//! ```text
//! mix(z)      = SplitMix64 finaliser of z + 0x9E3779B97F4A7C15:
//!               z += 0x9E3779B97F4A7C15
//!               z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9
//!               z = (z ^ (z >> 27)) * 0x94D049BB133111EB
//!               z ^ (z >> 31)                          (all arithmetic wrapping, u64)
//! key(seed, stream, cell, input, index)
//!             = mix(mix(mix(mix(mix(seed) ^ stream) ^ cell) ^ input) ^ index)
//! word(key, j) = mix(key ^ (j + 1) * 0xD1B54A32D192ED03)  (coordinate j of the point)
//! unit(word)  = (word >> 11) * 2^-53                      (in [0, 1), exact in f64)
//! coordinate  = lo + unit * (hi - lo)                      (IEEE-754 double, round-to-nearest)
//! ```
//! `stream` separates the uses of the generator ([`Stream`]).

/// The purposes the generator serves; each has its own stream constant.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u64)]
pub enum Stream {
    /// Samples (x, w) of the nominal scenario growth bound.
    Nominal = 1,
    /// First draws of the pairwise (§5) bound.
    PairFirst = 2,
    /// Second draws of the pairwise bound.
    PairSecond = 3,
    /// Lipschitz estimation: base points.
    LipschitzBase = 4,
    /// Lipschitz estimation: offsets.
    LipschitzOffset = 5,
    /// Coordinate-wise Lipschitz estimation (the covering guarantee's M).
    CoordinateSlope = 6,
    /// Fresh validation samples (`ddabs falsify`), never seen by an LP.
    Validation = 7,
    /// Closed-loop falsification: initial states, disturbances, input choices.
    Falsify = 8,
}

/// The SplitMix64 finaliser.
#[inline]
pub fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The key of one sample.
#[inline]
pub fn key(seed: u64, stream: Stream, cell: u64, input: u64, index: u64) -> u64 {
    key_raw(seed, stream as u64, cell, input, index)
}

/// The part of [`key`] that does not depend on the sample index:
/// `key(seed, stream, cell, input, i) == key_at(prefix(seed, stream, cell, input), i)`.
#[inline]
pub fn prefix(seed: u64, stream: Stream, cell: u64, input: u64) -> u64 {
    mix(mix(mix(mix(seed) ^ stream as u64) ^ cell) ^ input)
}

/// The key of sample `index` from its [`prefix`].
#[inline]
pub fn key_at(prefix: u64, index: u64) -> u64 {
    mix(prefix ^ index)
}

/// The key of one sample with the stream given by its number.
#[inline]
pub fn key_raw(seed: u64, stream: u64, cell: u64, input: u64, index: u64) -> u64 {
    mix(mix(mix(mix(mix(seed) ^ stream) ^ cell) ^ input) ^ index)
}

/// The 64-bit word of coordinate `j` of a key.
#[inline]
pub fn word(key: u64, j: u64) -> u64 {
    mix(key ^ (j.wrapping_add(1)).wrapping_mul(0xD1B5_4A32_D192_ED03))
}

/// The u64 -> f64 mapping: the top 53 bits as a fraction in [0, 1).
#[inline]
pub fn unit(w: u64) -> f64 {
    (w >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Coordinate `j` of the point of `key` in the box: `lo + unit(word(key, j)) * (hi - lo)`.
#[inline]
pub fn coordinate(key: u64, j: usize, lo: f64, hi: f64) -> f64 {
    lo + unit(word(key, j as u64)) * (hi - lo)
}

/// Fills `out[j] = lo[j] + unit(word(key, j)) * (hi[j] - lo[j])`.
#[inline]
pub fn point_in_box(key: u64, lo: &[f64], hi: &[f64], out: &mut [f64]) {
    for j in 0..out.len() {
        out[j] = coordinate(key, j, lo[j], hi[j]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Test vectors, repeated in docs/protocol.md for other implementations.
    #[test]
    fn test_vectors() {
        assert_eq!(mix(0), 0xE220_A839_7B1D_CDAF);
        let k = key(42, Stream::Nominal, 7, 1, 0);
        assert_eq!(k, 0x5713_92CA_9DB5_19A4);
        assert_eq!(word(k, 0), 0x6A85_13E5_B70A_8A5D);
        assert_eq!(unit(word(k, 0)), 0.4160931049182556);
        let mut p = [0.0; 2];
        point_in_box(k, &[0.0, -1.0], &[1.0, 1.0], &mut p);
        assert_eq!(p, [0.4160931049182556, -0.2741940348930354]);
        let k2 = key(42, Stream::Nominal, 7, 1, 1);
        for i in [0, 1, 17, u64::MAX] {
            assert_eq!(
                key_at(prefix(42, Stream::PairSecond, 7, 1), i),
                key(42, Stream::PairSecond, 7, 1, i)
            );
        }
        assert_ne!(k, k2);
        let u = unit(word(k, 0));
        assert!((0.0..1.0).contains(&u));
        assert_eq!(unit(u64::MAX), 1.0 - 2f64.powi(-53));
        assert_eq!(unit(0), 0.0);
    }

    #[test]
    fn uniform_enough() {
        let mut hist = [0u32; 10];
        for i in 0..100_000u64 {
            let u = unit(word(key(1, Stream::Nominal, 0, 0, i), 0));
            hist[(u * 10.0) as usize] += 1;
        }
        for h in hist {
            assert!((h as i64 - 10_000).abs() < 500, "{hist:?}");
        }
    }
}
