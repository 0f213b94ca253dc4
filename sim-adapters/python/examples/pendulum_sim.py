#!/usr/bin/env python3
"""A damped pendulum served as a ddabs simulator with the `ddabs_sim` package:

    theta'' = -(g/l) sin(theta) - b theta' + u + w,  state (theta, omega), input u, disturbance w
    tau = 0.1 by default, RK4 with 10 steps, on numpy arrays (every point of a batch at once)

Usage: python3 pendulum_sim.py --connect tcp/127.0.0.1:7447 [--model pendulum] [--tau 0.1]
(with the package installed: pip install ./sim-adapters/python; or from a checkout, with
sim-adapters/python on PYTHONPATH). The run: examples/pendulum.toml.
"""

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import ddabs_sim  # noqa: E402  (the checkout's package when it is not installed)

G_OVER_L = 9.81
DAMPING = 0.1


def pendulum(tau, steps=10):
    h = tau / steps

    def f(th, om, u, w):
        return om, -G_OVER_L * np.sin(th) - DAMPING * om + u + w

    def step(x, u, w):
        th, om = x[:, 0].copy(), x[:, 1].copy()
        u, w = u[:, 0], w[:, 0]
        for _ in range(steps):
            k1 = f(th, om, u, w)
            k2 = f(th + 0.5 * h * k1[0], om + 0.5 * h * k1[1], u, w)
            k3 = f(th + 0.5 * h * k2[0], om + 0.5 * h * k2[1], u, w)
            k4 = f(th + h * k3[0], om + h * k3[1], u, w)
            th += h / 6.0 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            om += h / 6.0 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        return np.column_stack([th, om])

    return step


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--connect", action="append", required=True)
    ap.add_argument("--model", default="pendulum")
    ap.add_argument("--tau", type=float, default=0.1)
    args = ap.parse_args()
    ddabs_sim.serve(pendulum(args.tau), model=args.model, state_dim=2, input_dim=1, dist_dim=1,
                    tau=args.tau, connect=args.connect)


if __name__ == "__main__":
    main()
