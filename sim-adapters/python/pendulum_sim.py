#!/usr/bin/env python3
"""A ddabs simulator adapter in Python: a damped pendulum served over Zenoh with the official
`eclipse-zenoh` package, speaking the protocol of docs/protocol.md.

    theta'' = -(g/l) sin(theta) - b theta' + u + w,  state (theta, omega), input u, disturbance w
    tau = 0.1 by default, RK4 with 10 steps

Usage: python3 pendulum_sim.py --connect tcp/127.0.0.1:7447 [--model pendulum] [--tau 0.1]
"""

import argparse
import math
import os
import signal
import sys
import threading

import zenoh

import ddabs_protocol as proto

G_OVER_L = 9.81
DAMPING = 0.1


def step(x, u, w, tau, steps=10):
    th, om = x
    h = tau / steps

    def f(a, b):
        return b, -G_OVER_L * math.sin(a) - DAMPING * b + u + w

    for _ in range(steps):
        k1 = f(th, om)
        k2 = f(th + 0.5 * h * k1[0], om + 0.5 * h * k1[1])
        k3 = f(th + 0.5 * h * k2[0], om + 0.5 * h * k2[1])
        k4 = f(th + h * k3[0], om + h * k3[1])
        th += h / 6.0 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        om += h / 6.0 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    return th, om


def answer(model, tau, payload):
    try:
        req = proto.decode_request(payload)
    except (ValueError, OverflowError) as e:
        return proto.encode_error(str(e))
    if req[0] == "info":
        if req[1]["model"] != model:
            return proto.encode_error("this simulator serves model `%s`, not `%s`" % (model, req[1]["model"]))
        # answer with what this simulator serves; the worker compares it with what it asked
        return proto.encode_info(model, 2, 1, 1, tau, "{}")
    # this simulator serves one tau and no options: refuse anything else
    if req[1] != tau or req[2] != "{}":
        return proto.encode_error("this pendulum serves tau = %r with options {} only; asked for tau = %r, options %s"
                                  % (tau, req[1], req[2]))
    out = []
    if req[0] == "points":
        _, _, _, xs, us, ws = req
        k = len(xs) // 2
        if not ws and k:
            ws = [0.0] * k  # a run without [disturbance] (n_w = 0): w = 0
        if len(xs) != 2 * k or len(us) != k or len(ws) != k:
            return proto.encode_error("points of the wrong dimensions for the pendulum (n = 2, m = 1, n_w = 1)")
        for i in range(k):
            out.extend(step((xs[2 * i], xs[2 * i + 1]), us[i], ws[i], tau))
        return proto.encode_successors(out)
    _, _, _, seed, n, blocks = req
    if n != 2:
        return proto.encode_error("the pendulum has 2 state coordinates, not %d" % n)
    for b in blocks:
        # d = n + n_w: 3 with the disturbance, 2 for a run without [disturbance] (w = 0)
        d = len(b["lo"])
        if d not in (2, 3) or len(b["hi"]) != d or len(b["u"]) != 1 or len(b["extra"]) % d:
            return proto.encode_error("keyed block of the wrong dimensions for the pendulum")
        u = b["u"][0]
        for k in range(b["count"]):
            p = proto.point_in_box(proto.key(seed, b["stream"], b["cell"], b["input"], b["start"] + k), b["lo"], b["hi"])
            out.extend(step((p[0], p[1]), u, p[2] if d == 3 else 0.0, tau))
        e = b["extra"]
        for i in range(0, len(e), d):
            out.extend(step((e[i], e[i + 1]), u, e[i + 2] if d == 3 else 0.0, tau))
    return proto.encode_successors(out)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", action="append", required=True)
    ap.add_argument("--model", default="pendulum")
    ap.add_argument("--tau", type=float, default=0.1)
    args = ap.parse_args()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", "[%s]" % ",".join('"%s"' % e for e in args.connect))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/timeout_ms", "-1")
    session = zenoh.open(conf)
    sim_id = "pysim-%d" % os.getpid()

    def on_query(query):
        payload = query.payload.to_bytes() if query.payload is not None else b""
        query.reply(query.key_expr, answer(args.model, args.tau, payload))

    queryable = session.declare_queryable("ddabs/*/sim/%s/%s" % (args.model, sim_id), on_query)
    # the last chunk is the number of requests it can compute at once (one: Zenoh's callback thread)
    token = session.liveliness().declare_token("ddabs/live/sim/%s/%s/%d/1" % (args.model, sim_id, proto.PROTOCOL_VERSION))
    print("pendulum simulator %s serving model %s" % (sim_id, args.model), file=sys.stderr, flush=True)
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    done.wait()
    token.undeclare()
    queryable.undeclare()
    session.close()


if __name__ == "__main__":
    main()
