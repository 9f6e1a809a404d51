//! Cost of 1 ms of MuJoCo physics (what each `apf-sim-mujoco` tick spends: the model's steps
//! with the actuator model's torques), against a baseline in the same run: the gantry
//! simulator's 1 ms robot step (`sim::robot::Robot`), the same work `apf-sim` does per tick.
//!
//! `cargo run -p sim_mujoco --example mj_step_cost [--release]`; prints p50/p99/p99.9/max in µs.
//! Standing on the hoist with the paper's PD, then released and kicked, so contacts and the
//! free base are in the measurement.

use std::time::Instant;

use sim::config::SimConfig;
use sim::joint::ActuatorCommand;
use sim::robot::Robot;
use sim_mujoco::actuator::Actuators;
use sim_mujoco::model::MjRobot;

fn report(name: &str, mut ns: Vec<u64>) {
    ns.sort_unstable();
    let p = |q: f64| ns[((ns.len() as f64 - 1.0) * q) as usize] as f64 / 1000.0;
    println!(
        "{name:<34} p50 {:7.1} µs  p99 {:7.1} µs  p99.9 {:7.1} µs  max {:7.1} µs  (n = {})",
        p(0.5),
        p(0.99),
        p(0.999),
        p(1.0),
        ns.len()
    );
}

fn main() {
    let config = SimConfig::shipped();
    let n = 5000;
    let stand = [0.0, 0.8, 1.6, 0.0, 0.8, 1.6];
    let cmd = |k: usize| {
        let s = 0.2 * (k as f64 * 0.006).sin();
        std::array::from_fn(|i| ActuatorCommand::pd(stand[i] + s, 30.0, 1.5))
    };

    let mut gantry = Robot::new(config.robot()).unwrap();
    let mut base = Vec::with_capacity(n);
    for k in 0..n {
        let c = cmd(k);
        let t = Instant::now();
        gantry.step(0.001, &c);
        base.push(t.elapsed().as_nanos() as u64);
    }

    let mut robot = MjRobot::agile_pf().unwrap();
    robot.place([0.0, 0.0, 0.296], &stand);
    let dt = robot.timestep_s();
    let per_ms = (1e-3 / dt).round() as usize;
    let mut act = Actuators::uniform(config.actuator, dt).unwrap();
    let mut mj = Vec::with_capacity(n);
    for k in 0..n {
        if k == n / 2 {
            robot.set_hoist(false);
            robot.kick([0.3, 0.2, 0.0]);
        }
        let c = cmd(k);
        let t = Instant::now();
        for _ in 0..per_ms {
            let tau = act.torques(&c, &robot.joint_q(), &robot.joint_dq());
            robot.step(&tau);
        }
        mj.push(t.elapsed().as_nanos() as u64);
    }
    println!(
        "1 ms of physics; MuJoCo step {} ms ({per_ms} per ms); gantry {} Hz substeps; {} cores available",
        dt * 1e3,
        config.physics.rate_hz,
        std::thread::available_parallelism().map_or(0, |n| n.get())
    );
    report("baseline: gantry robot (apf-sim)", base);
    report("MuJoCo floating base + actuators", mj);
}
