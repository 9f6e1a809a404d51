#!/usr/bin/env python3
"""Convert the DFKI double pendulum's torque-commanded system-identification runs into `apf gap`
recordings for a torque-input plant.

Source: github.com/dfki-ric-underactuated-lab/double_pendulum (BSD 3-Clause, LICENSE here),
commit 1e8544e67f3da72a51ee52fbbb278e131ce2a43f, files
data/experiment_records/design_C.0/20220914/sys_id/trajectory_{00,01}.csv.

    python3 convert.py REPO_CHECKOUT          # writes sysid00.csv and sysid01.csv here

Each source row is one control step of the lab's loop: the two motors' replies (position,
velocity, torque) and the torque the loop commanded (`tau_con1`, `tau_con2`, sent to the
AK80-6 drives with kp = kd = 0). Joint 1 (the shoulder) is called `shoulder`, joint 2 (the
elbow, its angle relative to the first link) `elbow`:

    t = time, <joint>.q = pos_meas, <joint>.dq = vel_meas, <joint>.tau = tau_con

There is no desired angle: the commanded torque is the input. The friction compensation of
the source (`tau_fric`) is zero on these runs; the reported torque (`tau_meas`) is not used.
Only rounding changes the numbers (angles to 1e-7 rad, velocities and torques to 1e-5).
"""
import csv
import os
import sys

RUNS = {"sysid00": "trajectory_00.csv", "sysid01": "trajectory_01.csv"}
DIR = "data/experiment_records/design_C.0/20220914/sys_id"
JOINTS = (("shoulder", "1"), ("elbow", "2"))


def convert(src, dst):
    with open(src, newline="") as f:
        rows = list(csv.DictReader(f))
    head = ["t"]
    for name, _ in JOINTS:
        head += [f"{name}.q", f"{name}.dq", f"{name}.tau"]
    with open(dst, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(head)
        for r in rows:
            out = [f"{float(r['time']):.6f}"]
            for _, k in JOINTS:
                out += [
                    f"{float(r['pos_meas' + k]):.7f}",
                    f"{float(r['vel_meas' + k]):.5f}",
                    f"{float(r['tau_con' + k]):.5f}",
                ]
            w.writerow(out)
    return len(rows)


def main():
    if len(sys.argv) != 2:
        sys.exit("usage: convert.py PATH/TO/double_pendulum")
    here = os.path.dirname(os.path.abspath(__file__))
    for run, name in RUNS.items():
        n = convert(os.path.join(sys.argv[1], DIR, name), os.path.join(here, run + ".csv"))
        print(f"{run}.csv: {n} rows")


if __name__ == "__main__":
    main()
