"""An independent decoder of the messages a worker exchanges with a coordinator, written from
docs/protocol.md alone ("Encoding", "Messages"): it reads a stream of records (u32 length, u8
kind: 0 RunParams, 1 WorkReply, 2 TaskResult, then the payload with its version prefix) and prints
one JSON object per record, every f64 as the integer of its IEEE-754 bits (exact, and NaN-safe),
enum variants by the names the document lists in index order. Any byte left over, a length past
the end or an unknown variant is an error (exit 1)."""

import json
import struct
import sys

VERSION = 4


class Reader:
    def __init__(self, data):
        self.data, self.pos = data, 0

    def take(self, n):
        if n < 0 or self.pos + n > len(self.data):
            raise ValueError("a length past the end of the message at byte %d" % self.pos)
        out = self.data[self.pos:self.pos + n]
        self.pos += n
        return out

    def unpack(self, fmt):
        return struct.unpack("<" + fmt, self.take(struct.calcsize("<" + fmt)))[0]

    def u8(self): return self.unpack("B")
    def u16(self): return self.unpack("H")
    def u32(self): return self.unpack("I")
    def u64(self): return self.unpack("Q")
    def f64(self): return self.unpack("Q")  # the bits

    def boolean(self):
        v = self.u8()
        if v not in (0, 1):
            raise ValueError("bool %d" % v)
        return v == 1

    def string(self):
        return self.take(self.u64()).decode("utf-8")

    def vec(self, item):
        n = self.u64()
        if n > len(self.data) - self.pos:  # every element takes at least one byte
            raise ValueError("a vector of %d elements in %d bytes" % (n, len(self.data) - self.pos))
        return [item() for _ in range(n)]

    def f64s(self):
        return self.vec(self.f64)

    def option(self, item):
        tag = self.u8()
        if tag == 0:
            return None
        if tag == 1:
            return item()
        raise ValueError("option tag %d" % tag)

    def variant(self, names):
        i = self.u32()
        if i >= len(names):
            raise ValueError("variant %d of %s" % (i, names))
        return names[i]


def grid(r):
    return dict(convention=r.variant(["Tile", "Scots"]), lb=r.f64s(), ub=r.f64s(), eta=r.f64s(),
                first=r.f64s(), n=r.vec(r.u32), nn=r.vec(r.u64))


def cover_terms(r):
    return dict(shrink=r.f64s(), padding=r.f64s(), m=r.f64s())


def growth_params(r):
    return dict(form=r.variant(["Constant", "Affine"]), objective=r.variant(["Radius", "Paper"]),
                radius_mode=r.variant(["Theorem", "Paper"]), gamma=r.f64(), lipschitz=r.f64(),
                theta_max=r.f64s(), cell_radius=r.f64s(), weight_radius=r.f64s(),
                cover=r.option(lambda: cover_terms(r)))


def sampling(r):
    return dict(seed=r.u64(), grid=grid(r), inputs=r.vec(r.f64s), w_bar=r.f64s(), samples=r.u64(),
                growth=r.vec(lambda: growth_params(r)),
                cover=r.option(lambda: dict(counts=r.vec(r.u32), half_spacing=r.f64s())),
                pairwise=r.boolean())


def run_params(r):
    return dict(run=r.string(), revision=r.u32(), model=r.string(), sampling=sampling(r),
                lipschitz=dict(lo=r.f64s(), hi=r.f64s(), batches=r.u32(), pairs_per_batch=r.u32(),
                               delta=r.f64(), coordinate=r.boolean()),
                record=r.option(lambda: dict(dir=r.string(), samples=r.boolean(), zstd=r.boolean())),
                tau=r.f64(), options=r.string())


def task(r):
    out = dict(id=r.u64(), revision=r.u32(), lease_ms=r.u64(), lease=r.take(16).hex(),
               avoid_sims=r.vec(r.string), banned_sims=r.vec(r.string))
    kind = r.variant(["Bounds", "Lipschitz"])
    if kind == "Bounds":
        out["kind"] = dict(Bounds=dict(pairs=r.vec(lambda: [r.u32(), r.u32()])))
    else:
        out["kind"] = dict(Lipschitz=dict(input=r.u32(), **{"from": r.u32()}, to=r.u32()))
    return out


def work_reply(r):
    v = r.variant(["Task", "Wait", "Done"])
    if v == "Task":
        return dict(Task=task(r))
    if v == "Wait":
        return dict(Wait=r.u32())
    return "Done"


def growth_bound(r):
    return dict(status=r.variant(["Valid", "OutOfDomain", "LpFailed", "ThetaBound", "NonFinite", "NotSampled"]),
                center=r.f64s(), radius=r.f64s(), theta1=r.f64s(), theta2=r.f64s(), max_slope=r.f64(),
                method=r.variant(["ClosedForm", "Simplex", "Clarabel"]), detail=r.option(r.string),
                m_refuted=r.option(lambda: dict(k=r.u16(), j=r.u16(), slope=r.f64(), m=r.f64(),
                                                points=[r.f64s(), r.f64s()])))


def task_result(r):
    out = dict(task=r.u64(), lease=r.take(16).hex(), revision=r.u32(), worker=r.string(),
               simulations=r.u64(), sims=r.vec(r.string))
    body = r.variant(["Bounds", "Lipschitz", "Failed"])
    if body == "Bounds":
        out["body"] = dict(Bounds=r.vec(lambda: dict(cell=r.u32(), input=r.u32(), bound=growth_bound(r))))
    elif body == "Lipschitz":
        out["body"] = dict(Lipschitz=r.f64s())
    else:
        out["body"] = dict(Failed=dict(message=r.string(), fatal=r.boolean()))
    return out


def main(path):
    data = open(path, "rb").read()
    pos = 0
    while pos < len(data):
        length, kind = struct.unpack("<IB", data[pos:pos + 5])
        payload = data[pos + 5:pos + 5 + length]
        pos += 5 + length
        if len(payload) != length:
            raise ValueError("a record cut short")
        if struct.unpack("<I", payload[:4])[0] != VERSION:
            raise ValueError("protocol version %d" % struct.unpack("<I", payload[:4])[0])
        r = Reader(payload[4:])
        value = [run_params, work_reply, task_result][kind](r)
        if r.pos != len(r.data):
            raise ValueError("%d trailing bytes" % (len(r.data) - r.pos))
        print(json.dumps(value, sort_keys=True))


if __name__ == "__main__":
    main(sys.argv[1])
