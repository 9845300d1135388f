#!/usr/bin/env python3
"""Pinocchio's dynamics of a URDF at random states: the oracle of launch's Pinocchio test.

Run with the venv that .ci/run makes (target/oracle-venv/bin/python). Writes the states as
CSV (q, then qd, then qdd, joints in the order given by --joints: the tree's order of
`launch model --json`) and, per state, one JSON object with Pinocchio's M (crba, both
triangles), tau = rnea(q, qd, qdd), gravity (computeGeneralizedGravity), coriolis =
nonLinearEffects - gravity (C(q, qd) qd) and qdd = aba(q, qd, tau), in the same order.

Joints locked with --lock NAME=VALUE are removed with buildReducedModel at that value (the
same as `launch model --lock`). A continuous joint (nq = 2 in Pinocchio) gets (cos, sin).
States: q uniform within the position limits (+-pi where there are none), qd uniform in
+-2, qdd uniform in +-5 (rad or m units), from numpy's default_rng(--seed).
"""

import argparse
import json
import math
import sys

import numpy as np
import pinocchio as pin


def reduced_model(urdf, locks):
    model = pin.buildModelFromUrdf(urdf)
    if not locks:
        return model
    q_ref = pin.neutral(model)
    ids = []
    for name, value in locks:
        if not model.existJointName(name):
            sys.exit(f"pinocchio_oracle: no joint {name} in {urdf}")
        jid = model.getJointId(name)
        ids.append(jid)
        q_ref[model.joints[jid].idx_q] = value
    return pin.buildReducedModel(model, ids, q_ref)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--urdf", required=True)
    ap.add_argument("--lock", action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument("--joints", required=True, help="comma-separated joint names, in order")
    ap.add_argument("--states", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--states-out", required=True)
    ap.add_argument("--expected-out", required=True)
    a = ap.parse_args()
    locks = [(n, float(v)) for n, v in (s.split("=", 1) for s in a.lock)]
    model = reduced_model(a.urdf, locks)
    data = model.createData()
    names = a.joints.split(",")
    if model.nv != len(names):
        sys.exit(f"pinocchio_oracle: Pinocchio has nv = {model.nv}, we have {len(names)} joints")
    joints = [model.joints[model.getJointId(n)] for n in names]
    perm = [j.idx_v for j in joints]
    lo, hi = [], []
    for j in joints:
        lower, upper = model.lowerPositionLimit[j.idx_q], model.upperPositionLimit[j.idx_q]
        bounded = j.nq == 1 and math.isfinite(lower) and math.isfinite(upper) and lower < upper
        lo.append(lower if bounded else -math.pi)
        hi.append(upper if bounded else math.pi)
    rng = np.random.default_rng(a.seed)
    n = len(names)
    with open(a.states_out, "w") as states, open(a.expected_out, "w") as expected:
        states.write(f"# {a.states} states of {a.urdf} (seed {a.seed}): q, qd, qdd of {','.join(names)}\n")
        for _ in range(a.states):
            q = rng.uniform(lo, hi)
            qd = rng.uniform(-2.0, 2.0, n)
            qdd = rng.uniform(-5.0, 5.0, n)
            qp = pin.neutral(model)
            v = np.zeros(model.nv)
            acc = np.zeros(model.nv)
            for i, j in enumerate(joints):
                if j.nq == 2:
                    qp[j.idx_q : j.idx_q + 2] = [math.cos(q[i]), math.sin(q[i])]
                else:
                    qp[j.idx_q] = q[i]
                v[j.idx_v] = qd[i]
                acc[j.idx_v] = qdd[i]
            m = pin.crba(model, data, qp).copy()
            m = np.triu(m) + np.triu(m, 1).T
            tau = pin.rnea(model, data, qp, v, acc).copy()
            g = pin.computeGeneralizedGravity(model, data, qp).copy()
            c = pin.nonLinearEffects(model, data, qp, v).copy() - g
            a_out = pin.aba(model, data, qp, v, tau).copy()
            row = list(q) + list(qd) + list(qdd)
            states.write(",".join(repr(float(x)) for x in row) + "\n")
            out = {
                "M": [[float(m[pi, pj]) for pj in perm] for pi in perm],
                "tau": [float(tau[p]) for p in perm],
                "gravity": [float(g[p]) for p in perm],
                "coriolis": [float(c[p]) for p in perm],
                "qdd": [float(a_out[p]) for p in perm],
            }
            expected.write(json.dumps(out) + "\n")


if __name__ == "__main__":
    main()
