//! Cross-crate tests of ddabs live in `tests/tests/`: the data-driven growth bounds of the linear
//! built-in models against exact reachable sets (matrix exponential), and the Lipschitz estimate
//! against the exact constant. Process-level tests of the `ddabs` binary live next to it in
//! `coordinator/tests/`.
