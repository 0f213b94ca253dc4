"""Tests of the ddabs_sim package: the sample generator against the project's test vectors, and
every answer of the server, request by request (no Zenoh needed)."""

import os
import struct
import sys
import unittest

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import ddabs_sim  # noqa: E402
from ddabs_sim import protocol as p  # noqa: E402

V = p.PROTOCOL_VERSION


def s(text):
    b = text.encode()
    return struct.pack("<Q", len(b)) + b


def v(values):
    return struct.pack("<Q", len(values)) + struct.pack("<%dd" % len(values), *values)


def info(model="lag", n=1, m=1, nw=1, tau=0.1, options="{}", version=V):
    return struct.pack("<II", version, 0) + s(model) + struct.pack("<IIId", n, m, nw, tau) + s(options)


def points(xs, us, ws, tau=0.1, options="{}"):
    return struct.pack("<II", V, 1) + struct.pack("<d", tau) + s(options) + v(xs) + v(us) + v(ws)


def keyed(seed, n, blocks, tau=0.1, options="{}"):
    out = struct.pack("<II", V, 2) + struct.pack("<d", tau) + s(options) + struct.pack("<QIQ", seed, n, len(blocks))
    for b in blocks:
        out += struct.pack("<QQQQQ", b["stream"], b["cell"], b["input"], b["start"], b["count"])
        out += v(b["lo"]) + v(b["hi"]) + v(b["u"]) + v(b["extra"])
    return out


def reply(data):
    version, tag = struct.unpack("<II", data[:8])
    assert version == V
    r = p.Reader(data[8:])
    if tag == 1:
        return "successors", r.f64s()
    if tag == 2:
        return "error", r.string()
    if tag == 0:
        return "info", (r.string(), r.u32(), r.u32(), r.u32(), r.f64(), r.string())
    raise AssertionError(tag)


def lag(x, u, w):
    return x + 0.1 * (u - x) + w


class Generator(unittest.TestCase):
    def test_vectors(self):
        # the vectors of docs/protocol.md and common/src/rng.rs
        k = p.key(42, 1, 7, 1, 0)
        self.assertEqual(p.mix(0), 0xE220A8397B1DCDAF)
        self.assertEqual(k, 0x571392CA9DB519A4)
        self.assertEqual(p.word(k, 0), 0x6A8513E5B70A8A5D)
        self.assertEqual(p.point_in_box(k, [0.0, -1.0], [1.0, 1.0]), [0.4160931049182556, -0.2741940348930354])

    def test_block_points_are_the_scalar_generator_bit_for_bit(self):
        lo, hi = [0.0, -1.0, 5.0], [1.0, 1.0, 5.5]
        got = p.block_points(42, 1, 7, 1, 3, 50, lo, hi)
        for i in range(50):
            want = p.point_in_box(p.key(42, 1, 7, 1, 3 + i), lo, hi)
            self.assertEqual([x.hex() for x in got[i]], [x.hex() for x in want])


class Answers(unittest.TestCase):
    def setUp(self):
        self.srv = ddabs_sim.Server(lag, "lag", 1, 1, 1, 0.1)

    def test_info(self):
        self.assertEqual(reply(self.srv.answer(info())), ("info", ("lag", 1, 1, 1, 0.1, "{}")))
        kind, msg = reply(self.srv.answer(info(model="other")))
        self.assertEqual(kind, "error")
        self.assertIn("serves model `lag`, not `other`", msg)

    def test_points_and_a_run_without_disturbance(self):
        kind, out = reply(self.srv.answer(points([1.0, 2.0], [0.0, 1.0], [0.5, 0.0])))
        self.assertEqual(kind, "successors")
        np.testing.assert_array_equal(out, lag(np.array([[1.0], [2.0]]), np.array([[0.0], [1.0]]), np.array([[0.5], [0.0]]))[:, 0])
        # n_w = 0: no ws, w = 0
        kind, out = reply(self.srv.answer(points([1.0], [0.0], [])))
        self.assertEqual((kind, list(out)), ("successors", [0.9]))
        # empty batch
        self.assertEqual(reply(self.srv.answer(points([], [], [])))[0], "successors")

    def test_keyed_with_and_without_disturbance(self):
        b = dict(stream=1, cell=7, input=0, start=0, count=20, lo=[0.0, -0.1], hi=[1.0, 0.1], u=[0.5], extra=[0.25, 0.0])
        kind, out = reply(self.srv.answer(keyed(9, 1, [b])))
        self.assertEqual(kind, "successors")
        pts = np.vstack([p.block_points(9, 1, 7, 0, 0, 20, b["lo"], b["hi"]), [[0.25, 0.0]]])
        np.testing.assert_array_equal(out, lag(pts[:, :1], np.full((21, 1), 0.5), pts[:, 1:])[:, 0])
        b = dict(b, lo=[0.0], hi=[1.0], extra=[])
        kind, out = reply(self.srv.answer(keyed(9, 1, [b])))
        pts = p.block_points(9, 1, 7, 0, 0, 20, [0.0], [1.0])
        np.testing.assert_array_equal(out, lag(pts, np.full((20, 1), 0.5), np.zeros((20, 1)))[:, 0])

    def test_refusals(self):
        cases = [
            (b"\x01", "shorter than the version prefix"),
            (info(version=V + 1), "protocol version mismatch"),
            (points([1.0], [0.0], [0.0], tau=0.2), "serves tau = 0.1 with options {} only; the run asks for tau = 0.2"),
            (points([1.0], [0.0], [0.0], options="{ steps = 5 }"), "the run asks for tau = 0.1, options { steps = 5 }"),
            (points([1.0, 2.0], [0.0], [0.0, 0.0]), "points of the wrong dimensions"),
            (points([1.0], [0.0], [0.0]) + b"x", "trailing bytes"),
            (points([1.0], [0.0], [0.0])[:-4], "longer than the message"),
            (keyed(1, 2, []), "keyed request for n = 2"),
            (keyed(1, 1, [dict(stream=0, cell=0, input=0, start=0, count=1, lo=[0.0, 0.0, 0.0], hi=[1.0, 1.0, 1.0], u=[0.0], extra=[])]), "keyed block of the wrong dimensions"),
            (keyed(1, 1, [dict(stream=0, cell=0, input=0, start=0, count=1 << 40, lo=[0.0], hi=[1.0], u=[0.0], extra=[])]), "more than 16777216 points"),
            (struct.pack("<II", V, 9), "unknown request variant 9"),
            # the silent points docs/protocol.md decides
            (keyed(1, 1, [dict(stream=0, cell=0, input=0, start=0, count=1, lo=[1.0, 0.0], hi=[0.5, 0.1], u=[0.0], extra=[])]), "lo above hi"),
            (keyed(1, 1, [dict(stream=0, cell=0, input=0, start=0, count=1, lo=[0.0, 0.0], hi=[1.0, 0.1], u=[0.0], extra=[]),
                          dict(stream=0, cell=0, input=0, start=0, count=1, lo=[0.0], hi=[1.0], u=[0.0], extra=[])]), "different sample dimensions"),
            (keyed(1, 1, [dict(stream=0, cell=0, input=0, start=(1 << 64) - 1, count=1, lo=[0.0], hi=[1.0], u=[0.0], extra=[])]), "beyond u64"),
            (keyed(1, 1, [dict(stream=0, cell=0, input=0, start=0, count=(1 << 23), lo=[0.0], hi=[1.0], u=[0.0], extra=[])]), "above the 67108864-byte message limit"),
            (points([float("nan")], [0.0], [0.0]), "non-finite"),
            (keyed(1, 1, [dict(stream=0, cell=0, input=0, start=0, count=1, lo=[0.0], hi=[float("inf")], u=[0.0], extra=[])]), "non-finite"),
        ]
        for payload, want in cases:
            kind, msg = reply(self.srv.answer(payload))
            self.assertEqual(kind, "error", want)
            self.assertIn(want, msg)

    def test_a_failing_or_misshaped_step_is_an_error(self):
        def boom(x, u, w):
            raise RuntimeError("diverged")

        kind, msg = reply(ddabs_sim.Server(boom, "lag", 1, 1, 1, 0.1).answer(points([1.0], [0.0], [0.0])))
        self.assertEqual((kind, msg), ("error", "step failed: RuntimeError: diverged"))
        kind, msg = reply(ddabs_sim.Server(lambda x, u, w: x[:, :0], "lag", 1, 1, 1, 0.1).answer(points([1.0], [0.0], [0.0])))
        self.assertIn("step returned shape (1, 0) for 1 points of dimension 1", msg)

    def test_bad_arguments(self):
        with self.assertRaises(ValueError):
            ddabs_sim.Server(lag, "no spaces", 1, 1, 1, 0.1)
        with self.assertRaises(ValueError):
            ddabs_sim.Server(lag, "lag", 1, 1, 1, 0.0)


if __name__ == "__main__":
    unittest.main()
