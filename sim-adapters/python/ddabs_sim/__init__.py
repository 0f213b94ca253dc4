"""Serve a Python model as a ddabs simulator: one call, `serve(step, ...)`.

    import numpy as np, ddabs_sim

    def step(x, u, w):              # x: (k, n), u: (k, m), w: (k, n_w) float64 arrays
        return x + 0.1 * u          # the states after one sampling time tau: (k, n)

    ddabs_sim.serve(step, model="integrator", state_dim=1, input_dim=1, tau=0.1,
                    connect="tcp/127.0.0.1:7447")

The package speaks the protocol of docs/protocol.md: the `Info` handshake, `Points` and `Keyed`
requests (it regenerates keyed points with the project's sample generator), batching, the
liveliness token; it refuses malformed requests, other protocol versions, another model, τ or
options and wrong dimensions with `SimReply::Error`, and an exception or a wrongly shaped
result of `step` likewise. A run without `[disturbance]` has n_w = 0: `step` then gets w = 0.
"""

import os
import signal
import sys
import threading

import numpy as np

from . import protocol
from .protocol import PROTOCOL_VERSION

__all__ = ["serve", "Server", "PROTOCOL_VERSION", "protocol"]

#: The most points one request may ask for (keyed counts and extra points together).
MAX_POINTS = 1 << 24
MAX_MESSAGE = 64 << 20

#: Test hook: `DDABS_SIM_FAULT` makes the server break one rule of docs/protocol.md on purpose, so
#: that the tests can show `ddabs sim-check` finds it: `ignore-tau` (serves a request's other τ or
#: options although `Info` says it serves only its own), `lo-above-hi` (simulates a keyed block
#: whose lo is above its hi), `mixed` (blocks of two sample dimensions in one request),
#: `non-finite` (a request with NaN or infinity),
#: `trailing` (reads a request with bytes after it), `wildcard` (answers a query under a wildcard
#: key).
FAULTS = ("ignore-tau", "lo-above-hi", "mixed", "non-finite", "trailing", "wildcard")


class Server:
    """What `serve` answers: the model, its dimensions, τ and options, and `step`. `answer(payload)`
    turns one request's bytes into the reply's bytes (usable without Zenoh, e.g. in tests)."""

    def __init__(self, step, model, state_dim, input_dim=0, dist_dim=0, tau=None, options="{}"):
        if not model or len(model) > 128 or not all(c.isalnum() or c in "-_." for c in model) or not model.isascii():
            raise ValueError("model %r: letters, digits, - _ . only (at most 128)" % (model,))
        if state_dim < 1 or input_dim < 0 or dist_dim < 0:
            raise ValueError("state_dim must be at least 1, input_dim and dist_dim at least 0")
        if tau is None or not (float(tau) > 0.0 and np.isfinite(tau)):
            raise ValueError("tau must be a positive number, got %r" % (tau,))
        self.step = step
        self.model = model
        self.n, self.m, self.nw = int(state_dim), int(input_dim), int(dist_dim)
        self.tau = float(tau)
        self.options = options
        self.fault = os.environ.get("DDABS_SIM_FAULT", "")
        if self.fault and self.fault not in FAULTS:
            raise ValueError("DDABS_SIM_FAULT=%r: one of %s" % (self.fault, ", ".join(FAULTS)))

    def _error(self, msg):
        return protocol.encode_error(msg)

    def answer(self, payload):
        try:
            req = protocol.decode_request(payload, strict=self.fault != "trailing",
                                          finite=self.fault != "non-finite")
        except (ValueError, OverflowError) as e:
            return self._error(str(e))
        if req[0] == "info":
            setup = req[1]
            if setup["model"] != self.model:
                return self._error("this simulator serves model `%s`, not `%s`" % (self.model, setup["model"]))
            # what this simulator serves; the worker compares it with what it asked
            return protocol.encode_info(self.model, self.n, self.m, self.nw, self.tau, self.options)
        tau, options = req[1], req[2]
        if (tau != self.tau or options != self.options) and self.fault != "ignore-tau":
            return self._error(
                "this simulator of `%s` serves tau = %r with options %s only; the run asks for tau = %r, options %s"
                % (self.model, self.tau, self.options, tau, options))
        try:
            if req[0] == "points":
                return self._points(*req[3:])
            return self._keyed(*req[3:])
        except _Refused as e:
            return self._error(str(e))
        except Exception as e:  # never left unanswered, never fatal to the server
            return self._error("the simulator failed on this request: %s: %s" % (type(e).__name__, e))

    def _dims(self):
        return "n = %d, m = %d, n_w = %d" % (self.n, self.m, self.nw)

    def _points(self, xs, us, ws):
        n, m, nw = self.n, self.m, self.nw
        k = len(xs) // n
        if len(xs) != k * n or len(us) != k * m or len(ws) not in ((0, k * nw) if k else (0,)):
            raise _Refused("points of the wrong dimensions: %d state, %d input, %d disturbance values for %s"
                           % (len(xs), len(us), len(ws), self._dims()))
        if k > MAX_POINTS:
            raise _Refused("%d points in one request, more than %d" % (k, MAX_POINTS))
        x = xs.reshape(k, n)
        u = us.reshape(k, m)
        w = ws.reshape(k, nw) if len(ws) else np.zeros((k, nw))
        return self._successors(x, u, w)

    def _keyed(self, seed, kn, blocks):
        n, m, nw = self.n, self.m, self.nw
        if kn != n:
            raise _Refused("keyed request for n = %d, this simulator has %s" % (kn, self._dims()))
        total = 0
        for b in blocks:
            d = len(b["lo"])
            # d = n + n_w, or n for a run without [disturbance] (w = 0)
            if d not in (n, n + nw) or len(b["hi"]) != d or len(b["u"]) != m or len(b["extra"]) % d:
                raise _Refused("keyed block of the wrong dimensions for this simulator (%s)" % self._dims())
            if d != len(blocks[0]["lo"]) and self.fault != "mixed":
                raise _Refused("keyed blocks of different sample dimensions in one request")
            if np.any(b["lo"] > b["hi"]) and self.fault != "lo-above-hi":
                raise _Refused("keyed block with lo above hi")
            if b["start"] + b["count"] > 2 ** 64 - 1:
                raise _Refused("keyed block with start + count beyond u64")
            total += b["count"] + len(b["extra"]) // d
            if total > MAX_POINTS:
                raise _Refused("more than %d points in one request" % MAX_POINTS)
        if 16 + 8 * total * n > MAX_MESSAGE:
            raise _Refused("%d successors of dimension %d make a reply above the %d-byte message limit"
                           % (total, n, MAX_MESSAGE))
        xs, us, ws = [], [], []
        for b in blocks:
            d = len(b["lo"])
            p = protocol.block_points(seed, b["stream"], b["cell"], b["input"], b["start"], b["count"], b["lo"], b["hi"])
            p = np.vstack([p, b["extra"].reshape(-1, d)])
            xs.append(p[:, :n])
            ws.append(p[:, n:] if d == n + nw else np.zeros((len(p), nw)))
            us.append(np.broadcast_to(b["u"], (len(p), m)))
        if not blocks:
            return protocol.encode_successors(np.zeros(0))
        return self._successors(np.vstack(xs), np.vstack(us), np.vstack(ws))

    def _successors(self, x, u, w):
        k = len(x)
        if k == 0:
            return protocol.encode_successors(np.zeros(0))
        try:
            out = self.step(np.ascontiguousarray(x), np.ascontiguousarray(u), np.ascontiguousarray(w))
        except Exception as e:  # the model's own failure, reported to the worker
            raise _Refused("step failed: %s: %s" % (type(e).__name__, e))
        out = np.asarray(out, dtype=np.float64)
        if out.shape != (k, self.n):
            raise _Refused("step returned shape %s for %d points of dimension %d (expected (%d, %d))"
                           % (out.shape, k, self.n, k, self.n))
        return protocol.encode_successors(out)


class _Refused(Exception):
    pass


def _config(connect, listen, zenoh_config):
    import zenoh

    conf = zenoh.Config.from_file(zenoh_config) if zenoh_config else zenoh.Config()
    as_list = lambda v: [v] if isinstance(v, str) else list(v or [])
    connect, listen = as_list(connect), as_list(listen)
    if not connect and not listen and not zenoh_config:
        raise ValueError("give connect= (an endpoint such as tcp/127.0.0.1:7447), listen= or zenoh_config=")
    if not zenoh_config:
        conf.insert_json5("mode", '"peer"' if listen else '"client"')
        conf.insert_json5("scouting/multicast/enabled", "false")
    if connect:
        conf.insert_json5("connect/endpoints", "[%s]" % ",".join('"%s"' % e for e in connect))
        conf.insert_json5("connect/timeout_ms", "-1")
    if listen:
        conf.insert_json5("listen/endpoints", "[%s]" % ",".join('"%s"' % e for e in listen))
    return conf


def serve(step, *, model, state_dim, input_dim=0, dist_dim=0, tau, connect=None, listen=None,
          zenoh_config=None, options="{}", ready=None, stop=None):
    """Serve `step` as the simulator of `model` until SIGINT/SIGTERM (or `stop`, a
    `threading.Event`, is set).

    `step(x, u, w)` gets float64 arrays of shapes (k, state_dim), (k, input_dim), (k, dist_dim) and
    returns the k successors after one sampling time `tau` as a (k, state_dim) array. It must be
    deterministic: ddabs checks workers and simulators by replication. `options` is the canonical
    options string the runs of this model ask for (docs/protocol.md; "{}" when they give none).
    `connect`/`listen` take one endpoint or a list; `zenoh_config` a Zenoh JSON5 file. `ready`,
    if given, is called once the simulator is on the bus."""
    import zenoh

    server = Server(step, model, state_dim, input_dim, dist_dim, tau, options)
    session = zenoh.open(_config(connect, listen, zenoh_config))
    sim_id = "pysim-%d-%d" % (os.getpid(), threading.get_ident() % 100000)

    def on_query(query):
        payload = query.payload.to_bytes() if query.payload is not None else b""
        if "*" in str(query.key_expr) and server.fault != "wildcard":
            # no worker's query: a reply needs a key without wildcards (docs/protocol.md)
            query.reply_err(protocol.encode_error("a query's key must name one run and one simulator, without wildcards"))
            return
        query.reply(query.key_expr, server.answer(payload))

    queryable = session.declare_queryable("ddabs/*/sim/%s/%s" % (model, sim_id), on_query)
    # the last chunk: requests it computes at once (one: Zenoh's callback thread)
    token = session.liveliness().declare_token("ddabs/live/sim/%s/%s/%d/1" % (model, sim_id, PROTOCOL_VERSION))
    print("ddabs_sim: simulator %s serving model %s (n = %d, m = %d, n_w = %d, tau = %r)"
          % (sim_id, model, server.n, server.m, server.nw, server.tau), file=sys.stderr, flush=True)
    done = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, lambda *_: done.set())
        signal.signal(signal.SIGINT, lambda *_: done.set())
    if ready:
        ready()
    try:
        while not done.wait(0.5):
            pass
    finally:
        token.undeclare()
        queryable.undeclare()
        session.close()
