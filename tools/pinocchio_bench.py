#!/usr/bin/env python3
"""Pinocchio's own cost of the rigid-body algorithms on a URDF, timed from Python.

The figures beside the criterion bench of nmpc_core::rbd (benches/core/benches/dynamics.rs)
that issue 24 asks for. Each call goes through Python and the bindings, so a figure is an
upper bound of Pinocchio's C++ cost. Run with the venv .ci/oracle-venv makes:

    target/oracle-venv/bin/python tools/pinocchio_bench.py models/panda.urdf \\
        --lock panda_finger_joint1=0.02 --lock panda_finger_joint2=0.02

Prints one line per algorithm: the median over --repeats of the mean time per call of
--number calls, in microseconds, at the bench's state (the same q, qd, qdd as dynamics.rs
for a 7-joint arm; seeded random ones otherwise).
"""

import argparse
import statistics
import timeit

import numpy as np
import pinocchio as pin

from pinocchio_oracle import reduced_model

# dynamics.rs's state of the Panda.
Q7 = [0.1, -0.4, 0.3, -1.8, 0.2, 1.6, 0.7]
QD7 = [0.5, -0.3, 0.8, 0.2, -1.1, 0.6, 1.3]
QDD7 = [1.0, -2.0, 0.5, 3.0, -1.5, 2.5, -0.7]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("urdf")
    ap.add_argument("--lock", action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument("--number", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=7)
    a = ap.parse_args()
    locks = [(n, float(v)) for n, v in (s.split("=", 1) for s in a.lock)]
    model = reduced_model(a.urdf, locks)
    data = model.createData()
    if model.nq == model.nv == 7:
        q, v, acc = np.array(Q7), np.array(QD7), np.array(QDD7)
    else:
        rng = np.random.default_rng(1)
        q = pin.randomConfiguration(model)
        v, acc = rng.uniform(-1, 1, model.nv), rng.uniform(-1, 1, model.nv)
    tau = pin.rnea(model, data, q, v, acc).copy()
    algorithms = {
        "rnea": lambda: pin.rnea(model, data, q, v, acc),
        "crba": lambda: pin.crba(model, data, q),
        "aba": lambda: pin.aba(model, data, q, v, tau),
        "gravity": lambda: pin.computeGeneralizedGravity(model, data, q),
        "nonlinear_effects (C qd + g)": lambda: pin.nonLinearEffects(model, data, q, v),
        "coriolis_matrix": lambda: pin.computeCoriolisMatrix(model, data, q, v),
        "python call overhead (a no-op lambda)": lambda: None,
    }
    print(f"pinocchio {pin.__version__}, {a.urdf}: nq = {model.nq}, nv = {model.nv}")
    for name, f in algorithms.items():
        times = timeit.repeat(f, number=a.number, repeat=a.repeats)
        us = statistics.median(times) / a.number * 1e6
        print(f"{name:<40} {us:8.3f} us")


if __name__ == "__main__":
    main()
