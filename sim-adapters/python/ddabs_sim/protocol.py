"""ddabs wire protocol for Python: the envelope, the bincode layouts of the simulator messages and
the project's sample generator, written from docs/protocol.md alone (no Rust code involved)."""

import struct

import numpy as np

PROTOCOL_VERSION = 4
M64 = (1 << 64) - 1


def mix(z):
    """SplitMix64 finaliser of z + 0x9E3779B97F4A7C15."""
    z = (z + 0x9E3779B97F4A7C15) & M64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & M64
    return z ^ (z >> 31)


def key(seed, stream, cell, inp, index):
    return mix(mix(mix(mix(mix(seed) ^ stream) ^ cell) ^ inp) ^ index)


def word(k, j):
    return mix(k ^ (((j + 1) * 0xD1B54A32D192ED03) & M64))


def unit(w):
    return (w >> 11) * (1.0 / (1 << 53))


def point_in_box(k, lo, hi):
    return [lo[j] + unit(word(k, j)) * (hi[j] - lo[j]) for j in range(len(lo))]


# the generator on numpy arrays (uint64 arithmetic wraps modulo 2^64, as the document's)
_C1, _C2, _C3 = np.uint64(0x9E3779B97F4A7C15), np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_W = 0xD1B54A32D192ED03


def mix_array(z):
    """`mix` of every element of a uint64 array."""
    z = z + _C1
    z = (z ^ (z >> _S30)) * _C2
    z = (z ^ (z >> _S27)) * _C3
    return z ^ (z >> _S31)


def block_points(seed, stream, cell, inp, start, count, lo, hi):
    """The `count` points of a keyed block, samples start .. start + count - 1: a (count, d) array,
    bit for bit the points of `point_in_box(key(...))`."""
    base = np.uint64(mix(mix(mix(mix(seed) ^ stream) ^ cell) ^ inp))
    idx = np.arange(start, start + count, dtype=np.uint64)
    keys = mix_array(base ^ idx)
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    out = np.empty((count, len(lo)), dtype=np.float64)
    for j in range(len(lo)):
        w = mix_array(keys ^ np.uint64(((j + 1) * _W) & M64))
        u = (w >> _S11).astype(np.float64) * (1.0 / (1 << 53))
        out[:, j] = lo[j] + u * (hi[j] - lo[j])
    return out


class Reader:
    def __init__(self, data):
        self.data = data
        self.pos = 0

    def take(self, n):
        if self.pos + n > len(self.data):
            raise ValueError("message too short")
        b = self.data[self.pos:self.pos + n]
        self.pos += n
        return b

    def u32(self):
        return struct.unpack("<I", self.take(4))[0]

    def u64(self):
        return struct.unpack("<Q", self.take(8))[0]

    def f64(self):
        return struct.unpack("<d", self.take(8))[0]

    def string(self):
        n = self.u64()
        if n > len(self.data) - self.pos:
            raise ValueError("string longer than the message")
        return self.take(n).decode()

    def f64s(self):
        n = self.u64()
        if n > (len(self.data) - self.pos) // 8:
            raise ValueError("vector longer than the message")
        return np.frombuffer(self.take(8 * n), dtype="<f8").astype(np.float64)


def f64s(values):
    a = np.ascontiguousarray(values, dtype="<f8").ravel()
    return struct.pack("<Q", a.size) + a.tobytes()


def string(s):
    b = s.encode()
    return struct.pack("<Q", len(b)) + b


def decode_request(payload, strict=True, finite=True):
    """SimRequest: ("info", setup) | ("points", tau, options, xs, us, ws)
    | ("keyed", tau, options, seed, n, blocks); setup is a dict of the SimInfo fields, vectors
    are float64 numpy arrays. Raises ValueError on anything malformed (never reads past the end,
    never allocates more than the message holds)."""
    if len(payload) < 4:
        raise ValueError("shorter than the version prefix")
    version = struct.unpack("<I", payload[:4])[0]
    if version != PROTOCOL_VERSION:
        raise ValueError(
            "protocol version mismatch: the worker speaks version %d, this simulator speaks version %d; upgrade the %s"
            % (version, PROTOCOL_VERSION, "worker" if version < PROTOCOL_VERSION else "simulator"))
    r = Reader(payload[4:])
    tag = r.u32()
    if tag == 0:
        setup = dict(model=r.string(), state_dim=r.u32(), input_dim=r.u32(), dist_dim=r.u32())
        setup["tau"] = r.f64()
        setup["options"] = r.string()
        out = ("info", setup)
    elif tag == 1:
        tau, options = r.f64(), r.string()
        out = ("points", tau, options, r.f64s(), r.f64s(), r.f64s())
    elif tag == 2:
        tau, options = r.f64(), r.string()
        seed = r.u64()
        n = r.u32()
        blocks = []
        for _ in range(r.u64()):
            b = dict(stream=r.u64(), cell=r.u64(), input=r.u64(), start=r.u64(), count=r.u64())
            b["lo"] = r.f64s()
            b["hi"] = r.f64s()
            b["u"] = r.f64s()
            b["extra"] = r.f64s()
            blocks.append(b)
        out = ("keyed", tau, options, seed, n, blocks)
    else:
        raise ValueError("unknown request variant %d" % tag)
    if r.pos != len(r.data) and strict:
        raise ValueError("trailing bytes")
    if tag in (1, 2) and finite:
        arrays = out[3:] if tag == 1 else [a for b in out[5] for a in (b["lo"], b["hi"], b["u"], b["extra"])]
        if not np.isfinite(out[1]) or any(not np.all(np.isfinite(a)) for a in arrays):
            raise ValueError("a request with a non-finite number")
    return out


def encode_info(model, n, m, nw, tau, options="{}"):
    body = struct.pack("<I", 0) + string(model) + struct.pack("<IIId", n, m, nw, tau) + string(options)
    return struct.pack("<I", PROTOCOL_VERSION) + body


def encode_successors(values):
    return struct.pack("<I", PROTOCOL_VERSION) + struct.pack("<I", 1) + f64s(values)


def encode_error(message):
    return struct.pack("<I", PROTOCOL_VERSION) + struct.pack("<I", 2) + string(message)
