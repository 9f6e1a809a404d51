#!/usr/bin/env python3
"""Convert the DFKI simple pendulum's PD-tracked swing-ups into `apf gap` recordings.

Source: github.com/dfki-ric-underactuated-lab/torque_limited_simple_pendulum (BSD 3-Clause,
LICENSE here), commit ed17ea2, files results/control_method_<run>/data_{desired,measured}.csv.

    python3 convert.py REPO_CHECKOUT          # writes ddp.csv and dircol.csv here

Row i of data_desired.csv is the command sent at step i (MIT mode: position, velocity and
feed-forward torque, with the run's kp and kd); row i of data_measured.csv is the motor's reply
to it (position, velocity, torque). The recording's time is the measured one (the desired file
holds the planned grid). The joint is called `pendulum`:

    t = measured time, pendulum.q_des/.dq_des/.tau_ff = desired position/velocity/torque,
    pendulum.q/.dq = measured position/velocity

The PD gains were not logged. They are estimated from the motor's reported torque, which
follows the MIT law  tau = kp*(q_des - q) + kd*(dq_des - dq) + c*tau_ff + bias:  a least-squares
fit, refitted once without the samples beyond 3 standard deviations (the reported torque has
spikes). The script prints the estimates; the plant files use them rounded to 0.1.
"""
import csv
import os
import sys

RUNS = {"ddp": "control_method_ddp", "dircol": "control_method_direct_collocation"}


def read(path):
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return [{k: float(v) for k, v in r.items()} for r in rows]


def solve(a, b):
    """Gaussian elimination with partial pivoting for a small dense system."""
    n = len(b)
    m = [row[:] + [b[i]] for i, row in enumerate(a)]
    for c in range(n):
        p = max(range(c, n), key=lambda r: abs(m[r][c]))
        m[c], m[p] = m[p], m[c]
        for r in range(c + 1, n):
            f = m[r][c] / m[c][c]
            for k in range(c, n + 1):
                m[r][k] -= f * m[c][k]
    x = [0.0] * n
    for r in reversed(range(n)):
        x[r] = (m[r][n] - sum(m[r][k] * x[k] for k in range(r + 1, n))) / m[r][r]
    return x


def lstsq(rows, y):
    n = len(rows[0])
    ata = [[sum(r[i] * r[j] for r in rows) for j in range(n)] for i in range(n)]
    aty = [sum(r[i] * v for r, v in zip(rows, y)) for i in range(n)]
    return solve(ata, aty)


def gains(des, meas):
    rows = [[d["position"] - m["position"], d["velocity"] - m["velocity"], d["torque"], 1.0]
            for d, m in zip(des, meas)]
    y = [m["torque"] for m in meas]
    x = lstsq(rows, y)
    res = [v - sum(a * b for a, b in zip(r, x)) for r, v in zip(rows, y)]
    sd = (sum(e * e for e in res) / len(res)) ** 0.5
    keep = [i for i, e in enumerate(res) if abs(e) < 3 * sd]
    x = lstsq([rows[i] for i in keep], [y[i] for i in keep])
    return x, len(res) - len(keep)


def main():
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    here = os.path.dirname(os.path.abspath(__file__))
    for name, folder in RUNS.items():
        base = os.path.join(sys.argv[1], "results", folder)
        des = read(os.path.join(base, "data_desired.csv"))
        meas = read(os.path.join(base, "data_measured.csv"))
        if len(des) != len(meas):
            sys.exit(f"{folder}: {len(des)} desired rows, {len(meas)} measured")
        (kp, kd, c, bias), dropped = gains(des, meas)
        print(f"{name}: {len(meas)} rows, kp {kp:.2f} N·m/rad, kd {kd:.3f} N·m·s/rad, "
              f"feed-forward x{c:.3f}, bias {bias:+.3f} N·m ({dropped} spikes left out)")
        with open(os.path.join(here, f"{name}.csv"), "w") as f:
            f.write("t,pendulum.q_des,pendulum.dq_des,pendulum.tau_ff,pendulum.q,pendulum.dq\n")
            for d, m in zip(des, meas):
                f.write(f"{m['time']:.6f},{d['position']:.6f},{d['velocity']:.5f},"
                        f"{d['torque']:.5f},{m['position']:.7f},{m['velocity']:.5f}\n")


if __name__ == "__main__":
    main()
