#!/usr/bin/env python3
"""The gap plant written again, outside the tool, and integrated by MuJoCo.

Every joint (and every model of it) is a hinge of its own in one MuJoCo model: inertia J as
the hinge's armature, everything else the README's plant table applied as a force
(`mjcb_passive`, so RK4 evaluates it at each of its four stages):

    J·q̈ = τ_act − b·q̇ − f·tanh(q̇/0.05) − m_gl·sin(q)
    f     = f_c + f_s·exp(−(q̇/v_s)²) + μ·|τ_act|
    τ_act = sat(g·τ_cmd, −τ_lim − k_e·q̇, τ_lim − k_e·q̇), then while motoring
            |τ_act| ≤ τ_lim·(1 − k_ω·|q̇|)⁺
    τ_cmd = kp·(q_des(t − d) − q) + kd·(dq_des(t − d) − q̇) + τ_ff(t − d)
            at rate_hz from the segment's first sample, held between ticks
    recorded = q + o                                   (no backlash here: refused)

`q_des` and `dq_des` are interpolated linearly (the end samples beyond the ends), `τ_ff` is
held from its sample on, |q̇| is clamped to the velocity limit after each step. A segment
starts at its first recorded sample: angle minus the offset, velocity from the `dq` column.
The recorded angle between steps is interpolated linearly.

    generate CONFIG.json OUT.csv     a recording of "true" joints (noise and all), free-run
    check REPORT.json SIM.csv OUT.json --data FIT.csv... [--heldout HELD.csv...] --rate-hz R
                                     every model a report lists, re-simulated over the
                                     report's blocks (the `block`/`heldout` columns of
                                     `apf gap simulate`'s CSV, with its `validation`
                                     column): held-out RMS block-wise and free-run, fit and
                                     validation RMS block-wise

Nothing of the gap tool's code is used; only its file formats.
"""

import argparse
import csv
import json
import math
import sys

import mujoco
import numpy as np

EPS = 0.05  # tanh smoothing of Coulomb friction, rad/s (the model's definition)
MAX_STEP_S = 5e-4  # RK4 step bound: 1 µrad from a step twice as fine on the test cases
KEYS = [
    "inertia", "damping", "friction", "gravity", "torque_limit", "velocity_limit", "kp",
    "kd", "delay", "gain", "offset", "backlash", "torque_speed", "stribeck",
    "stribeck_velocity", "saturation", "load_friction",
]


def mjcf(inertias):
    # The inertia goes into the XML: this MuJoCo keeps the mass matrix it compiled, so
    # writing `dof_armature` afterwards would not reach it.
    bodies = "".join(
        f'<body name="b{i}" pos="{i} 0 0"><joint name="j{i}" type="hinge" axis="0 1 0" '
        f'armature="{float(J)!r}"/><inertial pos="0 0 0" mass="1e-6" diaginertia="1e-9 1e-9 1e-9"/>'
        f"</body>"
        for i, J in enumerate(inertias)
    )
    return (
        '<mujoco><option timestep="0.001" integrator="RK4" gravity="0 0 0"/>'
        f"<worldbody>{bodies}</worldbody></mujoco>"
    )


class Plant:
    """N independent joints, one parameter dict each, in one MuJoCo model."""

    def __init__(self, params):
        for p in params:
            if p.get("backlash", 0.0) != 0.0:
                sys.exit("mujoco_plant.py: backlash is not modelled here")
        self.n = len(params)
        col = lambda k, d=0.0: np.array([float(p.get(k, d)) for p in params])
        self.model = mujoco.MjModel.from_xml_string(mjcf(col("inertia")))
        self.data = mujoco.MjData(self.model)
        self.b, self.fc, self.mgl = col("damping"), col("friction"), col("gravity")
        self.lim, self.vlim = col("torque_limit", math.inf), col("velocity_limit", math.inf)
        self.kp, self.kd, self.delay = col("kp"), col("kd"), col("delay")
        self.gain, self.offset = col("gain", 1.0), col("offset")
        self.kw, self.fs, self.vs = col("torque_speed"), col("stribeck"), col("stribeck_velocity", 0.1)
        self.ke, self.mu = col("saturation"), col("load_friction")
        self.tau_cmd = np.zeros(self.n)
        self.any_ke, self.any_kw = bool(self.ke.any()), bool(self.kw.any())
        self.any_fs, self.any_mu = bool(self.fs.any()), bool(self.mu.any())

    def forces(self, m, d):
        # Called at every RK4 stage; the terms no joint has are skipped (numpy's per-call cost
        # is what this script spends its time on).
        v = d.qvel
        tau = self.gain * self.tau_cmd
        if self.any_ke:
            shift = self.ke * v
            tau = np.minimum(np.maximum(tau, -self.lim - shift), self.lim - shift)
        else:
            tau = np.minimum(np.maximum(tau, -self.lim), self.lim)
        if self.any_kw:
            avail = self.lim * np.maximum(1.0 - self.kw * np.abs(v), 0.0)
            motoring = tau * v > 0.0
            tau = np.where(motoring, np.minimum(np.maximum(tau, -avail), avail), tau)
        f = self.fc
        if self.any_fs:
            f = f + self.fs * np.exp(-((v / self.vs) ** 2))
        if self.any_mu:
            f = f + self.mu * np.abs(tau)
        d.qfrc_passive[:] += tau - self.b * v - f * np.tanh(v / EPS) - self.mgl * np.sin(d.qpos)

    def run(self, t, cmds, start, end, q0_rec, dq0, rate_hz, velocity=False):
        """Simulates samples start..end of time axis `t`; `cmds` per joint: (q_des, dq_des,
        tau_ff) arrays over the whole axis (None: zero). Returns recorded angles, (N, end-start),
        and with `velocity` the velocities too."""
        m, d = self.model, self.data
        tick = 1.0 / rate_hz
        sub = max(1, math.ceil(tick / MAX_STEP_S - 1e-9))
        h = tick / sub
        m.opt.timestep = h
        mujoco.mj_resetData(m, d)
        d.qpos[:] = q0_rec - self.offset
        d.qvel[:] = np.clip(dq0, -self.vlim, self.vlim)
        mujoco.set_mjcb_passive(self.forces)
        try:
            out = np.empty((self.n, end - start))
            vel = np.empty((self.n, end - start))
            out[:, 0] = q0_rec
            vel[:, 0] = d.qvel
            t0 = t[start]
            nxt = start + 1
            k = 0
            y_prev = d.qpos.copy()
            v_prev = d.qvel.copy()
            qdm = np.array([c[0] for c in cmds])
            dqm = np.array([np.zeros_like(t) if c[1] is None else c[1] for c in cmds])
            ffm = np.array([np.zeros_like(t) if c[2] is None else c[2] for c in cmds])
            rows = np.arange(self.n)
            last = len(t) - 1
            while nxt < end:
                at = t0 + k * tick - self.delay
                # q_des, dq_des linear (the end samples beyond the ends), tau_ff held.
                i = np.clip(np.searchsorted(t, at, side="right") - 1, 0, last)
                j = np.minimum(i + 1, last)
                span = np.where(j > i, t[j] - t[i], 1.0)
                a = np.clip((at - t[i]) / span, 0.0, 1.0)
                qd = qdm[rows, i] + a * (qdm[rows, j] - qdm[rows, i])
                dqd = dqm[rows, i] + a * (dqm[rows, j] - dqm[rows, i])
                ff = ffm[rows, i]
                self.tau_cmd = self.kp * (qd - d.qpos) + self.kd * (dqd - d.qvel) + ff
                for s in range(sub):
                    t_prev = t0 + (k * sub + s) * h
                    mujoco.mj_step(m, d)
                    d.qvel[:] = np.clip(d.qvel, -self.vlim, self.vlim)
                    y = d.qpos.copy()
                    v = d.qvel.copy()
                    t_now = t0 + (k * sub + s + 1) * h
                    while nxt < end and t[nxt] <= t_now:
                        a = (t[nxt] - t_prev) / h
                        out[:, nxt - start] = y_prev + a * (y - y_prev) + self.offset
                        vel[:, nxt - start] = v_prev + a * (v - v_prev)
                        nxt += 1
                    y_prev, v_prev = y, v
                k += 1
            return (out, vel) if velocity else out
        finally:
            mujoco.set_mjcb_passive(None)


def read_csv(path):
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    head = rows[0]
    cols = {h: np.array([float(r[i]) if r[i] != "" else math.nan for r in rows[1:]])
            for i, h in enumerate(head)}
    return cols


def generate(cfg_path, out_path):
    cfg = json.load(open(cfg_path))
    rng = np.random.default_rng(cfg.get("seed", 1))
    fs = cfg["sample_hz"]
    t = np.arange(int(cfg["duration_s"] * fs)) / fs
    names = list(cfg["joints"])
    params = [cfg["joints"][n] for n in names]
    cmds = []
    for n in names:
        c = cfg["joints"][n]["command"]
        f0, f1, amp = c["f0_hz"], c["f1_hz"], c["amplitude_rad"]
        dur = t[-1]
        # An exponential chirp f0 → f1 over the recording, faded in over 1 s.
        k = math.log(f1 / f0) / dur
        phase = 2 * math.pi * f0 * (np.exp(k * t) - 1.0) / k
        qd = c.get("bias_rad", 0.0) + amp * np.sin(phase + c.get("phase", 0.0)) * np.minimum(t / 1.0, 1.0)
        cmds.append((qd, None, None))
    plant = Plant(params)
    q0 = np.array([p.get("offset", 0.0) for p in params])
    q, dq = plant.run(t, cmds, 0, len(t), q0, np.zeros(len(names)), cfg["rate_hz"], velocity=True)
    with open(out_path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t"] + [f"{n}.{c}" for n in names for c in ("q_des", "q", "dq")])
        noise = cfg.get("noise_rad", 0.0)
        qn = q + noise * rng.standard_normal(q.shape)
        dqn = dq + cfg.get("dq_noise_rad_s", 0.0) * rng.standard_normal(q.shape)
        for i in range(len(t)):
            row = [repr(float(t[i]))]
            for j in range(len(names)):
                row += [repr(float(cmds[j][0][i])), repr(float(qn[j, i])), repr(float(dqn[j, i]))]
            w.writerow(row)


def check(args):
    report = json.load(open(args.report))
    models = report["models"]
    sim = read_csv(args.sim)
    recs = [read_csv(p) for p in args.data + args.heldout]
    rates = args.rate_hz
    if len(rates) == 1:
        rates = rates * len(recs)
    entries = [(j, name) for j in models for name in models[j]]
    params = [models[j][name] for j, name in entries]
    plant = Plant(params)
    # Blocks and held-out flags per recording, from the simulate CSV.
    sse = {e: {"heldout": 0.0, "fit": 0.0, "validation": 0.0, "heldout_free_run": 0.0} for e in entries}
    counts = {"heldout": 0, "fit": 0, "validation": 0}
    for ri, r in enumerate(recs):
        t = r["t"]
        sel = sim["recording"] == ri
        block = sim["block"][sel]
        held = sim["heldout"][sel] == 1
        valid = sim["validation"][sel] == 1
        if len(block) != len(t):
            sys.exit(f"recording {ri}: {len(t)} rows, the simulate CSV has {len(block)}")
        for name in models:
            if f"{name}.dq" not in r:
                sys.exit(f"recording {ri}: no `{name}.dq` column (the start velocity)")
        cmds = [(r[f"{j}.q_des"], r.get(f"{j}.dq_des"), r.get(f"{j}.tau_ff")) for j, _ in entries]
        q_real = np.array([r[f"{j}.q"] for j, _ in entries])
        dq_real = np.array([r[f"{j}.dq"] for j, _ in entries])
        # Block-wise.
        starts = [i for i in range(len(t)) if not math.isnan(block[i]) and (i == 0 or block[i] != block[i - 1])]
        for s in starts:
            e = s
            while e < len(t) and block[e] == block[s]:
                e += 1
            out = plant.run(t, cmds, s, e, q_real[:, s], dq_real[:, s], rates[ri])
            err2 = ((out - q_real[:, s:e]) ** 2).sum(axis=1)
            which = "heldout" if held[s] else "validation" if valid[s] else "fit"
            counts[which] += e - s
            for k, ent in enumerate(entries):
                sse[ent][which] += err2[k]
        # Free-run over the whole recording, scored on the held-out samples.
        out = plant.run(t, cmds, 0, len(t), q_real[:, 0], dq_real[:, 0], rates[ri])
        err2 = ((out - q_real) ** 2)[:, held].sum(axis=1)
        for k, ent in enumerate(entries):
            sse[ent]["heldout_free_run"] += err2[k]
    result = {}
    for (j, name), s in sse.items():
        result.setdefault(j, {})[name] = {
            "heldout": math.sqrt(s["heldout"] / max(counts["heldout"], 1)),
            "heldout_free_run": math.sqrt(s["heldout_free_run"] / max(counts["heldout"], 1)),
            "fit": math.sqrt(s["fit"] / max(counts["fit"], 1)),
            "validation": math.sqrt(s["validation"] / max(counts["validation"], 1)),
        }
    json.dump(result, open(args.out, "w"), indent=1)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate")
    g.add_argument("config")
    g.add_argument("out")
    c = sub.add_parser("check")
    c.add_argument("report")
    c.add_argument("sim")
    c.add_argument("out")
    c.add_argument("--data", nargs="+", required=True)
    c.add_argument("--heldout", nargs="*", default=[])
    c.add_argument("--rate-hz", nargs="+", type=float, required=True)
    a = p.parse_args()
    if a.cmd == "generate":
        generate(a.config, a.out)
    else:
        check(a)


if __name__ == "__main__":
    main()
